"""Ground-truth correspondences of two keypoint sets, from a homography or from depth + pose.

Labels, as in the paper: a pair (i, j) is a match when each keypoint projects onto the other
within `positive_threshold` pixels and they are mutual nearest neighbours (and, in 3D, the depth
agrees); a keypoint is unmatchable (-1) when its projection is farther than
`negative_threshold` from every keypoint of the other image, falls outside it, or is occluded
there; anything in between is ignored (-2) by the loss.

SIFT describes a patch in the frame of its detected orientation, and may detect several
orientations at one spot. A geometric match whose orientations disagree (the orientation of one
keypoint, carried into the other image, is more than `max_orientation_error` degrees from the
other's) pairs two descriptors of differently rotated patches: nothing in the descriptors supports
it, and 16% of the labelled matches of our homography pairs were such pairs. With
`max_orientation_error` set, those pairs are ignored, and among co-located keypoints the
consistent one is the match.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..geometry import warp_points

UNMATCHABLE, IGNORE = -1, -2


def _inside(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    return (
        (points[:, 0] >= -0.5)
        & (points[:, 1] >= -0.5)
        & (points[:, 0] < w - 0.5)
        & (points[:, 1] < h - 0.5)
    )


def angle_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute difference of angles in degrees, in [0, 180]."""
    return np.abs((a - b + 180) % 360 - 180)


def carried_orientations(
    kpts: np.ndarray,
    oris: np.ndarray,
    project: Callable[[np.ndarray], np.ndarray],
    step: float = 2.0,
) -> np.ndarray:
    """Orientations (degrees) of `kpts` seen in the other image: the direction between the
    projections of each keypoint and of a point `step` pixels along its orientation."""
    theta = np.deg2rad(oris)
    tips = kpts + step * np.stack([np.cos(theta), np.sin(theta)], 1)
    delta = project(tips) - project(kpts)
    return np.rad2deg(np.arctan2(delta[:, 1], delta[:, 0]))


def _orientation_error(kpts0, oris0, project0, kpts1, oris1, project1) -> np.ndarray:
    """M x N: the larger disagreement, over both directions, between a keypoint's orientation
    carried into the other image (`project0` maps image 0 pixels into image 1, `project1` back)
    and the orientation detected there."""
    if oris0 is None or oris1 is None:
        raise ValueError("max_orientation_error needs the orientations oris0 and oris1")
    return np.maximum(
        angle_difference(carried_orientations(kpts0, oris0, project0)[:, None], oris1[None]),
        angle_difference(oris0[:, None], carried_orientations(kpts1, oris1, project1)[None]),
    )


def _assign(
    projected0: np.ndarray,
    projected1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    valid0: np.ndarray,
    valid1: np.ndarray,
    positive_threshold: float,
    negative_threshold: float,
    orientation_error: np.ndarray | None = None,
    max_orientation_error: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels from symmetric reprojection distances; `valid` marks projections that land
    visibly in the other image (invalid ones are unmatchable). An M x N `orientation_error`
    (degrees) breaks ties between co-located keypoints (it adds under a pixel) and vetoes
    matches above `max_orientation_error`, which are then ignored."""
    m, n = len(kpts0), len(kpts1)
    matches0 = np.full(m, IGNORE, np.int64)
    matches1 = np.full(n, IGNORE, np.int64)
    if m == 0 or n == 0:
        matches0[:] = UNMATCHABLE
        matches1[:] = UNMATCHABLE
        return matches0, matches1
    dist0 = np.linalg.norm(projected0[:, None] - kpts1[None], axis=-1)
    dist1 = np.linalg.norm(kpts0[:, None] - projected1[None], axis=-1)
    dist = np.maximum(dist0, dist1)
    dist[~valid0] = np.inf
    dist[:, ~valid1] = np.inf
    cost = dist if orientation_error is None else dist + orientation_error / 181.0
    nearest0, nearest1 = cost.argmin(1), cost.argmin(0)
    mutual = nearest1[nearest0] == np.arange(m)
    positive = mutual & (dist[np.arange(m), nearest0] < positive_threshold)
    if orientation_error is not None:
        positive &= orientation_error[np.arange(m), nearest0] <= max_orientation_error
    matches0[positive] = nearest0[positive]
    matches1[nearest0[positive]] = np.arange(m)[positive]
    matches0[(~positive) & (dist.min(1) > negative_threshold)] = UNMATCHABLE
    matches1[(matches1 == IGNORE) & (dist.min(0) > negative_threshold)] = UNMATCHABLE
    return matches0, matches1


def matches_from_homography(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    H: np.ndarray,
    size0: tuple[int, int],
    size1: tuple[int, int],
    positive_threshold: float = 3.0,
    negative_threshold: float = 5.0,
    oris0: np.ndarray | None = None,
    oris1: np.ndarray | None = None,
    max_orientation_error: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels for keypoints of image 0 and 1 where `H` maps pixels of image 0 to image 1;
    with orientations (degrees) and `max_orientation_error`, orientation-inconsistent matches
    are ignored."""
    H_inv = np.linalg.inv(H)
    projected0, projected1 = warp_points(kpts0, H), warp_points(kpts1, H_inv)
    orientation_error = None
    if max_orientation_error is not None:
        orientation_error = _orientation_error(
            kpts0, oris0, lambda p: warp_points(p, H), kpts1, oris1, lambda p: warp_points(p, H_inv)
        )
    return _assign(
        projected0,
        projected1,
        kpts0,
        kpts1,
        _inside(projected0, size1),
        _inside(projected1, size0),
        positive_threshold,
        negative_threshold,
        orientation_error,
        max_orientation_error,
    )


def _depth_at(kpts: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Depth (z) under each keypoint; NaN where there is none."""
    h, w = depth.shape
    xi = np.clip(np.round(kpts[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(kpts[:, 1]).astype(int), 0, h - 1)
    z = depth[yi, xi].astype(np.float64)
    return np.where(np.isfinite(z) & (z > 0), z, np.nan)


def _reproject(pixels, z, K_self, K_other, T_other_from_self):
    """Pixels at depth z in one camera, seen from the other: pixels and their depth there."""
    rays = np.concatenate([pixels, np.ones_like(pixels[:, :1])], 1) @ np.linalg.inv(K_self).T
    points = (rays * z[:, None]) @ T_other_from_self[:3, :3].T + T_other_from_self[:3, 3]
    projected = points @ K_other.T
    return projected[:, :2] / np.clip(projected[:, 2:], 1e-8, None), points[:, 2]


def _project_with_depth(kpts, depth_self, K_self, K_other, T_other_from_self, depth_other):
    """Project keypoints through their depth into the other camera; returns the pixels, whether
    the point is visible there (in front, inside, and not occluded), and the projection of
    any points at the keypoints' depths (for carrying orientations)."""
    z = _depth_at(kpts, depth_self)
    has_depth = np.isfinite(z)
    z = np.where(has_depth, z, 1.0)
    pixels, z_other = _reproject(kpts, z, K_self, K_other, T_other_from_self)
    ho, wo = depth_other.shape
    visible = has_depth & (z_other > 1e-3) & _inside(pixels, (wo, ho))
    xo = np.clip(np.round(pixels[:, 0]).astype(int), 0, wo - 1)
    yo = np.clip(np.round(pixels[:, 1]).astype(int), 0, ho - 1)
    observed = depth_other[yo, xo].astype(np.float64)
    consistent = np.isfinite(observed) & (np.abs(observed - z_other) < 0.05 * z_other)

    def project(points: np.ndarray) -> np.ndarray:
        return _reproject(points, z, K_self, K_other, T_other_from_self)[0]

    return pixels, visible & consistent, project


def matches_from_depth(
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    depth0: np.ndarray,
    depth1: np.ndarray,
    K0: np.ndarray,
    K1: np.ndarray,
    T_1from0: np.ndarray,
    positive_threshold: float = 3.0,
    negative_threshold: float = 5.0,
    oris0: np.ndarray | None = None,
    oris1: np.ndarray | None = None,
    max_orientation_error: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels from per-image depth (z, metres; 0 = none) and the relative pose (4x4); with
    orientations (degrees) and `max_orientation_error`, orientation-inconsistent matches are
    ignored (orientations are carried at the keypoint's depth)."""
    projected0, valid0, project0 = _project_with_depth(kpts0, depth0, K0, K1, T_1from0, depth1)
    projected1, valid1, project1 = _project_with_depth(
        kpts1, depth1, K1, K0, np.linalg.inv(T_1from0), depth0
    )
    orientation_error = None
    if max_orientation_error is not None:
        orientation_error = _orientation_error(kpts0, oris0, project0, kpts1, oris1, project1)
    return _assign(
        projected0,
        projected1,
        kpts0,
        kpts1,
        valid0,
        valid1,
        positive_threshold,
        negative_threshold,
        orientation_error,
        max_orientation_error,
    )
