"""Matching lists of pairs: per-image work done once (`encode`) gives the matches of `forward`,
the cheaper assignment gives those of the full one, and the matcher's cache is bounded."""

import numpy as np
import pytest
import torch
from test_model import make_image, matched_pair, sharp_model

from mambaglue_loc.matchers.learned import LearnedMatcher
from mambaglue_loc.matching import _to_data
from mambaglue_loc.models import LightGlue, MambaGlue


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
@pytest.mark.parametrize("adaptive", [False, True])
def test_encoded_images_give_the_matches_of_forward(cls, adaptive):
    """`encode` runs the first mixer per image, `forward` per pair (both images as one batch):
    the same matches, scores and layers run, with and without the exit test and pruning."""
    conf = {"depth_confidence": 0.9, "width_confidence": 0.95} if adaptive else {}
    model = sharp_model(cls, **conf)
    torch.nn.init.normal_(model.layers[0].mixer.ffn[-1].weight, std=0.05)  # a mixer that acts
    pairs = [matched_pair(40, seed=5), {**matched_pair(40, seed=5), "image1": make_image(1, 33)}]
    with torch.inference_mode():
        for k, pair in enumerate(pairs):
            expected = model(pair)
            got = model.match_encoded(model.encode(pair["image0"]), model.encode(pair["image1"]))
            assert torch.equal(got["matches0"], expected["matches0"])
            assert torch.equal(got["matches1"], expected["matches1"])
            torch.testing.assert_close(got["matching_scores0"], expected["matching_scores0"])
            assert got["stop"] == expected["stop"]
            assert k == 1 or (expected["matches0"] > -1).sum() > 10  # the sharp model matches


@pytest.mark.parametrize("padded", [False, True])
def test_assignment_maxima_equal_the_full_assignment(padded):
    """The inference path reads only row and column maxima of the log assignment; its matches
    are those of `filter_matches` on the full assignment, with padded batches too."""
    from mambaglue_loc.models.mambaglue import filter_matches

    torch.manual_seed(0)
    head = sharp_model().log_assignment[0]
    x0, x1 = torch.randn(2, 30, 64), torch.randn(2, 25, 64)
    x1[:, :20] = x0[:, :20] + 0.1 * torch.randn(2, 20, 64)
    mask0 = mask1 = None
    if padded:
        mask0, mask1 = torch.ones(2, 30, dtype=torch.bool), torch.ones(2, 25, dtype=torch.bool)
        mask0[1, 24:], mask1[1, 18:] = False, False
    with torch.inference_mode():
        expected = filter_matches(head(x0, x1, mask0, mask1), 0.1)
        got = head.match(x0, x1, 0.1, mask0, mask1)
    valid0 = slice(None) if mask0 is None else mask0
    valid1 = slice(None) if mask1 is None else mask1
    for e, g, valid in zip(expected, got, (valid0, valid1, valid0, valid1), strict=True):
        torch.testing.assert_close(g[valid], e[valid])
    assert (expected[0][valid0] > -1).sum() > 10


def sift_like(n: int, seed: int) -> dict[str, np.ndarray]:
    """One image's features as the features file holds them (descriptors D x N)."""
    image = make_image(1, n, seed=seed, dim=128)
    feats = {k: v[0].numpy().astype(np.float32) for k, v in image.items() if k != "image_size"}
    feats["descriptors"] = np.abs(feats["descriptors"]).T.copy()
    feats["image_size"] = np.array([640, 480])
    return feats


def test_match_pairs_equals_forward_and_reuses_each_image():
    torch.manual_seed(0)
    matcher = LearnedMatcher(
        {"allow_random_weights": True, "cache_images": 2, "model": {"n_layers": 2}}
    )
    features = {"a": sift_like(50, 1), "b": sift_like(40, 2), "c": sift_like(0, 3)}
    features["b"]["descriptors"][:, :30] = features["a"]["descriptors"][:, :30]  # matchable
    pairs = [("a", "b"), ("b", "a"), ("a", "c"), ("a", "b")]
    encoded = []
    real_encode = matcher.net.encode
    matcher.net.encode = lambda image, which: encoded.append(which) or real_encode(image, which)
    results = matcher.match_pairs(pairs, features)
    for (name0, name1), got in zip(pairs, results, strict=True):
        expected = matcher(_to_data(features[name0], features[name1], "cpu"))
        assert torch.equal(got["matches0"], expected["matches0"])
        torch.testing.assert_close(got["matching_scores0"], expected["matching_scores0"])
    assert (results[0]["matches0"] > -1).sum() > 10
    assert (results[2]["matches0"] == -1).all() and results[2]["matches0"].shape == (50,)
    # a and b once each, then c pushes b out of the 2-image cache, so b is encoded again
    assert encoded == ["a", "b", "c", "b"] and len(matcher._cache) == 2
    changed = {**features, "a": {**features["a"], "keypoints": features["a"]["keypoints"] + 1}}
    matcher.match_pairs([("a", "b")], changed)
    assert encoded[-1] == "a"  # same name, other features: computed again, not reused


def test_match_pairs_names_the_image_with_bad_features():
    matcher = LearnedMatcher({"allow_random_weights": True, "model": {"n_layers": 2}})
    bad = {"a": sift_like(10, 1), "b": sift_like(10, 2)}
    del bad["b"]["scales"]
    with pytest.raises(KeyError, match="scales.*image b"):
        matcher.match_pairs([("a", "b")], bad)


def test_compile_falls_back_to_eager_without_a_compiler(monkeypatch, caplog):
    from torch._inductor import config

    monkeypatch.setattr(config.cpp, "cxx", ("/nonexistent/c++",))
    conf = {"allow_random_weights": True, "compile": True, "model": {"n_layers": 2}}
    matcher = LearnedMatcher(conf)
    assert matcher._run is matcher.net and "no C++ compiler" in caplog.text
    features = {"a": sift_like(20, 1), "b": sift_like(20, 2)}
    out = matcher(_to_data(features["a"], features["b"], "cpu"))
    assert out["matches0"].shape == (20,)


def test_kept_mixer_fold_follows_weight_changes():
    """Without autograd the mixer keeps its folded first linear; a change of the weights (as an
    optimiser step or a load makes) must be seen at the next call."""
    torch.manual_seed(0)
    mixer = sharp_model().layers[0].mixer
    torch.nn.init.normal_(mixer.ffn[-1].weight, std=0.1)  # not the identity it starts as
    x, enc = torch.randn(1, 12, 64), torch.randn(2, 1, 1, 12, 32)
    with torch.no_grad():
        before = mixer.single(x, enc)
        assert torch.equal(mixer.single(x, enc), before)
        mixer.mamba.out_y.weight.add_(0.5)
        mixer.ffn[0].weight.mul_(2)
        after = mixer.single(x, enc)
    with torch.enable_grad():
        fresh = mixer.single(x, enc)  # computed anew: grad mode never reuses the fold
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, fresh.detach())
