"""Ground-truth correspondences of two keypoint sets, from a homography or from depth + pose.

Labels, as in the paper: a pair (i, j) is a match when each keypoint projects onto the other
within `positive_threshold` pixels and they are mutual nearest neighbours (and, in 3D, the depth
agrees); a keypoint is unmatchable (-1) when its projection is farther than
`negative_threshold` from every keypoint of the other image, falls outside it, or is occluded
there; anything in between is ignored (-2) by the loss.
"""

from __future__ import annotations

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


def _assign(
    projected0: np.ndarray,
    projected1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    valid0: np.ndarray,
    valid1: np.ndarray,
    positive_threshold: float,
    negative_threshold: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Labels from symmetric reprojection distances; `valid` marks projections that land
    visibly in the other image (invalid ones are unmatchable)."""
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
    nearest0, nearest1 = dist.argmin(1), dist.argmin(0)
    mutual = nearest1[nearest0] == np.arange(m)
    positive = mutual & (dist[np.arange(m), nearest0] < positive_threshold)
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
) -> tuple[np.ndarray, np.ndarray]:
    """Labels for keypoints of image 0 and 1 where `H` maps pixels of image 0 to image 1."""
    projected0 = warp_points(kpts0, H)
    projected1 = warp_points(kpts1, np.linalg.inv(H))
    return _assign(
        projected0,
        projected1,
        kpts0,
        kpts1,
        _inside(projected0, size1),
        _inside(projected1, size0),
        positive_threshold,
        negative_threshold,
    )


def _project_with_depth(kpts, depth_self, K_self, K_other, T_other_from_self, depth_other):
    """Project keypoints through their depth into the other camera; returns the pixels and
    whether the point is visible there (in front, inside, and not occluded)."""
    h, w = depth_self.shape
    xi = np.clip(np.round(kpts[:, 0]).astype(int), 0, w - 1)
    yi = np.clip(np.round(kpts[:, 1]).astype(int), 0, h - 1)
    z = depth_self[yi, xi].astype(np.float64)
    has_depth = np.isfinite(z) & (z > 0)
    z = np.where(has_depth, z, 1.0)
    rays = np.concatenate([kpts, np.ones_like(kpts[:, :1])], 1) @ np.linalg.inv(K_self).T
    points = rays * z[:, None]
    points_other = points @ T_other_from_self[:3, :3].T + T_other_from_self[:3, 3]
    z_other = points_other[:, 2]
    pixels = points_other @ K_other.T
    pixels = pixels[:, :2] / np.clip(pixels[:, 2:], 1e-8, None)
    ho, wo = depth_other.shape
    visible = has_depth & (z_other > 1e-3) & _inside(pixels, (wo, ho))
    xo = np.clip(np.round(pixels[:, 0]).astype(int), 0, wo - 1)
    yo = np.clip(np.round(pixels[:, 1]).astype(int), 0, ho - 1)
    observed = depth_other[yo, xo].astype(np.float64)
    consistent = np.isfinite(observed) & (np.abs(observed - z_other) < 0.05 * z_other)
    return pixels, visible & consistent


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
) -> tuple[np.ndarray, np.ndarray]:
    """Labels from per-image depth (z, metres; 0 = none) and the relative pose (4x4)."""
    projected0, valid0 = _project_with_depth(kpts0, depth0, K0, K1, T_1from0, depth1)
    projected1, valid1 = _project_with_depth(kpts1, depth1, K1, K0, np.linalg.inv(T_1from0), depth0)
    return _assign(
        projected0,
        projected1,
        kpts0,
        kpts1,
        valid0,
        valid1,
        positive_threshold,
        negative_threshold,
    )
