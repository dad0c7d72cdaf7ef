"""A toy scene for the triangulation/localization tests: known 3D points and cameras.

Keypoints are exact projections (hloc convention) plus noise, extra random keypoints are
distractors, matches are the true correspondences plus a few wrong ones. Files are written with
plain h5py and pycolmap, in the layout of formats.md, so that the tests do not depend on the
extraction and matching steps.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np
import pycolmap

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0


def camera(camera_id: int = 1) -> pycolmap.Camera:
    return pycolmap.Camera(
        model="PINHOLE",
        width=WIDTH,
        height=HEIGHT,
        params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2],
        camera_id=camera_id,
    )


def look_at(center: np.ndarray, target: np.ndarray) -> pycolmap.Rigid3d:
    """cam_from_world of a camera at `center` looking at `target` (y down, z forward)."""
    z = target - center
    z = z / np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ center)


@dataclass
class ToyScene:
    points: np.ndarray  # P x 3
    poses: dict[str, pycolmap.Rigid3d]  # name -> cam_from_world
    keypoints: dict[str, np.ndarray] = field(default_factory=dict)  # hloc convention
    point_ids: dict[str, np.ndarray] = field(default_factory=dict)  # keypoint -> point or -1

    @property
    def names(self) -> list[str]:
        return list(self.poses)


def make_scene(
    num_db: int = 6,
    queries: tuple[str, ...] = ("query/day/day_0001.jpg",),
    num_points: int = 400,
    noise: float = 0.5,
    num_distractors: int = 50,
    seed: int = 0,
) -> ToyScene:
    """Points on three walls, db cameras on an arc, queries in between."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(-4, 4, (2, num_points))
    wall = rng.integers(0, 3, num_points)
    points = np.stack(
        [
            np.where(wall == 0, u, np.where(wall == 1, -4.0, 4.0)),
            v * 0.5,
            np.where(wall == 0, 8.0 + 0.0 * u, 5.0 + u),
        ],
        -1,
    )
    target = np.array([0.0, 0.0, 7.0])
    poses = {}
    for i in range(num_db):
        angle = np.deg2rad(-25 + 50 * i / max(num_db - 1, 1))
        center = target + 7.0 * np.array([np.sin(angle), 0.0, -np.cos(angle)])
        poses[f"db/db_{i + 1:04d}.jpg"] = look_at(center, target)
    for j, name in enumerate(queries):
        angle = np.deg2rad(-10 + 20 * (j + 0.5) / max(len(queries), 1))
        center = target + 6.5 * np.array([np.sin(angle), 0.1, -np.cos(angle)])
        poses[name] = look_at(center, target + np.array([0.2, 0.0, 0.0]))
    scene = ToyScene(points, poses)
    cam = camera()
    for name, pose in poses.items():
        p_cam = points @ pose.rotation.matrix().T + pose.translation
        valid = p_cam[:, 2] > 0.1
        uv = cam.img_from_cam(p_cam) - 0.5  # COLMAP -> hloc convention
        valid &= np.all((uv >= 0) & (uv < [WIDTH - 1, HEIGHT - 1]), axis=1)
        ids = np.where(valid)[0]
        kps = uv[ids] + rng.normal(0, noise, (len(ids), 2))
        extra = rng.uniform([0, 0], [WIDTH - 1, HEIGHT - 1], (num_distractors, 2))
        scene.keypoints[name] = np.concatenate([kps, extra]).astype(np.float32)
        scene.point_ids[name] = np.concatenate([ids, -np.ones(num_distractors, int)])
    return scene


def true_matches(
    scene: ToyScene, name0: str, name1: str, num_wrong: int = 0, seed: int = 0
) -> np.ndarray:
    """matches0 of a pair (index in image 1 or -1): the true ones plus `num_wrong` random."""
    ids0, ids1 = scene.point_ids[name0], scene.point_ids[name1]
    lookup = {pid: i for i, pid in enumerate(ids1) if pid >= 0}
    matches0 = np.array([lookup.get(pid, -1) if pid >= 0 else -1 for pid in ids0])
    rng = np.random.default_rng(seed)
    unmatched = np.where(matches0 == -1)[0]
    wrong = rng.choice(unmatched, min(num_wrong, len(unmatched)), replace=False)
    matches0[wrong] = rng.integers(0, len(ids1), len(wrong))
    return matches0


def write_features(scene: ToyScene, path: Path) -> Path:
    with h5py.File(path, "w") as f:
        for name, kps in scene.keypoints.items():
            g = f.create_group(name)
            d = g.create_dataset("keypoints", data=kps.astype(np.float16))
            d.attrs["uncertainty"] = 1.0
            g.create_dataset("descriptors", data=np.zeros((8, len(kps)), np.float16))
            g.create_dataset("scores", data=np.ones(len(kps), np.float16))
            g.create_dataset("image_size", data=np.array([WIDTH, HEIGHT]))
    return path


def write_matches(
    scene: ToyScene, pairs: list[tuple[str, str]], path: Path, num_wrong: int = 0
) -> Path:
    with h5py.File(path, "w") as f:
        for i, (name0, name1) in enumerate(pairs):
            m = true_matches(scene, name0, name1, num_wrong, seed=i)
            g = f.require_group(name0.replace("/", "-")).create_group(name1.replace("/", "-"))
            g.create_dataset("matches0", data=m.astype(np.int16))
            g.create_dataset("matching_scores0", data=(m >= 0).astype(np.float16))
    return path


def write_pairs(pairs: list[tuple[str, str]], path: Path) -> Path:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    return path


def write_reference(scene: ToyScene, path: Path, names: list[str]) -> Path:
    """COLMAP model of `names`: one shared camera, poses, no points."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera())
    for image_id, name in enumerate(names, 1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, scene.poses[name])
    path.mkdir(parents=True, exist_ok=True)
    rec.write(path)
    return path


def db_names(scene: ToyScene) -> list[str]:
    return [n for n in scene.names if n.startswith("db/")]


def query_names(scene: ToyScene) -> list[str]:
    return [n for n in scene.names if n.startswith("query/")]


QUERIES = ("query/day/day_0001.jpg", "query/day/day_0002.jpg", "query/night/night_0001.jpg")


def write_all(root: Path, num_wrong: int = 30, seed: int = 0) -> dict:
    """Every file of a localization run on the toy scene, up to (not including) triangulation.

    Returns the scene and the paths: images (blank), features, matches, db pairs, query pairs
    (each query to the first three db images), reference model, query list, ground truth.
    """
    scene = make_scene(queries=QUERIES, seed=seed)
    db = db_names(scene)
    db_pairs = list(itertools.combinations(db, 2))
    query_pairs = [(q, n) for q in QUERIES for n in db[:3]]
    rng = np.random.default_rng(seed)
    for name in scene.names:
        path = root / "images" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8))
    intrinsics = f"PINHOLE {WIDTH} {HEIGHT} {FOCAL} {FOCAL} {WIDTH / 2} {HEIGHT / 2}"
    (root / "queries.txt").write_text("".join(f"{q} {intrinsics}\n" for q in QUERIES))
    gt_lines = []
    for q in QUERIES:
        pose = scene.poses[q]
        qx, qy, qz, qw = pose.rotation.quat
        gt_lines.append(" ".join(map(str, [q, qw, qx, qy, qz, *pose.translation])) + "\n")
    (root / "query_poses.txt").write_text("".join(gt_lines))
    return {
        "scene": scene,
        "images": root / "images",
        "features": write_features(scene, root / "feats.h5"),
        "matches": write_matches(scene, db_pairs + query_pairs, root / "matches.h5", num_wrong),
        "db_pairs": write_pairs(db_pairs, root / "pairs-db.txt"),
        "query_pairs": write_pairs(query_pairs, root / "pairs-query.txt"),
        "reference": write_reference(scene, root / "reference", db),
        "queries": root / "queries.txt",
        "ground_truth": root / "query_poses.txt",
    }


def write_triangulated(root: Path) -> dict:
    """`write_all`, then the toy model triangulated with our pipeline step (key "sfm")."""
    from mambaglue_loc import triangulation

    files = write_all(root)
    files["sfm"] = triangulation.main(
        root / "sfm", files["reference"], files["images"], files["db_pairs"], files["features"],
        files["matches"],
    )  # fmt: skip
    return files


def write_localized(root: Path) -> dict:
    """`write_triangulated`, then the queries localized with our pipeline step (key "results")."""
    from mambaglue_loc import localization

    files = write_triangulated(root)
    files["results"] = localization.main(
        files["sfm"], files["queries"], files["query_pairs"], files["features"], files["matches"],
        root / "results.txt",
    )  # fmt: skip
    return files
