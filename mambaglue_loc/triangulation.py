"""Step: features + matches -> COLMAP database -> SfM model.

Three entry points, as in hloc:
- `main`: triangulate 3D points for a reference model whose poses are known (the Aachen flow).
  Matches are verified with the epipolar geometry of the known poses (or by pycolmap's
  RANSAC verification), then `pycolmap.triangulate_points` builds the points.
- `reconstruct`: full SfM from scratch (`pycolmap.incremental_mapping`) for images without poses.
- `import_into_database`: import our keypoints and matches into a COLMAP database made elsewhere,
  images looked up by name.
Keypoints are stored in hloc's convention (centre of the top-left pixel at (0, 0)); COLMAP's
convention puts its corner there, hence the +0.5 shift on import.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pycolmap
from tqdm import tqdm

from . import cli as cli_frame
from .errors import InputError, MissingInputError, UnknownNameError
from .io import (
    atomic_dir,
    open_h5,
    parse_pairs,
    read_features,
    read_keypoints,
    read_matches,
    read_model,
)
from .matching import dedupe_pairs

logger = logging.getLogger(__name__)

confs: dict[str, dict[str, Any]] = {
    # Epipolar check with the known poses: Sampson error below max_error pixels.
    "poses": {"verification": "poses", "max_error": 4.0, "min_match_score": None},
    # pycolmap's RANSAC verification (E/F/H), for when the poses are not trusted.
    "colmap": {"verification": "colmap", "max_error": 4.0, "min_match_score": None},
}
default_conf = confs["poses"]

# COLMAP's convention: the corner of the top-left pixel is (0, 0); hloc's: its centre.
COLMAP_SHIFT = 0.5


def _resolve_conf(conf: str | dict[str, Any] | None) -> dict[str, Any]:
    if conf is None:
        return dict(default_conf)
    if isinstance(conf, str):
        if conf not in confs:
            raise UnknownNameError(
                f"Unknown triangulation preset {conf!r}; presets: {sorted(confs)}"
            )
        return dict(confs[conf])
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise UnknownNameError(f"Unknown triangulation options {sorted(unknown)}")
    return {**default_conf, **conf}


def create_db_from_model(reference: pycolmap.Reconstruction, database_path: Path) -> dict[str, int]:
    """Write the cameras, rigs, frames and images of a model into a new database.

    Ids are kept so that the database and the model agree, which `triangulate_points` needs.
    Returns image name -> image id.
    """
    if database_path.exists():
        database_path.unlink()
    with pycolmap.Database.open(database_path) as db:
        for camera in reference.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for rig in reference.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in reference.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in reference.images.values():
            db.write_image(image, use_image_id=True)
    return {image.name: image_id for image_id, image in reference.images.items()}


def image_ids_from_database(database_path: Path) -> dict[str, int]:
    """Image name -> id of an existing database."""
    if not database_path.exists():
        raise MissingInputError(f"COLMAP database not found: {database_path}")
    with pycolmap.Database.open(database_path) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def import_features(
    image_ids: dict[str, int], database_path: Path, features: Path, *, overwrite: bool = False
) -> dict[str, int]:
    """Write the keypoints of every image of `image_ids` into the database (+0.5 shift).

    Returns the number of keypoints of each image, which `import_matches` checks against.
    """
    logger.info("Importing keypoints of %d images into %s.", len(image_ids), database_path)
    counts = {}
    with pycolmap.Database.open(database_path) as db, open_h5(features) as fd:
        for name, image_id in tqdm(image_ids.items(), desc="keypoints", smoothing=0.1):
            keypoints = read_features(features, name, fd=fd)["keypoints"].astype(np.float32)
            keypoints = np.ascontiguousarray(keypoints + COLMAP_SHIFT)
            counts[name] = len(keypoints)
            if db.exists_keypoints(image_id):
                if not overwrite:
                    raise InputError(
                        f"Image {name!r} already has keypoints in {database_path}; "
                        "pass overwrite=True to replace them."
                    )
                db.update_keypoints(image_id, keypoints)
            else:
                db.write_keypoints(image_id, keypoints)
    return counts


def _unique_pairs(
    pairs: Iterable[tuple[str, str]], image_ids: dict[str, int], pairs_path: Path
) -> list[tuple[str, str]]:
    """Drop self-pairs and a pair's reverse; fail on images the database does not know."""
    pairs = list(pairs)
    for name in (name for pair in pairs for name in pair):
        if name not in image_ids:
            raise UnknownNameError(
                f"Image {name!r} of pairs file {pairs_path} is not in the database."
            )
    return dedupe_pairs(pairs)


def _read_filtered_matches(
    matches_path: Path,
    fd: h5py.File,
    name0: str,
    name1: str,
    min_match_score: float | None,
    num_keypoints: dict[str, int] | None,
) -> np.ndarray:
    sizes = None if num_keypoints is None else (num_keypoints[name0], num_keypoints[name1])
    matches, scores = read_matches(matches_path, name0, name1, fd=fd, num_keypoints=sizes)
    if min_match_score is not None:
        matches = matches[scores > min_match_score]
    return np.ascontiguousarray(matches, dtype=np.uint32).reshape(-1, 2)


def epipolar_inliers(
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    matches: np.ndarray,
    image0: pycolmap.Image,
    image1: pycolmap.Image,
    max_error: float,
) -> np.ndarray:
    """Mask of the matches that agree with the known relative pose of the two images.

    Keypoints are in COLMAP's convention. The squared Sampson error is computed on normalized
    image coordinates with the essential matrix of the poses and compared with `max_error`
    pixels converted by the mean focal length of the two cameras.
    """
    if len(matches) == 0:
        return np.zeros(0, dtype=bool)
    cam1_from_cam0 = image1.cam_from_world() * image0.cam_from_world().inverse()
    E = pycolmap.essential_matrix_from_pose(cam1_from_cam0)
    pts0 = image0.camera.cam_from_img(keypoints0[matches[:, 0]].astype(np.float64))
    pts1 = image1.camera.cam_from_img(keypoints1[matches[:, 1]].astype(np.float64))
    error = np.asarray(pycolmap.compute_squared_sampson_error(pts0, pts1, E))
    focal = np.sqrt(image0.camera.mean_focal_length() * image1.camera.mean_focal_length())
    return error < (max_error / focal) ** 2


def import_matches(
    image_ids: dict[str, int],
    database_path: Path,
    pairs_path: Path,
    matches_path: Path,
    *,
    min_match_score: float | None = None,
    reference: pycolmap.Reconstruction | None = None,
    features: Path | None = None,
    max_error: float = 4.0,
    overwrite: bool = False,
    num_keypoints: dict[str, int] | None = None,
) -> list[tuple[str, str]]:
    """Write the raw matches of each pair; with `reference`, also the verified two-view geometry.

    With a reference model (known poses) the inliers of the epipolar check are written as the
    pair's two-view geometry, so no RANSAC is needed. Given `num_keypoints` (what
    `import_features` returns), matches that do not fit the keypoints are refused with an
    error naming the pair, before COLMAP sees them. Returns the imported pairs.
    """
    pairs = _unique_pairs(parse_pairs(pairs_path), image_ids, pairs_path)
    logger.info("Importing matches of %d pairs into %s.", len(pairs), database_path)
    keypoint_cache: dict[str, np.ndarray] = {}

    def keypoints(name: str) -> np.ndarray:
        if name not in keypoint_cache:
            keypoint_cache[name] = read_keypoints(features, name) + COLMAP_SHIFT
        return keypoint_cache[name]

    num_matches = num_inliers = 0
    with pycolmap.Database.open(database_path) as db, open_h5(matches_path) as fd:
        for name0, name1 in tqdm(pairs, desc="matches", smoothing=0.1):
            id0, id1 = image_ids[name0], image_ids[name1]
            matches = _read_filtered_matches(
                matches_path, fd, name0, name1, min_match_score, num_keypoints
            )
            if db.exists_matches(id0, id1):
                if not overwrite:
                    raise InputError(
                        f"Pair ({name0}, {name1}) already has matches in {database_path}; "
                        "pass overwrite=True to replace them."
                    )
                db.delete_matches(id0, id1)
                if db.exists_two_view_geometry(id0, id1):
                    db.delete_two_view_geometry(id0, id1)
            db.write_matches(id0, id1, matches)
            num_matches += len(matches)
            if reference is None:
                continue
            mask = epipolar_inliers(
                keypoints(name0),
                keypoints(name1),
                matches,
                reference.images[id0],
                reference.images[id1],
                max_error,
            )
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = np.ascontiguousarray(matches[mask])
            db.write_two_view_geometry(id0, id1, geometry)
            num_inliers += int(mask.sum())
    if reference is not None:
        ratio = num_inliers / max(num_matches, 1)
        logger.info(
            "Epipolar check kept %d of %d matches (%.1f%%).", num_inliers, num_matches, 100 * ratio
        )
    return pairs


def verify_with_colmap(
    database_path: Path,
    pairs_path: Path,
    max_error: float = 4.0,
    *,
    random_seed: int = 0,
    verbose: bool = False,
) -> None:
    """Geometric verification by pycolmap's RANSAC (E/F/H) on the pairs of `pairs_path`.

    The RANSAC is seeded (COLMAP's default, -1, draws a new seed each run), so the verified
    matches, and the model built on them, are the same in every run.
    """
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_error = max_error
    options.ransac.random_seed = random_seed
    with pycolmap.Database.open(database_path) as db:
        image_ids = {image.name: image.image_id for image in db.read_all_images()}
    _unique_pairs(parse_pairs(pairs_path), image_ids, pairs_path)  # fail early on bad names
    with colmap_logging(verbose):
        pycolmap.verify_matches(database_path, pairs_path, options=options)


def _mapper_options(
    options: dict[str, Any] | None, *, known_poses: bool
) -> pycolmap.IncrementalPipelineOptions:
    mapper = pycolmap.IncrementalPipelineOptions()
    # With known poses, two-view tracks are trusted: many db points are seen by two images only.
    mapper.triangulation.ignore_two_view_tracks = not known_poses
    options = dict(options or {})
    # One seed for every RANSAC of the mapper (COLMAP >= 3.13 hands `random_seed` down).
    seed = options.pop("random_seed", 0)
    mapper.random_seed = mapper.mapper.random_seed = mapper.triangulation.random_seed = seed
    if "num_threads" in options:
        mapper.mapper.num_threads = options["num_threads"]
    if options:
        mapper.mergedict(options)
    return mapper


@contextlib.contextmanager
def colmap_logging(verbose: bool = False):
    """COLMAP's own (glog) messages only when `verbose`; errors always."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = previous if verbose else 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def _is_model(path: Path) -> bool:
    return any((path / f"points3D{ext}").exists() for ext in (".bin", ".txt"))


def _log_model(model: pycolmap.Reconstruction) -> None:
    logger.info(
        "Model: %d registered images, %d points, mean track length %.2f, "
        "mean reprojection error %.2f px.",
        model.num_reg_images(),
        model.num_points3D(),
        model.compute_mean_track_length(),
        model.compute_mean_reprojection_error(),
    )


def main(
    sfm_dir: Path,
    reference_model: Path,
    image_dir: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    *,
    conf: str | dict[str, Any] | None = None,
    mapper_options: dict[str, Any] | None = None,
    overwrite: bool = False,
    verbose: bool = False,
) -> Path:
    """Triangulate the points of a reference model with known poses; returns `sfm_dir`.

    `sfm_dir` receives `database.db` and the model; it is written in a temporary folder and
    moved into place at the end, so an interrupted run leaves no half model. Skipped when the
    model already exists, unless `overwrite`.
    """
    sfm_dir, reference_model = Path(sfm_dir), Path(reference_model)
    conf = _resolve_conf(conf)
    if _is_model(sfm_dir) and not overwrite:
        logger.info("Skipping triangulation: model %s exists.", sfm_dir)
        return sfm_dir
    for path in (reference_model, features, matches, pairs, image_dir):
        if not Path(path).exists():
            raise MissingInputError(f"Triangulation input not found: {path}")
    reference = read_model(reference_model, "reference model")
    if reference.num_images() == 0:
        raise InputError(f"Reference model {reference_model} has no images.")
    unposed = sorted(image.name for image in reference.images.values() if not image.has_pose)
    if unposed:
        raise InputError(
            f"{len(unposed)} images of the reference model {reference_model} have no pose "
            f"(e.g. {unposed[0]!r}): triangulation needs known poses; use `reconstruct`, or "
            "remove them from the model"
        )

    with atomic_dir(sfm_dir) as tmp_dir:
        database = tmp_dir / "database.db"
        image_ids = create_db_from_model(reference, database)
        counts = import_features(image_ids, database, Path(features))
        by_poses = conf["verification"] == "poses"
        import_matches(
            image_ids,
            database,
            Path(pairs),
            Path(matches),
            min_match_score=conf["min_match_score"],
            reference=reference if by_poses else None,
            features=Path(features),
            max_error=conf["max_error"],
            num_keypoints=counts,
        )
        if not by_poses:
            verify_with_colmap(database, Path(pairs), conf["max_error"], verbose=verbose)

        logger.info("Triangulating points with known poses.")
        with colmap_logging(verbose):
            model = pycolmap.triangulate_points(
                reference,
                database,
                Path(image_dir),
                tmp_dir,
                clear_points=True,
                options=_mapper_options(mapper_options, known_poses=True),
            )
        if model.num_points3D() == 0:
            raise RuntimeError(
                f"Triangulation produced no 3D points (pairs {pairs}, matches {matches}); "
                "check that the pairs overlap and the matches are correct."
            )
        _log_model(model)
        model.write(tmp_dir)
    return sfm_dir


def reconstruct(
    sfm_dir: Path,
    image_dir: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    *,
    image_list: list[str] | None = None,
    camera_mode: str = "AUTO",
    conf: str | dict[str, Any] | None = "colmap",
    mapper_options: dict[str, Any] | None = None,
    overwrite: bool = False,
    verbose: bool = False,
) -> Path:
    """Full SfM from scratch for images without poses; the largest model lands in `sfm_dir`.

    Intrinsics come from the images (EXIF or a guess) through pycolmap's image reader;
    `camera_mode` is a `pycolmap.CameraMode` name (AUTO, SINGLE, PER_FOLDER, PER_IMAGE).
    """
    sfm_dir, image_dir = Path(sfm_dir), Path(image_dir)
    conf = _resolve_conf(conf)
    if _is_model(sfm_dir) and not overwrite:
        logger.info("Skipping reconstruction: model %s exists.", sfm_dir)
        return sfm_dir
    if not image_dir.is_dir():
        raise MissingInputError(f"Image folder not found: {image_dir}")
    if image_list is None:
        image_list = sorted({name for pair in parse_pairs(pairs) for name in pair})
    if not image_list:
        raise InputError(f"No images to reconstruct (pairs file {pairs} is empty).")

    if not hasattr(pycolmap.CameraMode, camera_mode):
        raise InputError(
            f"Unknown camera mode {camera_mode!r}: AUTO, SINGLE, PER_FOLDER, PER_IMAGE"
        )
    options = _mapper_options(mapper_options, known_poses=False)

    with atomic_dir(sfm_dir) as tmp_dir:  # no half model left behind
        (tmp_dir / "models").mkdir()
        largest = _map_from_scratch(
            tmp_dir,
            image_dir,
            image_list,
            pairs,
            features,
            matches,
            camera_mode,
            conf,
            options,
            verbose,
        )
        shutil.rmtree(tmp_dir / "models")
        largest.write(tmp_dir)
    return sfm_dir


def _map_from_scratch(
    tmp_dir: Path,
    image_dir: Path,
    image_list: list[str],
    pairs: Path,
    features: Path,
    matches: Path,
    camera_mode: str,
    conf: dict[str, Any],
    options: pycolmap.IncrementalPipelineOptions,
    verbose: bool,
) -> pycolmap.Reconstruction:
    """Database, verification and incremental mapping in `tmp_dir`; the largest model."""
    database = tmp_dir / "database.db"
    pycolmap.Database.open(database).close()  # import_images needs an existing database
    pycolmap.import_images(
        database, image_dir, getattr(pycolmap.CameraMode, camera_mode), image_names=image_list
    )
    image_ids = image_ids_from_database(database)
    missing = sorted(set(image_list) - set(image_ids))
    if missing:
        raise MissingInputError(f"Images not found or unreadable in {image_dir}: {missing[:5]}")
    counts = import_features(image_ids, database, Path(features))
    import_matches(
        image_ids,
        database,
        Path(pairs),
        Path(matches),
        min_match_score=conf["min_match_score"],
        num_keypoints=counts,
    )
    verify_with_colmap(
        database, Path(pairs), conf["max_error"], random_seed=options.random_seed, verbose=verbose
    )
    with pycolmap.Database.open(database) as db:
        num_verified, num_matched = db.num_verified_image_pairs(), db.num_matched_image_pairs()
        num_inliers = db.num_inlier_matches()
    if num_verified == 0:
        raise RuntimeError(
            f"No pair of the {len(image_ids)} images of {pairs} passed the geometric "
            f"verification (0 of {num_matched} pairs): do the photos show the same place, "
            "from nearby viewpoints?"
        )

    logger.info(
        "Running incremental mapping on %d images (%d verified pairs, seed %d).",
        len(image_ids),
        num_verified,
        options.random_seed,
    )
    with colmap_logging(verbose):
        models = pycolmap.incremental_mapping(database, image_dir, tmp_dir / "models", options)
    if not models:
        raise RuntimeError(
            f"Incremental mapping found no model for the {len(image_ids)} images of {pairs} "
            f"({num_verified} verified pairs, {num_inliers} inlier matches in all; a first "
            f"pair needs {options.mapper.init_min_num_inliers}): do the photos overlap?"
        )
    largest = max(models.values(), key=lambda m: m.num_reg_images())
    logger.info("Largest of %d models:", len(models))
    _log_model(largest)
    return largest


def import_into_database(
    database_path: Path,
    pairs: Path,
    features: Path,
    matches: Path,
    *,
    min_match_score: float | None = None,
    verify: bool = True,
    overwrite: bool = False,
    verbose: bool = False,
) -> Path:
    """Import our keypoints and matches into an existing COLMAP database (images by name).

    The database keeps its cameras and images; only the images named in `pairs` receive
    keypoints. With `verify`, pycolmap's geometric verification writes the two-view geometries.
    """
    database_path = Path(database_path)
    image_ids = image_ids_from_database(database_path)
    names = sorted({name for pair in parse_pairs(pairs) for name in pair})
    missing = [name for name in names if name not in image_ids]
    if missing:
        raise UnknownNameError(f"Images of {pairs} not in database {database_path}: {missing[:5]}")
    used = {name: image_ids[name] for name in names}
    counts = import_features(used, database_path, Path(features), overwrite=overwrite)
    import_matches(
        used,
        database_path,
        Path(pairs),
        Path(matches),
        min_match_score=min_match_score,
        overwrite=overwrite,
        num_keypoints=counts,
    )
    if verify:
        verify_with_colmap(database_path, Path(pairs), verbose=verbose)
    return database_path


def _parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli_frame.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--pairs", type=cli_frame.file, required=True)
    common.add_argument("--features", type=cli_frame.file, required=True)
    common.add_argument("--matches", type=cli_frame.file, required=True)
    common.add_argument("--overwrite", action="store_true")

    tri = sub.add_parser("triangulate", parents=[common], help="known poses -> 3D points")
    tri.add_argument("--sfm_dir", type=Path, required=True)
    tri.add_argument("--reference_model", type=cli_frame.folder, required=True)
    tri.add_argument("--image_dir", type=cli_frame.folder, required=True)
    tri.add_argument("--conf", default="poses", choices=sorted(confs))

    sfm = sub.add_parser("reconstruct", parents=[common], help="full SfM from scratch")
    sfm.add_argument("--sfm_dir", type=Path, required=True)
    sfm.add_argument("--image_dir", type=cli_frame.folder, required=True)
    sfm.add_argument("--camera_mode", default="AUTO")

    imp = sub.add_parser("import", parents=[common], help="into an existing COLMAP database")
    imp.add_argument("--database", type=cli_frame.file, required=True)
    imp.add_argument("--skip_verification", action="store_true")
    return parser.parse_args(argv)


def cli(argv: list[str] | None = None) -> None:
    args = _parse_args(argv)
    if args.command == "triangulate":
        main(
            args.sfm_dir,
            args.reference_model,
            args.image_dir,
            args.pairs,
            args.features,
            args.matches,
            conf=args.conf,
            overwrite=args.overwrite,
        )
    elif args.command == "reconstruct":
        reconstruct(
            args.sfm_dir,
            args.image_dir,
            args.pairs,
            args.features,
            args.matches,
            camera_mode=args.camera_mode,
            overwrite=args.overwrite,
        )
    else:
        import_into_database(
            args.database,
            args.pairs,
            args.features,
            args.matches,
            verify=not args.skip_verification,
            overwrite=args.overwrite,
        )


if __name__ == "__main__":
    cli_frame.run(cli, log_format="[%(asctime)s %(name)s %(levelname)s] %(message)s")
