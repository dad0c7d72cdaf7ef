"""The synthetic scene: layout, formats, determinism, geometry of the depth maps, night, resume."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from mambaglue_loc.synthetic import (
    build_scene,
    confs,
    generate_scene,
    intrinsics,
    read_depth,
    render_view,
    sample_camera_poses,
)
from mambaglue_loc.synthetic.generate import main

TINY = confs["tiny"]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    return generate_scene(tmp_path_factory.mktemp("tiny") / "scene", seed=3, **TINY)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "scene.json"
    }


def _poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    poses = {}
    for line in path.read_text().splitlines():
        name, *values = line.split()
        qw, qx, qy, qz, *t = map(float, values)
        poses[name] = (pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix(), np.array(t))
    return poses


def test_layout_and_formats(tiny: Path):
    w, h = TINY["width"], TINY["height"]
    names = {}
    for kind, path in (("day", "day_time"), ("night", "night_time")):
        lines = (tiny / f"queries/{path}_queries_with_intrinsics.txt").read_text().splitlines()
        assert len(lines) == TINY[f"num_{kind}"]
        for line in lines:
            name, model, width, height, *params = line.split()
            assert name.startswith(f"query/{kind}/{kind}_") and name.endswith(".jpg")
            assert (model, int(width), int(height)) == ("PINHOLE", w, h)
            assert len(params) == 4
            assert (tiny / "images_upright" / name).is_file()
        names[kind] = [line.split()[0] for line in lines]
    rec = pycolmap.Reconstruction(tiny / "3D-models")
    assert rec.num_reg_images() == TINY["num_db"] and rec.num_points3D() == 0
    gt = _poses(tiny / "ground_truth/poses.txt")
    assert set(_poses(tiny / "ground_truth/query_poses.txt")) == set(names["day"] + names["night"])
    basenames = [Path(n).name for n in gt]
    assert len(set(basenames)) == len(basenames)
    for image in rec.images.values():
        assert image.name.startswith("db/db_")
        R, t = gt[image.name]
        np.testing.assert_allclose(image.cam_from_world().rotation.matrix(), R, atol=1e-6)
        np.testing.assert_allclose(image.cam_from_world().translation, t, atol=1e-6)
    cameras = (tiny / "ground_truth/cameras.txt").read_text().splitlines()
    assert {line.split()[0] for line in cameras} == set(gt)
    for name in gt:
        image = cv2.imread(str(tiny / "images_upright" / name))
        assert image.shape == (h, w, 3)
        depth = read_depth(tiny, name)
        assert depth.shape == (h, w) and (depth > 0).mean() > 0.5  # mostly structure, not sky
    brightness = {
        k: np.mean([cv2.imread(str(tiny / "images_upright" / n)).mean() for n in v])
        for k, v in names.items()
    }
    assert brightness["night"] < 0.7 * brightness["day"]
    summary = json.loads((tiny / "scene.json").read_text())
    assert summary["seed"] == 3 and summary["counts"]["db"] == TINY["num_db"]


def test_depth_lies_on_the_geometry(tiny: Path):
    """Every pixel's depth, back-projected with the model's pose, lands on a rectangle of the
    scene, and projects back to the pixel with pycolmap."""
    quads = json.loads((tiny / "scene.json").read_text())["scene"]["quads"]
    rec = pycolmap.Reconstruction(tiny / "3D-models")
    image = rec.find_image_with_name("db/db_0001.jpg")
    camera = rec.camera(image.camera_id)
    depth = read_depth(tiny, image.name)
    vs, us = np.nonzero(depth > 0)
    pick = np.random.default_rng(0).choice(len(us), size=200, replace=False)
    pixels = np.stack([us[pick], vs[pick]], 1) + 0.5  # COLMAP: pixel centres at +0.5
    cam_points = camera.cam_from_img(pixels)
    cam_points = np.c_[cam_points, np.ones(len(pixels))] * depth[vs[pick], us[pick]][:, None]
    world = image.cam_from_world().inverse() * cam_points
    np.testing.assert_allclose(image.project_point(world[0]), pixels[0], atol=1e-3)
    distances = []
    for quad in quads:
        o, u, v = (np.array(quad[k]) for k in ("origin", "u", "v"))
        rel = world - o
        a, b, off = rel @ u, rel @ v, np.abs(rel @ np.cross(u, v))
        inside = (
            (a > -0.05) & (a < quad["size"][0] + 0.05) & (b > -0.05) & (b < quad["size"][1] + 0.05)
        )
        distances.append(np.where(inside, off, np.inf))
    nearest = np.min(distances, axis=0)
    assert np.all(nearest < 0.01 * depth[vs[pick], us[pick]] + 0.01)  # float16 storage


def test_render_view_ground_depth_and_night():
    scene = build_scene(1, TINY)
    w, h = 80, 60
    K = intrinsics(w, h, 70.0)
    R, t = sample_camera_poses(scene, 1, np.random.default_rng(0))[0]
    day, depth = render_view(scene, K, (R, t), w, h, night=False, rng=np.random.default_rng(0))
    night, depth2 = render_view(scene, K, (R, t), w, h, night=True, rng=np.random.default_rng(0))
    assert day.shape == night.shape == (h, w, 3) and day.dtype == np.uint8
    assert depth.dtype == np.float32 and np.array_equal(depth, depth2)
    assert night.mean() < 0.8 * day.mean()
    # a camera looking straight down from 1.6 m sees the ground at depth 1.6 in the middle
    from mambaglue_loc.synthetic import look

    hx, hy = scene.plaza
    for xy in ([hx - 1.2, hy - 1.2], [-hx + 1.2, -hy + 1.2], [hx - 1.2, -hy + 1.2]):
        R, t = look([*xy, 1.6], 0.0, pitch=-np.pi / 2 + 1e-6)
        _, depth = render_view(scene, K, (R, t), w, h, rng=np.random.default_rng(0))
        assert abs(depth[h // 2, w // 2] - 1.6) < 1e-3
        np.testing.assert_allclose(
            depth[h // 2 - 5 : h // 2 + 5, w // 2 - 5 : w // 2 + 5], 1.6, atol=1e-3
        )


def test_deterministic_and_resumes(tiny: Path, tmp_path: Path):
    reference = _files(tiny)
    again = tmp_path / "again"
    main(["--output", str(again), "--seed", "3", "--conf", "tiny"])
    assert _files(again) == reference
    # interrupt: images, a depth map and the model gone, a stale temporary file left behind
    for name in ("images_upright/db/db_0002.jpg", "images_upright/query/night/night_0001.jpg"):
        (again / name).unlink()
    (again / "ground_truth/depth/query-day-day_0002.jpg.npy").unlink()
    shutil.rmtree(again / "3D-models")
    (again / "images_upright/db/db_0003.jpg.tmp").write_bytes(b"half")
    generate_scene(again, seed=3, **TINY)
    (again / "images_upright/db/db_0003.jpg.tmp").unlink()
    assert _files(again) == reference
    with pytest.raises(ValueError, match="scene.json"):
        generate_scene(again, seed=4, **TINY)
    with pytest.raises(ValueError, match="Unknown"):
        generate_scene(tmp_path / "other", seed=0, colour="red")


def test_texture_dir(tmp_path: Path):
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(0)
    for i in range(2):
        cv2.imwrite(str(photos / f"{i}.png"), rng.integers(0, 255, (40, 60, 3), dtype=np.uint8))
    assert len(build_scene(0, {**TINY, "texture_dir": str(photos)}).quads) > 5
    with pytest.raises(FileNotFoundError, match="missing"):
        build_scene(0, {**TINY, "texture_dir": str(tmp_path / "missing")})
