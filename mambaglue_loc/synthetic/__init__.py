"""Synthetic Aachen-style scenes: a textured plaza rendered by exact ray casting, day and night.

Dataset generation (the Aachen Day-Night layout plus ground truth, see docs/synthetic.md)::

    python -m mambaglue_loc.synthetic --output DIR --seed S [--conf tiny] [--night_level 1.5]
    generate_scene(output_dir, seed=0, **conf) -> Path

Rendering arbitrary views, e.g. for training pairs with known depth and poses::

    scene = build_scene(seed, conf)                       # geometry + textures, once per scene
    poses = sample_camera_poses(scene, n, rng)            # [(R, t)] cam_from_world at eye height
    poses = sample_camera_poses(scene, n, rng, near=poses)  # views a few metres/degrees away
    K = intrinsics(width, height, focal)
    image, depth = render_view(scene, K, (R, t), width, height, night=False, rng=rng)

`image` is sRGB uint8 H x W x 3, `depth` float32 z-depth in metres (0 = sky). Cameras follow
COLMAP: x_cam = R @ x_world + t, pixel centres at +0.5 (principal point = (w/2, h/2)).
`read_depth(dataset_dir, name)` loads a written depth map.
"""

from .generate import confs, default_conf, depth_path, generate_scene, read_depth
from .render import intrinsics, render_view
from .scene import Scene, build_scene, look, sample_camera_poses

__all__ = [
    "Scene",
    "build_scene",
    "confs",
    "default_conf",
    "depth_path",
    "generate_scene",
    "intrinsics",
    "look",
    "read_depth",
    "render_view",
    "sample_camera_poses",
]
