"""MambaGlue / LightGlue preset: architecture, scan, order invariance, adaptivity, bad input."""

from pathlib import Path

import pytest
import torch

from mambaglue_loc.models import LightGlue, MambaGlue
from mambaglue_loc.models.mambaglue import (
    LearnableFourierPositionalEncoding,
    descriptor_pooling,
    hilbert_index,
)
from mambaglue_loc.models.scan import linear_recurrence, selective_scan, selective_scan_reference
from mambaglue_loc.train.trainer import export_weights

SMALL = {"descriptor_dim": 64, "n_layers": 3, "num_heads": 2, "input_dim": 32}


def make_image(b: int, m: int, seed: int = 0, dim: int = 32) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "keypoints": torch.rand(b, m, 2, generator=g) * torch.tensor([640.0, 480.0]),
        "descriptors": torch.nn.functional.normalize(torch.randn(b, m, dim, generator=g), dim=-1),
        "image_size": torch.tensor([[640, 480]] * b),
        "scales": torch.rand(b, m, generator=g) * 10 + 1,
        "oris": torch.rand(b, m, generator=g) * 360 - 180,
    }


def matched_pair(m: int = 40, seed: int = 0) -> dict:
    """Image 1 is image 0 shifted: a model that has learned anything could match it; here it
    gives inputs whose outputs we compare across permutations."""
    image0 = make_image(1, m, seed)
    image1 = {k: v.clone() for k, v in image0.items()}
    image1["keypoints"] = image1["keypoints"] + 3.0
    return {"image0": image0, "image1": image1}


def sharp_model(cls=MambaGlue, **conf) -> MambaGlue:
    """A random model whose similarity is sharp enough to produce matches."""
    torch.manual_seed(0)
    model = cls(**{**SMALL, "depth_confidence": -1, "width_confidence": -1, **conf}).eval()
    with torch.no_grad():
        for head in model.log_assignment:
            head.final_proj.weight.mul_(20)
            head.matchability.bias.fill_(5)
    return model


@pytest.mark.parametrize("length", [1, 2, 3, 17, 64, 100])
def test_scan_equals_sequential_reference(length):
    g = torch.Generator().manual_seed(length)
    b, d, n = 2, 6, 4
    u = torch.randn(b, length, d, generator=g)
    delta = torch.nn.functional.softplus(torch.randn(b, length, d, generator=g))
    A = -torch.rand(d, n, generator=g) * 3
    B, C = torch.randn(b, length, n, generator=g), torch.randn(b, length, n, generator=g)
    D = torch.randn(d, generator=g)
    fast = selective_scan(u, delta, A, B, C, D).double()
    assert torch.allclose(fast, selective_scan_reference(u, delta, A, B, C, D), atol=1e-4)


def test_linear_recurrence_gradients_match_loop():
    a = torch.rand(1, 9, 3, requires_grad=True)
    b = torch.randn(1, 9, 3, requires_grad=True)
    linear_recurrence(a, b).sum().backward()
    grad_a, grad_b = a.grad.clone(), b.grad.clone()
    a.grad, b.grad = None, None
    h, total = torch.zeros(1, 3), 0
    for t in range(9):
        h = a[:, t] * h + b[:, t]
        total = total + h.sum()
    total.backward()
    assert torch.allclose(grad_a, a.grad, atol=1e-5) and torch.allclose(grad_b, b.grad, atol=1e-5)


def test_hilbert_index_is_a_bijection_of_neighbours():
    side = 8
    y, x = torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij")
    d = hilbert_index(x.flatten(), y.flatten(), order=3)
    assert sorted(d.tolist()) == list(range(side * side))
    order = d.argsort()
    steps = (x.flatten()[order].diff().abs() + y.flatten()[order].diff().abs()).tolist()
    assert all(s == 1 for s in steps)  # consecutive curve cells are grid neighbours


def test_architecture_of_the_two_presets():
    mamba, light = MambaGlue(**SMALL), LightGlue(**SMALL)
    assert mamba.layers[0].mixer.mamba is not None and light.layers[0].mixer.mamba is None
    assert mamba.layers[0].mixer.ffn[0].in_features == 4 * 64  # [x | s | y | z]
    assert light.layers[0].mixer.ffn[0].in_features == 2 * 64  # [x | s]
    deep = [m for m in mamba.confidence[0].net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in deep] == [(64, 32), (32, 16), (16, 1)]
    assert isinstance(light.confidence[0].net, torch.nn.Linear)
    assert len(mamba.confidence) == SMALL["n_layers"] - 1


@pytest.mark.parametrize("m,n,padded", [(30, 30, False), (30, 21, False), (30, 30, True)])
def test_mixer_equals_its_definition_per_image(m, n, padded):
    """The mixer folds the branch's output linears into its MLP and scans both images as one
    batch; per image it must still be x + MLP([x | s | Linear(Scan(f(x))) | Linear(f(x))])."""
    torch.manual_seed(0)
    mixer = MambaGlue(**SMALL).layers[0].mixer
    torch.nn.init.normal_(mixer.ffn[-1].weight, std=0.1)  # not the identity it starts as
    x0, x1 = torch.randn(2, m, 64), torch.randn(2, n, 64)
    encoding = LearnableFourierPositionalEncoding(5, 32)
    enc0, enc1 = encoding(torch.randn(2, m, 5)), encoding(torch.randn(2, n, 5))
    mask0 = mask1 = None
    if padded:  # padding at the end of the second pair, as the model lays out batches
        mask0 = torch.ones(2, m, dtype=torch.bool)
        mask1 = torch.ones(2, n, dtype=torch.bool)
        mask0[1, 20:], mask1[1, 12:] = False, False

    def definition(x, enc, mask):
        scanned, u = mixer.mamba(x, mask).chunk(2, -1)
        message = [mixer.attention(x, enc, mask), mixer.mamba.out_y(scanned), mixer.mamba.out_z(u)]
        return x + mixer.ffn(torch.cat([x, *message], -1))

    for grad in (False, True):  # inference (the native branch where built) and training
        with torch.set_grad_enabled(grad):
            out0, out1 = mixer(x0, x1, enc0, enc1, mask0, mask1)
            for out, x, enc, mask in ((out0, x0, enc0, mask0), (out1, x1, enc1, mask1)):
                valid = slice(None) if mask is None else mask
                torch.testing.assert_close(out[valid], definition(x, enc, mask)[valid])


def test_shapes_and_batch_padding_match_single_pairs():
    model = sharp_model()
    pairs = [matched_pair(30, seed=1), matched_pair(22, seed=2)]
    with torch.inference_mode():
        singles = [model(p) for p in pairs]
        batch = {}
        for key in ("image0", "image1"):
            image = {}
            for name in pairs[0][key]:
                values = [p[key][name][0] for p in pairs]
                if name == "image_size":
                    image[name] = torch.stack(values)
                    continue
                pad = 30 - values[1].shape[0]
                values[1] = torch.cat(
                    [values[1], values[1][:1].repeat(pad, *[1] * (values[1].ndim - 1))]
                )
                image[name] = torch.stack(values)
            image["mask"] = torch.tensor([[True] * 30, [True] * 22 + [False] * 8])
            batch[key] = image
        out = model(batch)
    assert out["matches0"].shape == (2, 30) and out["matching_scores0"].shape == (2, 30)
    assert (out["matches0"][1, 22:] == -1).all()
    for i, single in enumerate(singles):
        n = 30 if i == 0 else 22
        assert torch.equal(out["matches0"][i, :n], single["matches0"][0])
        assert (single["matches0"][0] > -1).sum() > 5  # the sharp model does match
        assert len(out["matches"][i]) == (out["matches0"][i] > -1).sum()


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
def test_shuffled_keypoints_give_the_same_matches_permuted(cls):
    model = sharp_model(cls)
    data = matched_pair(50, seed=3)
    perm0, perm1 = torch.randperm(50), torch.randperm(50)
    shuffled = {
        "image0": {k: v[:, perm0] if v.ndim > 1 and k != "image_size" else v
                   for k, v in data["image0"].items()},
        "image1": {k: v[:, perm1] if v.ndim > 1 and k != "image_size" else v
                   for k, v in data["image1"].items()},
    }  # fmt: skip
    with torch.inference_mode():
        out, out_shuffled = model(data), model(shuffled)
    m0 = out["matches0"][0]
    expected = torch.where(m0[perm0] >= 0, perm1.argsort()[m0[perm0].clamp(min=0)], -1)
    assert (m0 > -1).sum() > 10
    assert torch.equal(out_shuffled["matches0"][0], expected)


def test_gradients_reach_every_parameter():
    """After one step (the residual updates start at zero, so the first step only moves the
    last linear of each update MLP), every parameter gets a gradient."""
    model = MambaGlue(**SMALL).train()
    optimizer = torch.optim.SGD(model.parameters(), lr=0.1)
    for _ in range(2):
        optimizer.zero_grad()
        out = model(matched_pair(20))
        loss = sum(la[:, :-1, :-1].logsumexp(-1).mean() + la[:, :-1, -1].mean()
                   for la in out["log_assignments"])  # fmt: skip
        loss = loss + sum(c.mean() for c in out["confidence_logits0"] + out["confidence_logits1"])
        loss.backward()
        optimizer.step()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum()]
    assert not missing
    assert any(n.startswith("layers.0.mixer.mamba.A_log") for n, _ in model.named_parameters())


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
def test_untrained_model_matches_nearest_neighbours_and_leaves_points_without_partner(cls):
    """The initialisation training starts from: the layers pass SIFT-like descriptors through
    and the matchability reads the distance to the soft nearest neighbour, so noisy copies of
    image 0's descriptors, moved and shuffled, are matched back, and the points of image 0
    whose copy was replaced by an unrelated descriptor stay unmatched."""
    torch.manual_seed(0)
    model = cls.untrained("sift", n_layers=2, depth_confidence=-1, width_confidence=-1).eval()
    image0 = make_image(1, 60, seed=1, dim=128)
    image0["descriptors"] = image0["descriptors"].abs()  # histograms are non-negative
    perm = torch.randperm(60)  # image 1's point k comes from image 0's point perm[k] ...
    image1 = {k: v.clone() for k, v in image0.items()}
    image1["keypoints"] = torch.rand(1, 60, 2) * torch.tensor([640.0, 480.0])
    copies = image0["descriptors"][:, perm] + 0.02 * torch.randn(1, 60, 128)
    unrelated = make_image(1, 60, seed=2, dim=128)["descriptors"]
    desc1 = torch.where((perm < 40)[None, :, None], copies, unrelated)  # ... if perm[k] < 40
    image1["descriptors"] = torch.nn.functional.normalize(desc1.abs(), dim=-1)
    with torch.inference_mode():
        m0 = model({"image0": image0, "image1": image1})["matches0"][0]
    expected, has_partner = perm.argsort(), torch.arange(60) < 40
    assert (m0[has_partner] == expected[has_partner]).float().mean() > 0.85
    assert (m0[~has_partner] == -1).all()


def test_descriptor_pooling_keeps_sift_bins_and_refuses_a_layout_that_does_not_fit():
    pooling = descriptor_pooling(128, 32, (4, 4, 8))
    assert torch.allclose(pooling.T @ pooling, torch.eye(32))
    # bin 3 of the four top-left cells (rows 0-1, cols 0-1) lands in one pooled value
    assert set(pooling[:, 3].nonzero().flatten().tolist()) == {3, 11, 35, 43}
    with pytest.raises(ValueError, match="descriptor_layout"):
        descriptor_pooling(128, 16, (4, 4, 8))


def test_exit_test_stops_early_when_confident_and_never_when_disabled():
    model = sharp_model(depth_confidence=0.5)
    with torch.no_grad():
        for head in model.confidence:
            head.net[-1].bias.fill_(10.0)  # every point confident
    with torch.inference_mode():
        assert model(matched_pair())["stop"] == 1
        model.conf["depth_confidence"] = -1
        assert model(matched_pair())["stop"] == SMALL["n_layers"]


def test_pruned_points_map_back_to_the_right_keypoints(monkeypatch):
    """Prune every third token of image 0 after layer 1: exactly those points report
    prune == 1 and no match, and every remaining match pairs a keypoint with its shifted copy."""
    model = sharp_model(width_confidence=0.5)
    data = matched_pair(60, seed=4)
    with torch.inference_mode():
        unpruned = model(data)
    m0 = unpruned["matches0"][0]
    kpts0, kpts1 = data["image0"]["keypoints"][0], data["image1"]["keypoints"][0]
    correct = (kpts1[m0.clamp(min=0)] - kpts0 - 3.0).abs().max(-1).values < 1e-3
    assert (m0 > -1).sum() > 30 and correct[m0 > -1].all()

    calls = []

    def every_third(confidence, matchability, layer_index):
        """Image 0 (called first in each layer) loses every third token after layer 1."""
        calls.append(layer_index)
        keep = torch.ones_like(confidence, dtype=torch.bool)
        keep[:, ::3] = layer_index > 0 or len(calls) % 2 == 0
        return keep

    monkeypatch.setattr(model, "_keep_mask", every_third)
    with torch.inference_mode():
        out = model(data)
    pruned = out["prune0"][0] == 1
    assert out["stop"] == SMALL["n_layers"]
    assert pruned.sum() == 20 and (out["prune0"][0][~pruned] == SMALL["n_layers"]).all()
    assert (out["matches0"][0][pruned] == -1).all()
    m0 = out["matches0"][0]
    valid = m0 > -1
    assert valid.sum() > 20
    assert torch.allclose(kpts1[m0[valid]] - kpts0[valid], torch.tensor(3.0), atol=1e-3)
    m1 = out["matches1"][0]
    assert torch.equal(m1[m0[valid]], torch.arange(60)[valid])  # mutual, in input indices


@pytest.mark.parametrize("m,n", [(0, 5), (5, 0), (0, 0)])
def test_zero_keypoints_give_all_unmatched(m, n):
    model = MambaGlue(**SMALL).eval()
    with torch.inference_mode():
        out = model({"image0": make_image(1, m), "image1": make_image(1, n)})
    assert out["matches0"].shape == (1, m) and out["matches1"].shape == (1, n)
    assert (out["matches0"] == -1).all() and (out["matches1"] == -1).all()
    assert out["matches"][0].shape == (0, 2)


def test_one_keypoint_works():
    model = MambaGlue(**SMALL).eval()
    with torch.inference_mode():
        out = model({"image0": make_image(1, 1), "image1": make_image(1, 1, seed=1)})
    assert out["matches0"].shape == (1, 1)


def test_bad_inputs_raise_clear_errors():
    model = MambaGlue(**SMALL).eval()
    good = make_image(1, 10)
    with pytest.raises(ValueError, match="dimension 16.*input_dim=32"):
        model({"image0": make_image(1, 10, dim=16), "image1": good})
    wrong_count = {**good, "descriptors": good["descriptors"][:, :7]}
    with pytest.raises(ValueError, match="descriptors for"):
        model({"image0": wrong_count, "image1": good})
    nan = {**good, "keypoints": good["keypoints"].clone()}
    nan["keypoints"][0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        model({"image0": good, "image1": nan})
    no_scales = {k: v for k, v in good.items() if k != "scales"}
    with pytest.raises(ValueError, match="scales"):
        model({"image0": good, "image1": no_scales})
    with pytest.raises(ValueError, match="Unknown MambaGlue conf"):
        MambaGlue(n_layer=3)


def test_weights_round_trip_and_mismatch(tmp_path: Path):
    model = MambaGlue(**SMALL)
    path = export_weights(model, tmp_path / "w.pth")
    loaded = MambaGlue(**{**SMALL, "weights": str(path)})
    for (name, a), (_, b) in zip(
        model.state_dict().items(), loaded.state_dict().items(), strict=True
    ):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="do not fit the conf.*n_layers"):
        MambaGlue(**{**SMALL, "n_layers": 2, "weights": str(path)})
    with pytest.raises(ValueError, match="do not fit the conf.*mixer"):
        LightGlue(**{**SMALL, "weights": str(path)})
    with pytest.raises(FileNotFoundError, match="No weights"):
        MambaGlue(**{**SMALL, "weights": str(tmp_path / "missing.pth")})


def test_weights_carry_their_architecture(tmp_path: Path):
    path = export_weights(MambaGlue(**SMALL), tmp_path / "w.pth")
    loaded = MambaGlue(weights=str(path))  # no sizes given: they come from the file
    assert {k: loaded.conf[k] for k in SMALL} == SMALL
