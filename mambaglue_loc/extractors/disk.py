"""DISK (kornia's network) with the released `depth` weights, in hloc's conventions.

hloc's `disk` conf: RGB images resized to 1600 px at most, NMS window 5, no score threshold,
padded to a multiple of 16. We keep 2,048 keypoints like our SIFT (hloc: 5,000): the matchers'
cost grows with their square. Keypoints are integer pixels, centre of the top-left at (0, 0).
"""

from __future__ import annotations

import numpy as np
import torch

from ..released import weights_path
from .aliked import rgb_tensor
from .sift import empty_features


class DISK:
    default_conf = {"max_keypoints": 2048, "nms_window_size": 5, "detection_threshold": 0.0}
    grayscale = False  # takes RGB images
    features = "disk"  # the matchers' weights for these features

    def __init__(self, conf: dict | None = None):
        import kornia.feature

        self.conf = {**self.default_conf, **(conf or {})}
        path = weights_path("disk-depth")  # first: missing weights fail before any work
        self.net = kornia.feature.DISK(desc_dim=128)
        state = torch.load(path, map_location="cpu", weights_only=True)
        self.net.load_state_dict(state["extractor"])
        self.net.eval()

    @torch.inference_mode()
    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Detect and describe on an RGB uint8 image of shape H x W x 3."""
        features = self.net(
            rgb_tensor(image, "DISK"),
            n=self.conf["max_keypoints"],
            window_size=self.conf["nms_window_size"],
            score_threshold=self.conf["detection_threshold"],
            pad_if_not_divisible=True,
        )[0]
        if len(features.keypoints) == 0:
            return empty_features(128)
        return {
            "keypoints": features.keypoints.numpy().astype(np.float32),
            "scores": features.detection_scores.numpy().astype(np.float32),
            "descriptors": features.descriptors.numpy().astype(np.float32),
        }
