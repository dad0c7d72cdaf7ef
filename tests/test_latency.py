"""The latency benchmark's parts on tiny sizes: inputs, timing loop, report. No timing asserts."""

import cv2
import numpy as np
import pytest

from mambaglue_loc.benchmark import latency
from mambaglue_loc.extractors import SIFT
from mambaglue_loc.presets import load_preset
from mambaglue_loc.synthetic import confs
from mambaglue_loc.synthetic.scene import default_scene_conf

TINY_SCENE = {k: v for k, v in confs["tiny"].items() if k in default_scene_conf}
IMAGE = (160, 120)


def features(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    desc = np.abs(rng.normal(size=(n, 128))).astype(np.float32)
    return {
        "keypoints": (rng.random((n, 2)) * IMAGE).astype(np.float32),
        "scales": rng.uniform(2, 10, n).astype(np.float32),
        "oris": rng.uniform(0, 360, n).astype(np.float32),
        "scores": np.sort(rng.random(n))[::-1].astype(np.float32),
        "descriptors": desc / np.linalg.norm(desc, axis=1, keepdims=True),
    }


def test_exact_size_cuts_or_pads():
    f = features(50)
    cut = latency.exact_size(f, 20, IMAGE, np.random.default_rng(0))
    assert all(np.array_equal(cut[k], f[k][:20]) for k in f)
    padded = latency.exact_size(f, 130, IMAGE, np.random.default_rng(0))
    assert all(len(v) == 130 and v.dtype == f[k].dtype for k, v in padded.items())
    assert all(np.array_equal(padded[k][:50], f[k]) for k in f)
    kp = padded["keypoints"][50:]
    assert (kp >= 0).all() and (kp <= np.asarray(IMAGE) - 1).all()
    desc = padded["descriptors"][50:]
    assert (desc >= 0).all() and np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-4)
    again = latency.exact_size(f, 130, IMAGE, np.random.default_rng(0))
    assert all(np.array_equal(again[k], padded[k]) for k in f)
    with pytest.raises(ValueError, match="No keypoints"):
        latency.exact_size(features(0), 10, IMAGE, np.random.default_rng(0))


def test_inputs_have_exact_sizes_and_are_sifts_strongest():
    inputs = latency.build_inputs([16, 3000], seed=0, image_size=IMAGE, scene_conf=TINY_SCENE)
    assert sorted(inputs) == [16, 3000]
    for k, pair in inputs.items():
        assert len(pair) == 2 and all(len(f[key]) == k for f in pair for key in f)
    # the 16-keypoint inputs are what SIFT(max_keypoints=16) gives on the same views
    sift_conf = {k: v for k, v in load_preset("extractors", "sift")["model"].items() if k != "name"}
    images = latency.render_pair(0, IMAGE, TINY_SCENE)
    for image, f in zip(images, inputs[16], strict=True):
        direct = SIFT({**sift_conf, "max_keypoints": 16})(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
        assert all(np.array_equal(direct[key], f[key]) for key in direct)


def test_interleaved_timing_counts_and_budget():
    calls = []
    runs = {"a": lambda: calls.append("a") or "A", "b": lambda: calls.append("b") or "B"}
    times, outputs = latency.time_interleaved(runs, repeats=4, warmup=1, synchronize=lambda: None)
    assert outputs == {"a": "A", "b": "B"} and all(len(t) == 4 for t in times.values())
    assert calls == ["a", "b", "a", "b", "b", "a", "a", "b", "b", "a"]  # alternating direction
    times, _ = latency.time_interleaved(runs, 50, 1, lambda: None, budget_s=1e-12)
    assert all(len(t) == latency.MIN_REPEATS for t in times.values())


def test_exponent_fit():
    sizes = [256, 512, 1024, 2048]
    assert latency.fit_exponent(sizes, [3e-4 * s**1.5 for s in sizes]) == pytest.approx(1.5)
    assert latency.fit_exponent([256], [1.0]) is None


def test_write_section_replaces_only_its_block(tmp_path):
    path = tmp_path / "latency.md"
    path.write_text(
        "# Latency\n\nMethod text.\n\n<!-- latency:cpu:begin -->\nold\n"
        "<!-- latency:cpu:end -->\n\nAfter.\n"
    )
    latency.write_section(path, "cpu", "new table")
    latency.write_section(path, "cuda", "gpu table")
    latency.write_section(path, "cpu", "newer table")
    text = path.read_text()
    assert "old" not in text and "new table" not in text and text.count("newer table") == 1
    assert text.startswith("# Latency\n\nMethod text.") and "After." in text
    assert text.index("newer table") < text.index("After.") < text.index("gpu table")
    assert text.count("<!-- latency:cpu:begin -->") == 1
    assert text.count("<!-- latency:cuda:end -->") == 1


def row(size, preset, mode, precision, median, **extra):
    return {
        "size": size,
        "preset": preset,
        "mode": mode,
        "precision": precision,
        "median": median,
        "q1": median * 0.9,
        "q3": median * 1.1,
        "seconds": [median / 1000] * 3,
        "stop": 5,
        "matches": 0,
        "repeats": 3,
        "identical": 1.0,
        "identical_matched": None,
        **extra,
    }


def test_ratio_pairs_the_runs_of_each_round():
    """A drift of the machine between rounds hits both runs of a round: the per-round ratio
    cancels it, the ratio of the medians would not (here 2.2 / 1.0)."""
    mambaglue = {"seconds": [1.0, 3.0, 2.2]}
    lightglue = {"seconds": [0.9, 1.0, 2.0]}
    assert latency.paired_ratio(mambaglue, lightglue) == pytest.approx(1.0 / 0.9)


def test_report_states_the_ratio_at_1024():
    rows = [
        row(1024, p, mode, prec, ms)
        for p, ms in (("mambaglue", 105.0), ("lightglue", 100.0))
        for mode in latency.MODES
        for prec in ("fp32", "bf16")
        if prec == "fp32" or mode == "full"
    ]
    result = {
        "device": "cpu",
        "rows": rows,
        "branches": {"milliseconds": {"mamba": {1024: 2.0}}, "exponents": {"mamba": None}},
        "weights": {"mambaglue": "random", "lightglue": "random"},
        "features": "sift",
    }
    text = latency.render_report(result, "python -m x", {"CPU": "test"})
    assert "MambaGlue / LightGlue at 1024 keypoints, full depth, fp32, cpu: 1.05×" in text
    plot = f"images/latency{latency.plot_suffix(latency.section_name('cpu', 'sift'))}.png"
    assert "**random**" in text and "n/a" in text and plot in text


def test_end_to_end_tiny(tmp_path):
    conf = {
        "sizes": [16, 24],
        "repeats": 1,
        "warmup": 1,
        "devices": ["cpu"],
        "precisions": ["fp32"],
        "image_size": IMAGE,
        "scene_conf": TINY_SCENE,
    }
    output = latency.run_benchmark(conf, tmp_path / "docs" / "latency.md", "python -m test")
    text = output.read_text()
    section = latency.section_name("cpu", "sift")
    assert f"<!-- latency:{section}:begin -->" in text and "| 24 | exit |" in text
    assert "Command: `python -m test`" in text and "no ratio at 1024" in text
    plot = f"latency{latency.plot_suffix(section)}.png"
    assert (tmp_path / "docs" / "images" / plot).stat().st_size > 1000


def test_end_to_end_tiny_at_the_papers_size(tmp_path):
    """`--features aliked`: ALIKED inputs, d 256 / 9 layers, LightGlue with its released weights
    and MambaGlue started from them, in its own section beside the SIFT one; the report says
    which CPU paths ran."""
    conf = {
        "features": "aliked",
        "sizes": [16],
        "repeats": 1,
        "warmup": 0,
        "devices": ["cpu"],
        "precisions": ["fp32"],
        "image_size": (320, 240),
        "scene_conf": TINY_SCENE,
    }
    output = latency.run_benchmark(conf, tmp_path / "latency.md", "python -m test")
    text = output.read_text()
    section = latency.section_name("cpu", "aliked")
    assert f"<!-- latency:{section}:begin -->" in text and "| 16 | full |" in text
    assert "aliked: d 256, 9 layers, 4 heads" in text and "- CPU paths: " in text
    assert latency.RELEASED_START in text
    assert (tmp_path / "images" / f"latency{latency.plot_suffix(section)}.png").exists()


@pytest.mark.parametrize(
    ("flags", "march", "section"),
    [
        ("avx2 fma avx512f", None, "cpu:aliked"),
        ("avx2 fma", None, "cpu:aliked:avx2"),
        ("avx2 fma avx512f", "x86-64-v3", "cpu:aliked:x86-64-v3"),
    ],
)
def test_each_cpu_kind_has_its_own_section(monkeypatch, flags, march, section):
    """An AVX2-only machine's figures go beside the AVX-512 ones, not over them."""
    monkeypatch.setattr(latency, "cpu_flags", lambda: flags)
    if march:
        monkeypatch.setenv("MAMBAGLUE_MARCH", march)
    else:
        monkeypatch.delenv("MAMBAGLUE_MARCH", raising=False)
    assert latency.section_name("cpu", "aliked") == section
    assert latency.section_name("cuda", "aliked") == "cuda:aliked"
