"""Matchers on relative pose: the analogue here of the paper's Table II (MegaDepth-1500).

`python -m mambaglue_loc.eval.pose --matchers nn-ratio,lightglue,mambaglue [--conf quick]`

Pairs are rendered from synthetic scenes (`synthetic.build_scene`, seeds that neither training
nor the Aachen benchmark scenes use), with ground-truth poses and depth from the renderer. As
MegaDepth-1500 does, pairs are drawn in bins of visual overlap (covisibility: the share of one
image's pixels that the depth maps show in the other, the smaller of both directions), the same
number per bin. Image 0 is always a day view; image 1 is rendered twice, by day (`day`) and by
night (`night`), so both conditions share their geometry. Features are those of the pipeline's
preset named by the conf's `extractor` (`sift` when absent; `--extractor`); the rendering does
not depend on it, so every extractor sees the same images.

Per pair and matcher: the essential matrix by OpenCV's RANSAC and by pycolmap's LO-RANSAC
(`pycolmap.estimate_essential_matrix`, the family of PoseLib's that the paper uses), the pose
error max(angle of R, angle of t) against the renderer's pose, its AUC at 5/10/20 degrees (a
failed estimate is an infinite error; the mean over `ransac_seeds` seeds of the sampling), the
match precision from the depth (a match is correct when image 0's keypoint, lifted by its depth
and projected into image 1 unoccluded, lands within 3 px of its partner) and the matcher's
time per pair.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import shlex
import sys
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from .. import io
from ..train.data import DataExtractor, extract, extractor_of, extractor_tag, without_extractor
from ..train.ground_truth import _project_with_depth
from . import homography as ev

logger = logging.getLogger(__name__)

FEATURE_KEYS = ev.FEATURE_KEYS
AUC_DEGREES = (5.0, 10.0, 20.0)
CORRECT_PX = 3.0
ESTIMATORS = ("ransac", "lo-ransac")  # OpenCV RANSAC, pycolmap LO-RANSAC
CONDITIONS = ("day", "night")

confs = {
    "default": {
        "scene_seeds": [301, 302],
        "bins": [[0.1, 0.3], [0.3, 0.5], [0.5, 0.7]],  # overlap, as MegaDepth-1500's range
        "pairs_per_bin": 3,  # per scene
        "image_size": [640, 480],
        "focal": 525.0,
        "max_keypoints": 1024,
        "offset": [0.5, 6.0],  # metres between the two cameras
        "max_angle": 30.0,  # degrees of turn between them
        "ransac_th": 1.0,  # px
        "ransac_seeds": 3,
        "seed": 0,
    },
    "quick": {
        "scene_seeds": [301],
        "bins": [[0.3, 1.0]],
        "pairs_per_bin": 2,
        "image_size": [320, 240],
        "focal": 262.5,
        "max_keypoints": 512,
        "offset": [0.5, 2.0],
        "max_angle": 10.0,
        "ransac_th": 1.0,
        "ransac_seeds": 2,
        "seed": 0,
    },
}


# ---------------------------------------------------------------------------------------------
# Geometry
# ---------------------------------------------------------------------------------------------
def covisibility(depth0, depth1, K, T_1from0: np.ndarray, step: int = 4) -> float:
    """The smaller of the shares of each image's pixels (every `step`-th) visible in the other."""

    def share(d_self, d_other, T):
        h, w = d_self.shape
        ys, xs = np.mgrid[step // 2 : h : step, step // 2 : w : step]
        pixels = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64) + 0.5
        _, visible, _ = _project_with_depth(pixels, d_self, K, K, T, d_other)
        return float(visible.mean())

    return min(share(depth0, depth1, T_1from0), share(depth1, depth0, np.linalg.inv(T_1from0)))


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between two vectors (inf when one is zero)."""
    norm = np.linalg.norm(a) * np.linalg.norm(b)
    if norm == 0:
        return math.inf
    return math.degrees(math.acos(np.clip(np.dot(a, b) / norm, -1.0, 1.0)))


def pose_error(R: np.ndarray | None, t: np.ndarray | None, T_1from0: np.ndarray) -> float:
    """max(rotation error, translation direction error) in degrees, the translation's sign
    ambiguity folded as glue-factory does; inf for no estimate."""
    if R is None:
        return math.inf
    cos = (np.trace(R.T @ T_1from0[:3, :3]) - 1) / 2
    r_err = math.degrees(math.acos(np.clip(cos, -1.0, 1.0)))
    t_err = angle_between(np.asarray(t, np.float64), T_1from0[:3, 3])
    return max(r_err, min(t_err, 180.0 - t_err))


def estimate_relative_pose(
    p0: np.ndarray, p1: np.ndarray, K: np.ndarray, size, method: str, threshold: float, seed: int
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(R, t) of camera 1 from camera 0 by an essential matrix: `ransac` (OpenCV, threshold in
    px) or `lo-ransac` (pycolmap, threshold in px); (None, None) when it fails."""
    if len(p0) < 5:
        return None, None
    p0, p1 = p0.astype(np.float64), p1.astype(np.float64)
    if method == "lo-ransac":
        import pycolmap

        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        camera = pycolmap.Camera(
            model="PINHOLE", width=int(size[0]), height=int(size[1]), params=[fx, fy, cx, cy]
        )
        options = pycolmap.RANSACOptions()
        options.max_error, options.random_seed = threshold, seed
        result = pycolmap.estimate_essential_matrix(p0, p1, camera, camera, options)
        if result is None:
            return None, None
        pose = result["cam2_from_cam1"]
        return pose.rotation.matrix(), np.asarray(pose.translation)
    if method != "ransac":
        raise ValueError(f"Unknown relative pose estimator {method!r}: {ESTIMATORS}")
    cv2.setRNGSeed(seed)
    try:
        E, mask = cv2.findEssentialMat(p0, p1, K, cv2.RANSAC, 0.99999, threshold)
    except cv2.error:  # degenerate samples (e.g. a handful of near-collinear points)
        return None, None
    if E is None or E.shape != (3, 3):  # several stacked solutions: take none, as a failure
        return None, None
    _, R, t, _ = cv2.recoverPose(E, p0, p1, K, mask=mask)
    return R, t.ravel()


def correct_matches(feats0: dict, feats1: dict, matches0: np.ndarray, pair: dict) -> np.ndarray:
    """Whether each match of `matches0` (valid ones, in order) is right by the depth."""
    valid = matches0 > -1
    k0, k1 = feats0["keypoints"][valid], feats1["keypoints"][matches0[valid]]
    if not len(k0):
        return np.zeros(0, bool)
    K, T = pair["K"], pair["T_1from0"]
    projected, visible, _ = _project_with_depth(k0, pair["depth0"], K, K, T, pair["depth1"])
    return visible & (np.linalg.norm(projected - k1, axis=1) < CORRECT_PX)


def pair_metrics(feats0, feats1, matches0, pair: dict, threshold: float, seeds: int) -> dict:
    """Precision from the depth, matches, and the pose errors of each estimator and seed."""
    p0, p1 = ev.matched_points(feats0, feats1, matches0)
    correct = correct_matches(feats0, feats1, matches0, pair)
    size = feats0["image_size"]
    errors = {
        method: [
            pose_error(
                *estimate_relative_pose(p0, p1, pair["K"], size, method, threshold, s),
                pair["T_1from0"],
            )
            for s in range(seeds)
        ]
        for method in ESTIMATORS
    }
    return {
        "precision": float(correct.mean()) if len(correct) else 0.0,
        "correct": int(correct.sum()),
        "matches": len(p0),
        "errors": errors,
    }


def summarize(records: list[dict]) -> dict:
    """Means over pairs, AUCs in % (the mean over seeds), and ms per pair of the matcher."""
    out = ev.pair_means(records)
    for method in ESTIMATORS:
        errors = np.array([r["errors"][method] for r in records], np.float64)
        for t, auc in zip(AUC_DEGREES, ev.seed_mean_auc(errors, AUC_DEGREES), strict=True):
            out[f"{method}_auc@{t:g}deg"] = 100 * auc
    stops = [r["stop"] for r in records if r.get("stop") is not None]
    out["layers"] = float(np.mean(stops)) if stops else None
    return out


# ---------------------------------------------------------------------------------------------
# Pairs, rendered once and cached
# ---------------------------------------------------------------------------------------------
def cache_path(cache_dir: Path, conf: dict) -> Path:
    """Named by the pair conf (not the estimator's) and the extractor conf; a learned
    extractor's name is in the file name too."""
    keys = ("scene_seeds", "bins", "pairs_per_bin", "image_size", "focal", "max_keypoints")
    identity = repr(
        ([conf[k] for k in keys], conf["offset"], conf["max_angle"], conf["seed"]),
    ) + repr(sorted(without_extractor(conf)[1].items()))
    digest = hashlib.md5(identity.encode()).hexdigest()[:8]
    return Path(cache_dir) / f"pose-eval-{extractor_tag(conf)}{digest}.h5"


def _sample_scene_pairs(scene, conf: dict, rng: np.random.Generator) -> list[dict]:
    """Camera pairs of one scene, `pairs_per_bin` per overlap bin, the overlap measured on
    depth rendered at 1/8 of the resolution (cheap), then re-measured at full size."""
    from .. import synthetic

    w, h = conf["image_size"]
    small = synthetic.intrinsics(w // 8, h // 8, conf["focal"] / 8)
    wanted = {i: conf["pairs_per_bin"] for i in range(len(conf["bins"]))}
    found = []
    for _ in range(400 * sum(wanted.values())):
        if not any(wanted.values()):
            return found
        pose0 = synthetic.sample_camera_poses(scene, 1, rng)[0]
        pose1 = synthetic.sample_camera_poses(
            scene, 1, rng, near=[pose0], offset=tuple(conf["offset"]), max_angle=conf["max_angle"]
        )[0]
        T = relative_pose(pose0, pose1)
        depths = [synthetic.render_view(scene, small, p, w // 8, h // 8)[1] for p in (pose0, pose1)]
        overlap = covisibility(*depths, small, T, step=1)
        for i, (low, high) in enumerate(conf["bins"]):
            if wanted[i] and low <= overlap < high:
                wanted[i] -= 1
                found.append({"poses": (pose0, pose1), "bin": i})
                break
    raise RuntimeError(f"Scene {scene.seed}: could not fill the overlap bins {conf['bins']}")


def relative_pose(pose0, pose1) -> np.ndarray:
    """4x4 T_1from0 of two cam_from_world (R, t)."""
    T = [np.eye(4), np.eye(4)]
    for Ti, (R, t) in zip(T, (pose0, pose1), strict=True):
        Ti[:3, :3], Ti[:3, 3] = R, t
    return T[1] @ np.linalg.inv(T[0])


def build_pairs(path: Path, conf: dict) -> None:
    """Render and extract the pairs of every scene into `path`; a scene already complete is
    skipped, so a killed build resumes by scene."""
    from .. import synthetic

    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = conf["image_size"]
    K = synthetic.intrinsics(w, h, conf["focal"])
    extractor = DataExtractor(extractor_of(conf))
    with io.open_h5(path, "a") as f:
        for scene_seed in conf["scene_seeds"]:
            key = str(scene_seed)
            if key in f and f[key].attrs.get("complete", False):
                continue
            if key in f:
                del f[key]
            scene = synthetic.build_scene(scene_seed)
            rng = np.random.default_rng([conf["seed"], scene_seed])
            group = f.create_group(key)
            cameras = _sample_scene_pairs(scene, conf, rng)
            for i, camera in enumerate(tqdm(cameras, desc=f"pose pairs scene {scene_seed}")):
                pose0, pose1 = camera["poses"]
                image0, depth0 = synthetic.render_view(scene, K, pose0, w, h, rng=rng)
                day, depth1 = synthetic.render_view(scene, K, pose1, w, h, rng=rng)
                night, _ = synthetic.render_view(scene, K, pose1, w, h, night=True, rng=rng)
                T = relative_pose(pose0, pose1)
                g = group.create_group(str(i))
                for name, image in (("0", image0), ("day", day), ("night", night)):
                    feats = extract(extractor, image, conf["max_keypoints"])
                    for k in (k for k in FEATURE_KEYS if k in feats):  # learned: no scales
                        value = feats[k].astype(np.float32)
                        if k == "descriptors":  # D x N float16, as extraction stores them
                            value = np.ascontiguousarray(value.T).astype(np.float16)
                        g.create_dataset(f"{k}{name}", data=value)
                g.create_dataset("depth0", data=depth0, compression="gzip")
                g.create_dataset("depth1", data=depth1, compression="gzip")
                g.create_dataset("K", data=K)
                g.create_dataset("T_1from0", data=T)
                g.attrs["bin"] = camera["bin"]
                g.attrs["overlap"] = covisibility(depth0, depth1, K, T)
            group.attrs["complete"] = True
            f.flush()


def load_pairs(path: Path, conf: dict) -> list[dict]:
    """Every pair of the cache: `feats0`, `day`, `night` (the file layout `match_features`
    reads), depth0/depth1, K, T_1from0, bin, overlap, scene."""
    pairs = []
    size = np.asarray(conf["image_size"], np.int64)
    with io.open_h5(path) as f:
        for scene_seed in conf["scene_seeds"]:
            group = f[str(scene_seed)]
            for i in sorted(group, key=int):
                g = group[i]
                pair = {k: g[k][()] for k in ("depth0", "depth1", "K", "T_1from0")}
                for name, out in (("0", "feats0"), ("day", "day"), ("night", "night")):
                    feat = ev.read_features(g, name)
                    feat["image_size"] = size
                    pair[out] = feat
                pair.update(
                    bin=int(g.attrs["bin"]), overlap=float(g.attrs["overlap"]), scene=scene_seed
                )
                pairs.append(pair)
    return pairs


def pose_pairs(conf: dict, cache_dir: Path) -> list[dict]:
    """The pairs of `conf`, rendered into the cache on first use."""
    path = cache_path(cache_dir, conf)
    build_pairs(path, conf)
    return load_pairs(path, conf)


# ---------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------
def evaluate_runs(pairs: list[dict], condition: str, runs: list[dict], conf: dict) -> list[dict]:
    """Per-pair records of one matcher's runs (matches0, seconds, stop) on one condition."""
    return [
        {
            **pair_metrics(
                pair["feats0"],
                pair[condition],
                run["matches0"],
                pair,
                conf["ransac_th"],
                conf["ransac_seeds"],
            ),
            "seconds": run["seconds"],
            "stop": run["stop"],
            "bin": pair["bin"],
        }
        for pair, run in zip(pairs, runs, strict=True)
    ]


def evaluate_matchers(variants: list[tuple[str, dict]], pairs: list[dict], conf: dict) -> dict:
    """{condition: {label: summary, with `by_bin` summaries}} of (label, matching conf) rows."""
    results = {}
    for condition in CONDITIONS:
        triples = [(p["feats0"], p[condition], None) for p in pairs]
        results[condition] = {}
        for label, matcher_conf in variants:
            runs, n_layers = ev.run_matcher(matcher_conf, triples, f"{label} {condition}")
            records = evaluate_runs(pairs, condition, runs, conf)
            summary = summarize(records)
            summary["n_layers"] = n_layers
            summary["by_bin"] = {
                str(b): summarize([r for r in records if r["bin"] == b])
                for b in range(len(conf["bins"]))
                if any(r["bin"] == b for r in records)
            }
            results[condition][label] = summary
            logger.info("pose %s %s: %s", condition, label, json.dumps(ev._json_ready(summary)))
    return results


def evaluate(
    matchers: list[str],
    output: Path,
    conf: dict | str = "default",
    cache_dir: Path = Path("runs/cache"),
    full_depth: bool = False,
    command: str = "",
    extractor: str | None = None,
) -> Path:
    """Evaluate matcher presets on the rendered pairs with the features of `extractor` (the
    conf's when None); writes every number to `output` (JSON)."""
    conf = dict(confs[conf]) if isinstance(conf, str) else dict(conf)
    if extractor is not None:
        conf["extractor"] = extractor
    # before any rendering: weights for other features would match badly
    variants = ev.matcher_variants(matchers, full_depth=full_depth, extractor=extractor_of(conf))
    pairs = pose_pairs(conf, cache_dir)
    results = evaluate_matchers(variants, pairs, conf)
    report = {
        "command": command,
        "conf": conf,
        "num_pairs": len(pairs),
        "pairs_per_bin": [sum(p["bin"] == b for p in pairs) for b in range(len(conf["bins"]))],
        "overlap": [p["overlap"] for p in pairs],
        "results": results,
    }
    return io.write_text_atomic(Path(output), json.dumps(ev._json_ready(report), indent=2) + "\n")


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matchers", default="nn-mutual,nn-ratio,lightglue,mambaglue")
    parser.add_argument("--conf", choices=sorted(confs), default="default")
    parser.add_argument("--extractor", default="sift", help="extractor preset of the features")
    parser.add_argument("--output", type=Path, default=Path("runs/pose.json"))
    parser.add_argument("--cache_dir", type=Path, default=Path("runs/cache"))
    parser.add_argument("--full_depth", action="store_true", help="also learned at full depth")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    raw = sys.argv[1:] if argv is None else argv
    return evaluate(
        [m.strip() for m in args.matchers.split(",") if m.strip()],
        args.output,
        args.conf,
        args.cache_dir,
        args.full_depth,
        shlex.join(["python", "-m", "mambaglue_loc.eval.pose", *raw]),
        args.extractor,
    )


if __name__ == "__main__":
    main()
