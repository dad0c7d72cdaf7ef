"""matching.py and matchers/nearest_neighbor.py on real SIFT features of rendered images."""

import time

import cv2
import h5py
import numpy as np
import pytest
import torch
from feature_images import write_scene_images

from mambaglue_loc import io, matchers
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.matchers.nearest_neighbor import NearestNeighbor
from mambaglue_loc.matching import confs, dedupe_pairs, main, match_features


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("scene")
    truth = write_scene_images(root / "images", num_scenes=2)
    cv2.imwrite(str(root / "images" / "flat.png"), np.full((50, 50), 90, np.uint8))
    features = extract_features("sift", root / "images", root)
    return root, features, truth


def test_presets_mirror_yaml():
    assert confs["nn-ratio"] == {
        "output": "matches-nn-ratio",
        "model": {
            "name": "nearest_neighbor",
            "mutual_check": True,
            "ratio_threshold": 0.8,
            "distance_threshold": None,
        },
    }
    assert confs["nn-mutual"]["model"]["ratio_threshold"] is None


def test_matches_are_right_and_layout_is_hloc(scene, tmp_path):
    root, features, truth = scene
    pairs = [("db/scene0.png", "query/scene0.png"), ("db/scene1.png", "query/scene1.png")]
    path = match_features("nn-ratio", pairs, features, matches=tmp_path / "m.h5")
    with h5py.File(path, "r") as f:
        group = f["db-scene0.png"]["query-scene0.png"]
        assert set(group) == {"matches0", "matching_scores0"}
        assert group["matches0"].dtype == np.int16
        assert group["matching_scores0"].dtype == np.float16
        n0 = f["db-scene0.png"]["query-scene0.png"]["matches0"].shape[0]
    assert n0 == len(io.read_keypoints(features, "db/scene0.png"))
    for name0, name1 in pairs:
        m, scores = io.read_matches(path, name0, name1)
        assert len(m) > 50 and np.all((scores > 0) & (scores <= 1))
        kp0, kp1 = io.read_keypoints(features, name0), io.read_keypoints(features, name1)
        H = truth[name1][1]
        projected = cv2.perspectiveTransform(kp0[m[:, 0]][None].astype(np.float64), H)[0]
        error = np.linalg.norm(projected - kp1[m[:, 1]], axis=1)
        assert np.mean(error < 3) > 0.9


def test_pairs_file_dedupe_resume_and_default_name(scene, tmp_path):
    root, features, _ = scene
    pairs_path = tmp_path / "pairs-test.txt"
    a, b, c = "db/scene0.png", "query/scene0.png", "db/scene1.png"
    io.write_pairs(pairs_path, [(a, b)])
    path = match_features("nn-mutual", pairs_path, features, tmp_path)
    assert path == tmp_path / "feats-sift_matches-nn-mutual_pairs-test.h5"
    with h5py.File(path, "a") as f:  # a sentinel, and what a kill mid-pair leaves behind
        f[io.names_to_pair(a, b)]["matching_scores0"][0] = 0.125
        f.create_group(io.TMP_GROUP).create_dataset("matches0", data=np.zeros(3, np.int16))
    io.write_pairs(pairs_path, [(a, b), (b, a), (a, c), (c, a), (a, a)])
    match_features("nn-mutual", pairs_path, features, tmp_path)
    with h5py.File(path, "r") as f:
        assert f[io.names_to_pair(a, b)]["matching_scores0"][0] == 0.125  # resumed, not redone
        assert io.TMP_GROUP not in f
        assert io.names_to_pair(b, a) not in f and io.names_to_pair(c, a) not in f
        assert io.names_to_pair(a, c) in f
        assert io.names_to_pair(a, a) not in f
    match_features("nn-mutual", pairs_path, features, tmp_path, overwrite=True)
    with h5py.File(path, "r") as f:
        assert f[io.names_to_pair(a, b)]["matching_scores0"][0] != 0.125
    assert dedupe_pairs([(a, b), (b, a), (a, b), (a, c)]) == [(a, b), (a, c)]


def test_zero_keypoints_give_no_matches(scene, tmp_path):
    _, features, _ = scene
    pairs = [("flat.png", "db/scene0.png"), ("db/scene1.png", "flat.png")]
    path = match_features("nn-ratio", pairs, features, matches=tmp_path / "m.h5")
    with h5py.File(path, "r") as f:
        assert f["flat.png/db-scene0.png/matches0"].shape == (0,)
        m = f["db-scene1.png/flat.png/matches0"][()]
        assert len(m) == len(io.read_keypoints(features, "db/scene1.png")) and np.all(m == -1)
    assert len(io.read_matches(path, "db/scene0.png", "flat.png")[0]) == 0


def test_features_ref_second_file(scene, tmp_path):
    root, features, _ = scene
    ref = extract_features(
        "sift", root / "images", image_list=["db/scene0.png"], feature_path=tmp_path / "ref.h5"
    )
    pairs = [("query/scene0.png", "db/scene0.png")]
    path = match_features("nn-ratio", pairs, features, tmp_path, features_ref=ref)
    assert len(io.read_matches(path, *pairs[0])[0]) > 50
    with pytest.raises(KeyError, match=r"ref\.h5: query/scene0\.png"):
        match_features(
            "nn-ratio",
            [("db/scene0.png", "query/scene0.png")],
            features,
            matches=tmp_path / "m2.h5",
            features_ref=ref,
        )


def test_bad_inputs(scene, tmp_path):
    _, features, _ = scene
    with pytest.raises(KeyError, match=r"feats-sift\.h5: db/nope\.png"):
        match_features("nn-ratio", [("db/scene0.png", "db/nope.png")], features, tmp_path)
    bad_pairs = tmp_path / "pairs.txt"
    bad_pairs.write_text("db/scene0.png query/scene0.png\ndb/scene1.png\n")
    with pytest.raises(ValueError, match=r"pairs.txt:2"):
        match_features("nn-ratio", bad_pairs, features, tmp_path)
    with pytest.raises(ValueError, match="Unknown matchers preset"):
        match_features("superglue", [], features, tmp_path)
    with pytest.raises(ValueError, match="Unknown options"):
        match_features(
            {"model": {"name": "nearest_neighbor", "ratio": 0.8}},
            [("db/scene0.png", "query/scene0.png")],
            features,
            matches=tmp_path / "m.h5",
        )


def test_descriptor_sizes(tmp_path, monkeypatch):
    path = tmp_path / "feats.h5"
    rng = np.random.default_rng(0)
    with io.H5Writer(path) as writer:
        for name, dim in (("a", 128), ("b", 128), ("c", 64)):
            io.write_features(
                writer,
                name,
                {
                    "keypoints": rng.random((10, 2), np.float32),
                    "descriptors": rng.random((dim, 10), np.float32),
                    "scores": np.ones(10, np.float32),
                    "image_size": np.array([10, 10]),
                },
            )
    with pytest.raises(ValueError, match=r"\(a, c\).*128 and 64"):
        match_features("nn-ratio", [("a", "c")], path, matches=tmp_path / "m.h5")

    class Wants256(NearestNeighbor):
        descriptor_dim = 256

    monkeypatch.setattr(matchers, "get_matcher", lambda name: Wants256)
    monkeypatch.setattr("mambaglue_loc.matching.get_matcher", lambda name: Wants256)
    with pytest.raises(ValueError, match="expects 256"):
        match_features("nn-ratio", [("a", "b")], path, matches=tmp_path / "m3.h5")


def test_registry():
    assert matchers.get_matcher("nearest_neighbor") is NearestNeighbor
    assert set(matchers.MATCHERS) == {"nearest_neighbor", "learned"}
    with pytest.raises(ValueError, match="Unknown matcher 'sift'"):
        matchers.get_matcher("sift")


def _unit(v):
    return torch.nn.functional.normalize(torch.tensor(v, dtype=torch.float32), dim=0)


def test_ratio_test_is_on_distances():
    # Image 0: one descriptor at e0. Image 1: candidates at L2 distances 0.5 and 0.6 or 0.7.
    def candidate(dist):  # unit vector at this L2 distance from e0
        cos = 1 - dist**2 / 2
        return [cos, np.sqrt(1 - cos**2), 0]

    d0 = _unit([[1.0], [0.0], [0.0]])
    matcher = NearestNeighbor({"ratio_threshold": 0.8, "mutual_check": False})
    pass_ = torch.tensor([candidate(0.5), candidate(0.7)], dtype=torch.float32).T
    fail = torch.tensor([candidate(0.5), candidate(0.6)], dtype=torch.float32).T
    pass_[2, 1] = fail[2, 1] = 0.0
    pass_[1, 1], fail[1, 1] = -pass_[1, 1], -fail[1, 1]  # the two on either side of e0
    out = matcher({"descriptors0": d0, "descriptors1": pass_})
    assert out["matches0"].tolist() == [0]
    assert out["matching_scores0"].item() == pytest.approx(1 - 0.25 / 4, abs=1e-5)
    # 0.5 / 0.6 = 0.83 > 0.8 fails on distances (on squared distances 0.69 would pass).
    assert matcher({"descriptors0": d0, "descriptors1": fail})["matches0"].tolist() == [-1]


def test_mutual_check_and_edge_sizes():
    d1 = torch.eye(3)
    d0 = torch.stack([d1[:, 0], d1[:, 0] * 0.9 + d1[:, 1] * 0.1], 1)  # both nearest to d1[:, 0]
    out = NearestNeighbor({"mutual_check": True})({"descriptors0": d0, "descriptors1": d1})
    assert out["matches0"].tolist() == [0, -1]
    out = NearestNeighbor({"mutual_check": False})({"descriptors0": d0, "descriptors1": d1})
    assert out["matches0"].tolist() == [0, 0]
    ratio = NearestNeighbor({"ratio_threshold": 0.8})
    assert ratio({"descriptors0": d0, "descriptors1": d1[:, :1]})["matches0"].tolist() == [0, -1]
    empty = ratio({"descriptors0": d0, "descriptors1": d1[:, :0]})
    assert empty["matches0"].tolist() == [-1, -1]
    assert ratio({"descriptors0": d0[:, :0], "descriptors1": d1})["matches0"].shape == (0,)


def test_nn_speed_2048():
    gen = torch.Generator().manual_seed(0)
    d0 = torch.nn.functional.normalize(torch.rand(128, 2048, generator=gen), dim=0)
    d1 = torch.nn.functional.normalize(d0 + 0.05 * torch.randn(128, 2048, generator=gen), dim=0)
    matcher = NearestNeighbor({"ratio_threshold": 0.8})
    matcher({"descriptors0": d0, "descriptors1": d1})
    start = time.perf_counter()
    out = matcher({"descriptors0": d0, "descriptors1": d1})
    assert time.perf_counter() - start < 1.0  # ~50 ms on one busy core
    assert (out["matches0"] == torch.arange(2048)).float().mean() > 0.5


def test_cli(scene, tmp_path):
    _, features, _ = scene
    pairs = io.write_pairs(tmp_path / "pairs.txt", [("db/scene0.png", "query/scene0.png")])
    path = main(
        [
            "--pairs",
            str(pairs),
            "--features",
            str(features),
            "--matches",
            str(tmp_path / "m.h5"),
            "--conf",
            "nn-mutual",
        ]
    )
    assert len(io.read_matches(path, "db/scene0.png", "query/scene0.png")[0]) > 50
