"""Localization of toy queries against a triangulated toy model; failures are not crashes."""

import json

import h5py
import numpy as np
import pycolmap
import pytest
import toy_scene as ts

from mambaglue_loc import localization
from mambaglue_loc.evaluation import pose_errors, read_poses
from mambaglue_loc.io import CorruptFileError


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    files = ts.write_triangulated(root)
    return files


def _localize(toy, results, **kwargs):
    return localization.main(
        toy["sfm"], toy["queries"], toy["query_pairs"], toy["features"], toy["matches"], results,
        **kwargs,
    )  # fmt: skip


@pytest.mark.parametrize("conf", ["default", "covis"])
def test_localizes_queries(toy, tmp_path, conf):
    results = _localize(toy, tmp_path / "results.txt", conf=conf)
    lines = results.read_text().splitlines()
    assert [line.split()[0] for line in lines] == [q.split("/")[-1] for q in ts.QUERIES]
    assert all(len(line.split()) == 8 for line in lines)
    truth = read_poses(toy["ground_truth"])
    estimates = read_poses(results)
    for name in ts.QUERIES:
        dt, dr = pose_errors(estimates[name.split("/")[-1]], truth[name])
        assert dt < 0.05 and dr < 0.5
    logs = json.loads((tmp_path / "results.txt_logs.json").read_text())
    for name in ts.QUERIES:
        log = logs["queries"][name]
        assert log["success"] and log["num_inliers"] > 100
        assert len(log["inliers"]) == log["num_correspondences"] == len(log["point3D_ids"])


def test_covisibility_clusters(toy):
    model = pycolmap.Reconstruction(toy["sfm"])
    ids = sorted(model.images)
    assert localization.covisibility_clusters(ids, model) == [ids]


def test_too_few_correspondences_not_localized(toy, tmp_path):
    """A query whose matches are all gone falls back to its first db image's pose."""
    matches = tmp_path / "matches.h5"
    matches.write_bytes(toy["matches"].read_bytes())
    qname = ts.QUERIES[0]
    with h5py.File(matches, "a") as f:
        for key in f[qname.replace("/", "-")]:
            f[qname.replace("/", "-")][key]["matches0"][...] = -1
    results = localization.main(
        toy["sfm"], toy["queries"], toy["query_pairs"], toy["features"], matches,
        tmp_path / "results.txt",
    )  # fmt: skip
    log = localization.read_logs(results)["queries"][qname]
    assert not log["success"] and log["num_correspondences"] == 0
    first_db = pycolmap.Reconstruction(toy["sfm"]).find_image_with_name(log["db"][0])
    assert np.allclose(log["pose"], localization.pose_values(first_db.cam_from_world()))
    assert len(results.read_text().splitlines()) == len(ts.QUERIES)


def test_query_without_retrieval_left_out(toy, tmp_path):
    pairs = ts.write_pairs(
        [p.split() for p in toy["query_pairs"].read_text().splitlines() if ts.QUERIES[1] not in p],
        tmp_path / "pairs.txt",
    )
    results = localization.main(
        toy["sfm"], toy["queries"], pairs, toy["features"], toy["matches"], tmp_path / "res.txt"
    )
    names = [line.split()[0] for line in results.read_text().splitlines()]
    assert ts.QUERIES[1].split("/")[-1] not in names and len(names) == len(ts.QUERIES) - 1
    assert not localization.read_logs(results)["queries"][ts.QUERIES[1]]["success"]


def test_model_without_points(toy, tmp_path):
    with pytest.raises(ValueError, match="no 3D points"):
        localization.main(
            toy["reference"], toy["queries"], toy["query_pairs"], toy["features"],
            toy["matches"], tmp_path / "results.txt",
        )  # fmt: skip
    assert not (tmp_path / "results.txt").exists()


def test_missing_pair_names_it(toy, tmp_path):
    matches = tmp_path / "matches.h5"
    matches.write_bytes(toy["matches"].read_bytes())
    with h5py.File(matches, "a") as f:
        del f[ts.QUERIES[2].replace("/", "-")]
    with pytest.raises(KeyError, match="night_0001.jpg"):
        localization.main(
            toy["sfm"], toy["queries"], toy["query_pairs"], toy["features"], matches,
            tmp_path / "results.txt",
        )  # fmt: skip
    assert not (tmp_path / "results.txt").exists()


def test_corrupt_matches_file(toy, tmp_path):
    corrupt = tmp_path / "matches.h5"
    corrupt.write_bytes(toy["matches"].read_bytes()[:4096])
    with pytest.raises(CorruptFileError, match="matches.h5"):
        localization.main(
            toy["sfm"], toy["queries"], toy["query_pairs"], toy["features"], corrupt,
            tmp_path / "results.txt",
        )  # fmt: skip
    assert not (tmp_path / "results.txt").exists()
