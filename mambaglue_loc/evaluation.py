"""Step: query poses + ground truth -> recall at Aachen's thresholds, per condition.

The thresholds are those of the Aachen Day-Night benchmark: (0.25 m, 2 deg), (0.5 m, 5 deg),
(5 m, 10 deg). The position error is the distance between camera centres, the rotation error the
angle of the relative rotation. A query missing from the results counts as not localized.
Conditions (day, night) come from the folder of each ground-truth name (`query/day/...`).
`recall.json` = `{"day": [r1, r2, r3], "night": [r1, r2, r3]}` in percent, next to the results.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from . import cli
from .errors import InputError, MissingInputError
from .io import write_text_atomic

logger = logging.getLogger(__name__)

THRESHOLDS: list[tuple[float, float]] = [(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)]
CONDITIONS = ("day", "night")


def read_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`name qw qx qy qz tx ty tz` lines -> name -> (R cam_from_world 3x3, t 3)."""
    path = Path(path)
    if not path.exists():
        raise MissingInputError(f"Poses file not found: {path}")
    poses = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        try:
            name, q, t = parse_pose_line(line)
        except ValueError as e:
            raise InputError(f"{path}:{lineno}: malformed pose line {line!r}: {e}") from e
        if name in poses:
            raise InputError(f"{path}:{lineno}: duplicate pose for {name!r}")
        poses[name] = (quaternion_to_matrix(q), t)
    return poses


def parse_pose_line(line: str) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, quaternion wxyz, translation) of a results line; ValueError says what is wrong."""
    parts = line.split()
    if len(parts) != 8:
        raise InputError(f"expected 8 fields, got {len(parts)}")
    q = np.array(parts[1:5], dtype=float)
    t = np.array(parts[5:8], dtype=float)
    if not np.isfinite(q).all() or not np.isfinite(t).all() or np.linalg.norm(q) == 0:
        raise InputError("non-finite values or a zero quaternion")
    return parts[0], q, t


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, normalized first."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_errors(
    estimate: tuple[np.ndarray, np.ndarray], truth: tuple[np.ndarray, np.ndarray]
) -> tuple[float, float]:
    """(distance of camera centres in metres, rotation angle in degrees) of two cam_from_world."""
    (R_est, t_est), (R_gt, t_gt) = estimate, truth
    position_error = np.linalg.norm(-R_est.T @ t_est + R_gt.T @ t_gt)
    cos = np.clip((np.trace(R_est.T @ R_gt) - 1) / 2, -1.0, 1.0)
    return float(position_error), float(np.rad2deg(np.arccos(cos)))


def condition_of(name: str) -> str:
    """`query/night/night_0001.jpg` -> `night`: the folder holding the image."""
    parts = name.split("/")
    return parts[-2] if len(parts) > 1 else ""


def query_errors(results: Path, ground_truth: Path) -> dict[str, tuple[float, float]]:
    """(position m, rotation deg) of every ground-truth query, by its full name; infinite for
    a query missing from the results. Results match by full name or basename (Aachen's)."""
    estimates = read_poses(results)
    truth = read_poses(ground_truth)
    by_basename = {name.split("/")[-1]: name for name in truth}
    if len(by_basename) != len(truth):
        raise InputError(f"Ground-truth basenames are not unique in {ground_truth}")
    unknown = [n for n in estimates if n not in truth and n not in by_basename]
    if unknown:
        logger.warning("Results for images without ground truth, ignored: %s", unknown[:5])
    estimates = {by_basename.get(n, n): pose for n, pose in estimates.items() if n not in unknown}
    missing = len(truth) - len(estimates)
    if missing:
        logger.warning("%d of %d queries are missing from %s.", missing, len(truth), results)
    return {
        name: pose_errors(estimates[name], gt_pose) if name in estimates else (np.inf, np.inf)
        for name, gt_pose in truth.items()
    }


def evaluate(
    results: Path,
    ground_truth: Path,
    *,
    thresholds: list[tuple[float, float]] = THRESHOLDS,
    output: Path | None = None,
) -> dict[str, list[float]]:
    """Recall (percent) per condition; writes `recall.json` next to `results` (or `output`).

    Results are matched to the ground truth by basename (Aachen's submission format) or by the
    full name; a result for an image without ground truth is ignored with a warning.
    """
    results = Path(results)
    errors: dict[str, list[tuple[float, float]]] = {}
    for name, error in query_errors(results, ground_truth).items():
        errors.setdefault(condition_of(name), []).append(error)

    recall: dict[str, list[float]] = {}
    for condition in CONDITIONS:
        if condition not in errors:
            logger.warning("No %s queries in %s.", condition, ground_truth)
            continue
        err = np.array(errors[condition])
        recall[condition] = [
            float(100 * np.mean((err[:, 0] <= t) & (err[:, 1] <= r))) for t, r in thresholds
        ]
    log_table(recall, thresholds, {c: len(e) for c, e in errors.items()})
    output = results.parent / "recall.json" if output is None else Path(output)
    write_text_atomic(output, json.dumps(recall, indent=2) + "\n")
    return recall


def log_table(
    recall: dict[str, list[float]],
    thresholds: list[tuple[float, float]],
    counts: dict[str, int],
) -> None:
    """Log the recall as a small table, one row per condition."""
    header = "condition  " + "  ".join(f"{t:g}m,{r:g}deg".rjust(12) for t, r in thresholds)
    rows = [
        f"{condition:<6}({counts[condition]:>3})" + "  ".join(f"{value:11.1f}%" for value in values)
        for condition, values in recall.items()
    ]
    logger.info("Localization recall:\n%s", "\n".join([header, *rows]))


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=cli.file, required=True)
    parser.add_argument("--ground_truth", type=cli.file, required=True, help="query_poses.txt")
    parser.add_argument("--output", type=Path, help="default: recall.json next to results")
    args = parser.parse_args(argv)
    return evaluate(args.results, args.ground_truth, output=args.output)


if __name__ == "__main__":
    cli.run(main)
