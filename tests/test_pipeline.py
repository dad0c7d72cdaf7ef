"""The whole Aachen flow on a tiny synthetic scene, and a rerun that redoes nothing."""

import json

import h5py
import numpy as np
import pycolmap
import pytest
from browser import colour_fraction, open_offline

from mambaglue_loc.synthetic import confs as scene_confs
from mambaglue_loc.synthetic import generate_scene
from pipelines import aachen

# The generator's tiny scene at 320 x 240: enough SIFT keypoints to triangulate and localize.
SCENE = {**scene_confs["tiny"], "width": 320, "height": 240, "focal": 275.0, "num_db": 10}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("aachen")
    dataset = generate_scene(root / "dataset", seed=0, **SCENE)
    out = aachen.run(
        "nn-ratio", dataset, root / "outputs", num_covis=5, num_loc=3, visualize=True, ply=True,
        report=True,
    )  # fmt: skip
    return dataset, root / "outputs", out


def test_results_and_recall(run):
    dataset, outputs, out = run
    lines = out["results"].read_text().splitlines()
    queries = [line.split()[0] for q in aachen.QUERY_LISTS for line in (dataset / q).open()]
    assert sorted(line.split()[0] for line in lines) == sorted(q.split("/")[-1] for q in queries)
    assert all(len(line.split()) == 8 for line in lines)
    recall = json.loads((outputs / "recall.json").read_text())
    assert set(recall) == {"day", "night"} and all(len(v) == 3 for v in recall.values())
    assert recall == out["recall"]
    assert pycolmap.Reconstruction(out["sfm"]).num_points3D() > 0
    logs = json.loads(out["results"].with_name(out["results"].name + "_logs.json").read_text())
    assert any(log["success"] for name, log in logs["queries"].items() if "/day/" in name)
    assert all(p.exists() for p in out["figures"]) and out["ply"].exists()


def test_files_follow_formats(run):
    _, outputs, _ = run
    with h5py.File(outputs / "feats-sift.h5", "r") as f:
        group = f["db"]["db_0001.jpg"]
        n = group["keypoints"].shape[0]
        assert group["keypoints"].shape == (n, 2) and group["descriptors"].shape == (128, n)
        assert group["keypoints"].dtype == np.float16 and "uncertainty" in group["keypoints"].attrs
        assert list(group["image_size"][()]) == [SCENE["width"], SCENE["height"]]
    with h5py.File(outputs / "matches-db_sift+nn-ratio.h5", "r") as f:
        name0 = next(iter(f))
        pair = f[name0][next(iter(f[name0]))]
        assert pair["matches0"].dtype == np.int16 and pair["matching_scores0"].dtype == np.float16


def test_rerun_redoes_nothing(run):
    dataset, outputs, out = run
    before = out["results"].read_text()
    again = aachen.run("nn-ratio", dataset, outputs, num_covis=5, num_loc=3)
    assert again["results"].read_text() == before
    assert again["timings"]["triangulation"] < 0.5


def test_report_in_browser(run, tmp_path):
    _, outputs, out = run
    text = out["report"].read_text()
    assert out["report"] == outputs / "report.html" and "Localization recall" in text
    seen = open_offline(out["report"], tmp_path / "report.png")
    assert seen["errors"] == [] and all(url.startswith("file:") for url in seen["requests"])
    # 2 day and 2 night queries (3 shown per condition) and 3 database pairs, all decoded.
    assert len(seen["images"]) == 7 and all(done and width > 0 for done, width in seen["images"])
    assert colour_fraction(seen["canvas"], (17, 17, 17), 8) < 0.995
    assert colour_fraction(seen["canvas"], (77, 163, 255)) > 1e-4  # database cameras
    logs = json.loads(out["results"].with_name(out["results"].name + "_logs.json").read_text())
    if any(log["success"] for log in logs["queries"].values()):
        assert colour_fraction(seen["canvas"], (255, 140, 0)) > 1e-5  # localized queries
