"""The hloc plugin on a real SIFT pair (random weights), alone and through hloc's loading path."""

import importlib
import sys

import numpy as np
import pytest
import torch
from feature_images import homography, texture, warp

import mambaglue_loc.plugins
from mambaglue_loc.extractors import SIFT
from mambaglue_loc.models.mambaglue import WEIGHTS_DIR
from mambaglue_loc.plugins.hloc import MambaGlueMatcher

SIZE = (240, 320)  # (h, w)
RANDOM = {"allow_random_weights": True}


@pytest.fixture(scope="module")
def pair():
    """hloc's batched flat keys (B = 1) of a real image and its warp, 150 keypoints each."""
    image = texture(0, SIZE)
    views = [image, warp(image, homography(1, SIZE))]
    features = [SIFT({"max_keypoints": 150})(v) for v in views]
    assert all(len(f["keypoints"]) == 150 for f in features)
    data = {}
    for i, f in zip("01", features, strict=True):
        data[f"keypoints{i}"] = torch.from_numpy(f["keypoints"])[None]
        data[f"descriptors{i}"] = torch.from_numpy(f["descriptors"]).t()[None]  # B x D x N
        data[f"scales{i}"] = torch.from_numpy(f["scales"])[None]
        data[f"oris{i}"] = torch.from_numpy(f["oris"])[None]
        data[f"scores{i}"] = torch.from_numpy(f["scores"])[None]
        data[f"image_size{i}"] = torch.tensor([[SIZE[1], SIZE[0]]], dtype=torch.float32)
        data[f"image{i}"] = torch.empty((1, 1, *SIZE))
    return data


def check_matches(pred: dict, n0: int, n1: int, b: int = 1) -> None:
    m0, s0, m1 = pred["matches0"], pred["matching_scores0"], pred["matches1"]
    assert m0.shape == (b, n0) and s0.shape == (b, n0) and m1.shape == (b, n1)
    assert m0.dtype == torch.long and s0.dtype == torch.float32
    assert ((m0 >= -1) & (m0 < n1)).all()
    assert (s0[m0 == -1] == 0).all()
    for k in range(b):  # mutual: i -> j implies j -> i
        i = torch.nonzero(m0[k] > -1).squeeze(1)
        assert (m1[k, m0[k, i]] == i).all()


def test_shapes_and_minus_one_for_no_match(pair):
    matcher = MambaGlueMatcher({**RANDOM, "filter_threshold": 0.0}).eval()
    pred = matcher(pair)
    check_matches(pred, 150, 150)
    strict = MambaGlueMatcher({**RANDOM, "filter_threshold": 1.0}).eval()(pair)
    assert (strict["matches0"] == -1).all() and (strict["matching_scores0"] == 0).all()


def test_batch_with_empty_image_tensor_for_the_size(pair):
    """B = 2 without image_size: the size comes from image0's shape (B x C x H x W)."""
    matcher = MambaGlueMatcher({**RANDOM, "filter_threshold": 0.0}).eval()
    reference = matcher(pair)
    batch = {k: torch.cat([v, v]) for k, v in pair.items() if not k.startswith("image_size")}
    assert batch["image0"].shape == (2, 1, *SIZE) and batch["image0"].numel() == 2 * 240 * 320
    pred = matcher(batch)
    check_matches(pred, 150, 150, b=2)
    for k in range(2):
        assert torch.equal(pred["matches0"][k], reference["matches0"][0])
        torch.testing.assert_close(pred["matching_scores0"][k], reference["matching_scores0"][0])


def test_colmap_scales_are_doubled(pair):
    """hloc's SIFT stores COLMAP scales (half the OpenCV size the model was trained on)."""
    colmap = MambaGlueMatcher({**RANDOM, "filter_threshold": 0.0}).eval()
    opencv = MambaGlueMatcher({**RANDOM, "filter_threshold": 0.0, "scale_convention": "opencv"})
    opencv.net.load_state_dict(colmap.net.state_dict())  # the same random weights
    halved = {**pair, "scales0": pair["scales0"] / 2, "scales1": pair["scales1"] / 2}
    assert torch.equal(colmap(halved)["matches0"], opencv.eval()(pair)["matches0"])


def test_lightglue_preset_and_full_depth(pair):
    matcher = MambaGlueMatcher({**RANDOM, "preset": "lightglue", "depth_confidence": -1})
    assert matcher.net.conf["mixer"] == "attention" and matcher.net.conf["depth_confidence"] == -1
    check_matches(matcher.eval()(pair), 150, 150)


def test_zero_keypoints_on_one_side(pair):
    empty = {**pair, "keypoints1": torch.zeros(1, 0, 2), "descriptors1": torch.zeros(1, 128, 0)}
    empty.update({"scales1": torch.zeros(1, 0), "oris1": torch.zeros(1, 0)})
    pred = MambaGlueMatcher(RANDOM).eval()(empty)
    assert pred["matches0"].shape == (1, 150) and (pred["matches0"] == -1).all()
    assert pred["matches1"].shape == (1, 0)


def test_bad_inputs_are_named(pair):
    matcher = MambaGlueMatcher(RANDOM).eval()
    with pytest.raises(ValueError, match="descriptors0 must be B x D x N"):
        matcher({**pair, "descriptors0": pair["descriptors0"].transpose(1, 2)})
    missing = {k: v for k, v in pair.items() if k != "oris1"}
    with pytest.raises((ValueError, AssertionError), match="oris1"):
        matcher(missing)
    with pytest.raises(ValueError, match="sinkhorn"):
        MambaGlueMatcher({**RANDOM, "sinkhorn_iterations": 5})
    with pytest.raises(ValueError, match="scale_convention"):
        MambaGlueMatcher({**RANDOM, "scale_convention": "vlfeat"})


def test_weights_refused_or_loaded():
    for preset in ("mambaglue", "lightglue"):
        if (WEIGHTS_DIR / f"{preset}_sift.pth").exists():
            assert MambaGlueMatcher({"preset": preset}).net.preset_name == preset
        else:
            with pytest.raises(FileNotFoundError, match="no trained weights"):
                MambaGlueMatcher({"preset": preset})


# --------------------------------------------------------------------------------------------
# Through hloc's own loading path, with a stand-in `hloc` package (hloc is not a dependency).
# --------------------------------------------------------------------------------------------
FAKE_BASE_MODEL = '''
import inspect
from abc import ABCMeta, abstractmethod
from copy import copy

from torch import nn


class BaseModel(nn.Module, metaclass=ABCMeta):
    default_conf = {}
    required_inputs = []

    def __init__(self, conf):
        super().__init__()
        self.conf = conf = {**self.default_conf, **conf}
        self.required_inputs = copy(self.required_inputs)
        self._init(conf)

    def forward(self, data):
        for key in self.required_inputs:
            assert key in data, f"Missing key {key} in data"
        return self._forward(data)

    @abstractmethod
    def _init(self, conf): ...

    @abstractmethod
    def _forward(self, data): ...


def dynamic_load(root, model):
    """As hloc: the one BaseModel subclass defined in module root.<model>."""
    module_path = f"{root.__name__}.{model}"
    module = __import__(module_path, fromlist=[""])
    classes = inspect.getmembers(module, inspect.isclass)
    classes = [c for c in classes if c[1].__module__ == module_path]
    classes = [c for c in classes if issubclass(c[1], BaseModel)]
    assert len(classes) == 1, classes
    return classes[0][1]
'''
DOCUMENTED_MODULE = """from mambaglue_loc.plugins.hloc import MambaGlueMatcher


class MambaGlue(MambaGlueMatcher):
    pass
"""


@pytest.fixture
def fake_hloc(tmp_path, monkeypatch):
    """A minimal `hloc` package on sys.path, and the plugin re-imported against it."""
    root = tmp_path / "hloc"
    for package in (root, root / "utils", root / "matchers"):
        package.mkdir(exist_ok=True)
        (package / "__init__.py").write_text("")
    (root / "utils" / "base_model.py").write_text(FAKE_BASE_MODEL)
    (root / "matchers" / "mambaglue_file.py").write_text(DOCUMENTED_MODULE)
    original = sys.modules["mambaglue_loc.plugins.hloc"]
    monkeypatch.syspath_prepend(str(tmp_path))
    del sys.modules["mambaglue_loc.plugins.hloc"]
    try:
        plugin = importlib.import_module("mambaglue_loc.plugins.hloc")
        yield plugin
    finally:
        sys.modules["mambaglue_loc.plugins.hloc"] = original
        mambaglue_loc.plugins.hloc = original
        for name in [n for n in sys.modules if n == "hloc" or n.startswith("hloc.")]:
            del sys.modules[name]


def test_hloc_dynamic_load_finds_the_matcher(fake_hloc, pair):
    import hloc.matchers
    from hloc.utils.base_model import BaseModel, dynamic_load

    assert issubclass(fake_hloc.MambaGlueMatcher, BaseModel)
    fake_hloc.register()
    for name in ("mambaglue", "mambaglue_file"):  # register() and the documented file
        Model = dynamic_load(hloc.matchers, name)
        assert issubclass(Model, fake_hloc.MambaGlueMatcher)
        # as hloc's match_features: the whole `model` conf, name included
        model = Model({"name": name, **RANDOM, "filter_threshold": 0.0}).eval()
        data = {k: v for k, v in pair.items() if not k.startswith("image_size")}
        check_matches(model(data), 150, 150)
        with pytest.raises(AssertionError, match="scales0"):
            model({k: v for k, v in data.items() if k != "scales0"})
    assert np.all(np.asarray(BaseModel.required_inputs) == [])  # the class list is untouched
