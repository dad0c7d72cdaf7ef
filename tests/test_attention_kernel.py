"""The native bf16 attention (`models/attention_kernel.c`): equal to attention on bf16-rounded
inputs, taken only where it applies, and close enough that the shipped weights still match the
fixed pair as recorded; on a CPU without AVX-512-BF16 it is absent and PyTorch's kernel runs."""

import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_shipped_weights import fixed_pair, shipped_matches0

from mambaglue_loc.models import LightGlue, MambaGlue, attention, native
from mambaglue_loc.precision import autocast

RECORDED = np.load(os.path.join(os.path.dirname(__file__), "data", "shipped_matches.npz"))


@pytest.fixture
def kernel():
    if os.environ.get("MAMBAGLUE_NATIVE") == "0" or native._compiler() is None:
        pytest.skip("no native kernels here: MAMBAGLUE_NATIVE=0 or no C compiler")
    if "avx512_bf16" not in native._cpu():  # the flags line native.py keys its build by
        assert native.attention() is None  # built, but without the bf16 instructions
        pytest.skip("this CPU has no AVX-512-BF16")
    kernel = native.attention()
    assert kernel is not None, "a C compiler and AVX-512-BF16 are here, yet no native attention"
    return kernel


def qkv(batch, heads, m, n, seed, spread=3.0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(batch, heads, m, 32, generator=g) * spread
    k, v = (torch.randn(batch, heads, n, 32, generator=g) * spread for _ in range(2))
    return q, k, v


def reference(q, k, v, scale):
    """In float64 from bf16-rounded q, k, v, with the probabilities rounded to bf16 before the
    product with v and the denominator from the unrounded ones: what the kernel computes."""
    q, k, v = (t.bfloat16().double() for t in (q, k, v))
    scores = (q @ k.transpose(-1, -2)) * scale
    weights = torch.exp(scores - scores.amax(-1, keepdim=True))
    rounded = weights.float().bfloat16().double()
    return (rounded @ v) / weights.sum(-1, keepdim=True)


@pytest.mark.parametrize(
    "shape", [(1, 1, 1, 1), (1, 4, 37, 45), (2, 4, 300, 7), (1, 4, 1024, 1024), (1, 2, 9, 2049)]
)
def test_kernel_equals_attention_on_bf16_inputs(kernel, shape):
    q, k, v = qkv(*shape, seed=sum(shape))
    scale = 32**-0.5
    out = attention._native_attention(kernel, q, k, v, scale)
    assert out.shape == q.shape and out.dtype == torch.float32
    assert torch.allclose(out.double(), reference(q, k, v, scale), atol=2e-3, rtol=1e-3)
    # and within bf16's rounding of the fp32 attention
    assert (out - F.scaled_dot_product_attention(q, k, v)).abs().max() < 0.1 * v.abs().max()


def test_kernel_reads_strided_views_and_a_given_scale(kernel):
    q, k, v = qkv(1, 8, 100, 120, seed=1)
    q_view = q.transpose(1, 2).contiguous().transpose(1, 2)  # (b, h, L, d) view, as in the model
    with torch.inference_mode(), attention.bf16_dot_products():
        out = attention.attention(q_view, k, v, scale=0.05)
    assert torch.allclose(out.double(), reference(q, k, v, 0.05), atol=2e-3, rtol=1e-3)


def test_switch_decides_the_path(kernel, monkeypatch):
    calls = []

    def counted(*args):
        calls.append(args[4:7])  # batch, m, n
        return kernel(*args)

    monkeypatch.setattr(native, "attention", lambda: counted)
    q, k, v = qkv(1, 4, 50, 60, seed=2)
    mask = torch.ones(1, 1, 1, 60, dtype=torch.bool)
    with torch.inference_mode():
        assert torch.equal(attention.attention(q, k, v), F.scaled_dot_product_attention(q, k, v))
        with attention.bf16_dot_products():
            attention.attention(q, k, v)
            attention.attention(q, k, v, attn_mask=mask)  # masked: PyTorch's
            attention.attention(q[..., :16], k[..., :16], v[..., :16])  # head size 16
        attention.attention(q, k, v)  # switched off again after the block
    with attention.bf16_dot_products():  # autograd on: PyTorch's
        attention.attention(q.requires_grad_(), k, v)
    assert calls == [(4, 50, 60)]


def test_auto_precision_switches_it_on_only_on_the_cpu():
    with autocast("cpu", "auto"):
        assert attention._state.bf16
    for device, precision in (("cpu", "fp32"), ("cuda", "auto")):
        context = autocast(device, precision)
        assert isinstance(context, torch.autocast) and not context._enabled  # fp32
        with context:
            assert not getattr(attention._state, "bf16", False)
    assert not getattr(attention._state, "bf16", False)


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
def test_shipped_weights_with_bf16_attention_match_the_fixed_pair(kernel, cls):
    data = fixed_pair()
    with attention.bf16_dot_products():
        m0 = shipped_matches0(cls, data)
    recorded = RECORDED[cls.default_conf["name"]]
    matched = (m0 > -1) | (recorded > -1)
    assert (m0[matched] == recorded[matched]).mean() > 0.95
    assert (m0 > -1).sum() >= 50
