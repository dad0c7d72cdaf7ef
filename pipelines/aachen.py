"""The hloc Aachen Day-Night flow, on a synthetic scene (default) or on a real Aachen folder.

    python -m pipelines.aachen --matcher nn-ratio [--dataset DIR] [--outputs DIR]

Steps (each a module of mambaglue_loc, talking through the files of docs/formats.md):
features of db + queries -> db pairs from the reference poses -> db matches -> triangulation
-> query retrieval pairs (VLAD) -> query matches -> localization -> evaluation (synthetic only;
on real Aachen the results file is the submission). Every step skips what its output file
already holds, so a rerun after an interruption redoes only what is missing.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import pycolmap

from mambaglue_loc import (
    cli,
    distributed,
    evaluation,
    localization,
    pairs,
    triangulation,
    visualization,
)
from mambaglue_loc.errors import InputError, MissingInputError
from mambaglue_loc.extraction import confs as extractor_confs
from mambaglue_loc.extraction import extract_features
from mambaglue_loc.io import (
    parse_pairs,
    parse_queries_with_intrinsics,
    read_model,
)
from mambaglue_loc.lock import locked
from mambaglue_loc.matching import confs as matcher_confs
from mambaglue_loc.matching import match_features, matcher_for
from mambaglue_loc.presets import load_preset, merge
from pipelines.timings import record_timings, timed

logger = logging.getLogger("pipelines.aachen")

QUERY_LISTS = (
    "queries/day_time_queries_with_intrinsics.txt",
    "queries/night_time_queries_with_intrinsics.txt",
)
GROUND_TRUTH = "ground_truth/query_poses.txt"


def find_reference_model(dataset: Path) -> Path:
    """`3D-models/` itself or its only subfolder holding a COLMAP model (e.g. aachen_v_1_1)."""
    if not Path(dataset).is_dir():
        raise MissingInputError(f"Aachen dataset folder not found: {dataset}")
    root = dataset / "3D-models"
    candidates = [root, *sorted(p for p in root.glob("*") if p.is_dir())] if root.is_dir() else []
    for path in candidates:
        if any((path / f"images{ext}").exists() for ext in (".bin", ".txt")):
            return path
    raise MissingInputError(
        f"No COLMAP model (images.bin or images.txt) in {root} or its subfolders; "
        "an NVM model must first be converted, e.g. with COLMAP's model_converter."
    )


def run(
    matcher: str,
    dataset: Path | None = None,
    outputs: Path | None = None,
    *,
    extractor: str | None = None,
    num_covis: int | None = None,
    num_loc: int | None = None,
    ray: str | None = None,
    workers: int | None = None,
    conf: dict[str, Any] | None = None,
    **options: Any,
) -> dict[str, Any]:
    """Run the whole flow (`_run`: what it returns) holding the lock of the outputs folder: a
    second run on the same folder stops at once, naming the running one. A wrong dataset
    folder, matcher or extractor fails before any output, and so does a matcher without
    weights for the features."""
    if dataset is not None:
        find_reference_model(Path(dataset))
    conf = merge(load_preset("pipelines", "aachen"), conf)
    overrides = {"extractor": extractor, "num_covis": num_covis, "num_loc": num_loc}
    overrides.update({"ray": ray, "workers": workers})
    conf.update({k: v for k, v in overrides.items() if v is not None})
    if matcher not in matcher_confs:
        raise InputError(f"Unknown matcher {matcher!r}; presets: {sorted(matcher_confs)}")
    if conf["extractor"] not in extractor_confs:
        raise InputError(f"Unknown extractor {conf['extractor']!r}: {sorted(extractor_confs)}")
    conf["matching"] = matcher_for(matcher, conf["extractor"])  # e.g. mambaglue's ALIKED weights
    outputs = Path(outputs if outputs is not None else conf["outputs"])
    outputs.mkdir(parents=True, exist_ok=True)
    with locked(outputs):
        return _run(matcher, dataset, outputs, conf, **options)


def _run(
    matcher: str,
    dataset: Path | None,
    outputs: Path,
    conf: dict[str, Any],
    *,
    visualize: bool = False,
    ply: bool = False,
    report: bool = False,
) -> dict[str, Any]:
    """Run the whole flow on `run`'s checked conf; returns the paths it wrote, the timings and
    (synthetic) the recall.

    Extraction, matching and localization run on `workers` threads (default: one per core),
    or with `ray` (an address or "local", docs/scaling.md) on Ray actors over one connection;
    triangulation stays here, in pycolmap.
    """
    timings: dict[str, float] = {}
    start = time.perf_counter()
    with distributed.connect(conf["ray"], workers=conf["workers"]):
        out = _run_steps(matcher, dataset, outputs, conf, timings, visualize, ply)
    total = time.perf_counter() - start
    logger.info(
        "Timings: %s; total %.1f s", ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()), total
    )
    out["timings"]["total"] = total
    timings_path = record_timings(outputs / "timings.json", "aachen", out["results"].stem, timings)
    if report:
        out["report"] = _report(outputs, out, timings_path, conf)
    return out


def _run_steps(
    matcher: str,
    dataset: Path | None,
    outputs: Path,
    conf: dict[str, Any],
    timings: dict[str, float],
    visualize: bool,
    ply: bool,
) -> dict[str, Any]:
    spread = {"ray_address": conf["ray"], "workers": conf["workers"]}  # Ray, or None

    if dataset is None:
        from mambaglue_loc.synthetic import generate_scene

        dataset = outputs / "dataset"
        with timed("synthetic scene", timings):
            generate_scene(dataset, seed=conf["synthetic"]["seed"])
    dataset = Path(dataset)
    images = dataset / "images_upright"
    reference = find_reference_model(dataset)
    query_lists = [dataset / q for q in QUERY_LISTS if (dataset / q).exists()]
    if not query_lists:
        raise MissingInputError(f"No query list in {dataset / 'queries'}: {QUERY_LISTS}")
    query_names = [name for q in query_lists for name, _ in parse_queries_with_intrinsics(q)]

    tag = f"{conf['extractor']}+{matcher}"
    features_path = outputs / f"feats-{conf['extractor']}.h5"
    sfm_pairs = outputs / f"pairs-db-poses{conf['num_covis']}.txt"
    loc_pairs = outputs / f"pairs-query-vlad{conf['num_loc']}-{conf['extractor']}.txt"
    sfm_dir = outputs / f"sfm_{tag}"
    results = outputs / f"Aachen_{tag}_vlad{conf['num_loc']}.txt"

    with timed("features", timings):
        db_names = sorted(
            im.name for im in read_model(reference, "reference model").images.values()
        )
        extract_features(
            conf["extractor"],
            images,
            image_list=db_names + query_names,
            feature_path=features_path,
            **spread,
        )
    with timed("database pairs", timings):
        if not sfm_pairs.exists():
            pairs.pairs_from_poses(
                reference, sfm_pairs, conf["num_covis"], conf["pairs_rotation_threshold"]
            )
    with timed("database matching", timings):
        sfm_matches = match_features(
            conf["matching"],
            sfm_pairs,
            features_path,
            matches=outputs / f"matches-db_{tag}.h5",
            **spread,
        )
    with timed("triangulation", timings):
        triangulation.main(
            sfm_dir,
            reference,
            images,
            sfm_pairs,
            features_path,
            sfm_matches,
            conf=conf["triangulation"],
        )
    with timed("query retrieval", timings):
        if not loc_pairs.exists():
            pairs.pairs_from_retrieval(
                features_path,
                loc_pairs,
                conf["num_loc"],
                query_list=query_names,
                db_list=db_names,
                **conf["retrieval"],
            )
    with timed("query matching", timings):
        loc_matches = match_features(
            conf["matching"],
            loc_pairs,
            features_path,
            matches=outputs / f"matches-query_{tag}.h5",
            **spread,
        )
    with timed("localization", timings):
        localization.main(
            sfm_dir,
            query_lists,
            loc_pairs,
            features_path,
            loc_matches,
            results,
            conf=conf["localization"],
            overwrite=True,  # cheap, and keeps the results in step with the matches
            **spread,
        )
    out: dict[str, Any] = {
        "results": results,
        "sfm": sfm_dir,
        "timings": timings,
        "dataset": dataset,
        "features": features_path,
        "db_pairs": sfm_pairs,
        "db_matches": sfm_matches,
    }
    ground_truth = dataset / GROUND_TRUTH
    if ground_truth.exists():
        with timed("evaluation", timings):
            out["recall"] = evaluation.evaluate(results, ground_truth)
    else:
        logger.info("No ground truth in %s: %s is the submission file.", dataset, results)
    if visualize:
        with timed("visualization", timings):
            out["figures"] = _visualize(
                outputs / f"figures_{tag}", images, features_path, sfm_matches, sfm_pairs,
                results, sfm_dir, query_names, conf["visualize"],
            )  # fmt: skip
    if ply:
        out["ply"] = visualization.export_ply(sfm_dir, sfm_dir / "points3D.ply")
    return out


def _report(outputs: Path, out: dict[str, Any], timings: Path, conf: dict[str, Any]) -> Path:
    """report.html from the files the steps wrote (`out`, what `_run_steps` returns): recall
    table, errors against the truth."""
    from mambaglue_loc.report import write_report

    results, recall = out["results"], out.get("recall")
    thresholds = [f"({m} m, {d}°)" for m, d in evaluation.THRESHOLDS]
    tables = []
    if recall is not None:
        rows = [[condition, *(f"{r:.1f}%" for r in values)] for condition, values in recall.items()]
        tables.append(("Localization recall", ["condition", *thresholds], rows))
    ground_truth = out["dataset"] / GROUND_TRUTH
    errors = {}
    if ground_truth.exists():
        errors = {
            name: {"position": position, "rotation": rotation}
            for name, (position, rotation) in evaluation.query_errors(results, ground_truth).items()
        }
    return write_report(
        outputs / "report.html",
        title=f"Aachen pipeline: {results.stem}",
        tables=tables,
        model=out["sfm"],
        image_dir=out["dataset"] / "images_upright",
        features=out["features"],
        pairs=out["db_pairs"],
        matches=out["db_matches"],
        results=results,
        errors=errors,
        timings=timings,
        run=results.stem,
        queries_per_group=conf["visualize"],
    )


def _visualize(
    folder: Path,
    images: Path,
    features: Path,
    db_matches: Path,
    db_pairs: Path,
    results: Path,
    sfm_dir: Path,
    query_names: list[str],
    per_condition: int,
) -> list[Path]:
    """PNGs of the first database pair's matches and of a few queries' inliers per condition."""
    folder.mkdir(parents=True, exist_ok=True)
    name0, name1 = parse_pairs(db_pairs)[0]
    figures = [
        visualization.save_pair_matches(
            images, features, db_matches, name0, name1, folder / "db-pair.png"
        )
    ]
    model = pycolmap.Reconstruction(sfm_dir)
    logs = localization.read_logs(results)["queries"]
    by_condition: dict[str, list[str]] = {}
    for name in query_names:
        by_condition.setdefault(evaluation.condition_of(name), []).append(name)
    for names in by_condition.values():
        for name in names[:per_condition]:
            if not logs.get(name, {}).get("point3D_ids"):
                continue
            out = folder / f"query-{name.replace('/', '-')}.png"
            figures.append(
                visualization.save_query_inliers(images, features, results, model, name, out)
            )
    logger.info("Wrote %d figures to %s.", len(figures), folder)
    return figures


def main(argv: list[str] | None = None) -> dict[str, Any]:
    defaults = load_preset("pipelines", "aachen")
    parser = cli.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matcher", default=defaults["matcher"], choices=sorted(matcher_confs))
    parser.add_argument("--dataset", type=cli.folder, help="Aachen folder; default: synthetic")
    parser.add_argument("--outputs", type=Path, default=Path(defaults["outputs"]))
    parser.add_argument(
        "--extractor", default=defaults["extractor"], choices=sorted(extractor_confs)
    )
    parser.add_argument("--num_covis", type=int, default=defaults["num_covis"])
    parser.add_argument("--num_loc", type=int, default=defaults["num_loc"])
    parser.add_argument("--visualize", action="store_true", help="PNGs of matches and inliers")
    parser.add_argument("--ply", action="store_true", help="PLY of the triangulated points")
    parser.add_argument("--report", action="store_true", help="write report.html")
    parser.add_argument(
        "--ray", default=defaults["ray"], help='Ray cluster: "local", "auto", host:6379, ray://...'
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=defaults["workers"],
        help="threads of this process (default: one per core), or Ray actors with --ray",
    )
    args = parser.parse_args(argv)
    return run(
        args.matcher,
        args.dataset,
        args.outputs,
        extractor=args.extractor,
        num_covis=args.num_covis,
        num_loc=args.num_loc,
        visualize=args.visualize,
        ply=args.ply,
        report=args.report,
        ray=args.ray,
        workers=args.workers,
    )


if __name__ == "__main__":
    cli.run(main)
