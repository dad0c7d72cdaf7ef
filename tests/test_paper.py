"""The paper benchmark: the relative-pose evaluation validated on ground-truth and shuffled
matches, the all-layers pass against the model's own exit test, and `--quick` end to end."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from mambaglue_loc.benchmark import paper
from mambaglue_loc.eval import homography as ev
from mambaglue_loc.eval import pose
from mambaglue_loc.presets import merge
from mambaglue_loc.train.ground_truth import matches_from_depth

POSE_CONF = pose.confs["quick"]


@pytest.fixture(scope="module")
def pose_pairs(tmp_path_factory):
    return pose.pose_pairs(POSE_CONF, tmp_path_factory.mktemp("pose-cache"))


def _records(pairs, matches, seeds=2):
    return [
        {**pose.pair_metrics(p["feats0"], p["day"], m, p, 1.0, seeds), "seconds": 0.0}
        for p, m in zip(pairs, matches, strict=True)
    ]


def test_pose_benchmark_on_ground_truth_and_shuffled_matches(pose_pairs):
    assert len(pose_pairs) == 2 and all(0.3 <= p["overlap"] <= 1.0 for p in pose_pairs)
    truth, shuffled = [], []
    rng = np.random.default_rng(0)
    for p in pose_pairs:
        f0, f1 = p["feats0"], p["day"]
        gt0, _ = matches_from_depth(
            f0["keypoints"], f1["keypoints"], p["depth0"], p["depth1"], p["K"], p["K"],
            p["T_1from0"],
        )  # fmt: skip
        m = np.where(gt0 >= 0, gt0, -1)
        assert (m >= 0).sum() >= 50
        truth.append(m)
        wrong = m.copy()
        wrong[m >= 0] = rng.permutation(m[m >= 0])
        shuffled.append(wrong)
    good, bad = (
        pose.summarize(_records(pose_pairs, truth)),
        pose.summarize(_records(pose_pairs, shuffled)),
    )
    assert good["precision"] == pytest.approx(100.0)
    assert good["lo-ransac_auc@5deg"] > 85 and good["lo-ransac_auc@20deg"] > 95
    assert bad["precision"] < 5 and bad["lo-ransac_auc@5deg"] < 5 and bad["ransac_auc@5deg"] < 5


def test_pose_error_and_estimator_on_a_known_pose():
    rng = np.random.default_rng(0)
    points = rng.uniform([-3, -2, 6], [3, 2, 12], (300, 3))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    angle = math.radians(8)
    R = np.array(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
    )
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [1.0, 0.1, 0.2]
    p0 = points @ K.T
    p1 = (points @ R.T + T[:3, 3]) @ K.T
    p0, p1 = p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:]
    for method in pose.ESTIMATORS:
        estimate = pose.estimate_relative_pose(p0, p1, K, (640, 480), method, 1.0, 0)
        assert pose.pose_error(*estimate, T) < 0.1
    assert pose.pose_error(np.eye(3), -T[:3, 3], T) == pytest.approx(8.0)  # sign folded
    assert pose.pose_error(None, None, T) == math.inf
    assert pose.estimate_relative_pose(p0[:4], p1[:4], K, (640, 480), "lo-ransac", 1.0, 0) == (
        None,
        None,
    )


def test_exit_layer():
    assert paper.exit_layer([0.5, 0.9, 0.99, 0.7], 0.95) == 3
    assert paper.exit_layer([0.5, 0.9, 0.99, 0.7], 0.8) == 2
    assert paper.exit_layer([0.5, 0.9, 0.99, 0.7], 1.0) == 5  # never stops: all five layers


@pytest.mark.parametrize("preset", ["mambaglue", "lightglue"])
def test_all_layers_pass_gives_the_models_own_exit_test_and_depths(pose_pairs, preset):
    """Stopping the recorded pass where the exit test would gives the matches of the model
    run with that exit test (pruning off), and layer n is the full-depth model."""
    triples = [(p["feats0"], p["day"], None) for p in pose_pairs]
    base = ev.matcher_conf(preset)
    runs = paper.layer_runs(base, triples, "all layers")
    for alpha in (0.8, 0.95, 1.0):
        conf = merge(
            base, {"model": {"model": {"depth_confidence": alpha, "width_confidence": -1}}}
        )
        direct, n_layers = ev.run_matcher(conf, triples)
        for run, record in zip(direct, runs, strict=True):
            stop = paper.exit_layer(record["ratios"], alpha)
            assert run["stop"] == stop <= n_layers
            agree = np.mean(run["matches0"] == record["matches0"][stop - 1])
            assert agree > 0.99


def test_perfect_matcher_on_an_identity_pair_scores_100():
    rng = np.random.default_rng(0)
    k = (rng.random((200, 2)) * [640, 480]).astype(np.float32)
    feats = {"keypoints": k, "image_size": np.array([640, 480])}
    records = [
        {
            **ev.pair_metrics(feats, feats, np.arange(200), np.eye(3), "pycolmap", 2.0, 2),
            "seconds": 0.0,
        }
    ]
    summary = ev.summarize(records)
    assert summary["precision"] == pytest.approx(100.0)
    assert summary["robust_auc@1px"] == pytest.approx(100.0, abs=0.5)
    assert summary["dlt_auc@1px"] == pytest.approx(100.0, abs=0.5)


def test_quick_benchmark_end_to_end(tmp_path):
    torch.manual_seed(0)
    work = tmp_path / "paper"
    output = paper.main(["--quick", "--work", str(work)])
    assert output == work / "benchmarks.md"
    text = output.read_text()
    for title in ("Table I", "Table II", "Table III", "Ablations"):
        assert f"### {title}" in text
    assert "not comparable figure for figure" in text and "--quick" in text
    images = sorted(p.name for p in (work / "images").glob("*.png"))
    assert images == sorted(
        f"paper_{n}.png"
        for n in ("alpha_auc", "alpha_layers", "per_layer", "pose_overlap", "localization")
    )
    report = json.loads(output.with_suffix(".json").read_text())["results"]

    def aucs(rows):
        return [
            v for m in rows.values() for k, v in m.items() if "auc@" in k and "by_seed" not in k
        ]

    for condition in ("day", "night"):
        table1 = report["homography"]["results"][condition]
        assert set(table1) >= {"nn-mutual", "nn-ratio", "lightglue", "mambaglue (full depth)"}
        table2 = report["pose"]["results"][condition]
        for value in aucs(table1) + aucs(table2):
            assert 0 <= value <= 100
        assert all(0 <= m["precision"] <= 100 for m in (*table1.values(), *table2.values()))
        for curves in report["ablation"]["results"][condition].values():
            n = curves["n_layers"]
            assert list(curves["layers"]) == [str(k) for k in range(1, n + 1)]
            layers = [curves["alpha"][f"{a:g}"]["layers"] for a in paper.ALPHAS]
            assert all(1 <= x <= n for x in layers) and layers[-1] == n  # alpha 1: full depth
            assert (
                curves["alpha"]["1"]["robust_auc@3px"] == curves["layers"][str(n)]["robust_auc@3px"]
            )
        assert paper.DEEP_LABEL in report["ablation"]["results"][condition]
    for run in report["localization"]["runs"].values():
        assert run["pairs_per_second"] > 0 and all(
            0 <= r <= 100 for v in run["recall"].values() for r in v
        )
    # a second call reads every section back
    again = paper.main(["--quick", "--work", str(work)])
    assert again.read_text().split("### Table I")[1] == text.split("### Table I")[1]


def test_sift_caches_keep_their_names():
    """The extractor key changed no SIFT cache's name: the pairs already built stay valid."""
    from pathlib import Path

    from mambaglue_loc.train.data import cache_base
    from mambaglue_loc.train.trainer import load_conf

    conf = load_conf(ev.DEFAULT_TRAIN_CONF)
    assert cache_base(conf, "homography", "train").name == "homography-train-757cbc9d.h5"
    assert cache_base(conf, "scenes", "val").name == "scenes-val-2122e6ec.h5"
    day = ev.pair_conf(conf, "day", 1024)
    assert ev.cache_path(Path("c"), day, 20000, "day").name == "homography-eval-day-550d4b32.h5"
    aliked = ev.pair_conf(conf, "day", 1024, extractor="aliked")
    assert ev.cache_path(Path("c"), aliked, 20000, "day").name.startswith("homography-eval-aliked")
    assert pose.cache_path(Path("c"), pose.confs["default"]).name == "pose-eval-234ddc88.h5"
    assert pose.cache_path(Path("c"), pose.confs["quick"]).name == "pose-eval-92a5da7f.h5"


def test_aliked_and_released_lightglue_on_quick_homographies_and_poses(tmp_path):
    """The --quick sizes with ALIKED features and LightGlue's released ALIKED weights: the
    features are ALIKED's (no scales/oris, the budget kept), the matches mostly right; MambaGlue
    without shipped ALIKED weights is refused before any work, naming its recipe."""
    torch.manual_seed(0)
    photos, cache = paper.quick_photos(tmp_path / "photos"), tmp_path / "cache"
    with pytest.raises(ValueError, match="no trained weights for aliked.*mambaglue_aliked_ft"):
        ev.evaluate(["mambaglue"], tmp_path / "no.md", photo_dirs=photos, cache_dir=cache,
                    extractor="aliked")  # fmt: skip
    assert not cache.exists()
    output = ev.evaluate(
        ["aliked+lightglue"], tmp_path / "h.md", num_pairs=2, max_keypoints=128,
        photo_dirs=photos, cache_dir=cache, ransac_seeds=2, full_depth=False, extractor="aliked",
    )  # fmt: skip
    report = json.loads(output.with_suffix(".json").read_text())
    assert report["extractor"] == "aliked" and "128 aliked keypoints" in output.read_text()
    _, pairs, _ = ev.held_out_pairs(
        ev.load_conf(ev.DEFAULT_TRAIN_CONF), "day", report["seed"], 2, 128, photos, cache, "aliked"
    )
    feats = pairs[0][0]
    assert "oris" not in feats and "scales" not in feats
    assert feats["descriptors"].shape[0] == 128 and 0 < len(feats["keypoints"]) <= 128
    assert report["results"]["day"]["aliked+lightglue"]["precision"] > 60
    pose_out = pose.evaluate(
        ["aliked+lightglue"], tmp_path / "pose.json", "quick", cache, extractor="aliked"
    )
    day = json.loads(pose_out.read_text())["results"]["day"]["aliked+lightglue"]
    assert day["precision"] > 80 and day["lo-ransac_auc@20deg"] > 50
    assert any(p.name.startswith("pose-eval-aliked-") for p in cache.iterdir())
    assert paper.variant_label("aliked+lightglue (released)", "aliked+lightglue",
                               "aliked+lightglue (full depth)")  == (
        "aliked+lightglue (released, full depth)"
    )  # fmt: skip


def test_init_skip_puts_new_heads_on_frozen_matching_weights():
    from mambaglue_loc.models import LightGlue
    from mambaglue_loc.train.trainer import load_init_weights

    shipped = LightGlue(features="sift")
    deep = LightGlue.untrained("sift", confidence_head="deep", n_layers=shipped.conf["n_layers"])
    heads = {k: v.clone() for k, v in deep.state_dict().items() if k.startswith("confidence.")}
    with pytest.raises(ValueError, match="do not fit"):
        load_init_weights(deep, "lightglue_sift")
    load_init_weights(deep, "lightglue_sift", ("confidence.",))
    for key, value in deep.state_dict().items():
        if key.startswith("confidence."):
            assert torch.equal(value, heads[key])  # the initialisation, kept
        else:
            assert torch.equal(value, shipped.state_dict()[key])
    with pytest.raises(ValueError, match="outside"):
        load_init_weights(deep, "lightglue_sift", ("log_assignment.",))
