"""SIFT keypoints and descriptors, from OpenCV or pycolmap, in hloc's conventions.

Both return keypoints in pixels of the image they were given, centre of the top-left pixel at
(0, 0), with `scales` (the keypoint size in pixels) and `oris` (degrees), and RootSIFT or
L2-normalised descriptors as `N x 128` float32. The caller rescales to the original image.
"""

from __future__ import annotations

import cv2
import numpy as np


def root_sift(descriptors: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """RootSIFT: L1-normalise, square-root, which makes the L2 norm 1."""
    descriptors = descriptors / (np.abs(descriptors).sum(axis=1, keepdims=True) + eps)
    return np.sqrt(np.clip(descriptors, 0, None)).astype(np.float32)


def _strongest(responses: np.ndarray, max_keypoints: int) -> np.ndarray:
    """Indices of the `max_keypoints` strongest responses, ties broken by index (stable)."""
    order = np.argsort(-responses, kind="stable")
    return order[:max_keypoints] if max_keypoints > 0 else order


class SIFT:
    """OpenCV's DoG detector and SIFT descriptor."""

    default_conf = {
        "max_keypoints": 2048,
        "rootsift": True,
        "contrast_threshold": 0.01,
        "edge_threshold": 10,
        "n_octave_layers": 3,
    }
    grayscale = True  # takes grayscale images
    features = "sift"  # the matchers' weights for these features

    def __init__(self, conf: dict | None = None):
        self.conf = {**self.default_conf, **(conf or {})}
        self._sift = cv2.SIFT_create(
            nfeatures=0,
            nOctaveLayers=self.conf["n_octave_layers"],
            contrastThreshold=self.conf["contrast_threshold"],
            edgeThreshold=self.conf["edge_threshold"],
        )

    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Detect and describe on a grayscale uint8 image of shape H x W."""
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(f"SIFT needs a grayscale uint8 image, got {image.dtype} {image.shape}")
        keypoints, descriptors = self._sift.detectAndCompute(image, None)
        if not keypoints:
            return empty_features(128)
        responses = np.array([k.response for k in keypoints], dtype=np.float32)
        keep = _strongest(responses, self.conf["max_keypoints"])
        keypoints = [keypoints[i] for i in keep]
        descriptors = descriptors[keep].astype(np.float32)
        if self.conf["rootsift"]:
            descriptors = root_sift(descriptors)
        else:
            descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True) + 1e-6
        return {
            "keypoints": np.array([k.pt for k in keypoints], dtype=np.float32),
            "scales": np.array([k.size for k in keypoints], dtype=np.float32),
            "oris": np.array([k.angle for k in keypoints], dtype=np.float32),
            "scores": responses[keep],
            "descriptors": descriptors,
        }


class SIFTColmap:
    """COLMAP's SIFT through pycolmap's `FeatureExtractor` (pycolmap >= 3.12 API), on the CPU."""

    default_conf = {"max_keypoints": 2048, "rootsift": True}
    grayscale = True
    features = "sift"  # the matchers' weights for these features

    def __init__(self, conf: dict | None = None):
        import pycolmap

        self.conf = {**self.default_conf, **(conf or {})}
        options = pycolmap.FeatureExtractionOptions()
        options.num_threads = 1
        if self.conf["max_keypoints"] > 0:
            options.sift.max_num_features = self.conf["max_keypoints"]
        options.sift.normalization = (
            pycolmap.Normalization.L1_ROOT if self.conf["rootsift"] else pycolmap.Normalization.L2
        )
        self._sift = pycolmap.FeatureExtractor.create(options, device=pycolmap.Device.cpu)

    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        if image.ndim != 2 or image.dtype != np.uint8:
            raise ValueError(f"SIFT needs a grayscale uint8 image, got {image.dtype} {image.shape}")
        keypoints, descriptors = self._sift.extract_from_uint8_array(np.ascontiguousarray(image))
        if len(keypoints) == 0:
            return empty_features(128)
        # COLMAP keypoints: corner convention, affine shape from which scale and angle follow.
        xy = np.array([(k.x, k.y) for k in keypoints], dtype=np.float32)
        scales = np.array([k.compute_scale() for k in keypoints], dtype=np.float32)
        oris = np.rad2deg([k.compute_orientation() for k in keypoints]).astype(np.float32)
        # uint8 descriptors (RootSIFT or L2, scaled by 512): back to unit L2 norm as floats.
        descriptors = np.asarray(descriptors.data, dtype=np.float32)
        descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True) + 1e-6
        # A point may have several orientations, so COLMAP can return more than asked for.
        keep = _strongest(scales, self.conf["max_keypoints"])
        return {
            "keypoints": xy[keep] - 0.5,
            "scales": scales[keep],
            "oris": oris[keep],
            "scores": scales[keep],
            "descriptors": descriptors[keep],
        }


def empty_features(dim: int) -> dict[str, np.ndarray]:
    """The result for an image with no keypoints: valid, empty arrays."""
    return {
        "keypoints": np.zeros((0, 2), np.float32),
        "scales": np.zeros((0,), np.float32),
        "oris": np.zeros((0,), np.float32),
        "scores": np.zeros((0,), np.float32),
        "descriptors": np.zeros((0, dim), np.float32),
    }
