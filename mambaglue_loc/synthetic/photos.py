"""A folder of "your own photos" of one place, rendered from the synthetic scene, with their poses.

For the SfM pipeline (`pipelines.sfm`), which starts from photos without poses: a person walking
along an arc in front of a corner of the plaza (two façades and the ground, so the structure is
not a plane), taking a photo every few degrees; optionally some of them at night, and held-back
photos between them to localize afterwards::

    python -m mambaglue_loc.synthetic.photos --output DIR [--num_images 12] [--num_night 0]
        [--num_queries 0] [--seed 0]

Layout: `images/photo_0001.jpg ...` (`night_0001.jpg ...` for the night ones, in the same walk),
`queries/query_0001.jpg ...` with `queries/queries_with_intrinsics.txt` (true intrinsics, names
relative to that folder), and `poses.txt`: `name qw qx qy qz tx ty tz` (cam_from_world, the
Aachen results format) of every image and query. Nothing here reads EXIF: the images have none,
so COLMAP guesses their focal length (1.2 x the longer side) and bundle adjustment refines it.
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import cv2
import numpy as np

from ..io import write_text_atomic
from .generate import _atomic_bytes, _pose_line, default_conf
from .render import intrinsics, render_view
from .scene import build_scene, inside_obstacle, look

logger = logging.getLogger(__name__)

default_photos_conf = {
    "width": 320,
    "height": 240,
    "focal": 275.0,
    "distance": 10.0,  # metres from the plaza corner the photos look at
    "arc": 50.0,  # degrees walked around that corner, first photo to last
    "pitch": 8.0,  # degrees up
}


def _walk(scene, n: int, conf: dict, steps: list[float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """cam_from_world at these `steps` of a walk of `n` evenly spaced photos (0.5: between the
    first two)."""
    hx, hy = scene.plaza
    corner = np.array([hx, hy])
    start = np.radians(225.0 - conf["arc"] / 2)
    step = np.radians(conf["arc"]) / max(n - 1, 1)
    poses = []
    for k in steps:
        phi = start + k * step
        xy = corner + conf["distance"] * np.array([np.cos(phi), np.sin(phi)])
        if inside_obstacle(scene, xy, margin=0.3):
            xy = xy + 1.0 * (np.array([0.0, 0.0]) - xy) / np.linalg.norm(xy)  # step inwards
        poses.append(look([*xy, 1.6], phi + np.pi, np.radians(conf["pitch"])))
    return poses


def render_photos(
    output_dir: str | Path,
    num_images: int = 12,
    seed: int = 0,
    *,
    num_night: int = 0,
    num_queries: int = 0,
    **conf,
) -> Path:
    """Render the walk of scene `seed` into `output_dir` (layout in the module docstring).

    `num_night` of the `num_images` photos, evenly spread along the walk, are night photos;
    `num_queries` day photos are taken between the others. Images already there are kept (same
    seed, same bytes), so a rerun renders only what is missing.
    """
    unknown = set(conf) - set(default_photos_conf)
    if unknown:
        raise ValueError(f"Unknown photo options: {sorted(unknown)}")
    if num_images < 1 or not 0 <= num_night <= num_images or num_queries < 0:
        raise ValueError(f"Bad counts: {num_images} images, {num_night} night, {num_queries}")
    conf = {**default_photos_conf, **conf}
    root = Path(output_dir)
    scene = build_scene(seed, default_conf)
    night = set(np.linspace(0, num_images - 1, num_night).round().astype(int).tolist())
    night = night if num_night else set()
    todo = []
    for k, pose in enumerate(_walk(scene, num_images, conf, list(range(num_images)))):
        name = f"night_{k + 1:04d}.jpg" if k in night else f"photo_{k + 1:04d}.jpg"
        todo.append((f"images/{name}", pose, k in night))
    spacing = (num_images - 1) / max(num_queries, 1)
    steps = [(j + 0.5) * spacing for j in range(num_queries)]
    for j, pose in enumerate(_walk(scene, num_images, conf, steps)):
        todo.append((f"queries/query_{j + 1:04d}.jpg", pose, False))
    w, h, f = conf["width"], conf["height"], conf["focal"]
    K = intrinsics(w, h, f)
    for k, (name, (R, t), is_night) in enumerate(todo):
        path = root / name
        if path.exists():
            continue
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7, k]))
        image, _ = render_view(scene, K, (R, t), w, h, night=is_night, rng=rng, conf=default_conf)
        ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])
        _atomic_bytes(path, buf.tobytes())
    names = [name.split("/", 1)[1] for name, _, _ in todo]
    write_text_atomic(
        root / "poses.txt",
        "".join(_pose_line(n, R, t) + "\n" for n, (_, (R, t), _) in zip(names, todo, strict=True)),
    )
    if num_queries:
        write_text_atomic(
            root / "queries" / "queries_with_intrinsics.txt",
            "".join(
                f"{n} PINHOLE {w} {h} {f:g} {f:g} {w / 2:g} {h / 2:g}\n"
                for n in names
                if n.startswith("query_")
            ),
        )
    logger.info(
        "Rendered %d photos (%d at night), %d queries in %s.",
        num_images,
        num_night,
        num_queries,
        root,
    )
    return root


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, required=True)
    parser.add_argument("--num_images", type=int, default=12)
    parser.add_argument("--num_night", type=int, default=0)
    parser.add_argument("--num_queries", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    for key, value in default_photos_conf.items():
        parser.add_argument(f"--{key}", type=type(value), default=value)
    args = vars(parser.parse_args(argv))
    output = args.pop("output")
    return render_photos(output, **args)


if __name__ == "__main__":
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s")
    main()
