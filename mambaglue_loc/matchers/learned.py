"""The adapter from the file layout (hloc's flat keys, descriptors D x N) to MambaGlue / LightGlue.

Inference options: `precision` ("fp32"; "bf16" autocast, on CUDA or a CPU with AMX /
AVX-512-BF16; "fp16" autocast on CUDA; "auto" = fp16 on CUDA, fp32 on CPU), `compile`
(`torch.compile`, opt-in), and always `torch.inference_mode`. Without shipped weights a preset
refuses to run unless `allow_random_weights` is set (tests, and the untrained baseline).
"""

from __future__ import annotations

import logging

import torch

from ..models.mambaglue import PRESETS
from ..precision import autocast

logger = logging.getLogger(__name__)


class LearnedMatcher(torch.nn.Module):
    default_conf = {
        "preset": "mambaglue",  # mambaglue | lightglue
        "features": "sift",  # the shipped weight set, e.g. weights/mambaglue_sift.pth
        "weights": None,  # another weights name or path; None = the shipped ones
        "allow_random_weights": False,  # the untrained model, for tests and baselines
        "precision": "fp32",  # fp32 | bf16 | fp16 | auto
        "compile": False,
        "model": {},  # model conf overrides: depth_confidence, width_confidence, ...
    }
    required_inputs = ["keypoints0", "descriptors0", "keypoints1", "descriptors1"]

    def __init__(self, conf: dict | None = None):
        super().__init__()
        unknown = set(conf or {}) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Unknown options {sorted(unknown)} for the learned matcher")
        self.conf = conf = {**self.default_conf, **(conf or {})}
        if conf["preset"] not in PRESETS:
            raise ValueError(f"Unknown preset {conf['preset']!r}; known: {sorted(PRESETS)}")
        cls = PRESETS[conf["preset"]]
        model_conf = dict(conf["model"])
        if conf["allow_random_weights"]:
            logger.warning("Matcher %s runs UNTRAINED (tests and baselines only)", conf["preset"])
            self.net = cls.untrained(conf["features"], **model_conf)
        else:
            if conf["weights"] is not None:
                model_conf["weights"] = conf["weights"]
            try:
                self.net = cls(features=conf["features"], **model_conf)
            except FileNotFoundError as error:
                raise FileNotFoundError(
                    f"The {conf['preset']} matcher has no trained weights for "
                    f"{conf['features']!r} features yet ({error}). Train them with "
                    f"`python -m mambaglue_loc.train --conf configs/train/"
                    f"{conf['preset']}_{conf['features']}.yaml`."
                ) from None
        autocast("cpu", conf["precision"])  # validates the option now, not at the first pair
        self.net.eval()
        self.descriptor_dim = self.net.conf["input_dim"]
        if self.net.conf["add_scale_ori"]:
            self.required_inputs = [*self.required_inputs, "scales0", "oris0", "scales1", "oris1"]
        self._run = torch.compile(self.net) if conf["compile"] else self.net

    @torch.inference_mode()
    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One pair in hloc's flat layout -> matches0 / matching_scores0 (N0)."""
        images = {}
        for i in "01":
            kpts = data[f"keypoints{i}"].float()
            image = {
                "keypoints": kpts[None],
                "descriptors": data[f"descriptors{i}"].float().t()[None],
            }
            if f"image_size{i}" in data:
                image["image_size"] = data[f"image_size{i}"].float().reshape(1, 2)
            for key in ("scales", "oris"):
                if f"{key}{i}" in data:
                    image[key] = data[f"{key}{i}"].float()[None]
            images[f"image{i}"] = image
        with autocast(images["image0"]["keypoints"].device, self.conf["precision"]):
            pred = self._run(images)
        return {
            "matches0": pred["matches0"][0],
            "matching_scores0": pred["matching_scores0"][0].float(),
            "stop": pred["stop"],
        }
