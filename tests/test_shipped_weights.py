"""The shipped weights: they load by name, match a fixed pair as recorded, and match it well."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mambaglue_loc.extractors import SIFT
from mambaglue_loc.models import LightGlue, MambaGlue
from mambaglue_loc.models.mambaglue import WEIGHTS_DIR
from mambaglue_loc.train.ground_truth import warp_points

RECORDED = Path(__file__).parent / "data" / "shipped_matches.npz"
H = np.array([[0.9, 0.12, 30.0], [-0.1, 0.95, 20.0], [2e-4, 1e-4, 1.0]])


def fixed_pair() -> dict:
    """A drawn picture and its warp by H, with SIFT features as the pipeline extracts them."""
    rng = np.random.default_rng(7)
    image = np.full((480, 640), 120, np.uint8)
    for _ in range(150):
        x, y, r = (int(v) for v in rng.integers(0, 640, 3))
        shade = int(rng.integers(0, 255))
        if rng.random() < 0.5:
            cv2.rectangle(image, (x, y % 480), (x + r % 60 + 5, y % 480 + r % 40 + 5), shade, -1)
        else:
            cv2.circle(image, (x, y % 480), r % 30 + 3, shade, -1)
    cv2.putText(image, "MAMBAGLUE", (60, 250), cv2.FONT_HERSHEY_SIMPLEX, 2.5, 255, 6)
    warped = cv2.warpPerspective(image, H, (640, 480))
    sift = SIFT({"max_keypoints": 512})
    data = {}
    for key, img in (("image0", image), ("image1", warped)):
        f = sift(img)
        data[key] = {k: torch.from_numpy(f[k])[None] for k in ("keypoints", "descriptors",
                                                                "scales", "oris")}  # fmt: skip
        data[key]["image_size"] = torch.tensor([[640, 480]])
    return data


def shipped_matches0(cls, data: dict) -> np.ndarray:
    """matches0 of the shipped weights of `cls` on the fixed pair, as recorded and as tested."""
    torch.set_num_threads(1)
    with torch.inference_mode():
        return cls(features="sift").eval()(data)["matches0"][0].numpy()


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
def test_shipped_weights_match_the_fixed_pair_as_recorded(cls):
    name = cls.default_conf["name"]
    if not (WEIGHTS_DIR / f"{name}_sift.pth").exists():
        pytest.fail(f"No shipped weights {WEIGHTS_DIR / f'{name}_sift.pth'}")
    data = fixed_pair()
    m0 = shipped_matches0(cls, data)
    recorded = np.load(RECORDED)[name]
    assert (m0 == recorded).mean() > 0.98  # stable (allows a rare tie across CPUs)
    valid = m0 > -1
    k0 = data["image0"]["keypoints"][0].numpy()[valid]
    k1 = data["image1"]["keypoints"][0].numpy()[m0[valid]]
    correct = np.linalg.norm(warp_points(k0, H) - k1, axis=1) < 3
    assert valid.sum() >= 50 and correct.mean() > 0.8


def record() -> None:
    """Re-record the fixture after retraining: `python -m tests.test_shipped_weights`."""
    data = fixed_pair()
    recorded = {
        cls.default_conf["name"]: shipped_matches0(cls, data) for cls in (MambaGlue, LightGlue)
    }
    np.savez_compressed(RECORDED, **recorded)


if __name__ == "__main__":
    record()
