"""Visual checks: PNG of the matches of a pair, PNG of a query's PnP inliers, PLY of 3D points.

Only reads the step files (features, matches, localization log, SfM model); figures are
matplotlib `Figure`s rendered without pyplot, so no display or backend choice is needed.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from matplotlib.figure import Figure

from . import cli
from .errors import InputError, MissingInputError, UnknownNameError
from .io import atomic_output, read_keypoints, read_matches
from .localization import read_logs

logger = logging.getLogger(__name__)


def read_image(image_dir: Path, name: str) -> np.ndarray:
    """RGB uint8 image `image_dir/name`; FileNotFoundError naming it when unreadable."""
    path = Path(image_dir) / name
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise MissingInputError(f"Cannot read image {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def _fit(image: np.ndarray, kpts: np.ndarray, max_size: int | None):
    """Scale an image down so that its longer side is at most `max_size`, and its keypoints."""
    scale = 1.0 if not max_size else min(1.0, max_size / max(image.shape[:2]))
    if scale == 1.0:
        return image, kpts
    size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), (kpts + 0.5) * scale - 0.5


def matches_figure(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    *,
    colors: np.ndarray | None = None,
    title: str = "",
    dpi: int = 100,
    max_size: int | None = None,
) -> Figure:
    """Two images side by side with a line per correspondence (kpts0[i] <-> kpts1[i]), each
    image scaled down to `max_size` pixels (longer side) when given."""
    image0, kpts0 = _fit(image0, np.asarray(kpts0, float).reshape(-1, 2), max_size)
    image1, kpts1 = _fit(image1, np.asarray(kpts1, float).reshape(-1, 2), max_size)
    gap = 10
    h = max(image0.shape[0], image1.shape[0])
    canvas = np.full((h, image0.shape[1] + gap + image1.shape[1], 3), 255, np.uint8)
    canvas[: image0.shape[0], : image0.shape[1]] = image0
    canvas[: image1.shape[0], image0.shape[1] + gap :] = image1
    fig = Figure(figsize=(canvas.shape[1] / dpi, canvas.shape[0] / dpi), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.imshow(canvas)
    ax.set_axis_off()
    if colors is None:
        colors = np.tile([[0.1, 0.9, 0.1]], (len(kpts0), 1))
    offset = image0.shape[1] + gap
    for (x0, y0), (x1, y1), color in zip(kpts0, kpts1, colors, strict=True):
        ax.plot([x0, x1 + offset], [y0, y1], color=color, linewidth=0.6, alpha=0.8)
    ax.scatter(kpts0[:, 0], kpts0[:, 1], c=colors, s=2)
    ax.scatter(kpts1[:, 0] + offset, kpts1[:, 1], c=colors, s=2)
    if title:
        ax.text(10, 25, title, color="w", fontsize=10, backgroundcolor=(0, 0, 0, 0.5))
    return fig


def save_figure(fig: Figure, output: Path) -> Path:
    """Write a figure (format from the suffix) atomically."""
    output = Path(output)
    with atomic_output(output) as tmp:
        fig.savefig(tmp, format=output.suffix.lstrip(".") or "png", dpi=fig.dpi)
    return output


def pair_matches_figure(
    image_dir: Path,
    features: Path,
    matches: Path,
    name0: str,
    name1: str,
    *,
    max_size: int | None = None,
) -> Figure:
    """All the matches of one pair, coloured by match score (red low, green high)."""
    kpts0, kpts1 = read_keypoints(features, name0), read_keypoints(features, name1)
    pair_matches, scores = read_matches(matches, name0, name1)
    scores = np.clip(scores, 0, 1)[:, None]
    colors = np.concatenate([1 - scores, scores, np.zeros_like(scores)], 1)
    return matches_figure(
        read_image(image_dir, name0),
        read_image(image_dir, name1),
        kpts0[pair_matches[:, 0]],
        kpts1[pair_matches[:, 1]],
        colors=colors,
        title=f"{name0} - {name1}: {len(pair_matches)} matches",
        max_size=max_size,
    )


def save_pair_matches(
    image_dir: Path, features: Path, matches: Path, name0: str, name1: str, output: Path
) -> Path:
    """PNG of `pair_matches_figure`."""
    return save_figure(pair_matches_figure(image_dir, features, matches, name0, name1), output)


def query_inliers_figure(
    image_dir: Path,
    features: Path,
    results: Path,
    reconstruction: Path | pycolmap.Reconstruction,
    query: str,
    *,
    query_dir: Path | None = None,
    max_size: int | None = None,
) -> tuple[Figure, str]:
    """A query next to the db image that sees most of its PnP correspondences, and its name.

    Lines join the query keypoint and the db observation of the same 3D point: green for
    RANSAC inliers, red for outliers. Needs the log written next to the results file; the query
    image is read from `query_dir` (default `image_dir`), `features` holds its keypoints.
    """
    if not isinstance(reconstruction, pycolmap.Reconstruction):
        reconstruction = pycolmap.Reconstruction(reconstruction)
    logs = read_logs(results)["queries"]
    if query not in logs:
        raise UnknownNameError(f"Query {query!r} is not in the log of {results}")
    log = logs[query]
    if not log.get("point3D_ids"):
        raise InputError(f"Query {query!r} has no 2D-3D correspondence to draw ({results})")
    inliers = np.array(log["inliers"] or [False] * len(log["point3D_ids"]), bool)
    kp_idxs, point_ids = np.array(log["keypoint_indices"]), np.array(log["point3D_ids"])
    db_ids = [reconstruction.find_image_with_name(name).image_id for name in log["db"]]
    # Per db image: which of the correspondences it observes, and where.
    observed = {}
    for db_id in db_ids:
        image = reconstruction.images[db_id]
        where = {p.point3D_id: p.xy for p in image.points2D if p.has_point3D()}
        idx = [i for i, pid in enumerate(point_ids) if pid in where]
        observed[db_id] = (idx, np.array([where[point_ids[i]] for i in idx]).reshape(-1, 2))
    best = max(db_ids, key=lambda i: (inliers[observed[i][0]].sum(), len(observed[i][0])))
    idx, db_xy = observed[best]
    kpts_q = read_keypoints(features, query)[kp_idxs[idx]]
    colors = np.where(inliers[idx][:, None], [[0.1, 0.9, 0.1]], [[0.9, 0.1, 0.1]])
    db_name = reconstruction.images[best].name
    fig = matches_figure(
        read_image(query_dir if query_dir is not None else image_dir, query),
        read_image(image_dir, db_name),
        kpts_q,
        db_xy - 0.5,  # COLMAP -> hloc convention, as the query keypoints
        colors=colors,
        title=f"{query}: {log['num_inliers']}/{log['num_correspondences']} inliers ({db_name})",
        max_size=max_size,
    )
    return fig, db_name


def save_query_inliers(
    image_dir: Path,
    features: Path,
    results: Path,
    reconstruction: Path | pycolmap.Reconstruction,
    query: str,
    output: Path,
) -> Path:
    """PNG of `query_inliers_figure`."""
    fig, _ = query_inliers_figure(image_dir, features, results, reconstruction, query)
    return save_figure(fig, output)


def export_ply(reconstruction: Path | pycolmap.Reconstruction, output: Path) -> Path:
    """Binary PLY of the model's 3D points with their colours (x y z float, r g b uchar)."""
    if not isinstance(reconstruction, pycolmap.Reconstruction):
        reconstruction = pycolmap.Reconstruction(reconstruction)
    points = list(reconstruction.points3D.values())
    vertices = np.zeros(
        len(points),
        dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")],
    )
    if points:
        xyz = np.array([p.xyz for p in points])
        rgb = np.array([p.color for p in points])
        for key, values in zip("xyz", xyz.T, strict=True):
            vertices[key] = values
        for key, values in zip("rgb", rgb.T, strict=True):
            vertices[key] = values
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(points)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        "end_header\n"
    )
    output = Path(output)
    with atomic_output(output) as tmp:
        tmp.write_bytes(header.encode("ascii") + vertices.tobytes())
    logger.info("Wrote %d points to %s.", len(points), output)
    return output


def main(argv: list[str] | None = None) -> Path:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    pair = sub.add_parser("pair", help="PNG of the matches of a pair")
    pair.add_argument("--image_dir", type=cli.folder, required=True)
    pair.add_argument("--features", type=cli.file, required=True)
    pair.add_argument("--matches", type=cli.file, required=True)
    pair.add_argument("--names", nargs=2, required=True)
    pair.add_argument("--output", type=Path, required=True)
    query = sub.add_parser("query", help="PNG of a query's PnP inliers")
    query.add_argument("--image_dir", type=cli.folder, required=True)
    query.add_argument("--features", type=cli.file, required=True)
    query.add_argument("--results", type=cli.file, required=True)
    query.add_argument("--sfm", type=cli.folder, required=True)
    query.add_argument("--query", required=True)
    query.add_argument("--output", type=Path, required=True)
    ply = sub.add_parser("ply", help="PLY of the 3D points of a model")
    ply.add_argument("--sfm", type=cli.folder, required=True)
    ply.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.command == "pair":
        return save_pair_matches(
            args.image_dir, args.features, args.matches, *args.names, args.output
        )
    if args.command == "query":
        return save_query_inliers(
            args.image_dir, args.features, args.results, args.sfm, args.query, args.output
        )
    return export_ply(args.sfm, args.output)


if __name__ == "__main__":
    cli.run(main)
