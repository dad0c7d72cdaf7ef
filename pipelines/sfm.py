"""Your own photos: SfM from scratch, then localization of new photos against the model.

    python -m pipelines.sfm --images DIR [--extractor aliked] [--matcher M] [--outputs DIR]
        [--pairs auto|exhaustive|retrieval] [--num_matched K] [--queries DIR_OR_LIST]
        [--seed S] [--threads T] [--ground_truth POSES] [--report]

Steps (each a module of mambaglue_loc, talking through the files of docs/formats.md): check the
images -> features -> pairs (exhaustive up to `exhaustive_max` images, VLAD retrieval above) ->
matching -> `triangulation.reconstruct` (COLMAP's incremental mapper, seeded) -> with
`--queries`: query features -> retrieval pairs -> matching -> localization. Every step skips
what its output already holds. Outputs: the COLMAP model `sfm_<run>/` and `summary_<run>.json`.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from PIL import Image

from mambaglue_loc import cli, evaluation, localization, pairs, triangulation
from mambaglue_loc.errors import InputError, MissingInputError
from mambaglue_loc.extraction import IMAGE_EXTENSIONS, extract_features
from mambaglue_loc.extraction import confs as extractor_confs
from mambaglue_loc.io import parse_pairs, parse_queries_with_intrinsics, write_text_atomic
from mambaglue_loc.matching import confs as matcher_confs
from mambaglue_loc.matching import default_matcher, match_features, matcher_for
from mambaglue_loc.presets import load_preset, merge
from pipelines.timings import record_timings, timed

logger = logging.getLogger("pipelines.sfm")

PAIRS_MODES = ("auto", "exhaustive", "retrieval")


def check_images(image_dir: Path, exclude: set[Path] = frozenset()) -> list[str]:
    """Names of the images below `image_dir` (minus the resolved paths `exclude`), each fully
    decoded.

    Files that are not images (by extension) are skipped with a warning naming them; an image
    that does not decode to the end (corrupt, truncated) is an error naming it, raised before
    any output is written.
    """
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise MissingInputError(f"Image folder not found: {image_dir}")
    names, skipped = [], []
    for path in sorted(p for p in image_dir.rglob("*") if p.is_file()):
        if path.resolve() in exclude:
            continue
        name = path.relative_to(image_dir).as_posix()
        if path.suffix.lower() not in IMAGE_EXTENSIONS:
            skipped.append(name)
            continue
        try:
            with Image.open(path) as image:
                image.load()  # decodes every byte: a truncated JPEG fails here
        except Exception as e:
            raise InputError(f"Cannot read image {path} (corrupt or truncated?): {e}") from e
        if any(c.isspace() for c in name):
            raise InputError(f"Image names with whitespace cannot go in a pairs file: {path}")
        names.append(name)
    if skipped:
        logger.warning(
            "Skipping %d non-image file(s) in %s: %s",
            len(skipped),
            image_dir,
            ", ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else ""),
        )
    return names


def resolve_queries(queries: Path) -> tuple[Path, list[str], Path | None]:
    """(image root, names, query list or None) of `--queries`: a folder of photos, or a query
    list (hloc's `name MODEL W H params...`) whose names are relative to the folder holding it.
    """
    queries = Path(queries)
    if queries.is_file():
        names = [name for name, _ in parse_queries_with_intrinsics(queries)]
        missing = [n for n in names if not (queries.parent / n).is_file()]
        if missing:
            raise MissingInputError(f"Queries of {queries} not in {queries.parent}: {missing[:5]}")
        return queries.parent, names, queries
    names = check_images(queries)
    if not names:
        raise InputError(f"No query images in {queries}")
    return queries, names, None


def guess_intrinsics(root: Path, names: list[str], output: Path) -> Path:
    """Query list of COLMAP's guess for each image: the EXIF focal length, else 1.2 x the
    longer side (`ImageReaderOptions.default_focal_length_factor`), SIMPLE_RADIAL."""
    lines = []
    for name in names:
        camera = pycolmap.infer_camera_from_image(root / name)
        params = " ".join(f"{p:g}" for p in camera.params)
        lines.append(f"{name} {camera.model.name} {camera.width} {camera.height} {params}\n")
    return write_text_atomic(output, "".join(lines))


def _check_image_list(path: Path, names: list[str]) -> None:
    """Write the image list on the first run; later runs must find the same images (the
    pairs files are reused as they are)."""
    if not path.exists():
        write_text_atomic(path, "".join(f"{n}\n" for n in names))
        return
    before = path.read_text().split()
    if before != names:
        added, removed = sorted(set(names) - set(before)), sorted(set(before) - set(names))
        raise InputError(
            f"The images differ from those of {path} (+{len(added)} {added[:3]}, "
            f"-{len(removed)} {removed[:3]}): use a new --outputs folder for a new set."
        )


def _similarity(
    rotations: np.ndarray, centres: np.ndarray, true_rotations: np.ndarray, true_centres: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t), true ~ s R x + t, from the model to the true frame.

    R is the chordal mean of the per-image R_true^T R_model (camera centres alone leave a
    rotation about the line of a walk poorly fixed); s and t then fit the centres by least
    squares.
    """
    U, _, Vt = np.linalg.svd(np.einsum("nji,njk->ik", true_rotations, rotations))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    a, b = (centres - centres.mean(0)) @ R.T, true_centres - true_centres.mean(0)
    s = float((a * b).sum() / max((a * a).sum(), 1e-12))
    return s, R, true_centres.mean(0) - s * R @ centres.mean(0)


def compare_to_ground_truth(
    model: pycolmap.Reconstruction,
    ground_truth: Path,
    extra: dict[str, list[float]] | None = None,
) -> dict[str, dict[str, float]]:
    """Pose errors of the registered images (and of `extra` poses, name -> [qw..tz]) against
    ground-truth poses, after the similarity that best maps the model's cameras onto the true
    ones: `{name: {"position": metres (ground-truth units), "rotation": degrees}}`."""
    truth = evaluation.read_poses(ground_truth)
    images = {im.name: im for im in model.images.values() if im.has_pose and im.name in truth}
    if len(images) < 3:
        raise InputError(f"Only {len(images)} registered images have a pose in {ground_truth}")
    names = sorted(images)
    poses = {}
    for name in names:
        cam_from_world = images[name].cam_from_world()
        poses[name] = (cam_from_world.rotation.matrix(), cam_from_world.translation)
    s, R_a, t_a = _similarity(
        np.stack([poses[n][0] for n in names]),
        np.stack([images[n].projection_center() for n in names]),
        np.stack([truth[n][0] for n in names]),
        np.stack([-truth[n][0].T @ truth[n][1] for n in names]),
    )
    for name, (qw, qx, qy, qz, *t) in (extra or {}).items():
        if name in truth:
            poses[name] = (evaluation.quaternion_to_matrix(np.array([qw, qx, qy, qz])), np.array(t))
    errors = {}
    for name, (R, t) in poses.items():
        R_g = R @ R_a.T  # the pose in the ground-truth frame (camera coordinates scaled by s)
        position, rotation = evaluation.pose_errors((R_g, s * t - R_g @ t_a), truth[name])
        errors[name] = {"position": position, "rotation": rotation}
    return errors


def model_summary(model: pycolmap.Reconstruction, names: list[str]) -> dict[str, Any]:
    """Registered images, points, track length and reprojection error of a model."""
    registered = {im.name for im in model.images.values() if im.has_pose}
    return {
        "images": len(names),
        "registered": len(registered),
        "unregistered": [n for n in names if n not in registered],
        "points": model.num_points3D(),
        "mean_track_length": model.compute_mean_track_length(),
        "mean_reprojection_error": model.compute_mean_reprojection_error(),
        "cameras": len(model.cameras),
    }


def run(
    images: Path,
    outputs: Path | None = None,
    *,
    extractor: str | None = None,
    matcher: str | None = None,
    pairs_mode: str | None = None,
    num_matched: int | None = None,
    queries: Path | None = None,
    seed: int | None = None,
    threads: int | None = None,
    camera_mode: str | None = None,
    ground_truth: Path | None = None,
    report: bool = False,
    conf: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run the whole flow; returns the paths it wrote, the summary and the timings."""
    conf = merge(load_preset("pipelines", "sfm"), conf)
    overrides = {
        "extractor": extractor,
        "matcher": matcher,
        "pairs": pairs_mode,
        "num_matched": num_matched,
        "seed": seed,
        "threads": threads,
        "camera_mode": camera_mode,
    }
    conf.update({k: v for k, v in overrides.items() if v is not None})
    if conf["extractor"] not in extractor_confs:
        raise InputError(f"Unknown extractor {conf['extractor']!r}: {sorted(extractor_confs)}")
    if conf["matcher"] is None:
        conf["matcher"] = default_matcher(conf["extractor"])
    if conf["matcher"] not in matcher_confs:
        raise InputError(f"Unknown matcher {conf['matcher']!r}; presets: {sorted(matcher_confs)}")
    matching_conf = matcher_for(conf["matcher"], conf["extractor"])
    if conf["pairs"] not in PAIRS_MODES:
        raise InputError(f"Unknown pairs mode {conf['pairs']!r}: {PAIRS_MODES}")
    if ground_truth is not None and not Path(ground_truth).is_file():
        raise MissingInputError(f"Ground-truth poses not found: {ground_truth}")
    images = Path(images)
    outputs = Path(outputs if outputs is not None else conf["outputs"])
    timings: dict[str, float] = {}
    start = time.perf_counter()

    with timed("image check", timings):
        query_root, query_names, query_list = (
            resolve_queries(Path(queries)) if queries is not None else (None, [], None)
        )
        held_back = {(query_root / n).resolve() for n in query_names}
        names = check_images(images, exclude=held_back)
        if len(names) < 2:
            raise InputError(f"SfM needs at least 2 images; {images} has {len(names)}: {names}")
    outputs.mkdir(parents=True, exist_ok=True)
    _check_image_list(outputs / "images.txt", names)

    mode = conf["pairs"]
    if mode == "auto":
        mode = "exhaustive" if len(names) <= conf["exhaustive_max"] else "retrieval"
    pairs_tag = "exhaustive" if mode == "exhaustive" else f"retrieval{conf['num_matched']}"
    tag = f"{conf['extractor']}+{conf['matcher']}"
    run_name = f"{tag}_{pairs_tag}_seed{conf['seed']}"
    features = outputs / f"feats-{conf['extractor']}.h5"
    sfm_pairs = outputs / f"pairs-{pairs_tag}.txt"
    sfm_dir = outputs / f"sfm_{run_name}"

    with timed("features", timings):
        extract_features(conf["extractor"], images, image_list=names, feature_path=features)
    with timed("pairs", timings):
        if not sfm_pairs.exists():
            if mode == "exhaustive":
                pairs.pairs_exhaustive(sfm_pairs, names)
            else:
                pairs.pairs_from_retrieval(
                    features,
                    sfm_pairs,
                    conf["num_matched"],
                    query_list=names,
                    db_list=names,
                    **conf["retrieval"],
                )
    with timed("matching", timings):
        sfm_matches = match_features(
            matching_conf, sfm_pairs, features, matches=outputs / f"matches_{tag}_{pairs_tag}.h5"
        )
    with timed("reconstruction", timings):
        triangulation.reconstruct(
            sfm_dir,
            images,
            sfm_pairs,
            features,
            sfm_matches,
            image_list=names,
            camera_mode=conf["camera_mode"],
            conf=conf["triangulation"],
            mapper_options={
                **conf["mapper"],
                "random_seed": conf["seed"],
                "num_threads": conf["threads"],
            },
        )
    model = pycolmap.Reconstruction(sfm_dir)
    summary: dict[str, Any] = {
        "run": run_name,
        "model": str(sfm_dir),
        "pairs": {"mode": mode, "file": str(sfm_pairs), "count": len(parse_pairs(sfm_pairs))},
        "seed": conf["seed"],
        "threads": conf["threads"],
        **model_summary(model, names),
    }
    out: dict[str, Any] = {
        "sfm": sfm_dir,
        "features": features,
        "pairs": sfm_pairs,
        "matches": sfm_matches,
        "timings": timings,
    }

    if queries is not None:
        _check_image_list(outputs / "queries.txt", query_names)
        if query_list is None:
            query_list = guess_intrinsics(
                query_root, query_names, outputs / "queries_with_intrinsics.txt"
            )
        query_features = outputs / f"feats-{conf['extractor']}-queries.h5"
        loc_pairs = outputs / f"pairs-query-vlad{conf['num_loc']}.txt"
        results = outputs / f"poses-queries_{run_name}.txt"
        with timed("query features", timings):
            extract_features(
                conf["extractor"], query_root, image_list=query_names, feature_path=query_features
            )
        with timed("query retrieval", timings):
            if not loc_pairs.exists():
                pairs.pairs_from_retrieval(
                    query_features,
                    loc_pairs,
                    conf["num_loc"],
                    query_list=query_names,
                    db_list=names,
                    db_features=features,
                    **conf["retrieval"],
                )
        with timed("query matching", timings):
            loc_matches = match_features(
                matching_conf,
                loc_pairs,
                query_features,
                features_ref=features,
                matches=outputs / f"matches-query_{tag}_vlad{conf['num_loc']}.h5",
            )
        with timed("localization", timings):
            localization.main(
                model,
                query_list,
                loc_pairs,
                query_features,
                loc_matches,
                results,
                conf=conf["localization"],
                basenames=False,
            )
        logs = localization.read_logs(results)["queries"]
        summary["queries"] = {
            name: {key: log.get(key) for key in ("success", "num_inliers", "pose")}
            | {"num_correspondences": log.get("num_correspondences", 0)}
            for name, log in logs.items()
        }
        summary["localized"] = sum(log["success"] for log in logs.values())
        out.update(results=results, query_dir=query_root, query_features=query_features)
    if ground_truth is not None:
        extra = {n: q["pose"] for n, q in summary.get("queries", {}).items() if q["success"]}
        summary["errors"] = compare_to_ground_truth(model, Path(ground_truth), extra)
    summary_path = write_text_atomic(
        outputs / f"summary_{run_name}.json", json.dumps(summary, indent=1)
    )
    logger.info(
        "Registered %d of %d images, %d points, mean track length %.2f, reprojection error "
        "%.2f px%s.",
        summary["registered"],
        summary["images"],
        summary["points"],
        summary["mean_track_length"],
        summary["mean_reprojection_error"],
        f"; localized {summary['localized']} of {len(summary['queries'])} queries"
        if "queries" in summary
        else "",
    )
    timings["total"] = time.perf_counter() - start
    timings_path = record_timings(outputs / "timings.json", "sfm", run_name, timings)
    out.update(summary=summary, summary_path=summary_path)
    if report:
        out["report"] = _report(
            outputs / "report.html", summary, images, out, timings_path, conf["report"]
        )
    return out


def _report(
    output: Path,
    summary: dict[str, Any],
    images: Path,
    files: dict[str, Any],
    timings: Path,
    conf: dict[str, Any],
) -> Path:
    """report.html from the files the steps wrote: the reconstruction summary first."""
    from mambaglue_loc.report import write_report

    rows = [
        ["registered images", f"{summary['registered']} of {summary['images']}"],
        ["3D points", summary["points"]],
        ["mean track length", summary["mean_track_length"]],
        ["mean reprojection error (px)", summary["mean_reprojection_error"]],
        ["cameras", summary["cameras"]],
        ["pairs", f"{summary['pairs']['count']} ({summary['pairs']['mode']})"],
        ["seed, threads", f"{summary['seed']}, {summary['threads']}"],
    ]
    if "queries" in summary:
        rows.append(["localized queries", f"{summary['localized']} of {len(summary['queries'])}"])
    if summary["unregistered"]:
        rows.append(["not registered", ", ".join(summary["unregistered"][:10])])
    return write_report(
        output,
        title=f"SfM: {summary['run']}",
        tables=[("Reconstruction", [], rows)],
        model=files["sfm"],
        image_dir=images,
        features=files["features"],
        pairs=files["pairs"],
        matches=files["matches"],
        results=files.get("results"),
        query_dir=files.get("query_dir"),
        query_features=files.get("query_features"),
        errors=summary.get("errors"),
        unregistered=summary["unregistered"],
        timings=timings,
        run=summary["run"],
        queries_per_group=conf["queries"],
        num_pairs=conf["pairs"],
    )


def main(argv: list[str] | None = None) -> dict[str, Any]:
    defaults = load_preset("pipelines", "sfm")
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=cli.folder, required=True, help="folder of photos")
    parser.add_argument("--outputs", type=Path, default=Path(defaults["outputs"]))
    parser.add_argument(
        "--extractor", default=defaults["extractor"], choices=sorted(extractor_confs)
    )
    parser.add_argument(
        "--matcher",
        default=defaults["matcher"],
        choices=sorted(matcher_confs),
        help="default: the extractor's (aliked+lightglue, disk+lightglue, SIFT: mambaglue)",
    )
    parser.add_argument("--pairs", default=defaults["pairs"], choices=PAIRS_MODES)
    parser.add_argument("--num_matched", type=int, default=defaults["num_matched"])
    parser.add_argument("--queries", type=cli.file_or_folder, help="folder of photos, or a list")
    parser.add_argument("--seed", type=int, default=defaults["seed"])
    parser.add_argument("--threads", type=int, default=defaults["threads"])
    parser.add_argument("--camera_mode", default=defaults["camera_mode"])
    parser.add_argument("--ground_truth", type=cli.file, help="poses of the images, to compare")
    parser.add_argument("--report", action="store_true", help="write report.html")
    args = vars(parser.parse_args(argv))
    args.pop("verbose")
    return run(args.pop("images"), args.pop("outputs"), pairs_mode=args.pop("pairs"), **args)


if __name__ == "__main__":
    cli.run(main)
