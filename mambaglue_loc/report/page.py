"""report.html itself: the verdict on each query, the summary, the cards, the tables, the page.

A query fails where ground truth exists when it is not localized or lies beyond the loosest
recall threshold (5 m, 10°); without ground truth a localized query is "not verified", since a
PnP that succeeded may still be far off (docs/pipeline.md). Database images fail when the model
did not register them, or (with ground truth) beyond the same threshold.
"""

from __future__ import annotations

import base64
import html
import io as _io
import json
import logging
import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass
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
from .scene import scene_data

logger = logging.getLogger(__name__)

TEMPLATE = Path(__file__).with_name("template.html")
Table = tuple[str, Sequence[str], Sequence[Sequence[Any]]]  # caption, header, rows
LOOSEST = max(evaluation.THRESHOLDS)  # (5 m, 10°): beyond it a pose is wrong, not imprecise
LISTED = 10  # names listed in the summary


@dataclass(frozen=True)
class Verdict:
    """What the report says of one image: `status` ok | failed | unverified, the words that
    say why, and `badness` (higher: worse; the order of the cards)."""

    status: str
    words: str
    badness: float


def _error_words(error: dict[str, float]) -> str:
    return f"{error['position']:.3f} m, {error['rotation']:.2f}° from the truth"


def within(error: dict[str, float]) -> bool:
    """Whether a pose error is within the loosest recall threshold."""
    return error["position"] <= LOOSEST[0] and error["rotation"] <= LOOSEST[1]


def judge(localized: bool, error: dict[str, float] | None, num_inliers: int = 0) -> Verdict:
    """The verdict on a query (or database image: `localized` = registered)."""
    if not localized:
        return Verdict("failed", "not localized", np.inf)
    if error is None:
        return Verdict("unverified", "localized, not verified (no ground truth)", -num_inliers)
    badness = max(error["position"] / LOOSEST[0], error["rotation"] / LOOSEST[1])
    if not within(error):
        return Verdict("failed", f"failed: {_error_words(error)}", badness)
    return Verdict("ok", f"localized, {_error_words(error)}", badness)


def query_verdicts(logs: dict[str, dict], errors: dict[str, dict]) -> dict[str, Verdict]:
    """The verdict on each query of a localization log."""
    return {
        name: judge(bool(log.get("success")), errors.get(name), log.get("num_inliers", 0))
        for name, log in logs.items()
    }


def query_order(verdicts: dict[str, Verdict], per_group: int, max_failed: int) -> list[str]:
    """The queries to show: the failures of all conditions first, worst first (at most
    `max_failed`), then per condition the `per_group` worst of the others."""

    def worst_first(names: list[str]) -> list[str]:
        return sorted(names, key=lambda name: (-verdicts[name].badness, name))

    failed = worst_first([n for n, v in verdicts.items() if v.status == "failed"])[:max_failed]
    groups: dict[str, list[str]] = {}
    for name in sorted(verdicts):
        if verdicts[name].status != "failed":
            groups.setdefault(evaluation.condition_of(name), []).append(name)
    return failed + [name for names in groups.values() for name in worst_first(names)[:per_group]]


def card_id(name: str) -> str:
    """The HTML id of a query's card, from its name."""
    return "card-" + re.sub(r"[^A-Za-z0-9_.-]", "-", name)


def _count(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _short(error: dict[str, float]) -> str:
    return f"{error['position']:.1f} m, {error['rotation']:.1f}°"


def _names(names: Sequence[str], notes: dict[str, str], linked: Collection[str]) -> str:
    """A short list of names, each linked to its card if it has one, with its note."""
    items = []
    for name in names[:LISTED]:
        text = html.escape(name)
        if name in linked:
            text = f'<a href="#{card_id(name)}">{text}</a>'
        if name in notes:
            text += f" ({html.escape(notes[name])})"
        items.append(text)
    more = f" and {len(names) - LISTED} more" if len(names) > LISTED else ""
    return ", ".join(items) + more


def summary(
    verdicts: dict[str, Verdict],
    errors: dict[str, dict],
    linked: Collection[str],
    unregistered: Sequence[str] = (),
    db_failed: Sequence[str] = (),
) -> str:
    """The lines at the top of the page: the failed queries (links to their cards), else that
    none failed, or that the poses are not verified; the database images that failed."""
    lines = []
    failed = sorted(
        (n for n, v in verdicts.items() if v.status == "failed"),
        key=lambda name: (-verdicts[name].badness, name),
    )
    threshold = f"{LOOSEST[0]:g} m, {LOOSEST[1]:g}°"
    if failed:
        notes = {
            n: "not localized" if verdicts[n].badness == np.inf else _short(errors[n])
            for n in failed
        }
        lines.append(
            f'<span class="fail">{len(failed)} of {len(verdicts)} queries failed</span> '
            f"(not localized, or beyond {threshold} of the truth): {_names(failed, notes, linked)}"
        )
    elif any(v.status == "unverified" for v in verdicts.values()):
        lines.append(f"All {len(verdicts)} queries localized, not verified (no ground truth).")
    elif verdicts:
        lines.append(
            f'<span class="ok">All {len(verdicts)} queries localized within {threshold} of the '
            "truth.</span>"
        )
    if unregistered:
        lines.append(
            f'<span class="fail">{_count(len(unregistered), "image")} not registered</span>: '
            + _names(unregistered, {}, ())
        )
    if db_failed:
        off = _count(len(db_failed), "registered image")
        lines.append(
            f'<span class="fail">{off} beyond {threshold} of the truth</span>: '
            + _names(db_failed, {n: _short(errors[n]) for n in db_failed}, ())
        )
    return "".join(f'<p class="summary">{line}</p>' for line in lines)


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


def _query_cards(
    model: pycolmap.Reconstruction,
    results: Path,
    image_dir: Path,
    query_dir: Path,
    query_features: Path,
    logs: dict[str, dict],
    verdicts: dict[str, Verdict],
    shown: list[str],
    thumb: int,
) -> str:
    cards = []
    for name in shown:
        log, verdict = logs[name], verdicts[name]
        css = {"ok": "ok", "failed": "fail", "unverified": "unverified"}[verdict.status]
        text = f'{html.escape(name)}: <span class="{css}">{html.escape(verdict.words)}</span>; '
        text += f"{log.get('num_inliers', 0)} inliers of "
        text += f"{log.get('num_correspondences', 0)} 2D-3D correspondences"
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
        cards.append(
            f'<figure class="card {verdict.status}" id="{card_id(name)}">{img}'
            f"<figcaption>{text}</figcaption></figure>"
        )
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


def _legend(localized: int, failed: int, outside: int) -> str:
    swatch = '<span style="background:{}"></span>{}'
    parts = [swatch.format("#4da3ff", "database cameras")]
    parts.append(swatch.format("#ff8c00", f"localized queries ({localized})"))
    if failed:
        away = f"; {outside} off the view, the red arrow points to it: zoom out" if outside else ""
        parts.append(swatch.format("#d62728", f"failed ({failed}{away})"))
    return f"<p class=legend>Drag to rotate, wheel to zoom.{''.join(parts)}</p>"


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
    unregistered: Sequence[str] = (),
    timings: Path | None = None,
    run: str | None = None,
    queries_per_group: int = 3,
    max_failed: int = 12,
    num_pairs: int = 3,
    thumb: int = 320,
) -> Path:
    """Write the page to `output` (atomically) from the files of a run; returns its path.

    `results` is a localization results file (its log beside it), its queries read from
    `query_dir` (default `image_dir`) with keypoints in `query_features` (default `features`);
    `errors` maps query (and database image) names to `{"position", "rotation"}` errors
    against the ground truth; `unregistered` names the database images the model left out;
    `timings` is the pipelines' timings.json, of which the
    runs named `run` are shown.
    """
    reconstruction = pycolmap.Reconstruction(model)
    query_dir = Path(query_dir) if query_dir is not None else Path(image_dir)
    query_features = query_features if query_features is not None else features
    errors = errors or {}
    logs = read_logs(results)["queries"] if results is not None else {}
    verdicts = query_verdicts(logs, errors)
    shown = query_order(verdicts, queries_per_group, max_failed)
    registered = sorted(im.name for im in reconstruction.images.values() if im.has_pose)
    db_failed = [n for n in registered if n in errors and not within(errors[n])]
    failed = {n for n, v in verdicts.items() if v.status == "failed"} | set(db_failed)
    posed = {n: log["pose"] for n, log in logs.items() if log.get("success")}
    scene = scene_data(reconstruction, posed, failed)

    body = [summary(verdicts, errors, shown, unregistered, db_failed)]
    body.append("".join(_table(*t) for t in tables))
    body.append("<h2>Model</h2>")
    body.append(_legend(len(scene["queries"]), len(scene["failed"]), scene["outside"]))
    body.append('<canvas id="view" width="1000" height="560"></canvas>')
    if results is not None:
        body.append("<h2>Queries (failures first, worst first)</h2>")
        body.append(
            _query_cards(
                reconstruction,
                Path(results),
                Path(image_dir),
                query_dir,
                Path(query_features),
                logs,
                verdicts,
                shown,
                thumb,
            )
        )
    body.append("<h2>Database pairs</h2>")
    body.append(
        _pair_cards(Path(image_dir), Path(features), Path(pairs), Path(matches), num_pairs, thumb)
    )
    if timings is not None and Path(timings).exists():
        body.append("<h2>Timings</h2>" + _timings_table(Path(timings), run))
    scene_json = json.dumps(scene, separators=(",", ":"))
    page = (
        TEMPLATE.read_text()
        .replace("%%TITLE%%", html.escape(title))
        .replace("%%BODY%%", "\n".join(body))
        .replace("%%SCENE%%", scene_json.replace("</", "<\\/"))
    )
    write_text_atomic(output, page)
    logger.info("Wrote %s (%.0f kB).", output, len(page) / 1e3)
    return Path(output)
