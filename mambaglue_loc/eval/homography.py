"""Matchers on held-out homography pairs: a table like the paper's Table I (HPatches).

`python -m mambaglue_loc.eval.homography --matchers nn-ratio,lightglue,mambaglue`

Pairs are made by the training code (`train.data.homography_pair`) from the VALIDATION photos
of the training conf only, with a seed that neither the training nor the validation pairs use,
in two conditions: `day` (photometric changes, no night look) and `night` (image 1 always gets
the night-like darkening and colour cast). Features are the pipeline's preset `--extractor`
(`sift` by default; `aliked`, `disk` for LightGlue's released weights), cached in HDF5 under the
conf's cache dir and keyed by the pair conf and the extractor's conf, so a rerun only matches.
Every extractor draws from the same textured photos with the same seed; a pair is redrawn while
it has too few ground-truth matches for that extractor, so rare pairs differ between them.

Every matcher runs as `match_features` runs it: its preset from `matching.confs`, the class from
the registry, the pair as hloc's flat dict. Learned presets also run at full depth (no exit
test, no pruning) unless `--no_full_depth`. Metrics are described in `docs/homography.md`.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import itertools
import json
import logging
import math
import shlex
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from .. import io, matching
from ..errors import InputError
from ..geometry import corner_error, estimate_homography, warp_points
from ..matchers import get_matcher
from ..presets import CONFIG_DIR, merge
from ..train.data import (
    DEFAULT_EXTRACTOR,
    DataExtractor,
    PhotoCache,
    discover_photos,
    extractor_of,
    extractor_tag,
    homography_pair,
    textured_photos,
    without_extractor,
)
from ..train.trainer import load_conf

logger = logging.getLogger(__name__)

DEFAULT_TRAIN_CONF = CONFIG_DIR / "train" / "sift.yaml"
CONDITIONS = {"day": (0.0, 0.0), "night": (0.0, 1.0)}  # night probability of image 0, image 1
SEED_OFFSET = 20_000  # training pairs use conf seed, validation pairs seed + 10_000
CORRECT_PX = 3.0
AUC_PX = (1.0, 3.0, 5.0)
RANSAC_SEEDS = 8  # the robust AUC is the mean over this many seeds of the random sampling
FULL_DEPTH = {"depth_confidence": -1, "width_confidence": -1}
FULL_DEPTH_SUFFIX = " (full depth)"
BOOTSTRAP_SAMPLES = 2000
MARKERS = ("<!-- homography-results:start -->", "<!-- homography-results:end -->")
FEATURE_KEYS = ("keypoints", "descriptors", "scores", "scales", "oris")  # scales, oris: SIFT


# ---------------------------------------------------------------------------------------------
# Held-out pairs, cached
# ---------------------------------------------------------------------------------------------
def pair_conf(
    train_conf: dict,
    condition: str,
    max_keypoints: int,
    photo_dirs: list[str] | None = None,
    extractor: str = DEFAULT_EXTRACTOR,
) -> dict:
    """The training conf's homography data conf, for one evaluation condition and extractor
    preset. Held-out pairs are drawn on geometric matches alone (no orientation check): how
    training labels are made never changes the benchmark."""
    if condition not in CONDITIONS:
        raise ValueError(f"Unknown condition {condition!r}; known: {sorted(CONDITIONS)}")
    conf = {
        k: copy.deepcopy(v)
        for k, v in train_conf["data"]["homography"].items()
        if not k.endswith("_pairs") and k != "max_orientation_error"
    }
    conf["max_keypoints"] = max_keypoints
    conf["night_probabilities"] = list(CONDITIONS[condition])
    conf["extractor"] = extractor
    if photo_dirs is not None:
        conf["photo_dirs"] = [str(d) for d in photo_dirs]
    return conf


def cache_path(cache_dir: Path, conf: dict, seed: int, condition: str) -> Path:
    """Named by everything the pairs depend on (pair conf, seed, extractor conf); a learned
    extractor's name is in the file name too."""
    rest, extractor = without_extractor(conf)
    identity = repr((sorted(rest.items()), seed, sorted(extractor.items())))
    digest = hashlib.md5(identity.encode()).hexdigest()[:8]
    return Path(cache_dir) / f"homography-eval-{extractor_tag(conf)}{condition}-{digest}.h5"


def build_pairs(path: Path, conf: dict, seed: int, num_pairs: int) -> dict:
    """Generate pairs 0..num_pairs-1 into `path`, skipping those already there (one group per
    pair, flushed, marked complete last). Returns the photo counts stored with the file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with io.open_h5(path, "a") as f:
        done = {int(k) for k in f if f[k].attrs.get("complete", False)}
        todo = [i for i in range(num_pairs) if i not in done]
        if todo:
            extractor = DataExtractor(extractor_of(conf))
            photos = PhotoCache(
                discover_photos(conf["photo_dirs"], "val", conf["val_percent"]), conf["max_side"]
            )
            photos.usable = textured_photos(photos, conf["min_photo_keypoints"])
            if not photos.usable:
                raise ValueError(
                    f"None of the {len(photos.paths)} validation photos under "
                    f"{conf['photo_dirs']} has {conf['min_photo_keypoints']} SIFT keypoints"
                )
            f.attrs["val_photos"] = len(photos.paths)
            f.attrs["textured_photos"] = len(photos.usable)
            logger.info("Generating %d held-out pairs into %s", len(todo), path)
            for i in tqdm(todo, desc=f"eval pairs {path.stem}"):
                feats, _, _, extra = homography_pair(photos, i, seed, conf, extractor)
                _write_pair(f, i, feats, extra)
        return {key: int(f.attrs[key]) for key in ("val_photos", "textured_photos")}


def held_out_pairs(
    conf: dict,
    condition: str,
    seed: int,
    num_pairs: int,
    max_keypoints: int = 1024,
    photo_dirs: list[str] | None = None,
    cache_dir: Path | None = None,
    extractor: str = DEFAULT_EXTRACTOR,
) -> tuple[dict, list[tuple[dict, dict, np.ndarray]], dict]:
    """One condition's pairs of a draw with `extractor`'s features, built into the cache on
    first use: their data conf, the pairs, and what `build_pairs` says of the photos."""
    data_conf = pair_conf(conf, condition, max_keypoints, photo_dirs, extractor)
    cache_dir = Path(conf["cache_dir"] if cache_dir is None else cache_dir)
    path = cache_path(cache_dir, data_conf, seed, condition)
    photos = build_pairs(path, data_conf, seed, num_pairs)
    return data_conf, load_pairs(path, num_pairs), photos


def parse_draw_arguments(parser: argparse.ArgumentParser) -> argparse.Namespace:
    """Parse a diagnostic script's arguments, with the draw's `--seed` (the threshold sweep's by
    default), `--num_pairs` and `--threads`; set up logging and torch's threads."""
    parser.add_argument("--seed", type=int, default=30000)
    parser.add_argument("--num_pairs", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    torch.set_num_threads(args.threads)
    return args


def write_report(lines: list[str], output: Path) -> str:
    """A diagnostic script's markdown report, written atomically to `output`; returns its text."""
    text = "\n".join(lines) + "\n"
    io.write_text_atomic(output, text)
    return text


def _write_pair(f: h5py.File, index: int, feats: list[dict], extra: dict) -> None:
    key = str(index)
    if key in f:  # an incomplete group of a killed run
        del f[key]
    group = f.create_group(key)
    for j, feat in enumerate(feats):
        for name in (k for k in FEATURE_KEYS if k in feat):  # learned: no scales, oris
            if name == "descriptors":  # D x N float16, as extraction stores them
                value = np.ascontiguousarray(feat[name].T).astype(np.float16)
            else:
                value = feat[name].astype(np.float32)
            group.create_dataset(f"{name}{j}", data=value)
    group.create_dataset("H_1from0", data=extra["H_1from0"])
    group.create_dataset("image_size", data=np.asarray(extra["image_size"], np.int64))
    group.attrs["complete"] = True
    f.flush()


def read_features(group: h5py.Group, suffix: str) -> dict[str, np.ndarray]:
    """The features stored in `group` as `<key><suffix>`, float32, those of FEATURE_KEYS that
    are there (SIFT's scales and oris; learned extractors have neither)."""
    return {
        k: group[f"{k}{suffix}"][()].astype(np.float32)
        for k in FEATURE_KEYS
        if f"{k}{suffix}" in group
    }


def load_pairs(path: Path, num_pairs: int) -> list[tuple[dict, dict, np.ndarray]]:
    """(features0, features1, H_1from0) of pairs 0..num_pairs-1, features in the file layout
    that `match_features` reads (float32, descriptors D x N, image_size (w, h))."""
    pairs = []
    with io.open_h5(path) as f:
        for i in range(num_pairs):
            group = f[str(i)]
            size = group["image_size"][()]
            feats = []
            for j in (0, 1):
                feat = read_features(group, str(j))
                feat["image_size"] = size
                feats.append(feat)
            pairs.append((feats[0], feats[1], group["H_1from0"][()]))
    return pairs


# ---------------------------------------------------------------------------------------------
# Metrics
# ---------------------------------------------------------------------------------------------
def error_auc(errors: np.ndarray | list[float], thresholds: tuple[float, ...]) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1]
    (glue-factory / LightGlue); failures are infinite errors."""
    errors = np.sort(np.asarray(errors, np.float64))
    recall = np.arange(1, len(errors) + 1) / max(len(errors), 1)
    errors, recall = np.r_[0.0, errors], np.r_[0.0, recall]
    aucs = []
    for t in thresholds:
        last = int(np.searchsorted(errors, t))
        r = np.r_[recall[:last], recall[last - 1]]
        e = np.r_[errors[:last], t]
        aucs.append(float(np.trapezoid(r, x=e) / t))
    return aucs


def reprojection_error(p0: np.ndarray, p1: np.ndarray, H_1from0: np.ndarray) -> np.ndarray:
    """Symmetric error of matched points: the mean of |H p0 - p1| and |H^-1 p1 - p0|."""
    p0, p1 = p0.astype(np.float64), p1.astype(np.float64)
    forward = np.linalg.norm(warp_points(p0, H_1from0) - p1, axis=1)
    backward = np.linalg.norm(warp_points(p1, np.linalg.inv(H_1from0)) - p0, axis=1)
    return (forward + backward) / 2


def matched_points(
    feats0: dict, feats1: dict, matches0: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints of image 0 and of image 1 that `matches0` pairs, row by row."""
    valid = matches0 > -1
    return feats0["keypoints"][valid], feats1["keypoints"][matches0[valid]]


def count_correct(p0: np.ndarray, p1: np.ndarray, H_1from0: np.ndarray) -> int:
    """How many matched points are within `CORRECT_PX` of each other under the homography."""
    return int((reprojection_error(p0, p1, H_1from0) < CORRECT_PX).sum()) if len(p0) else 0


def cut_at(runs: list[dict], threshold: float) -> list[dict]:
    """`runs` with every match scored at or below `threshold` dropped: what a learned preset's
    `filter_threshold` does to its mutual matches, so one unthresholded run serves any cut."""
    return [
        {**run, "matches0": np.where(run["scores0"] > threshold, run["matches0"], -1)}
        for run in runs
    ]


def match_counts(pairs: list, runs: list[dict]) -> np.ndarray:
    """Correct and total matches of each pair: pairs x 2."""
    counts = []
    for (feats0, feats1, H_gt), run in zip(pairs, runs, strict=True):
        p0, p1 = matched_points(feats0, feats1, run["matches0"])
        counts.append((count_correct(p0, p1, H_gt), len(p0)))
    return np.array(counts, np.int64).reshape(-1, 2)


def pair_precision(counts: np.ndarray) -> np.ndarray:
    """Per-pair precision of `match_counts`, 0 for a pair without matches (as `pair_metrics`)."""
    return np.where(counts[:, 1] > 0, counts[:, 0] / np.maximum(counts[:, 1], 1), 0.0)


FINE_CUTS = tuple(round(0.02 * i, 2) for i in range(1, 50))  # 0.02 ... 0.98


def precision_at_count(
    pairs: list, runs: list[dict], count: float, thresholds: tuple[float, ...] = FINE_CUTS
) -> tuple[float, float] | None:
    """Mean precision (%) of unthresholded `runs` at the cut that leaves `count` correct matches
    per pair, and that cut: interpolated linearly between the two neighbouring `thresholds`.
    The training issue's targets compare precisions at NN-ratio's number of correct matches;
    None when no two cuts bracket `count`."""
    curve = []
    for t in thresholds:
        counts = match_counts(pairs, cut_at(runs, t))
        curve.append((t, 100 * float(pair_precision(counts).mean()), float(counts[:, 0].mean())))
    for (t0, p0, c0), (t1, p1, c1) in itertools.pairwise(curve):
        if c0 >= count >= c1:
            w = (c0 - count) / (c0 - c1) if c0 != c1 else 0.0
            return p0 + w * (p1 - p0), t0 + w * (t1 - t0)
    return None


def pair_metrics(
    feats0: dict,
    feats1: dict,
    matches0: np.ndarray,
    H_gt: np.ndarray,
    robust: str,
    th: float,
    ransac_seeds: int = RANSAC_SEEDS,
) -> dict:
    """Precision at 3 px, correct and total matches, and the corner errors of a DLT fit and of
    a robust fit for each of `ransac_seeds` seeds (0, 1, ...) of its random sampling."""
    p0, p1 = matched_points(feats0, feats1, matches0)
    correct = count_correct(p0, p1, H_gt)
    size = feats0["image_size"]
    return {
        "precision": correct / len(p0) if len(p0) else 0.0,
        "correct": correct,
        "matches": len(p0),
        "robust_errors": [
            corner_error(estimate_homography(p0, p1, robust, th, seed), H_gt, size)
            for seed in range(ransac_seeds)
        ],
        "dlt_error": corner_error(estimate_homography(p0, p1, "dlt", th), H_gt, size),
    }


def seed_aucs(errors: np.ndarray, thresholds: tuple[float, ...]) -> np.ndarray:
    """`error_auc` of each seed's column of pairs x seeds corner errors: seeds x thresholds."""
    return np.array([error_auc(errors[:, s], thresholds) for s in range(errors.shape[1])])


def seed_mean_auc(errors: np.ndarray, thresholds: tuple[float, ...]) -> list[float]:
    """The mean over seeds of `seed_aucs`. A robust estimate moves with its random sampling (on
    500 night pairs, AUC@5px 14.8 to 16.6 over eight seeds on the same matches), so one seed
    cannot resolve a point."""
    return seed_aucs(errors, thresholds).mean(0).tolist()


def pair_means(records: list[dict]) -> dict:
    """Means over pairs of the precision (%), the correct and all matches, and the ms per pair."""
    return {
        "precision": 100 * float(np.mean([r["precision"] for r in records])),
        "correct": float(np.mean([r["correct"] for r in records])),
        "matches": float(np.mean([r["matches"] for r in records])),
        "ms_per_pair": 1000 * float(np.mean([r["seconds"] for r in records])),
    }


def summarize(records: list[dict]) -> dict:
    """Means over pairs (precision and counts in %/per pair) and the AUCs in %."""
    out = pair_means(records)
    robust = seed_aucs(np.array([r["robust_errors"] for r in records], np.float64), AUC_PX)
    aucs = {
        "robust": robust.mean(0),
        "dlt": error_auc([r["dlt_error"] for r in records], AUC_PX),
    }
    for est, values in aucs.items():
        for t, a in zip(AUC_PX, values, strict=True):
            out[f"{est}_auc@{t:g}px"] = 100 * float(a)
    out[f"robust_auc@{max(AUC_PX):g}px_by_seed"] = (
        100 * robust[:, AUC_PX.index(max(AUC_PX))]
    ).tolist()
    stops = [r["stop"] for r in records if r.get("stop") is not None]
    out["layers"] = float(np.mean(stops)) if stops else None
    return out


def paired_difference(
    first: list[dict], second: list[dict], seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> dict:
    """One row minus another on the same pairs (the exit test minus full depth; a matcher
    minus another): the differences in precision and robust AUC@5px (in points; the AUC a
    mean over the records' RANSAC seeds) with 95% intervals of a paired bootstrap over pairs,
    so a difference can be told from the spread of the draw."""
    if len(first) != len(second) or not first:
        raise ValueError("paired_difference needs the same, non-empty list of pairs for both rows")
    precision = np.array([[r["precision"] for r in rows] for rows in (first, second)])
    errors = np.array([[r["robust_errors"] for r in rows] for rows in (first, second)])
    t = max(AUC_PX)

    def deltas(index: np.ndarray) -> tuple[float, float]:
        auc = [seed_mean_auc(e[index], (t,))[0] for e in errors]
        return 100 * float(precision[0, index].mean() - precision[1, index].mean()), 100 * (
            auc[0] - auc[1]
        )

    rng = np.random.default_rng(seed)
    n = len(first)
    boot = np.array([deltas(rng.integers(0, n, n)) for _ in range(samples)])
    point = deltas(np.arange(n))
    out = {}
    for k, name in enumerate(("precision", f"robust_auc@{t:g}px")):
        low, high = np.percentile(boot[:, k], [2.5, 97.5])
        out[name] = {"delta": point[k], "interval": [float(low), float(high)]}
    return out


# ---------------------------------------------------------------------------------------------
# Matchers, as the pipeline builds and calls them
# ---------------------------------------------------------------------------------------------
def matcher_conf(name: str, extractor: str | None = None) -> dict:
    """A copy of the matching preset `name`, for the features of `extractor` where given
    (`matching.matcher_for`: our presets take the weights of those features, others must fit
    them); an unknown name is a ValueError listing the presets."""
    if name not in matching.confs:
        raise ValueError(f"Unknown matcher preset {name!r}; known: {sorted(matching.confs)}")
    if extractor is not None:
        return matching.matcher_for(name, extractor)
    return copy.deepcopy(matching.confs[name])


def matcher_variants(
    names: list[str],
    random_weights: bool = False,
    full_depth: bool = True,
    extractor: str | None = None,
) -> list[tuple[str, dict]]:
    """(row label, matching conf) for each preset; learned presets also at full depth."""
    variants = []
    for name in names:
        conf = matcher_conf(name, extractor)
        if conf["model"]["name"] != "learned":
            variants.append((name, conf))
            continue
        if random_weights:
            conf["model"]["allow_random_weights"] = True
        variants.append((name, conf))
        if full_depth:
            full = merge(conf, {"model": {"model": FULL_DEPTH}})
            variants.append((name + FULL_DEPTH_SUFFIX, full))
    return variants


class TimedMatcher:
    """Wraps a matcher: times each call and keeps the layers it ran (`stop`, learned only)."""

    def __init__(self, matcher):
        self.matcher = matcher
        self.required_inputs = getattr(matcher, "required_inputs", [])
        self.seconds, self.stop = 0.0, None

    def __call__(self, data: dict) -> dict:
        cuda = next(iter(data.values())).is_cuda
        if cuda:
            torch.cuda.synchronize()
        start = time.perf_counter()
        pred = self.matcher(data)
        if cuda:
            torch.cuda.synchronize()
        self.seconds = time.perf_counter() - start
        self.stop = int(pred["stop"]) if "stop" in pred else None
        return pred


def run_matcher(conf: dict, pairs: list, desc: str = "match") -> tuple[list[dict], int | None]:
    """matches0, scores0, seconds and layers run (`stop`) of one matcher conf on every pair, as
    `match_features` calls it; and the layers the model has (learned)."""
    model_conf = dict(conf["model"])
    matcher = get_matcher(model_conf.pop("name"))(model_conf)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    if hasattr(matcher, "to"):
        matcher = matcher.to(device).eval()
    dim = getattr(matcher, "descriptor_dim", None)
    n_layers = getattr(getattr(matcher, "net", None), "conf", {}).get("n_layers")
    timed = TimedMatcher(matcher)
    runs = []
    for i, (feats0, feats1, _) in enumerate(tqdm(pairs, desc=desc, unit="pair")):
        names = (f"pair{i}/0", f"pair{i}/1")
        if i == 0:  # warm-up, not timed: first calls allocate and pick kernels
            matching._match_pair(timed, feats0, feats1, *names, dim, device)
        timed.seconds, timed.stop = 0.0, None
        matches0, scores0 = matching._match_pair(timed, feats0, feats1, *names, dim, device)
        runs.append(
            {"matches0": matches0, "scores0": scores0, "seconds": timed.seconds, "stop": timed.stop}
        )
    return runs, n_layers


def pair_records(
    pairs: list, runs: list[dict], robust: str, ransac_th: float, ransac_seeds: int = RANSAC_SEEDS
) -> list[dict]:
    """`pair_metrics` of each pair's matches, with its time and layers run."""
    return [
        {
            **pair_metrics(feats0, feats1, run["matches0"], H_gt, robust, ransac_th, ransac_seeds),
            "seconds": run["seconds"],
            "stop": run["stop"],
        }
        for (feats0, feats1, H_gt), run in zip(pairs, runs, strict=True)
    ]


def evaluate_matcher(
    conf: dict,
    pairs: list,
    robust: str,
    ransac_th: float,
    desc: str = "match",
    ransac_seeds: int = RANSAC_SEEDS,
) -> tuple[list[dict], int | None]:
    """Per-pair records of one matcher conf, and the layers the model has (learned)."""
    runs, n_layers = run_matcher(conf, pairs, desc)
    return pair_records(pairs, runs, robust, ransac_th, ransac_seeds), n_layers


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------
def _fmt(value, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown_tables(report: dict) -> str:
    """One table per condition, columns as the paper's Table I plus counts, layers, time."""
    robust = {"pycolmap": "LO-RANSAC", "opencv": "MAGSAC"}[report["estimator"]]
    auc = " | ".join(f"@{t:g}px" for t in AUC_PX)
    lines = [
        f"Command: `{report['command']}`",
        "",
        f"{report['num_pairs']} pairs per condition from {report['photos']['textured_photos']} "
        f"textured validation photos (of {report['photos']['val_photos']} in the val split), "
        f"{report['image_size'][0]}x{report['image_size'][1]} px, at most "
        f"{report['max_keypoints']} {report.get('extractor', DEFAULT_EXTRACTOR)} keypoints, "
        f"seed {report['seed']}, "
        f"{robust} threshold {report['ransac_th']:g} px, its AUC the mean over "
        f"{report['ransac_seeds']} seeds of its sampling, device {report['device']}.",
    ]
    if report["random_weights"]:
        lines += [
            "",
            "**Learned matchers ran UNTRAINED (the initialisation: nearest neighbours of the "
            "descriptors by dual softmax), not with their weights.**",
        ]
    for condition, rows in report["results"].items():
        lines += [
            "",
            f"**{condition}**",
            "",
            f"| matcher | PR@3px | correct | matches | {robust} AUC {auc} | DLT AUC {auc} "
            "| layers | ms/pair |",
            "|---|" + "---:|" * (5 + 2 * len(AUC_PX)),
        ]
        for label, m in rows.items():
            layers = "–" if m["layers"] is None else f"{m['layers']:.2f} / {m['n_layers']}"
            aucs = [_fmt(m[f"{e}_auc@{t:g}px"]) for e in ("robust", "dlt") for t in AUC_PX]
            cells = [_fmt(m["precision"]), _fmt(m["correct"]), _fmt(m["matches"]), *aucs]
            lines.append(
                f"| {label} | " + " | ".join(cells) + f" | {layers} | {_fmt(m['ms_per_pair'])} |"
            )
    lines += _exit_test_table(report)
    lines += _comparison_table(report)
    return "\n".join(lines) + "\n"


def _comparison_table(report: dict) -> list[str]:
    """Each asked-for matcher minus another, per condition, with bootstrap intervals."""
    rows = [
        f"| {pair} | {condition} | {_delta_cells(delta)} |"
        for condition, deltas in report.get("comparisons", {}).items()
        for pair, delta in deltas.items()
    ]
    title = "**Matchers against each other** (the first minus the second"
    header = [
        "| first − second | condition | Δ PR@3px [95%] | Δ AUC@5px [95%] |",
        "|---|---|---|---|",
    ]
    return _bootstrap_table(report, title, header, rows)


def _exit_test_table(report: dict) -> list[str]:
    """Exit test minus full depth, per learned preset and condition, with bootstrap intervals."""
    rows = []
    for condition, costs in report.get("exit_test", {}).items():
        for label, cost in costs.items():
            m = report["results"][condition][label]
            layers = f"{m['layers']:.2f} / {m['n_layers']}"
            rows.append(f"| {label} | {condition} | {layers} | {_delta_cells(cost)} |")
    title = "**Exit test against full depth** (exit minus full depth"
    header = [
        "| matcher | condition | layers | Δ PR@3px [95%] | Δ AUC@5px [95%] |",
        "|---|---|---:|---|---|",
    ]
    return _bootstrap_table(report, title, header, rows)


def _bootstrap_table(report: dict, title: str, header: list[str], rows: list[str]) -> list[str]:
    if not rows:
        return []
    note = (
        f"{title}, points, same pairs; 95% interval of a paired bootstrap over pairs, "
        f"{report['bootstrap_samples']} samples)"
    )
    return ["", note, "", *header, *rows]


def _delta_cells(delta: dict) -> str:
    return " | ".join(
        f"{c['delta']:+.1f} [{c['interval'][0]:+.1f}, {c['interval'][1]:+.1f}]"
        for c in (delta["precision"], delta["robust_auc@5px"])
    )


def write_section(
    path: Path,
    section: str,
    title: str = "# Homography evaluation",
    markers: tuple[str, str] = MARKERS,
) -> Path:
    """Put `section` between the result `markers` of `path`, keeping everything outside them;
    appended (file created) when the markers are absent."""
    path = Path(path)
    text = path.read_text() if path.exists() else f"{title}\n"
    block = f"{markers[0]}\n{section.rstrip()}\n{markers[1]}"
    start, end = text.find(markers[0]), text.find(markers[1])
    if start >= 0 and end > start:
        text = text[:start] + block + text[end + len(markers[1]) :]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    return io.write_text_atomic(path, text)


def _json_ready(value):
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


# ---------------------------------------------------------------------------------------------
# Entry point
# ---------------------------------------------------------------------------------------------
def evaluate(
    matchers: list[str],
    output: Path,
    *,
    num_pairs: int = 200,
    max_keypoints: int = 1024,
    train_conf: Path = DEFAULT_TRAIN_CONF,
    photo_dirs: list[str] | None = None,
    cache_dir: Path | None = None,
    seed: int | None = None,
    estimator: str = "pycolmap",
    ransac_th: float = 2.0,
    ransac_seeds: int = RANSAC_SEEDS,
    random_weights: bool = False,
    full_depth: bool = True,
    command: str = "",
    extractor: str = DEFAULT_EXTRACTOR,
    compare: list[tuple[str, str]] = (),
) -> Path:
    """Evaluate `matchers` (preset names) on both conditions with the features of `extractor`
    (a learned matcher must have weights for them), and each (first, second) row label of
    `compare` against each other (e.g. ("mambaglue", "aliked+lightglue")); writes the tables
    into `output`
    (markdown, between markers) and every number into `output` with suffix .json."""
    if estimator not in ("pycolmap", "opencv"):
        raise ValueError(f"Unknown robust estimator {estimator!r} (pycolmap | opencv)")
    if num_pairs < 1:
        raise ValueError(f"num_pairs must be positive, got {num_pairs}")
    if ransac_seeds < 1:
        raise ValueError(f"ransac_seeds must be positive, got {ransac_seeds}")
    for name in matchers:  # before any work: weights for other features would match badly
        matcher_conf(name, extractor)  # an unknown preset is named with the known ones
    conf = load_conf(train_conf)
    seed = conf["seed"] + SEED_OFFSET if seed is None else seed
    cache_dir = Path(conf["cache_dir"] if cache_dir is None else cache_dir)
    variants = matcher_variants(matchers, random_weights, full_depth, extractor)
    labels = [label for label, _ in variants]
    for pair in compare:
        if len(pair) != 2 or not set(pair) <= set(labels):
            raise InputError(f"Cannot compare {pair!r}: the rows are {labels}")
    results, exit_test, comparisons, photos = {}, {}, {}, {}
    for condition in CONDITIONS:
        _, pairs, photos = held_out_pairs(
            conf, condition, seed, num_pairs, max_keypoints, photo_dirs, cache_dir, extractor
        )
        results[condition], exit_test[condition], records = {}, {}, {}
        for label, variant_conf in variants:
            records[label], n_layers = evaluate_matcher(
                variant_conf, pairs, estimator, ransac_th, f"{label} {condition}", ransac_seeds
            )
            summary = summarize(records[label])
            results[condition][label] = {**summary, "n_layers": n_layers}
            logger.info("%s %s: %s", condition, label, json.dumps(_json_ready(summary)))
        for label in records:
            if label + FULL_DEPTH_SUFFIX in records:
                cost = paired_difference(records[label], records[label + FULL_DEPTH_SUFFIX], seed)
                exit_test[condition][label] = cost
        comparisons[condition] = {
            f"{first} − {second}": paired_difference(records[first], records[second], seed)
            for first, second in compare
        }
    report = {
        "command": command,
        "num_pairs": num_pairs,
        "max_keypoints": max_keypoints,
        "extractor": extractor,
        "image_size": list(conf["data"]["homography"]["image_size"]),
        "photos": photos,
        "photo_dirs": [str(d) for d in (photo_dirs or conf["data"]["homography"]["photo_dirs"])],
        "train_conf": str(train_conf),
        "seed": seed,
        "estimator": estimator,
        "ransac_th": ransac_th,
        "ransac_seeds": ransac_seeds,
        "correct_threshold_px": CORRECT_PX,
        "random_weights": random_weights,
        "device": "cuda" if torch.cuda.is_available() else "cpu",
        "matchers": {label: c for label, c in variants},
        "results": results,
        "exit_test": exit_test,
        "comparisons": comparisons,
        "bootstrap_samples": BOOTSTRAP_SAMPLES,
    }
    tables = markdown_tables(report)
    logger.info("Homography evaluation:\n%s", tables)
    output = Path(output)
    io.write_text_atomic(
        output.with_suffix(".json"), json.dumps(_json_ready(report), indent=2) + "\n"
    )
    return write_section(output, tables)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--matchers",
        default="nn-ratio,lightglue,mambaglue",
        help="comma-separated matcher presets (configs/matchers/)",
    )
    parser.add_argument(
        "--extractor",
        default=DEFAULT_EXTRACTOR,
        help="extractor preset (configs/extractors/) whose features the matchers get",
    )
    parser.add_argument("--num_pairs", type=int, default=200, help="pairs per condition")
    parser.add_argument("--max_keypoints", type=int, default=1024)
    parser.add_argument("--output", type=Path, default=Path("docs/homography.md"))
    parser.add_argument(
        "--train_conf",
        type=Path,
        default=DEFAULT_TRAIN_CONF,
        help="training conf whose validation photos and pair conf are used",
    )
    parser.add_argument(
        "--photo_dirs",
        default=None,
        help="comma-separated photo folders (default: the training conf's); "
        "only their validation split is used",
    )
    parser.add_argument(
        "--cache_dir",
        type=Path,
        default=None,
        help="where the pairs are cached (default: the training conf's)",
    )
    parser.add_argument(
        "--seed", type=int, default=None, help=f"pair seed (default: training seed + {SEED_OFFSET})"
    )
    parser.add_argument(
        "--estimator",
        choices=("pycolmap", "opencv"),
        default="pycolmap",
        help="robust estimator: pycolmap LO-RANSAC or OpenCV USAC_MAGSAC",
    )
    parser.add_argument("--ransac_th", type=float, default=2.0, help="inlier threshold, px")
    parser.add_argument(
        "--ransac_seeds",
        type=int,
        default=RANSAC_SEEDS,
        help="seeds of the robust estimator's sampling; its AUC is their mean",
    )
    parser.add_argument(
        "--random_weights",
        action="store_true",
        help="learned presets untrained (their initialisation): tests and baselines",
    )
    parser.add_argument(
        "--full_depth",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also run learned presets without exit test and pruning",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--compare",
        nargs="*",
        default=[],
        metavar="FIRST:SECOND",
        help="rows to set against each other, e.g. mambaglue:aliked+lightglue",
    )
    args = parser.parse_args(argv)
    compare = [tuple(pair.split(":")) for pair in args.compare]
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    raw = sys.argv[1:] if argv is None else argv
    return evaluate(
        [m.strip() for m in args.matchers.split(",") if m.strip()],
        args.output,
        num_pairs=args.num_pairs,
        max_keypoints=args.max_keypoints,
        train_conf=args.train_conf,
        photo_dirs=args.photo_dirs.split(",") if args.photo_dirs else None,
        cache_dir=args.cache_dir,
        seed=args.seed,
        estimator=args.estimator,
        ransac_th=args.ransac_th,
        ransac_seeds=args.ransac_seeds,
        random_weights=args.random_weights,
        full_depth=args.full_depth,
        command=shlex.join(["python", "-m", "mambaglue_loc.eval.homography", *raw]),
        extractor=args.extractor,
        compare=compare,
    )


if __name__ == "__main__":
    main()
