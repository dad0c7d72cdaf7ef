"""Step: query matches to a triangulated model -> query poses (Aachen results format).

For each query, every match to a retrieved database image whose keypoint has a 3D point in the
SfM model gives a 2D-3D correspondence; `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC
with P3P, then non-linear refinement) turns them into `cam_from_world`. With covisibility
clustering the retrieved images are split into groups that share 3D points and the group with
the most inliers wins, which helps when retrieval mixes places.

A query that cannot be localized (no correspondences, RANSAC failure, fewer than
`min_num_inliers` inliers) is logged as not localized and, like hloc does, receives the pose of
its first retrieved database image, so that the results file stays complete for a submission.
A query without any retrieved image is left out of the results.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from . import cli as cli_frame
from . import distributed
from .errors import InputError, MissingInputError, UnknownNameError
from .io import (
    atomic_output,
    open_h5,
    parse_queries_with_intrinsics,
    parse_retrieval,
    read_keypoints,
    read_matches,
    write_text_atomic,
)

logger = logging.getLogger(__name__)

_default = {
    "ransac_thresh": 12.0,  # pixels; hloc's Aachen setting
    "covisibility_clustering": False,
    "min_num_inliers": 6,  # fewer RANSAC inliers -> not localized
    "random_seed": 0,  # RANSAC sampling, for reproducible results
}
confs: dict[str, dict[str, Any]] = {
    "default": _default,
    "covis": {**_default, "covisibility_clustering": True},
}
COLMAP_SHIFT = 0.5  # hloc keypoints -> COLMAP convention, in which the intrinsics are given


def _resolve_conf(conf: str | dict[str, Any] | None) -> dict[str, Any]:
    if conf is None:
        conf = "default"
    if isinstance(conf, str):
        if conf not in confs:
            raise UnknownNameError(
                f"Unknown localization preset {conf!r}; presets: {sorted(confs)}"
            )
        return dict(confs[conf])
    unknown = set(conf) - set(confs["default"])
    if unknown:
        raise UnknownNameError(f"Unknown localization options {sorted(unknown)}")
    return {**confs["default"], **conf}


def covisibility_clusters(
    db_ids: Iterable[int], reconstruction: pycolmap.Reconstruction
) -> list[list[int]]:
    """Split images into connected groups of the "share a 3D point" graph, largest first."""
    db_ids = list(dict.fromkeys(db_ids))
    remaining = set(db_ids)
    clusters = []
    for seed in db_ids:
        if seed not in remaining:
            continue
        remaining.discard(seed)
        cluster, queue = [seed], [seed]
        while queue:
            image = reconstruction.images[queue.pop()]
            neighbors = {
                element.image_id
                for point2D in image.points2D
                if point2D.has_point3D()
                for element in reconstruction.points3D[point2D.point3D_id].track.elements
            }
            for neighbor in sorted(neighbors & remaining):
                remaining.discard(neighbor)
                cluster.append(neighbor)
                queue.append(neighbor)
        clusters.append(cluster)
    return sorted(clusters, key=len, reverse=True)


class QueryLocalizer:
    """2D-3D correspondences and absolute pose of one query against a set of db images."""

    def __init__(
        self,
        reconstruction: pycolmap.Reconstruction,
        features: Path,
        matches: Path,
        conf: dict[str, Any],
    ):
        self.reconstruction = reconstruction
        self.features = Path(features)
        self.matches = Path(matches)
        self.matches_fd = open_h5(self.matches)
        self.conf = conf
        self._point3D_ids: dict[int, np.ndarray] = {}

    def close(self) -> None:
        self.matches_fd.close()

    def point3D_ids(self, image_id: int) -> np.ndarray:
        """Per keypoint of a db image, the id of its 3D point or -1 (cached)."""
        if image_id not in self._point3D_ids:
            image = self.reconstruction.images[image_id]
            self._point3D_ids[image_id] = np.array(
                [p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64
            )
        return self._point3D_ids[image_id]

    def correspondences(self, qname: str, db_ids: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Query keypoint indices and 3D point ids, one entry per distinct (keypoint, point)."""
        kp_to_points: dict[int, list[int]] = defaultdict(list)
        for db_id in db_ids:
            point3D_ids = self.point3D_ids(db_id)
            if not (point3D_ids >= 0).any():
                continue
            db_name = self.reconstruction.images[db_id].name
            matches, _ = read_matches(self.matches, qname, db_name, fd=self.matches_fd)
            if len(matches) and matches[:, 1].max() >= len(point3D_ids):
                raise InputError(
                    f"Matches of ({qname}, {db_name}) in {self.matches} index keypoint "
                    f"{matches[:, 1].max()} but the model's image has {len(point3D_ids)}: "
                    "were the model and the matches made from the same features?"
                )
            for kp_idx, point_id in zip(
                matches[:, 0].tolist(), point3D_ids[matches[:, 1]].tolist(), strict=True
            ):
                if point_id >= 0 and point_id not in kp_to_points[kp_idx]:
                    kp_to_points[kp_idx].append(int(point_id))
        kp_idxs = [k for k, ids in kp_to_points.items() for _ in ids]
        point_ids = [i for ids in kp_to_points.values() for i in ids]
        return np.array(kp_idxs, dtype=np.int64), np.array(point_ids, dtype=np.int64)

    def prepare(
        self, qname: str, db_ids: list[int]
    ) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
        """The log of one try against a set of db images, without its pose yet, and the 2D
        and 3D points of its correspondences (the input of `estimate_pose`)."""
        keypoints = read_keypoints(self.features, qname).astype(np.float64) + COLMAP_SHIFT
        kp_idxs, point_ids = self.correspondences(qname, db_ids)
        if len(kp_idxs) and kp_idxs.max() >= len(keypoints):
            raise InputError(
                f"Matches of query {qname} in {self.matches} index keypoint {kp_idxs.max()} "
                f"but {self.features} has {len(keypoints)} keypoints for it."
            )
        log: dict[str, Any] = {
            "db": [self.reconstruction.images[i].name for i in db_ids],
            "keypoint_indices": kp_idxs.tolist(),
            "point3D_ids": point_ids.tolist(),
            "num_correspondences": len(kp_idxs),
            "num_inliers": 0,
            "inliers": [],
            "success": False,
        }
        points3D = np.array([self.reconstruction.points3D[i].xyz for i in point_ids])
        return log, keypoints[kp_idxs], points3D.reshape(-1, 3)


def estimate_pose(
    points2D: np.ndarray, points3D: np.ndarray, camera: pycolmap.Camera, conf: dict[str, Any]
) -> dict[str, Any] | None:
    """pycolmap's LO-RANSAC + refinement of one try, None with fewer than 4 correspondences."""
    if len(points2D) < 4:
        return None
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac.max_error = conf["ransac_thresh"]
    estimation.ransac.random_seed = conf["random_seed"]
    return pycolmap.estimate_and_refine_absolute_pose(
        points2D, points3D, camera, estimation_options=estimation
    )


def _add_pose(log: dict[str, Any], ret: dict[str, Any] | None, conf: dict[str, Any]) -> dict:
    """A try's log completed with the outcome of `estimate_pose`; `success` False if it failed."""
    if ret is not None:
        log["num_inliers"] = int(ret["num_inliers"])
        log["inliers"] = np.asarray(ret["inlier_mask"]).astype(bool).tolist()
        log["success"] = log["num_inliers"] >= conf["min_num_inliers"]
        log["cam_from_world"] = ret["cam_from_world"]
    return log


class _PoseEstimator:
    """`estimate_pose` of each try of one query (in this process or a Ray actor)."""

    def __init__(self, conf: dict[str, Any]):
        self.conf = conf

    def __call__(self, camera: pycolmap.Camera, shared: dict) -> list[dict[str, Any] | None]:
        (tries,) = shared.values()
        return [estimate_pose(p2D, p3D, camera, self.conf) for p2D, p3D in tries]


def pose_values(cam_from_world: pycolmap.Rigid3d) -> list[float]:
    """`[qw, qx, qy, qz, tx, ty, tz]` as in the results format (pycolmap stores xyzw)."""
    qx, qy, qz, qw = cam_from_world.rotation.quat
    return [float(v) for v in (qw, qx, qy, qz, *cam_from_world.translation)]


def _read_queries(queries: Path | Iterable[Path]) -> list[tuple[str, pycolmap.Camera]]:
    paths = [queries] if isinstance(queries, str | Path) else list(queries)
    out = [q for path in paths for q in parse_queries_with_intrinsics(path)]
    names = [name for name, _ in out]
    if len(set(names)) != len(names):
        raise InputError(f"Duplicate query names in {paths}")
    return out


def main(
    reference_sfm: Path | pycolmap.Reconstruction,
    queries: Path | Iterable[Path],
    retrieval: Path,
    features: Path,
    matches: Path,
    results: Path,
    *,
    conf: str | dict[str, Any] | None = None,
    basenames: bool = True,
    overwrite: bool = False,
    ray_address: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
) -> Path:
    """Localize every query of the query list(s); writes `results` and `<results>_logs.json`.

    `features` holds the keypoints of the queries; `matches` the query-db matches of the pairs
    in `retrieval`. Result names are the basenames of the query names (Aachen's submission
    format) unless `basenames=False`. Skipped when `results` exists, unless `overwrite`.
    The queries' PnP runs on `workers` threads of this process (default: one per core), or
    with `ray_address` on Ray actors; the correspondences are gathered on the driver, which
    writes the same files as one worker.
    """
    results = Path(results)
    log_path = results.with_name(results.name + "_logs.json")
    if results.exists() and log_path.exists() and not overwrite:
        logger.info("Skipping localization: %s exists.", results)
        return results
    conf = _resolve_conf(conf)
    for path in (features, matches, retrieval):
        if not Path(path).exists():
            raise MissingInputError(f"Localization input not found: {path}")
    if isinstance(reference_sfm, pycolmap.Reconstruction):
        reconstruction = reference_sfm
    else:
        if not Path(reference_sfm).exists():
            raise MissingInputError(f"SfM model not found: {reference_sfm}")
        reconstruction = pycolmap.Reconstruction(reference_sfm)
    if reconstruction.num_points3D() == 0:
        raise InputError(f"SfM model {reference_sfm} has no 3D points: triangulate it first.")
    db_name_to_id = {image.name: image_id for image_id, image in reconstruction.images.items()}
    query_list = _read_queries(queries)
    retrieved = parse_retrieval(retrieval)
    out_names = [name.split("/")[-1] if basenames else name for name, _ in query_list]
    if len(set(out_names)) != len(out_names):
        raise InputError("Query basenames are not unique; pass basenames=False.")

    jobs, tasks, lines, logs = [], [], [], {}
    for (qname, camera), out_name in zip(query_list, out_names, strict=True):
        db_names = retrieved.get(qname, [])
        unknown = [n for n in db_names if n not in db_name_to_id]
        if unknown:
            logger.warning("Retrieved images of %s not in the model: %s", qname, unknown[:3])
        db_ids = [db_name_to_id[n] for n in db_names if n in db_name_to_id]
        if not db_ids:
            logger.warning("Query %s has no retrieved db image: left out.", qname)
            logs[qname] = {"success": False, "num_inliers": 0, "db": []}
            continue
        jobs.append((qname, out_name, db_names, db_ids))
        tasks.append(distributed.Task(camera, ((qname, tuple(db_ids)),)))

    clustering = conf["covisibility_clustering"]
    localizer = QueryLocalizer(reconstruction, Path(features), Path(matches), conf)
    tries_of: dict[str, list[dict[str, Any]]] = {}  # the logs of each query's tries, poseless

    def load(key: tuple[str, tuple[int, ...]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Read on the driver: a query's correspondences, per try (per covisibility cluster)."""
        qname, db_ids = key
        groups = covisibility_clusters(db_ids, reconstruction) if clustering else [list(db_ids)]
        prepared = [localizer.prepare(qname, group) for group in groups]
        tries_of[qname] = [log for log, _, _ in prepared]
        return [(points2D, points3D) for _, points2D, points3D in prepared]

    try:
        with distributed.connect(
            ray_address, workers=workers, threads_per_worker=threads_per_worker
        ) as cluster:
            estimates = cluster.map(
                functools.partial(_PoseEstimator, conf),
                tasks,
                load,
                workers=workers,
                threads_per_worker=threads_per_worker,
                desc="localize",
                unit="query",
            )
            for (qname, out_name, db_names, db_ids), rets in zip(jobs, estimates, strict=True):
                tries = [
                    _add_pose(t, r, conf) for t, r in zip(tries_of.pop(qname), rets, strict=True)
                ]
                log = max(tries, key=lambda t: t["num_inliers"])
                if clustering:
                    log["num_clusters"] = len(tries)
                if log["success"]:
                    pose = log.pop("cam_from_world")
                else:
                    log.pop("cam_from_world", None)
                    pose = reconstruction.images[db_ids[0]].cam_from_world()
                    logger.info("Query %s not localized: pose of %s used.", qname, db_names[0])
                log["pose"] = pose_values(pose)
                logs[qname] = log
                lines.append(" ".join([out_name, *map(str, log["pose"])]) + "\n")
    finally:
        localizer.close()

    logs = {name: logs[name] for name, _ in query_list if name in logs}  # in query order
    num_ok = sum(log["success"] for log in logs.values())
    logger.info("Localized %d / %d queries.", num_ok, len(query_list))
    with atomic_output(log_path) as tmp:
        tmp.write_text(json.dumps({"conf": conf, "queries": logs}))
    write_text_atomic(results, "".join(lines))
    return results


def read_logs(results: Path) -> dict[str, Any]:
    """The per-query log written next to a results file."""
    path = Path(results).with_name(Path(results).name + "_logs.json")
    if not path.exists():
        raise MissingInputError(f"Localization log not found: {path}")
    return json.loads(path.read_text())


def _parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = cli_frame.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference_sfm", type=cli_frame.folder, required=True)
    parser.add_argument("--queries", type=cli_frame.file, nargs="+", required=True)
    parser.add_argument("--retrieval", type=cli_frame.file, required=True)
    parser.add_argument("--features", type=cli_frame.file, required=True)
    parser.add_argument("--matches", type=cli_frame.file, required=True)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--conf", default="default", choices=sorted(confs))
    parser.add_argument("--ransac_thresh", type=float)
    parser.add_argument("--full_names", action="store_true", help="do not strip query folders")
    parser.add_argument("--overwrite", action="store_true")
    return parser.parse_args(argv)


def cli(argv: list[str] | None = None) -> Path:
    args = _parse_args(argv)
    conf = dict(confs[args.conf])
    if args.ransac_thresh is not None:
        conf["ransac_thresh"] = args.ransac_thresh
    return main(
        args.reference_sfm,
        args.queries,
        args.retrieval,
        args.features,
        args.matches,
        args.results,
        conf=conf,
        basenames=not args.full_names,
        overwrite=args.overwrite,
    )


if __name__ == "__main__":
    cli_frame.run(cli)
