"""The data of the report's 3D view: points and camera frustums in a frame fitted to the cameras.

The view opens on the cameras (database and queries), not on the point cloud: a few far points
or one wildly wrong query pose would otherwise shrink the cameras to a clump in the middle. The
frame is the median camera centre and the radius that holds the cameras within a few times
their median distance from it; what lies outside (an outlier point, a query posed 100 m off) is
still drawn where it is, and the wheel zooms out to it.
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
import pycolmap

from .. import evaluation

OUTLIER_FACTOR = 4.0  # a camera farther than this x the median distance does not set the frame
MARGIN = 1.15  # the frame's radius over that of the cameras it holds


def _frustum(R: np.ndarray, t: np.ndarray, camera: pycolmap.Camera, size: float) -> np.ndarray:
    """World coordinates of a camera's centre and of its image corners at depth `size`."""
    w, h = camera.width, camera.height
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
    rays = np.concatenate([camera.cam_from_img(corners), np.ones((4, 1))], 1) * size
    centre = -R.T @ t
    return np.concatenate([centre[None], (rays - t) @ R])  # R^T (x - t) for each corner


def camera_frame(centres: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre, radius) of the view: the cameras without their far outliers; from the points
    when the cameras all stand in one place."""
    centre = np.median(centres, 0)
    distances = np.linalg.norm(centres - centre, axis=1)
    typical = np.median(distances)
    radius = distances[distances <= OUTLIER_FACTOR * typical].max() if typical > 0 else 0.0
    if radius <= 1e-9 and len(points):
        radius = float(np.median(np.linalg.norm(points - centre, axis=1)))
    return centre, MARGIN * max(float(radius), 1e-9)


def scene_data(
    model: pycolmap.Reconstruction,
    queries: dict[str, list[float]] | None = None,
    failed: Collection[str] = (),
    max_points: int = 5000,
) -> dict[str, list | int]:
    """Points (a deterministic subsample), database and query frustums (name -> qw..tz), those
    in `failed` apart, in the frame of `camera_frame` scaled to unit radius, with the database
    cameras' mean up along +y; `outside`: how many frustums lie beyond the opening view."""
    images = [im for im in model.images.values() if im.has_pose]
    if not images:
        raise ValueError("The model has no registered image to show")
    point_ids = sorted(model.points3D)[:: max(1, -(-len(model.points3D) // max_points))]
    xyz = np.array([model.points3D[i].xyz for i in point_ids]).reshape(-1, 3)
    rgb = np.array([model.points3D[i].color for i in point_ids], int).reshape(-1, 3)
    poses = [
        (im.name, im.cam_from_world().rotation.matrix(), im.cam_from_world().translation, im.camera)
        for im in images
    ]
    camera = images[0].camera
    for name, (qw, qx, qy, qz, *t) in (queries or {}).items():
        R = evaluation.quaternion_to_matrix(np.array([qw, qx, qy, qz]))
        poses.append((name, R, np.array(t), camera))
    centres = np.stack([-R.T @ t for _, R, t, _ in poses])
    trusted = np.array([name not in failed for name, *_ in poses])
    centre, radius = camera_frame(centres[trusted] if trusted.any() else centres, xyz)

    db_rotations = np.stack([R for _, R, _, _ in poses[: len(images)]])
    up = -db_rotations[:, 1].mean(0)  # image y points down
    up /= np.linalg.norm(up)
    forward = db_rotations[:, 2].mean(0)  # the mean viewing direction, made horizontal
    forward = forward - (forward @ up) * up
    if np.linalg.norm(forward) < 1e-6:  # cameras looking straight down (or all ways)
        forward = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward)
    view = np.stack([np.cross(up, forward), up, forward])  # rows: display x (right), y (up), z

    def show(p: np.ndarray) -> list[float]:
        return np.round((p - centre) @ view.T / radius, 3).ravel().tolist()

    size = 0.07 * radius
    out: dict[str, list | int] = {"points": show(xyz), "colors": rgb.ravel().tolist()}
    out.update(db=[], queries=[], failed=[])
    for k, (name, R, t, cam) in enumerate(poses):
        kind = "failed" if name in failed else "db" if k < len(images) else "queries"
        out[kind].append(show(_frustum(R, t, cam, size)))
    out["outside"] = int((np.linalg.norm(centres - centre, axis=1) > 1.6 * radius).sum())
    return out
