"""PNGs of matches and of a query's inliers, PLY of the triangulated points."""

import cv2
import numpy as np
import pycolmap
import pytest
import toy_scene as ts

from mambaglue_loc import visualization


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return ts.write_localized(tmp_path_factory.mktemp("toy"))


def test_pair_matches_png(toy, tmp_path):
    out = visualization.save_pair_matches(
        toy["images"], toy["features"], toy["matches"], "db/db_0001.jpg", "db/db_0002.jpg",
        tmp_path / "pair.png",
    )  # fmt: skip
    image = cv2.imread(str(out))
    assert image is not None and image.shape[1] > 2 * ts.WIDTH - 10


def test_query_inliers_png(toy, tmp_path):
    out = visualization.save_query_inliers(
        toy["images"], toy["features"], toy["results"], toy["sfm"], ts.QUERIES[0],
        tmp_path / "query.png",
    )  # fmt: skip
    assert cv2.imread(str(out)) is not None
    with pytest.raises(KeyError, match="unknown.jpg"):
        visualization.save_query_inliers(
            toy["images"], toy["features"], toy["results"], toy["sfm"], "query/day/unknown.jpg",
            tmp_path / "q.png",
        )  # fmt: skip


def test_missing_image_is_named(toy, tmp_path):
    with pytest.raises(FileNotFoundError, match="db_0009.jpg"):
        visualization.read_image(toy["images"], "db/db_0009.jpg")


def test_ply_export_reads_back(toy, tmp_path):
    out = visualization.export_ply(toy["sfm"], tmp_path / "points.ply")
    model = pycolmap.Reconstruction(toy["sfm"])
    data = out.read_bytes()
    header, body = data.split(b"end_header\n", 1)
    assert f"element vertex {model.num_points3D()}".encode() in header
    assert len(body) == model.num_points3D() * 15
    back = pycolmap.Reconstruction()
    back.import_PLY(out)
    xyz = np.sort(np.array([p.xyz for p in back.points3D.values()]), axis=0)
    ref = np.sort(np.array([p.xyz for p in model.points3D.values()]), axis=0)
    np.testing.assert_allclose(xyz, ref, atol=1e-4)
