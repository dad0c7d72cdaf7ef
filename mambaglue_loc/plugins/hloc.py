"""MambaGlue (or the LightGlue preset) as an hloc matcher: docs/hloc_plugin.md.

hloc finds a matcher from `conf["model"]["name"]` with `dynamic_load(hloc.matchers, name)`:
it imports `hloc.matchers.<name>` and takes the one `BaseModel` subclass *defined in* that
module. So either call `register()` (which creates the module `hloc.matchers.mambaglue` in
memory), or add a file `hloc/matchers/mambaglue.py` holding a subclass::

    from mambaglue_loc.plugins.hloc import MambaGlueMatcher

    class MambaGlue(MambaGlueMatcher):
        pass

then `match_features.main({"output": "matches-mambaglue", "model": {"name": "mambaglue"}}, ...)`
on features from hloc's `sift` extractor conf.

Inputs are hloc's batched flat keys: `keypoints0` (B x N x 2), `descriptors0` (B x D x N),
`image_size0` (B x 2, (w, h)) or, without it, `image0` (an empty B x C x H x W tensor: only its
shape is read), `scales0` / `oris0` (degrees), and the same with 1. hloc's SIFT (pycolmap DoG)
stores COLMAP's scale, half of the OpenCV keypoint size our extractor stores and our weights
were trained on, so `scale_convention="colmap"` doubles it; orientations are degrees in the same
direction in both (measured, docs/hloc_plugin.md) and pass unchanged. hloc is never required:
without it a local stand-in with the same protocol is used (tests, or our own pipelines).
"""

from __future__ import annotations

import sys
import types
from copy import copy

import torch

from ..matchers.learned import LearnedMatcher
from ..precision import autocast

try:  # hloc's own base class when hloc is installed, so that dynamic_load accepts the class
    from hloc.utils.base_model import BaseModel
except ImportError:

    class BaseModel(torch.nn.Module):
        """hloc's matcher protocol without hloc: `__init__(conf)` merges `default_conf` and
        calls `_init`; `forward(data)` checks `required_inputs`, then calls `_forward`."""

        default_conf: dict = {}
        required_inputs: list[str] = []

        def __init__(self, conf: dict):
            super().__init__()
            self.conf = conf = {**self.default_conf, **conf}
            self.required_inputs = copy(self.required_inputs)
            self._init(conf)

        def forward(self, data: dict) -> dict:
            for key in self.required_inputs:
                if key not in data:
                    raise ValueError(f"Missing key {key!r} in data for {type(self).__name__}")
            return self._forward(data)

        def _init(self, conf: dict) -> None:
            raise NotImplementedError

        def _forward(self, data: dict) -> dict:
            raise NotImplementedError


# Multiplier from the extractor's `scales` to the OpenCV keypoint size the model was trained on.
SCALE_CONVENTIONS = {"colmap": 2.0, "opencv": 1.0}
MODEL_OVERRIDES = ("depth_confidence", "width_confidence", "filter_threshold")


class MambaGlueMatcher(BaseModel):
    default_conf = {
        "name": "mambaglue",  # hloc's module name; ignored here
        "matcher": None,  # one of our matcher presets, e.g. "aliked+lightglue": sets the 3 below
        "preset": "mambaglue",  # mambaglue | lightglue
        "features": "sift",  # the shipped weight set
        "weights": None,  # another weights name or path
        "allow_random_weights": False,  # the untrained model, for tests only
        "scale_convention": "colmap",  # colmap: hloc's sift features; opencv: ours
        "precision": "auto",  # auto | fp32 | bf16 | fp16 (see precision.autocast)
        "depth_confidence": None,  # None: the model's default (0.95); -1: full depth
        "width_confidence": None,  # None: the model's default (0.99); -1: no pruning
        "filter_threshold": None,  # None: the model's default (0.1)
    }
    required_inputs = [
        "image0",
        "keypoints0",
        "descriptors0",
        "image1",
        "keypoints1",
        "descriptors1",
    ]

    def _init(self, conf: dict) -> None:
        unknown = set(conf) - set(self.default_conf)
        if unknown:
            raise ValueError(f"Unknown options {sorted(unknown)} for the hloc MambaGlue matcher")
        if conf["scale_convention"] not in SCALE_CONVENTIONS:
            raise ValueError(
                f"scale_convention must be one of {sorted(SCALE_CONVENTIONS)}, "
                f"got {conf['scale_convention']!r}"
            )
        overrides = {k: conf[k] for k in MODEL_OVERRIDES if conf[k] is not None}
        keys = ("preset", "features", "weights", "allow_random_weights", "precision")
        matcher_conf = {k: conf[k] for k in keys}
        if conf["matcher"] is not None:
            matcher_conf.update(_learned_preset(conf["matcher"]))
        self.matcher = LearnedMatcher({**matcher_conf, "model": overrides})
        self.net = self.matcher.net
        if self.net.conf["add_scale_ori"]:
            # a new list: old hloc versions keep `required_inputs` as the shared class attribute
            self.required_inputs = [*self.required_inputs, "scales0", "oris0", "scales1", "oris1"]

    def _image(self, data: dict, i: str) -> dict[str, torch.Tensor]:
        """One side of the pair in the model's layout (B x N x D descriptors)."""
        kpts, desc = data[f"keypoints{i}"], data[f"descriptors{i}"]
        if kpts.ndim != 3 or kpts.shape[-1] != 2:
            raise ValueError(f"keypoints{i} must be B x N x 2, got {tuple(kpts.shape)}")
        if desc.ndim != 3 or desc.shape[0] != kpts.shape[0] or desc.shape[2] != kpts.shape[1]:
            raise ValueError(
                f"descriptors{i} must be B x D x N (hloc's layout) for keypoints{i} of shape "
                f"{tuple(kpts.shape)}, got {tuple(desc.shape)}"
            )
        b = kpts.shape[0]
        size = data.get(f"image_size{i}")
        if size is None:
            h, w = data[f"image{i}"].shape[-2:]
            size = torch.tensor([w, h], dtype=torch.float32)
        image = {
            "keypoints": kpts.float(),
            "descriptors": desc.float().transpose(1, 2),
            "image_size": size.to(kpts.device).float().reshape(-1, 2).expand(b, 2),
        }
        if self.net.conf["add_scale_ori"]:
            factor = SCALE_CONVENTIONS[self.conf["scale_convention"]]
            image["scales"] = data[f"scales{i}"].float().reshape(b, -1) * factor
            image["oris"] = data[f"oris{i}"].float().reshape(b, -1)
        return image

    @torch.inference_mode()
    def _forward(self, data: dict) -> dict[str, torch.Tensor]:
        """hloc's flat keys -> `matches0` / `matching_scores0` (B x N0, -1 = unmatched), and
        the same for image1."""
        images = {f"image{i}": self._image(data, i) for i in "01"}
        device = images["image0"]["keypoints"].device
        with autocast(device, self.conf["precision"]):
            pred = self.net(images)
        return {
            "matches0": pred["matches0"],
            "matching_scores0": pred["matching_scores0"].float(),
            "matches1": pred["matches1"],
            "matching_scores1": pred["matching_scores1"].float(),
        }


def _learned_preset(name: str) -> dict:
    """preset, features and weights of one of our learned matcher presets (configs/matchers)."""
    from ..matching import confs

    model = confs.get(name, {}).get("model", {})
    if model.get("name") != "learned":
        learned = sorted(k for k, v in confs.items() if v["model"]["name"] == "learned")
        raise ValueError(f"matcher {name!r} is none of our learned matchers: {learned}")
    return {k: model[k] for k in ("preset", "features", "weights") if k in model}


def register(name: str = "mambaglue") -> type:
    """Make `{"name": name}` loadable by hloc's `dynamic_load(hloc.matchers, name)` without
    writing into hloc: puts a module `hloc.matchers.<name>` holding one subclass in memory."""
    try:
        import hloc.matchers
    except ImportError as error:
        raise ImportError(f"register() needs hloc installed ({error})") from None
    module_name = f"{hloc.matchers.__name__}.{name}"
    module = types.ModuleType(module_name, f"MambaGlue for hloc, from {__name__}")
    cls = type("MambaGlue", (MambaGlueMatcher,), {"__module__": module_name})
    module.MambaGlue = cls
    sys.modules[module_name] = module
    setattr(hloc.matchers, name, module)
    return cls
