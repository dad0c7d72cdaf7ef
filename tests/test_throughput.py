"""The throughput benchmark's --quick run on the tiny scene: table structure, sane figures, and a
rerun that reuses the finished measurements (real worker processes, real matching)."""

import json

import pytest

from mambaglue_loc.benchmark import throughput


def test_random_pairs_are_distinct_and_seeded():
    names = [f"db/{i:03d}.jpg" for i in range(20)]
    got = throughput.random_pairs(names, 150)
    assert len({tuple(sorted(p)) for p in got}) == 150 and all(a != b for a, b in got)
    assert got == throughput.random_pairs(names, 150)
    with pytest.raises(ValueError, match="only 190 distinct pairs"):
        throughput.random_pairs(names, 191)


def test_fresh_measures_again_what_it_is_asked_and_keeps_the_rest(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"pairs|a": {"v": 1}, "memory|b": {"v": 2}}))
    results = throughput.Results(path, fresh=True)
    calls = []

    def measure():
        calls.append(1)
        return {"v": 3}

    assert results.get("pairs|a", measure) == {"v": 3}
    assert results.get("pairs|a", measure) == {"v": 3} and len(calls) == 1  # once per run
    assert json.loads(path.read_text()) == {"pairs|a": {"v": 3}, "memory|b": {"v": 2}}
    report_only = throughput.Results(path, fresh=True, measure=False)
    assert report_only.get("memory|b", measure) == {"v": 2} and len(calls) == 1


def test_quick_run_table_and_resume(tmp_path, monkeypatch):
    output, workdir = tmp_path / "throughput.md", tmp_path / "work"
    argv = ["--quick", "--workdir", str(workdir), "--output", str(output)]
    report = throughput.main(argv)
    sections = report["sections"]

    rows = {r["variant"]: r for r in sections["pairs"]["rows"]}
    assert set(rows) == {"mambaglue (this)", "lightglue (this)"}
    for row in rows.values():
        assert row["pairs"] == 8 and len(row["seconds"]) == 2 and row["pairs_per_s"] > 0
    assert rows["lightglue (this)"]["ratio"] == 1.0  # the reference of the same checkout
    assert 0 < rows["mambaglue (this)"]["ratio"] < 100

    memory = sections["memory"]["rows"]
    assert [(r["matcher"], r["pairs"]) for r in memory] == [("nn-ratio", 10), ("nn-ratio", 40)]
    for row in memory:
        assert row["peak_mb"] >= row["rss_before_mb"] > 50  # torch and the package are imported
    assert memory[0]["vs_first"] == 1.0

    assert set(sections) == {"pairs", "memory"}  # the quick run's sections
    text = output.read_text()
    assert "## Pairs per second" in text and "## Peak memory" in text
    assert "| mambaglue (this) |" in text and "| this | nn-ratio | 2048 | 40 |" in text
    assert "CPU:" in text and "--quick" in text

    # match agreement (run when a baseline is given): the same checkout twice agrees fully
    root = throughput.Path(throughput.__file__).resolve().parents[2]
    pair_file = next((workdir / "pairs").glob("query-tiny-*.json"))
    checkouts = {k: (root, "x") for k in ("this", "baseline")}
    conf = {"threads": 1}
    got = throughput.match_agreement(
        "nn-ratio", pair_file, throughput.features(workdir, "tiny"), workdir, checkouts, conf
    )
    assert got["matched_by_either"] > 0 and got["identical"] == got["matched_by_either"]

    def no_worker(*args, **kwargs):
        raise AssertionError("a rerun must take every finished measurement from results.json")

    monkeypatch.setattr(throughput, "run_worker", no_worker)
    again = throughput.main(argv)
    assert json.dumps(again["sections"]) == json.dumps(sections)

    # --report-only measures nothing: the variant never measured is left out, not run
    partial = throughput.main([*argv, "--report-only", "--matchers", "mambaglue", "nn-ratio"])
    (row,) = partial["sections"]["pairs"]["rows"]
    assert row["variant"] == "mambaglue (this)" and row["ratio"] is None
