"""ALIKED (kornia's network) with the released `aliked-n16` weights, in hloc's conventions.

hloc's `aliked-n16` conf: RGB images resized to 1024 px at most, LightGlue's detector settings
(score threshold 0.2, NMS radius 2). We cap the keypoints at 2,048 like our SIFT (hloc's
conf takes every maximum above the threshold): the matchers' cost grows with their square.
Keypoints are sub-pixel, centre of the top-left pixel at (0, 0), as LightGlue's ALIKED.
"""

from __future__ import annotations

import numpy as np
import torch

from ..released import weights_path
from .sift import empty_features


class ALIKED:
    default_conf = {
        "model_name": "aliked-n16",  # aliked-n16 | aliked-n16rot | aliked-n32 | aliked-t16
        "max_keypoints": 2048,
        "detection_threshold": 0.2,
        "nms_radius": 2,
    }
    grayscale = False  # takes RGB images
    features = "aliked"  # the matchers' weights for these features

    def __init__(self, conf: dict | None = None):
        import kornia.feature

        self.conf = conf = {**self.default_conf, **(conf or {})}
        path = weights_path(conf["model_name"])  # first: missing weights fail before any work
        self.net = kornia.feature.ALIKED(
            model_name=conf["model_name"],
            max_num_keypoints=conf["max_keypoints"],
            detection_threshold=conf["detection_threshold"],
            nms_radius=conf["nms_radius"],
        )
        self.net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.net.eval()
        self.descriptor_dim = 64 if conf["model_name"] == "aliked-t16" else 128

    @torch.inference_mode()
    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Detect and describe on an RGB uint8 image of shape H x W x 3."""
        features = self.net(rgb_tensor(image, "ALIKED"))[0]
        if len(features.keypoints) == 0:
            return empty_features(self.descriptor_dim)
        return {
            "keypoints": features.keypoints.numpy().astype(np.float32),
            "scores": features.keypoint_scores.numpy().astype(np.float32),
            "descriptors": features.descriptors.numpy().astype(np.float32),
        }


def rgb_tensor(image: np.ndarray, extractor: str) -> torch.Tensor:
    """An RGB uint8 H x W x 3 image as the 1 x 3 x H x W float tensor in [0, 1] the learned
    extractors take."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"{extractor} needs an RGB uint8 image, got {image.dtype} {image.shape}")
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255
