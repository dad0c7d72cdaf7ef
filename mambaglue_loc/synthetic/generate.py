"""Write a synthetic scene as an Aachen Day-Night dataset folder, with its ground truth.

Layout (see docs/synthetic.md): images_upright/{db,query/day,query/night}/, queries/*_queries_
with_intrinsics.txt, 3D-models/ (COLMAP binary model of the database images, poses, no points),
ground_truth/{query_poses.txt, poses.txt, cameras.txt, depth/*.npy}, scene.json.
Every file is written atomically and images are rendered from per-image seeds, so a rerun after
an interruption renders only what is missing and gives the same bytes.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..distributed import cores
from .render import default_render_conf, intrinsics, render_view, view_is_valid
from .scene import (
    build_scene,
    default_scene_conf,
    inside_obstacle,
    look,
    sample_camera_poses,
    scene_path_poses,
)

logger = logging.getLogger(__name__)

default_conf = {
    "num_db": 40,
    "num_day": 15,
    "num_night": 15,
    "width": 640,
    "height": 480,
    "focal": 550.0,
    "query_offset": (0.5, 2.5),  # metres between a query and the database view it starts from
    "query_max_angle": 12.0,  # degrees
    **default_scene_conf,
    **default_render_conf,
}
confs = {
    "default": {},
    "tiny": {
        "num_db": 8,
        "num_day": 2,
        "num_night": 2,
        "width": 160,
        "height": 120,
        "focal": 137.5,
        "plaza_size": (16.0, 12.0),
        "num_pillars": 1,
        "num_kiosks": 1,
        "buildings_per_side": (1, 2),
        "texel": 0.04,
        "query_offset": (0.3, 1.0),
        "query_max_angle": 6.0,
    },
    "hard-night": {"night_level": 1.5},
    # scale tests (issue 37): 420 images on a plaza twice as wide, database views ~1 m apart
    "large": {
        "num_db": 320,
        "num_day": 50,
        "num_night": 50,
        "plaza_size": (60.0, 48.0),
        "buildings_per_side": (4, 7),
        "num_pillars": 8,
        "num_kiosks": 5,
        "num_lamps": 16,
    },
}
KINDS = {"db": ("db", "db"), "day": ("query/day", "day"), "night": ("query/night", "night")}
QUERY_LISTS = {
    "day": "queries/day_time_queries_with_intrinsics.txt",
    "night": "queries/night_time_queries_with_intrinsics.txt",
}


def depth_path(root: str | Path, name: str) -> Path:
    """Where the depth map of image `name` (relative to images_upright) lives."""
    return Path(root) / "ground_truth" / "depth" / (name.replace("/", "-") + ".npy")


def read_depth(root: str | Path, name: str) -> np.ndarray:
    """The float32 z-depth map (metres, 0 = sky) of image `name`."""
    return np.load(depth_path(root, name)).astype(np.float32)


def _atomic_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _atomic_text(path: Path, lines: list[str]) -> None:
    _atomic_bytes(path, "".join(line + "\n" for line in lines).encode())


def _atomic_npy(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    import pycolmap  # here, not at the top: rendering training pairs needs no pycolmap

    xyzw = pycolmap.Rotation3d(R).quat
    return np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])


def _plan_cameras(scene, conf: dict) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """Names and poses of all images: database sequences, then queries near database views."""
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, 2]))
    check = _validity(scene, conf)
    db = []
    turns = np.radians([0, 20, -20, 40, -40, 60, -60, 90, -90, 180])
    for pos, yaw in scene_path_poses(scene, conf["num_db"], rng):
        # where a pillar or kiosk stands on the path, step aside along the radius
        candidates = [
            (pos * (1 + s / np.linalg.norm(pos)), yaw + turn)
            for s in (0.0, 1.0, -1.0, 2.0, -2.0)
            for turn in turns
        ]
        for xy, heading in candidates:
            R, t = look([*xy, 1.6], heading)
            if not inside_obstacle(scene, xy) and check(R, t):
                db.append((R, t))
                break
        else:
            logger.warning("No valid database view near %s; skipping it.", pos)
    plan = {"db": db}
    for kind in ("day", "night"):
        plan[kind] = sample_camera_poses(
            scene,
            conf[f"num_{kind}"],
            rng,
            near=db,
            offset=conf["query_offset"],
            max_angle=conf["query_max_angle"],
            check=check,
        )
    return {
        kind: [
            (f"{KINDS[kind][0]}/{KINDS[kind][1]}_{i + 1:04d}.jpg", R, t)
            for i, (R, t) in enumerate(poses)
        ]
        for kind, poses in plan.items()
    }


def _validity(scene, conf):
    return lambda R, t: view_is_valid(scene, R, t, focal=conf["focal"] * 640 / conf["width"])


def _camera_line(name: str, conf: dict) -> str:
    f, w, h = conf["focal"], conf["width"], conf["height"]
    return f"{name} PINHOLE {w} {h} {f:g} {f:g} {w / 2:g} {h / 2:g}"


def _pose_line(name: str, R: np.ndarray, t: np.ndarray) -> str:
    return " ".join([name, *(f"{x:.9f}" for x in _quat_wxyz(R)), *(f"{x:.9f}" for x in t)])


def _write_model(path: Path, cameras: list[tuple[str, np.ndarray, np.ndarray]], conf) -> None:
    """COLMAP binary model of the database images: one shared camera, poses, no points."""
    import pycolmap  # here, not at the top: rendering training pairs needs no pycolmap

    f, w, h = conf["focal"], conf["width"], conf["height"]
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(
        model="PINHOLE", width=w, height=h, params=[f, f, w / 2, h / 2], camera_id=1
    )
    rec.add_camera_with_trivial_rig(camera)
    for image_id, (name, R, t) in enumerate(cameras, start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    tmp = path.with_name(path.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(tmp)
    shutil.rmtree(path, ignore_errors=True)
    os.replace(tmp, path)


def generate_scene(output_dir: str | Path, seed: int = 0, **conf) -> Path:
    """Render the scene of `seed` into `output_dir` (Aachen layout + ground truth); return it.

    Keyword arguments override `default_conf` (e.g. `num_db=40`, `night_level=1.5`). A rerun on
    a partly written folder completes it; one with a different seed or conf raises.
    """
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ValueError(f"Unknown synthetic scene options: {sorted(unknown)}")
    conf = {**default_conf, **conf}
    root = Path(output_dir)
    summary = root / "scene.json"
    settings = json.loads(json.dumps({"seed": seed, "conf": conf}))
    if summary.exists():
        previous = json.loads(summary.read_text())
        if {"seed": previous.get("seed"), "conf": previous.get("conf")} != settings:
            raise ValueError(f"{summary} was written with another seed or conf; use a new folder.")
    scene = build_scene(seed, conf)
    cameras = _plan_cameras(scene, conf)
    if not summary.exists():  # so that a rerun with other settings is caught
        _atomic_text(summary, [json.dumps(settings)])
    K = intrinsics(conf["width"], conf["height"], conf["focal"])
    views = [(kind, *camera) for kind in KINDS for camera in cameras[kind]]
    todo = [  # k: each view's own random stream, whichever thread renders it
        (k, kind, name, R, t)
        for k, (kind, name, R, t) in enumerate(views)
        if not ((root / "images_upright" / name).exists() and depth_path(root, name).exists())
    ]

    def render(item: tuple) -> None:
        k, kind, name, R, t = item
        rng = np.random.default_rng(np.random.SeedSequence([seed, 3, k]))
        image, depth = render_view(
            scene,
            K,
            (R, t),
            conf["width"],
            conf["height"],
            night=kind == "night",
            rng=rng,
            conf=conf,
        )
        _atomic_npy(depth_path(root, name), depth.astype(np.float16))
        ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        _atomic_bytes(root / "images_upright" / name, buf.tobytes())

    # Views on one thread per core: numpy and OpenCV release the GIL in their kernels.
    with ThreadPoolExecutor(cores()) as pool:
        for _ in tqdm(pool.map(render, todo), total=len(todo), desc="synthetic", leave=False):
            pass
    every = [c for kind in KINDS for c in cameras[kind]]
    queries = cameras["day"] + cameras["night"]
    _atomic_text(
        root / "ground_truth" / "cameras.txt", [_camera_line(n, conf) for n, _, _ in every]
    )
    _atomic_text(root / "ground_truth" / "poses.txt", [_pose_line(*c) for c in every])
    _atomic_text(root / "ground_truth" / "query_poses.txt", [_pose_line(*c) for c in queries])
    for kind, path in QUERY_LISTS.items():
        _atomic_text(root / path, [_camera_line(n, conf) for n, _, _ in cameras[kind]])
    _write_model(root / "3D-models", cameras["db"], conf)
    description = {
        **settings,
        "counts": {k: len(v) for k, v in cameras.items()},
        "scene": scene.describe(),
    }
    _atomic_text(summary, [json.dumps(description, indent=1)])
    logger.info("Synthetic scene %d written to %s: %s", seed, root, description["counts"])
    return root


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--conf", choices=list(confs), default="default")
    parser.add_argument("--texture_dir", type=Path, help="folder of photos used as posters")
    parser.add_argument("--night_level", type=float, help="night difficulty (1 = default)")
    for key in ("num_db", "num_day", "num_night"):
        parser.add_argument(f"--{key}", type=int)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    overrides = {
        k: v
        for k in ("num_db", "num_day", "num_night", "night_level", "texture_dir")
        if (v := getattr(args, k)) is not None
    }
    if "texture_dir" in overrides:
        overrides["texture_dir"] = str(overrides["texture_dir"])
    return generate_scene(args.output, args.seed, **{**confs[args.conf], **overrides})
