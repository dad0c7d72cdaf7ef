"""The adapter from the file layout (hloc's flat keys, descriptors D x N) to MambaGlue / LightGlue.

`forward` matches one pair; `match_pairs` matches a list of pairs given per-image features and
computes what depends on one image alone (its tokens, positional encoding and first mixer) once
per image, kept in a small cache by image name: in hloc's flows an image is in many pairs.

Inference options: `precision` ("auto": fp32 but for attention's dot products in bf16 on a CPU
with AVX-512-BF16, in int8 on one with AVX-512-VNNI and no BF16; "fp32"; "bf16" autocast, on
CUDA or a CPU with AMX / AVX-512-BF16; "fp16" autocast on CUDA), `compile`
(`torch.compile` of `forward`, opt-in, see docs/latency.md: eager with a log line where no C++
compiler is found), and always `torch.inference_mode`. Without shipped weights a preset refuses
to run unless `allow_random_weights` is set (tests, and the untrained baseline).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import threading
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from ..errors import MissingInputError
from ..models import mambaglue
from ..models.mambaglue import PRESETS
from ..precision import autocast
from ..presets import CONFIG_DIR

logger = logging.getLogger(__name__)

TRAIN_CONFS = CONFIG_DIR / "train"
IMAGE_KEYS = ("keypoints", "descriptors", "image_size", "scales", "oris")  # what the model reads


def require_weights(preset: str, features: str) -> None:
    """Fail, before any work, where the weights of `preset` for `features` are not shipped
    (mambaglue_loc/weights/<preset>_<features>.pth), naming the training conf that makes them."""
    if (mambaglue.WEIGHTS_DIR / f"{preset}_{features}.pth").exists():
        return
    recipes = sorted(TRAIN_CONFS.glob(f"{preset}_{features}*.yaml"))
    how = (
        f"train them with `python -m mambaglue_loc.train --conf configs/train/{recipes[0].name}`"
        if recipes
        else "no training conf here makes them"
    )
    raise MissingInputError(
        f"The {preset} matcher has no trained weights for {features} features yet "
        f"({mambaglue.WEIGHTS_DIR / f'{preset}_{features}.pth'} is absent): {how}"
    )


class LearnedMatcher(torch.nn.Module):
    thread_safe = True  # several threads may call it at once: the cache is locked
    default_conf = {
        "preset": "mambaglue",  # mambaglue | lightglue
        "features": "sift",  # the shipped weight set, e.g. weights/mambaglue_sift.pth
        "weights": None,  # another weights name or path; None = the shipped ones
        "allow_random_weights": False,  # the untrained model, for tests and baselines
        "precision": "auto",  # auto | fp32 | bf16 | fp16 (see precision.autocast)
        "compile": False,
        "cache_images": 64,  # images whose per-image work `match_pairs` keeps (LRU, ~1.5 MB each)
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
            else:
                require_weights(conf["preset"], conf["features"])
            self.net = cls(features=conf["features"], **model_conf)
        autocast("cpu", conf["precision"])  # validates the option now, not at the first pair
        self.net.eval()
        self.descriptor_dim = self.net.conf["input_dim"]
        if self.net.conf["add_scale_ori"]:
            self.required_inputs = [*self.required_inputs, "scales0", "oris0", "scales1", "oris1"]
        self._run = compiled(self.net) if conf["compile"] else self.net
        self._cache: collections.OrderedDict[tuple[int, str], tuple[bytes, dict]] = (
            collections.OrderedDict()
        )
        self._cache_lock = threading.Lock()

    @torch.inference_mode()
    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One pair in hloc's flat layout -> matches0 / matching_scores0 (N0)."""
        images = {f"image{i}": self._image(data, i) for i in "01"}
        with autocast(images["image0"]["keypoints"].device, self.conf["precision"]):
            pred = self._run(images)
        return self._result(pred)

    @torch.inference_mode()
    def match_pairs(
        self,
        pairs: Sequence[tuple[str, str]],
        features: Mapping[str, Mapping[str, np.ndarray | torch.Tensor]],
        features_ref: Mapping[str, Mapping[str, np.ndarray | torch.Tensor]] | None = None,
    ) -> list[dict[str, torch.Tensor]]:
        """`forward` on each pair (name0, name1), image 0 from `features`, image 1 from
        `features_ref` (default: `features`), each a mapping from image name to that image's
        features without the 0/1 suffix (`keypoints` N x 2, `descriptors` D x N, `image_size`,
        `scales`, `oris`: what `io.read_features` returns, numpy or torch).

        The work that depends on one image alone (`MambaGlue.encode`) is done once per image
        and kept for `cache_images` images (least recently used first out), keyed by name and
        checked against a digest of the features, so a reused name with other features is
        recomputed. Matches are those of `forward` up to float rounding (the first mixer runs
        per image instead of per pair).
        """
        results = []
        ref = features if features_ref is None else features_ref
        for name0, name1 in pairs:
            encoded = [
                self._encoded(name, source[name], side if source is not features else 0)
                for name, source, side in ((name0, features, 0), (name1, ref, 1))
            ]
            with autocast(encoded[0]["states"].device, self.conf["precision"]):
                pred = self.net.match_encoded(*encoded)
            results.append(self._result(pred))
        return results

    def _encoded(self, name: str, feats: Mapping, side: int) -> dict:
        """`MambaGlue.encode` of one image, from the cache when its features are unchanged."""
        needed = [k.rstrip("0") for k in self.required_inputs if k.endswith("0")]
        absent = [k for k in needed if k not in feats]
        if absent:
            raise KeyError(f"Matcher needs {absent}, absent from the features of image {name}")
        present = [k for k in IMAGE_KEYS if k in feats]
        digest = hashlib.blake2b(digest_size=16)
        for k in present:
            digest.update(np.ascontiguousarray(_numpy(feats[k])))
        key, digest = (side, name), digest.digest()
        cache = self._cache
        with self._cache_lock:  # held while encoding too: threads never encode an image twice
            if key in cache and cache[key][0] == digest:
                cache.move_to_end(key)
                return cache[key][1]
            image = self._image({k: torch.as_tensor(feats[k]) for k in present}, "")
            with autocast(self.device, self.conf["precision"]):
                encoded = self.net.encode(image, name)
            cache[key] = (digest, encoded)
            cache.move_to_end(key)
            while len(cache) > self.conf["cache_images"]:
                cache.popitem(last=False)
        return encoded

    def _image(self, data: Mapping[str, torch.Tensor], suffix: str) -> dict[str, torch.Tensor]:
        """The model's input for one image (a batch of one) from hloc's flat keys + `suffix`."""
        device = self.device
        kpts = data[f"keypoints{suffix}"].to(device).float()
        image = {
            "keypoints": kpts[None],
            "descriptors": data[f"descriptors{suffix}"].to(device).float().t()[None],
        }
        if f"image_size{suffix}" in data:
            image["image_size"] = data[f"image_size{suffix}"].to(device).float().reshape(1, 2)
        for key in ("scales", "oris"):
            if f"{key}{suffix}" in data:
                image[key] = data[f"{key}{suffix}"].to(device).float()[None]
        return image

    @property
    def device(self) -> torch.device:
        return self.net.tie_break.device

    @staticmethod
    def _result(pred: dict) -> dict[str, torch.Tensor]:
        return {
            "matches0": pred["matches0"][0],
            "matching_scores0": pred["matching_scores0"][0].float(),
            "stop": pred["stop"],
        }


def compiled(net: torch.nn.Module) -> torch.nn.Module:
    """`torch.compile(net)` where inductor finds the C++ compiler it builds CPU kernels with;
    else `net` itself, with a log line, rather than a failure at the first pair."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        get_cpp_compiler()
    except Exception as error:  # inductor raises its own InvalidCxxCompiler, or ImportError
        logger.warning("compile: no C++ compiler for torch.compile (%s); running eager", error)
        return net
    return torch.compile(net, dynamic=True)


def _numpy(value) -> np.ndarray:
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
