"""Triangulation with known poses, full SfM, import into an existing database, bad inputs."""

import itertools
import shutil

import h5py
import numpy as np
import pycolmap
import pytest
import toy_scene as ts

from mambaglue_loc import triangulation
from mambaglue_loc.io import CorruptFileError


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return ts.write_all(tmp_path_factory.mktemp("toy"))


@pytest.fixture(scope="module")
def sfm(toy, tmp_path_factory):
    out = tmp_path_factory.mktemp("sfm") / "sfm"
    return triangulation.main(
        out, toy["reference"], toy["images"], toy["db_pairs"], toy["features"], toy["matches"]
    )


def _point_errors(model, scene):
    errors = []
    for point in model.points3D.values():
        element = point.track.elements[0]
        true_id = scene.point_ids[model.images[element.image_id].name][element.point2D_idx]
        errors.append(np.linalg.norm(point.xyz - scene.points[true_id]) if true_id >= 0 else np.inf)
    return np.array(errors)


def test_triangulation_recovers_points(sfm, toy):
    model = pycolmap.Reconstruction(sfm)
    assert model.num_reg_images() == 6
    assert model.num_points3D() > 200
    errors = _point_errors(model, toy["scene"])
    assert np.median(errors) < 0.05
    assert np.mean(errors < 0.2) > 0.95
    # Poses are those of the reference, untouched.
    reference = pycolmap.Reconstruction(toy["reference"])
    for image_id, image in reference.images.items():
        assert np.allclose(
            model.images[image_id].cam_from_world().matrix(), image.cam_from_world().matrix()
        )


def test_database_keypoints_shifted_and_matches_verified(sfm, toy):
    name = "db/db_0001.jpg"
    with pycolmap.Database.open(sfm / "database.db") as db:
        image = db.read_image_with_name(name)
        keypoints = db.read_keypoints(image.image_id)
        assert db.num_verified_image_pairs() == 15
        num_inliers, num_raw = db.num_inlier_matches(), db.num_matches()
    with h5py.File(toy["features"], "r") as f:
        ours = f[name]["keypoints"][()].astype(np.float32)
    np.testing.assert_allclose(keypoints[:, :2], ours + 0.5, atol=1e-3)
    assert 0.5 * num_raw < num_inliers < num_raw  # the wrong matches went away


def test_epipolar_check_rejects_wrong_matches(toy):
    scene, reference = toy["scene"], pycolmap.Reconstruction(toy["reference"])
    name0, name1 = "db/db_0001.jpg", "db/db_0003.jpg"
    matches0 = ts.true_matches(scene, name0, name1, num_wrong=40)
    matches = np.stack([np.where(matches0 >= 0)[0], matches0[matches0 >= 0]], -1)
    ids0, ids1 = scene.point_ids[name0][matches[:, 0]], scene.point_ids[name1][matches[:, 1]]
    correct = (ids0 == ids1) & (ids0 >= 0)
    images = {im.name: im for im in reference.images.values()}
    mask = triangulation.epipolar_inliers(
        scene.keypoints[name0] + 0.5,
        scene.keypoints[name1] + 0.5,
        matches,
        images[name0],
        images[name1],
        max_error=4.0,
    )
    assert mask[correct].mean() > 0.98
    assert mask[~correct].mean() < 0.3
    assert triangulation.epipolar_inliers(
        scene.keypoints[name0], scene.keypoints[name1], matches[:0], images[name0], images[name1], 4
    ).shape == (0,)


def test_colmap_verification_preset(toy, tmp_path):
    out = triangulation.main(
        tmp_path / "sfm",
        toy["reference"],
        toy["images"],
        toy["db_pairs"],
        toy["features"],
        toy["matches"],
        conf="colmap",
    )
    assert pycolmap.Reconstruction(out).num_points3D() > 200


def test_rerun_skips_existing_model(sfm, toy):
    mtime = (sfm / "points3D.bin").stat().st_mtime_ns
    args = (toy["reference"], toy["images"], toy["db_pairs"], toy["features"], toy["matches"])
    triangulation.main(sfm, *args)
    assert (sfm / "points3D.bin").stat().st_mtime_ns == mtime


def test_no_matches_fails_without_output(toy, tmp_path):
    scene = toy["scene"]
    pairs = list(itertools.combinations(ts.db_names(scene), 2))
    empty = ts.ToyScene(scene.points, scene.poses, scene.keypoints, dict(scene.point_ids))
    empty.point_ids = {n: np.full_like(ids, -1) for n, ids in scene.point_ids.items()}
    matches = ts.write_matches(empty, pairs, tmp_path / "matches.h5")
    with pytest.raises(RuntimeError, match="no 3D points"):
        triangulation.main(
            tmp_path / "sfm", toy["reference"], toy["images"], toy["db_pairs"], toy["features"],
            matches,
        )  # fmt: skip
    assert not (tmp_path / "sfm").exists()


def test_pair_with_unknown_image(toy, tmp_path):
    pairs = ts.write_pairs([("db/db_0001.jpg", "db/nope.jpg")], tmp_path / "pairs.txt")
    with pytest.raises(KeyError, match="nope.jpg"):
        triangulation.main(
            tmp_path / "sfm", toy["reference"], toy["images"], pairs, toy["features"],
            toy["matches"],
        )  # fmt: skip
    assert not (tmp_path / "sfm").exists()


def test_corrupt_features_file(toy, tmp_path):
    corrupt = tmp_path / "feats.h5"
    corrupt.write_bytes(toy["features"].read_bytes()[:2000])
    with pytest.raises(CorruptFileError, match="feats.h5"):
        triangulation.main(
            tmp_path / "sfm", toy["reference"], toy["images"], toy["db_pairs"], corrupt,
            toy["matches"],
        )  # fmt: skip


def test_reconstruct_from_scratch(toy, tmp_path):
    out = triangulation.reconstruct(
        tmp_path / "sfm",
        toy["images"],
        toy["db_pairs"],
        toy["features"],
        toy["matches"],
        camera_mode="SINGLE",
    )
    model = pycolmap.Reconstruction(out)
    assert model.num_reg_images() == 6
    assert model.num_points3D() > 150


def test_import_into_existing_database(sfm, toy, tmp_path):
    database = tmp_path / "other.db"
    shutil.copy(sfm / "database.db", database)
    with pycolmap.Database.open(database) as db:
        db.clear_keypoints()
        db.clear_matches()
        db.clear_two_view_geometries()
    triangulation.import_into_database(database, toy["db_pairs"], toy["features"], toy["matches"])
    with pycolmap.Database.open(database) as db:
        assert db.num_keypoints_for_image(db.read_image_with_name("db/db_0002.jpg").image_id) > 0
        assert db.num_matched_image_pairs() == 15
        assert db.num_verified_image_pairs() > 10
    with pytest.raises(ValueError, match="already has keypoints"):
        triangulation.import_into_database(
            database, toy["db_pairs"], toy["features"], toy["matches"]
        )
    triangulation.import_into_database(
        database, toy["db_pairs"], toy["features"], toy["matches"], overwrite=True
    )


def test_import_into_database_unknown_image(sfm, toy, tmp_path):
    pairs = ts.write_pairs([("db/db_0001.jpg", "query/day/day_0001.jpg")], tmp_path / "p.txt")
    with pytest.raises(KeyError, match="day_0001.jpg"):
        triangulation.import_into_database(
            sfm / "database.db", pairs, toy["features"], toy["matches"]
        )
