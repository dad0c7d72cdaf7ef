"""The homography evaluation: metrics against hand-computed values, the markdown section, and
the command end to end on photos drawn here (no wallpaper packages needed)."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from mambaglue_loc.benchmark.paper import quick_photos
from mambaglue_loc.eval import homography as ev
from mambaglue_loc.geometry import warp_points
from mambaglue_loc.train.trainer import load_conf


def test_error_auc_hand_computed():
    # errors 0.5, 1.5, failure: recall 1/3 from 0.5 px, 2/3 from 1.5 px
    aucs = ev.error_auc([1.5, math.inf, 0.5], (1.0, 3.0, 5.0))
    assert aucs == pytest.approx([3 / 12, 19 / 36, 7 / 12])
    assert ev.error_auc([0.0, 0.0], (1.0,)) == pytest.approx([1.0])
    assert ev.error_auc([math.inf], (5.0,)) == pytest.approx([0.0])


def test_corner_and_reprojection_errors():
    shift = np.array([[1.0, 0, 3], [0, 1, 4], [0, 0, 1]])
    assert ev.corner_error(np.eye(3), shift, (640, 480)) == pytest.approx(5.0)
    assert ev.corner_error(None, shift, (640, 480)) == math.inf
    p0 = np.array([[10.0, 10.0], [100.0, 50.0]])
    assert ev.reprojection_error(p0, p0 + [3, 4], shift) == pytest.approx([0.0, 0.0])
    assert ev.reprojection_error(p0, p0, shift) == pytest.approx([5.0, 5.0])


def test_pair_metrics_with_planted_wrong_matches():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, 10.0], [1e-4, 5e-5, 1.0]])
    grid = np.stack(np.meshgrid(40 + 80 * np.arange(8), 40 + 90 * np.arange(5)), -1)
    k0 = grid.reshape(-1, 2).astype(np.float64)  # 40 points, >= 80 px apart
    k1 = warp_points(k0, H) + rng.normal(0, 0.3, (40, 2))
    matches0 = np.arange(40)
    matches0[30:] = -1  # 10 unmatched
    wrong = [0, 5, 10, 15, 20]
    matches0[wrong] = [1, 6, 11, 16, 21]  # planted: the neighbour's target, tens of px off
    f0 = {"keypoints": k0.astype(np.float32), "image_size": np.array([640, 480])}
    f1 = {"keypoints": k1.astype(np.float32), "image_size": np.array([640, 480])}
    m = ev.pair_metrics(f0, f1, matches0, H, "pycolmap", 2.0, ransac_seeds=3)
    assert (m["matches"], m["correct"]) == (30, 25)
    assert m["precision"] == pytest.approx(25 / 30)
    assert len(m["robust_errors"]) == 3  # one robust fit per seed of its sampling
    assert max(m["robust_errors"]) < 1.0 < m["dlt_error"]  # DLT has no outlier rejection
    none = ev.pair_metrics(f0, f1, np.full(40, -1), H, "opencv", 2.0, ransac_seeds=2)
    assert (none["matches"], none["precision"], none["robust_errors"]) == (0, 0.0, [math.inf] * 2)


def test_precision_at_a_number_of_correct_matches_interpolates_between_cuts():
    k = np.stack([50.0 * np.arange(10), np.full(10, 100.0)], 1).astype(np.float32)  # 50 px apart
    feats = {"keypoints": k, "image_size": np.array([640, 480])}
    matches0 = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 6])  # the last four are wrong
    scores0 = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.85, 0.55, 0.3, 0.2])
    pair, run = (feats, feats, np.eye(3)), {"matches0": matches0, "scores0": scores0}
    empty = {"matches0": np.full(10, -1), "scores0": np.zeros(10)}
    counts = ev.match_counts([pair, pair], [run, empty])
    assert counts.tolist() == [[6, 10], [0, 0]]
    assert ev.pair_precision(counts).tolist() == [0.6, 0.0]  # no match counts 0%
    # cuts: > 0.1 keeps 6 of 10 right, > 0.45 5 of 7, > 0.75 2 of 3
    cuts = (0.1, 0.45, 0.75)
    precision, cut = ev.precision_at_count([pair], [run], 5.5, cuts)
    assert (precision, cut) == pytest.approx((100 * (0.6 + 5 / 7) / 2, 0.275))
    precision, cut = ev.precision_at_count([pair], [run], 3.5, cuts)
    assert (precision, cut) == pytest.approx((100 * (5 / 7 + 2 / 3) / 2, 0.6))
    assert ev.precision_at_count([pair], [run], 7, cuts) is None  # no cut keeps that many
    assert ev.precision_at_count([pair], [run], 1, cuts) is None


def test_seed_mean_auc_averages_the_seeds():
    errors = np.array([[1.0, 3.0], [2.0, 4.0], [math.inf, 0.5]])  # 3 pairs x 2 seeds
    per_seed = [ev.error_auc(errors[:, s], (5.0,))[0] for s in range(2)]
    assert ev.seed_mean_auc(errors, (5.0,)) == pytest.approx([np.mean(per_seed)])
    assert per_seed[0] != pytest.approx(per_seed[1])  # the test would not see a mix-up


def test_paired_difference_bootstrap():
    rng = np.random.default_rng(0)
    full = [
        {"precision": p, "robust_errors": [e, e + s]}
        for p, e, s in zip(rng.random(60), rng.random(60) * 8, rng.random(60), strict=True)
    ]
    same = ev.paired_difference(full, full, samples=200)
    for name in ("precision", "robust_auc@5px"):
        assert same[name] == {"delta": 0.0, "interval": [0.0, 0.0]}
    # exit worse on every pair: 10 points of precision less, each corner error 1 px larger
    worse = [
        {"precision": r["precision"] - 0.1, "robust_errors": [e + 1 for e in r["robust_errors"]]}
        for r in full
    ]
    cost = ev.paired_difference(worse, full, samples=200)
    assert cost["precision"]["delta"] == pytest.approx(-10.0)
    auc = cost["robust_auc@5px"]
    assert auc["interval"][0] <= auc["delta"] <= auc["interval"][1] < 0
    expected = [
        ev.seed_mean_auc(np.array([r["robust_errors"] for r in rows]), (5.0,))[0]
        for rows in (worse, full)
    ]
    assert auc["delta"] == pytest.approx(100 * (expected[0] - expected[1]))
    # a noisy difference that favours neither: the interval straddles zero
    noisy = [{**r, "robust_errors": list(rng.random(2) * 8)} for r in full]  # same spread
    low, high = ev.paired_difference(noisy, full, samples=200)["robust_auc@5px"]["interval"]
    assert low < 0 < high
    with pytest.raises(ValueError, match="same"):
        ev.paired_difference(full[:10], full)


def test_write_section_replaces_only_the_marked_part(tmp_path):
    path = tmp_path / "homography.md"
    ev.write_section(path, "first table")
    assert path.read_text().startswith("# Homography evaluation")
    text = path.read_text().replace("# Homography evaluation", "# Title\n\nProse before.")
    path.write_text(text + "\nProse after.\n")
    ev.write_section(path, "second table\n")
    text = path.read_text()
    assert "first table" not in text and text.count("second table") == 1
    assert text.startswith("# Title\n\nProse before.") and text.endswith("Prose after.\n")
    assert text.count(ev.MARKERS[0]) == 1 and text.count(ev.MARKERS[1]) == 1


def test_conditions_and_variants():
    conf = load_conf(ev.DEFAULT_TRAIN_CONF)
    night = ev.pair_conf(conf, "night", 256)
    assert night["night_probabilities"] == [0.0, 1.0] and night["max_keypoints"] == 256
    assert ev.pair_conf(conf, "day", 256)["night_probabilities"] == [0.0, 0.0]
    assert "val_pairs" not in night
    with pytest.raises(ValueError, match="dusk"):
        ev.pair_conf(conf, "dusk", 256)
    variants = dict(ev.matcher_variants(["nn-ratio", "mambaglue"], random_weights=True))
    assert list(variants) == ["nn-ratio", "mambaglue", "mambaglue (full depth)"]
    full = variants["mambaglue (full depth)"]["model"]
    assert full["allow_random_weights"] and full["model"]["depth_confidence"] == -1
    assert variants["mambaglue"]["model"]["model"]["depth_confidence"] > 0
    with pytest.raises(ValueError, match="nope"):
        ev.matcher_variants(["nope"])


@pytest.mark.parametrize("script", ["sweep_filter_threshold.py", "error_by_pair_difficulty.py"])
def test_diagnostic_scripts_name_an_unknown_preset_before_any_work(script, tmp_path):
    output = tmp_path / "report.md"
    path = Path(__file__).parents[1] / "scripts" / script
    argv = [sys.executable, str(path), "--matchers", "mambaglue,nope", "--output", str(output)]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert done.returncode != 0
    assert "Unknown matcher preset 'nope'" in done.stderr
    assert not output.exists()


def test_descriptor_ranks_count_the_more_similar_descriptors_on_each_side():
    """scripts/error_by_pair_difficulty.py's descriptor column, against a brute-force count."""
    path = Path(__file__).parents[1] / "scripts" / "error_by_pair_difficulty.py"
    spec = importlib.util.spec_from_file_location("error_by_pair_difficulty", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    rng = np.random.default_rng(0)
    d1 = rng.normal(size=(12, 8))  # N1 x D
    d0 = np.concatenate([d1[[3]] + 0.01 * rng.normal(size=(1, 8)), rng.normal(size=(2, 8))])
    gt0 = np.array([3, 7, -1])  # point 0's partner is its near copy; point 1's is arbitrary
    rank0, rank1 = script.descriptor_ranks({"descriptors": d0.T}, {"descriptors": d1.T}, gt0)
    assert rank0[0] == 0 and rank1[0] == 0 and len(rank0) == 2

    def unit(d):
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    sim = unit(d0) @ unit(d1).T
    assert rank0[1] == sorted(-sim[1]).index(-sim[1, 7])
    assert rank1[1] == sorted(-sim[:, 7]).index(-sim[1, 7])


def _write_photos(folder, count: int = 3) -> None:
    """Textured photos whose names fall in the validation split (hash bucket < val_percent)."""
    quick_photos(folder, count)
    (folder / "photo_not_val.png").write_bytes(b"")  # train split: never read (would fail)


def test_command_end_to_end(tmp_path, monkeypatch):
    photos = tmp_path / "photos"
    _write_photos(photos)
    output = tmp_path / "docs" / "homography.md"
    argv = [
        "--matchers", "nn-ratio,mambaglue",
        "--num_pairs", "2",
        "--max_keypoints", "128",
        "--photo_dirs", str(photos),
        "--cache_dir", str(tmp_path / "cache"),
        "--output", str(output),
        "--random_weights",
        "--compare", "mambaglue:nn-ratio",
    ]  # fmt: skip
    assert ev.main(argv) == output
    text = output.read_text()
    assert "UNTRAINED" in text and "| mambaglue (full depth) |" in text
    assert "**Exit test against full depth**" in text and "| mambaglue | night |" in text
    assert "**day**" in text and "**night**" in text and "| nn-ratio |" in text
    report = json.loads(output.with_suffix(".json").read_text())
    assert report["num_pairs"] == 2 and report["photos"]["val_photos"] == 3
    assert report["command"].startswith("python -m mambaglue_loc.eval.homography --matchers")
    for condition in ("day", "night"):
        rows = report["results"][condition]
        assert set(rows) == {"nn-ratio", "mambaglue", "mambaglue (full depth)"}
        assert rows["nn-ratio"]["layers"] is None and rows["nn-ratio"]["matches"] > 0
        assert 1 <= rows["mambaglue (full depth)"]["layers"] <= rows["mambaglue"]["n_layers"]
        assert 0 <= rows["nn-ratio"]["precision"] <= 100
        cost = report["exit_test"][condition]["mambaglue"]["robust_auc@5px"]
        assert cost["interval"][0] <= cost["delta"] <= cost["interval"][1]
        assert list(report["exit_test"][condition]) == ["mambaglue"]
        delta = report["comparisons"][condition]["mambaglue − nn-ratio"]["precision"]
        expected = rows["mambaglue"]["precision"] - rows["nn-ratio"]["precision"]
        assert delta["delta"] == pytest.approx(expected, abs=1e-6)
    assert "**Matchers against each other**" in text and "| mambaglue − nn-ratio | day |" in text
    with pytest.raises(ValueError, match="Cannot compare"):
        ev.main([*argv[:-1], "mambaglue:nope"])
    caches = sorted((tmp_path / "cache").glob("homography-eval-*.h5"))
    assert [p.name.split("-")[2] for p in caches] == ["day", "night"]
    with h5py.File(caches[0], "r") as f:  # plain h5py reads the cache
        assert sorted(f) == ["0", "1"] and f["0"].attrs["complete"]
        assert f["0"]["descriptors0"].shape[0] == 128
        assert f["0"]["keypoints1"].shape[1] == 2 and f["0"]["H_1from0"].shape == (3, 3)

    def no_photos(*args):
        raise AssertionError("the rerun must read the cached pairs")

    monkeypatch.setattr(ev, "textured_photos", no_photos)
    ev.main(["--matchers", "nn-ratio", *argv[2:-1]])  # no learned matcher: no weights needed
    text = output.read_text()
    assert text.count(ev.MARKERS[0]) == 1 and "| mambaglue" not in text
