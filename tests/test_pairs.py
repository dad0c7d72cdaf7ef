"""pairs.py: exhaustive, from poses and covisibility of real pycolmap models, VLAD retrieval."""

import numpy as np
import pycolmap
import pytest
from feature_images import write_scene_images

from mambaglue_loc import io
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.pairs import (
    kmeans,
    main,
    pairs_exhaustive,
    pairs_from_covisibility,
    pairs_from_poses,
    pairs_from_retrieval,
    vlad,
)


def look(yaw_deg: float, centre) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at `centre` looking along +z rotated by `yaw` about y."""
    a = np.deg2rad(yaw_deg)
    R_wc = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    R = R_wc.T
    t = -R @ np.asarray(centre, float)
    return pycolmap.Rigid3d(np.concatenate([R, t[:, None]], 1))


def make_model(path, cameras, tracks=()):
    """A COLMAP model with `cameras` = [(name, yaw, centre)] and points seen by `tracks`."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model="PINHOLE", width=64, height=48, params=[50, 50, 32, 24], camera_id=1)
    )
    num_points = max([len(t) for t in tracks], default=0)
    for i, (name, yaw, centre) in enumerate(cameras, 1):
        points = [pycolmap.Point2D(np.array([1.0, 1.0])) for _ in range(max(num_points, 1) * 10)]
        image = pycolmap.Image(name=name, camera_id=1, image_id=i, points2D=points)
        rec.add_image_with_trivial_frame(image, look(yaw, centre))
    used = {}
    for image_ids in tracks:
        track = pycolmap.Track()
        for image_id in image_ids:
            track.add_element(image_id, used.get(image_id, 0))
            used[image_id] = used.get(image_id, 0) + 1
        rec.add_point3D(np.array([0.0, 0.0, 5.0]), track)
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))
    return path


def test_exhaustive(tmp_path):
    names = ["a.jpg", "b.jpg", "c.jpg"]
    path = pairs_exhaustive(tmp_path / "p.txt", names)
    assert io.parse_pairs(path) == [("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("b.jpg", "c.jpg")]
    path = pairs_exhaustive(tmp_path / "q.txt", ["q.jpg"], ref_names=names)
    assert io.parse_pairs(path) == [("q.jpg", n) for n in names]


def test_from_poses(tmp_path):
    cameras = [
        ("db/0.jpg", 0, [0, 0, 0]),
        ("db/1.jpg", 0, [1, 0, 0]),
        ("db/2.jpg", 180, [0.5, 0, 0]),  # nearest to everyone, but looks the other way
        ("db/3.jpg", 10, [3, 0, 0]),
    ]
    model = make_model(tmp_path / "model", cameras)
    pairs = io.parse_pairs(pairs_from_poses(model, tmp_path / "p.txt", 2))
    by_image = {}
    for a, b in pairs:
        by_image.setdefault(a, []).append(b)
    assert by_image["db/0.jpg"] == ["db/1.jpg", "db/3.jpg"]
    assert by_image["db/3.jpg"] == ["db/1.jpg", "db/0.jpg"]
    assert "db/2.jpg" not in by_image  # nobody within 30 degrees
    assert all("db/2.jpg" not in v for v in by_image.values())


def test_from_covisibility(tmp_path):
    cameras = [(f"db/{i}.jpg", 0, [i, 0, 0]) for i in range(4)]
    # Image 1 shares 3 points with image 2, 1 with image 3, none with 4.
    tracks = [(1, 2)] * 3 + [(1, 3), (3, 4)]
    model = make_model(tmp_path / "model", cameras, tracks)
    pairs = io.parse_pairs(pairs_from_covisibility(model, tmp_path / "p.txt", 5))
    assert [b for a, b in pairs if a == "db/0.jpg"] == ["db/1.jpg", "db/2.jpg"]
    assert [b for a, b in pairs if a == "db/2.jpg"] == ["db/0.jpg", "db/3.jpg"]  # tie: by name
    top1 = io.parse_pairs(pairs_from_covisibility(model, tmp_path / "p1.txt", 1))
    assert ("db/0.jpg", "db/1.jpg") in top1 and ("db/0.jpg", "db/2.jpg") not in top1
    empty = make_model(tmp_path / "empty", cameras)
    with pytest.raises(ValueError, match="no 3D points"):
        pairs_from_covisibility(empty, tmp_path / "x.txt", 1)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        pairs_from_covisibility(tmp_path / "nowhere", tmp_path / "x.txt", 1)


@pytest.fixture(scope="module")
def scene_features(tmp_path_factory):
    root = tmp_path_factory.mktemp("retrieval")
    write_scene_images(root / "images", num_scenes=4)
    return extract_features("sift", root / "images", root)


def test_retrieval_finds_the_same_scene(scene_features, tmp_path):
    kwargs = dict(query_prefix="query/", db_prefix="db/", num_words=16)
    path = pairs_from_retrieval(scene_features, tmp_path / "p.txt", 2, **kwargs)
    pairs = io.parse_pairs(path)
    assert len(pairs) == 8
    top1 = {q: r for q, r in pairs[::2]}
    assert top1 == {f"query/scene{k}.png": f"db/scene{k}.png" for k in range(4)}
    again = pairs_from_retrieval(scene_features, tmp_path / "p2.txt", 2, **kwargs)
    assert again.read_text() == path.read_text()  # deterministic
    with pytest.raises(ValueError, match="No query images"):
        pairs_from_retrieval(scene_features, tmp_path / "x.txt", 1, query_prefix="nope/")


def test_retrieval_with_db_model_and_list(scene_features, tmp_path):
    model = make_model(tmp_path / "model", [("db/scene1.png", 0, [0, 0, 0])])
    path = pairs_from_retrieval(
        scene_features, tmp_path / "p.txt", 3, query_list=["query/scene1.png"], db_model=model
    )
    assert io.parse_pairs(path) == [("query/scene1.png", "db/scene1.png")]


def test_vlad_and_kmeans():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 8)).astype(np.float32)
    c = kmeans(x, 4, seed=1)
    np.testing.assert_array_equal(c, kmeans(x, 4, seed=1))
    v = vlad(x[:50], c)
    assert v.shape == (32,) and np.linalg.norm(v) == pytest.approx(1, abs=1e-5)
    assert not np.any(vlad(np.zeros((0, 8), np.float32), c))
    with pytest.raises(ValueError, match="too few"):
        kmeans(x[:3], 4)


def test_kmeans_finds_separated_clusters():
    rng = np.random.default_rng(0)
    truth = rng.normal(scale=10, size=(5, 16)).astype(np.float32)
    x = (truth[rng.integers(0, 5, 2000)] + rng.normal(scale=0.1, size=(2000, 16))).astype(
        np.float32
    )
    c = kmeans(x, 5, seed=0)
    assert c.shape == (5, 16) and c.dtype == np.float32
    # every true centre has one found centre within a few noise widths, each used once
    nearest = np.linalg.norm(truth[:, None] - c[None], axis=2).argmin(1)
    assert sorted(nearest) == list(range(5))
    assert np.abs(c[nearest] - truth).max() < 0.1


def test_cli(tmp_path, scene_features):
    path = main(
        ["exhaustive", "--output", str(tmp_path / "p.txt"), "--features", str(scene_features)]
    )
    assert len(io.parse_pairs(path)) == 28
    model = make_model(tmp_path / "m", [("a", 0, [0, 0, 0]), ("b", 0, [1, 0, 0])])
    path = main(
        ["poses", "--model", str(model), "--output", str(tmp_path / "q.txt"), "--num_matched", "1"]
    )
    assert io.parse_pairs(path) == [("a", "b"), ("b", "a")]
    path = main(
        [
            "retrieval",
            "--features",
            str(scene_features),
            "--output",
            str(tmp_path / "r.txt"),
            "--num_matched",
            "1",
            "--query_prefix",
            "query/",
            "--db_prefix",
            "db/",
            "--num_words",
            "8",
        ]
    )
    assert len(io.parse_pairs(path)) == 4
