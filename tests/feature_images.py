"""Tiny rendered test images for the feature, pairs and matching tests (helper B's tests)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def texture(seed: int, size: tuple[int, int] = (240, 320)) -> np.ndarray:
    """A grayscale uint8 texture with blobs, boxes and text: plenty of SIFT keypoints."""
    rng = np.random.default_rng(seed)
    h, w = size
    noise = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 4)
    image = cv2.normalize(noise, None, 40, 200, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(25):
        x, y = int(rng.integers(0, w - 20)), int(rng.integers(0, h - 20))
        bw, bh = int(rng.integers(6, 40)), int(rng.integers(6, 40))
        cv2.rectangle(image, (x, y), (x + bw, y + bh), int(rng.integers(0, 256)), -1)
    for _ in range(15):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(image, centre, int(rng.integers(3, 15)), int(rng.integers(0, 256)), -1)
    for i in range(4):
        text = "".join(rng.choice(list("ABCDEFGHKMNPRSTUVWXYZ0123456789"), 5))
        org = (int(rng.integers(0, w - 120)), int(rng.integers(20, h)))
        cv2.putText(image, text, org, cv2.FONT_HERSHEY_SIMPLEX, 0.8, 255 * (i % 2), 2)
    return image


def homography(seed: int, size: tuple[int, int] = (240, 320), strength: float = 0.08):
    """A mild random homography of an image of `size` (H, W)."""
    rng = np.random.default_rng(seed)
    h, w = size
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    moved = corners + rng.uniform(-strength, strength, (4, 2)).astype(np.float32) * [w, h]
    return cv2.getPerspectiveTransform(corners, moved.astype(np.float32))


def warp(image: np.ndarray, H: np.ndarray) -> np.ndarray:
    return cv2.warpPerspective(image, H, image.shape[::-1], borderValue=128)


def write_scene_images(root: Path, num_scenes: int = 3) -> dict[str, tuple[int, np.ndarray]]:
    """db/sceneK.png and query/sceneK.png (a warped view of it), per scene; returns
    `{query name: (scene, homography from db to query)}`."""
    (root / "db").mkdir(parents=True, exist_ok=True)
    (root / "query").mkdir(parents=True, exist_ok=True)
    truth = {}
    for k in range(num_scenes):
        image = texture(k)
        H = homography(100 + k)
        cv2.imwrite(str(root / "db" / f"scene{k}.png"), image)
        cv2.imwrite(str(root / "query" / f"scene{k}.png"), warp(image, H))
        truth[f"query/scene{k}.png"] = (k, H)
    return truth
