"""report.html: one self-contained page that shows what a pipeline run produced.

It reads only the files the steps wrote (model, features, matches, pairs, localization log,
timings) and inlines everything: the figures as base64 JPEGs, the 3D view as a few lines of
hand-written canvas code (template.html) with its data as JSON, so the page opens offline and
weighs little (a few hundred kB). Sections: the tables the pipeline hands in (recall, or the
reconstruction summary); a rotatable view of the points and cameras, the localized queries in
orange; per query (a few per condition, failures first) the query, the database image that sees
most of its correspondences, the inliers drawn and the error against the ground truth where
there is one; the matches of a few database pairs; the timings of each step.
"""

from __future__ import annotations

import base64
import html
import io as _io
import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pycolmap

from .. import evaluation
from ..io import parse_pairs, write_text_atomic
from ..localization import read_logs
from ..matching import dedupe_pairs
from ..visualization import pair_matches_figure, query_inliers_figure, read_image

logger = logging.getLogger(__name__)

TEMPLATE = Path(__file__).with_name("template.html")
Table = tuple[str, Sequence[str], Sequence[Sequence[Any]]]  # caption, header, rows


def _jpeg(fig_or_image: Any, quality: int = 80) -> str:
    """An <img> of a matplotlib figure or an RGB array, as an inline base64 JPEG."""
    buf = _io.BytesIO()
    if isinstance(fig_or_image, np.ndarray):
        from PIL import Image

        Image.fromarray(fig_or_image).save(buf, format="jpeg", quality=quality)
    else:
        fig_or_image.savefig(
            buf, format="jpeg", dpi=fig_or_image.dpi, pil_kwargs={"quality": quality}
        )
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="" src="data:image/jpeg;base64,{data}">'


def _table(caption: str, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def cell(value: Any, tag: str) -> str:
        text = f"{value:.2f}" if isinstance(value, float) else str(value)
        return f"<{tag}>{html.escape(text)}</{tag}>"

    head = "<tr>" + "".join(cell(h, "th") for h in header) + "</tr>" if header else ""
    body = "".join("<tr>" + "".join(cell(v, "td") for v in row) + "</tr>" for row in rows)
    return f"<table><caption>{html.escape(caption)}</caption>{head}{body}</table>"


def _frustum(R: np.ndarray, t: np.ndarray, camera: pycolmap.Camera, size: float) -> np.ndarray:
    """World coordinates of a camera's centre and of its image corners at depth `size`."""
    w, h = camera.width, camera.height
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    rays = np.concatenate([camera.cam_from_img(corners), np.ones((4, 1))], 1) * size
    centre = -R.T @ t
    return np.concatenate([centre[None], (rays - t) @ R])  # R^T (x - t) for each corner


def scene_data(
    model: pycolmap.Reconstruction,
    queries: dict[str, list[float]] | None = None,
    max_points: int = 5000,
) -> dict[str, list]:
    """Points (a deterministic subsample), db and query frustums for the 3D view, in a frame
    centred on the cameras, scaled to about unit size, with the cameras' mean up along +y."""
    images = [im for im in model.images.values() if im.has_pose]
    if not images:
        raise ValueError("The model has no registered image to show")
    point_ids = sorted(model.points3D)[:: max(1, -(-len(model.points3D) // max_points))]
    xyz = np.array([model.points3D[i].xyz for i in point_ids]).reshape(-1, 3)
    rgb = np.array([model.points3D[i].color for i in point_ids], int).reshape(-1, 3)
    poses = [
        (im.cam_from_world().rotation.matrix(), im.cam_from_world().translation, im.camera)
        for im in images
    ]
    camera = images[0].camera
    for qw, qx, qy, qz, *t in (queries or {}).values():
        R = evaluation.quaternion_to_matrix(np.array([qw, qx, qy, qz]))
        poses.append((R, np.array(t), camera))
    centres = np.stack([-R.T @ t for R, t, _ in poses])
    centre = (
        np.median(centres, 0) + (np.median(xyz, 0) if len(xyz) else np.median(centres, 0))
    ) / 2
    distances = np.linalg.norm(np.concatenate([centres, xyz]) - centre, axis=1)
    extent = max(np.linalg.norm(centres - centre, axis=1).max(), np.percentile(distances, 90))
    db_rotations = np.stack([R for R, _, _ in poses[: len(images)]])
    up = -db_rotations[:, 1].mean(0)  # image y points down
    up /= np.linalg.norm(up)
    forward = db_rotations[:, 2].mean(0)  # the mean viewing direction, made horizontal
    forward = forward - (forward @ up) * up
    if np.linalg.norm(forward) < 1e-6:  # cameras looking straight down (or all ways)
        forward = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward)
    view = np.stack([np.cross(up, forward), up, forward])  # rows: display x (right), y (up), z

    def show(p: np.ndarray) -> list[float]:
        return np.round((p - centre) @ view.T / max(extent, 1e-9), 3).ravel().tolist()

    size = 0.08 * extent
    frustums = [show(_frustum(R, t, cam, size)) for R, t, cam in poses]
    return {
        "points": show(xyz),
        "colors": rgb.ravel().tolist(),
        "db": frustums[: len(images)],
        "queries": frustums[len(images) :],
    }


def _query_order(logs: dict[str, dict], errors: dict[str, dict], per_group: int) -> list[str]:
    """A few queries per condition, the failures of all conditions first; within a condition,
    failures then the largest errors (or the fewest inliers where there is no ground truth)."""
    groups: dict[str, list[str]] = {}
    for name in sorted(logs):
        groups.setdefault(evaluation.condition_of(name), []).append(name)

    def key(name: str) -> tuple:
        log, error = logs[name], errors.get(name)
        badness = -error["position"] if error else log.get("num_inliers", 0)
        return (bool(log.get("success")), badness, name)

    picked = [name for names in groups.values() for name in sorted(names, key=key)[:per_group]]
    return sorted(picked, key=lambda name: bool(logs[name].get("success")))  # stable


def _query_cards(
    model: pycolmap.Reconstruction,
    results: Path,
    image_dir: Path,
    query_dir: Path,
    query_features: Path,
    errors: dict[str, dict],
    per_group: int,
    thumb: int,
) -> str:
    logs = read_logs(results)["queries"]
    cards = []
    for name in _query_order(logs, errors, per_group):
        log = logs[name]
        status = (
            '<span class="ok">localized</span>'
            if log.get("success")
            else '<span class="fail">not localized</span>'
        )
        text = f"{html.escape(name)}: {status}, {log.get('num_inliers', 0)} inliers of "
        text += f"{log.get('num_correspondences', 0)} 2D-3D correspondences"
        if name in errors:
            e = errors[name]
            text += f"; error {e['position']:.3f} m, {e['rotation']:.2f}°"
        if log.get("point3D_ids"):
            fig, db_name = query_inliers_figure(
                image_dir,
                query_features,
                results,
                model,
                name,
                query_dir=query_dir,
                max_size=thumb,
            )
            text += f"; best database image {html.escape(db_name)} (green: inliers)"
            img = _jpeg(fig)
        else:
            image = read_image(query_dir, name)
            scale = min(1.0, thumb / max(image.shape[:2]))
            img = _jpeg(cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
        cards.append(f"<figure>{img}<figcaption>{text}</figcaption></figure>")
    return "".join(cards)


def _pair_cards(
    image_dir: Path, features: Path, pairs: Path, matches: Path, num: int, thumb: int
) -> str:
    pair_list = dedupe_pairs(parse_pairs(pairs))
    picks = sorted({round(i) for i in np.linspace(0, len(pair_list) - 1, num)}) if pair_list else []
    cards = []
    for i in picks:
        fig = pair_matches_figure(image_dir, features, matches, *pair_list[i], max_size=thumb)
        cards.append(
            f"<figure>{_jpeg(fig)}<figcaption>{html.escape(' - '.join(pair_list[i]))}: "
            "all matches, coloured by score (red low, green high)</figcaption></figure>"
        )
    return "".join(cards)


def _timings_table(timings: Path, run: str | None, last: int = 3) -> str:
    runs = [r for r in json.loads(Path(timings).read_text())["runs"] if run in (None, r["run"])]
    runs = runs[-last:]
    if not runs:
        return ""
    steps = list(dict.fromkeys(step for r in runs for step in r["steps"]))
    rows = [[step, *(r["steps"].get(step, "") for r in runs)] for step in steps]
    header = ["step (seconds)", *(r["finished"] for r in runs)]
    return _table("Timings of the last runs (a rerun skips what is done)", header, rows)


def write_report(
    output: Path,
    *,
    title: str,
    tables: Sequence[Table],
    model: Path,
    image_dir: Path,
    features: Path,
    pairs: Path,
    matches: Path,
    results: Path | None = None,
    query_dir: Path | None = None,
    query_features: Path | None = None,
    errors: dict[str, dict[str, float]] | None = None,
    timings: Path | None = None,
    run: str | None = None,
    queries_per_group: int = 3,
    num_pairs: int = 3,
    thumb: int = 320,
) -> Path:
    """Write the page to `output` (atomically) from the files of a run; returns its path.

    `results` is a localization results file (its log beside it), its queries read from
    `query_dir` (default `image_dir`) with keypoints in `query_features` (default `features`);
    `errors` maps query names to `{"position", "rotation"}` errors; `timings` is the
    pipelines' timings.json, of which the runs named `run` are shown.
    """
    reconstruction = pycolmap.Reconstruction(model)
    query_dir = Path(query_dir) if query_dir is not None else Path(image_dir)
    query_features = query_features if query_features is not None else features
    errors = errors or {}
    localized = {}
    if results is not None:
        logs = read_logs(results)["queries"]
        localized = {n: log["pose"] for n, log in logs.items() if log.get("success")}
    body = ["".join(_table(*t) for t in tables)]
    body.append(
        "<h2>Model</h2><p class=legend>Drag to rotate, wheel to zoom.<span "
        'style="background:#4da3ff"></span>database cameras<span style="background:#ff8c00">'
        f"</span>localized queries ({len(localized)})</p>"
        '<canvas id="view" width="1000" height="560"></canvas>'
    )
    if results is not None:
        body.append("<h2>Queries (failures first)</h2>")
        body.append(
            _query_cards(
                reconstruction,
                Path(results),
                Path(image_dir),
                query_dir,
                Path(query_features),
                errors,
                queries_per_group,
                thumb,
            )
        )
    body.append("<h2>Database pairs</h2>")
    body.append(
        _pair_cards(Path(image_dir), Path(features), Path(pairs), Path(matches), num_pairs, thumb)
    )
    if timings is not None and Path(timings).exists():
        body.append("<h2>Timings</h2>" + _timings_table(Path(timings), run))
    scene = json.dumps(scene_data(reconstruction, localized), separators=(",", ":"))
    page = (
        TEMPLATE.read_text()
        .replace("%%TITLE%%", html.escape(title))
        .replace("%%BODY%%", "\n".join(body))
        .replace("%%SCENE%%", scene.replace("</", "<\\/"))
    )
    write_text_atomic(output, page)
    logger.info("Wrote %s (%.0f kB).", output, len(page) / 1e3)
    return Path(output)
