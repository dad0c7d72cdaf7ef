"""The native attention (`models/attention_kernel.c`), bf16, int8 and fp32: equal to attention on
inputs rounded as the kernel rounds them (fp32: not rounded), within a stated tolerance of fp32
attention, taken only where it applies, and close enough that the shipped weights still match the
fixed pair as recorded; on a CPU without the kernel's instructions it is absent and PyTorch's
kernel runs."""

import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_shipped_weights import fixed_pair, shipped_matches0

from mambaglue_loc.models import LightGlue, MambaGlue, attention, native
from mambaglue_loc.precision import autocast

RECORDED = np.load(os.path.join(os.path.dirname(__file__), "data", "shipped_matches.npz"))
FLAGS = {  # /proc/cpuinfo's
    "bf16": ("avx512_bf16",),
    "int8": ("avx512_vnni", "avx512bw"),
    "fp32": ("avx2", "fma"),
}


def native_kernel(kind):
    if os.environ.get("MAMBAGLUE_NATIVE") == "0" or native._compiler() is None:
        pytest.skip("no native kernels here: MAMBAGLUE_NATIVE=0 or no C compiler")
    flags = native._cpu().split()  # the flags line native.py keys its build by
    if kind == "fp32" and "avx512f" in flags:  # built for AVX2-only CPUs
        assert native.attention(kind) is None
        pytest.skip("an AVX-512 CPU: PyTorch's fp32 kernel, no native fp32 one")
    if not all(flag in flags for flag in FLAGS[kind]):
        assert native.attention(kind) is None  # built, but without the instructions
        pytest.skip(f"this CPU lacks {' / '.join(FLAGS[kind])}: no {kind} attention kernel")
    kernel = native.attention(kind)
    assert kernel is not None, f"a C compiler and {FLAGS[kind]} are here, yet no {kind} kernel"
    return kernel


@pytest.fixture(params=["bf16", "int8", "fp32"])
def kind(request):
    return request.param


@pytest.fixture
def kernel(kind):
    return native_kernel(kind)


@pytest.fixture
def preferred():
    """The kernel `precision: auto` takes on this CPU (on one thread: see `test_fp32_...`)."""
    if native.attention() is None:
        native_kernel("int8" if "avx512f" in native._cpu().split() else "fp32")  # skips
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield native.attention()
    torch.set_num_threads(threads)


def qkv(batch, heads, m, n, seed, spread=3.0, dim=32):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(batch, heads, m, dim, generator=g) * spread
    k, v = (torch.randn(batch, heads, n, dim, generator=g) * spread for _ in range(2))
    return q, k, v


def bf16_reference(q, k, v, scale):
    """In float64 from bf16-rounded q, k, v, with the probabilities rounded to bf16 before the
    product with v and the denominator from the unrounded ones: what the kernel computes."""
    q, k, v = (t.bfloat16().double() for t in (q, k, v))
    scores = (q @ k.transpose(-1, -2)) * scale
    weights = torch.exp(scores - scores.amax(-1, keepdim=True))
    rounded = weights.float().bfloat16().double()
    return (rounded @ v) / weights.sum(-1, keepdim=True)


def int8(x, dim):
    """x rounded to int8 steps of its largest magnitude / 127 along `dim`, in float64."""
    step = x.abs().amax(dim, keepdim=True) / 127
    step = torch.where(step > 0, step, torch.ones_like(step))
    return (x / step).round().double() * step.double()


def int8_reference(q, k, v, scale):
    """In float64 from q, k rounded to int8 per row and v per column, with the softmax numerators
    rounded to steps of 1/255 and the denominator their sum: what the kernel computes."""
    q, k, v = int8(q, -1), int8(k, -1), int8(v, -2)
    scores = (q @ k.transpose(-1, -2)) * scale
    numerators = (255 * torch.exp(scores - scores.amax(-1, keepdim=True))).round()
    return (numerators @ v) / numerators.sum(-1, keepdim=True)


def close_to_reference(kind, out, q, k, v, scale) -> bool:
    """bf16, fp32: within float rounding. int8: the same, but for the rare rounding of an input or
    a numerator that lands one step apart from float64's (under 4% of the entries here)."""
    out = out.double()
    if kind == "fp32":
        reference = F.scaled_dot_product_attention(q.double(), k.double(), v.double(), scale=scale)
        return bool(((out - reference).abs() / v.abs().max()).max() < 1e-5)
    if kind == "bf16":
        return torch.allclose(out, bf16_reference(q, k, v, scale), atol=2e-3, rtol=1e-3)
    error = (out - int8_reference(q, k, v, scale)).abs() / v.abs().max()
    return bool(error.max() < 1e-2 and (error > 1e-5).double().mean() < 0.05)


@pytest.mark.parametrize("dim", [32, 64])
@pytest.mark.parametrize(
    "shape", [(1, 1, 1, 1), (1, 4, 37, 45), (2, 4, 300, 7), (1, 4, 1024, 1024), (1, 2, 9, 2049)]
)
def test_kernel_equals_attention_on_rounded_inputs(kernel, kind, shape, dim):
    q, k, v = qkv(*shape, seed=sum(shape), dim=dim)
    scale = dim**-0.5
    out = attention._native_attention(kernel, q, k, v, scale)
    assert out.shape == q.shape and out.dtype == torch.float32
    assert close_to_reference(kind, out, q, k, v, scale)


@pytest.mark.parametrize("dim", [32, 64])
@pytest.mark.parametrize("length", [1, 7, 33, 1000])
@pytest.mark.parametrize("spread, tolerance", [(1.5, 0.1), (0.3, 0.01)])  # strong, flat
def test_int8_kernel_is_near_fp32_attention(length, dim, spread, tolerance):
    """Strong attention: scores of std 2.25 (1.5^2), a row's top weight 0.02-0.95 at 1,000 keys;
    flat: std 0.09, top weights about 1 / keys. Within `tolerance` x max |v| of float64
    attention (measured: up to 0.06 strong, 0.0015 flat), and 20x closer on average."""
    kernel = native_kernel("int8")
    q, k, v = qkv(1, 4, length, length, seed=length + dim, spread=spread, dim=dim)
    out = attention._native_attention(kernel, q, k, v, dim**-0.5).double()
    error = (out - F.scaled_dot_product_attention(q.double(), k.double(), v.double())).abs()
    assert error.max() <= tolerance * v.abs().max()
    assert error.mean() <= tolerance / 20 * v.abs().max()


def test_kernel_reads_strided_views_and_a_given_scale(kernel, kind):
    q, k, v = qkv(1, 8, 100, 120, seed=1)
    q_view = q.transpose(1, 2).contiguous().transpose(1, 2)  # (b, h, L, d) view, as in the model
    out = attention._native_attention(kernel, q_view, k, v, 0.05)
    assert close_to_reference(kind, out, q, k, v, 0.05)


def test_switch_decides_the_path(preferred, monkeypatch):
    calls = []

    def counted(*args):
        calls.append(args[4:8])  # batch, m, n, dim
        return preferred(*args)

    monkeypatch.setattr(native, "attention", lambda kind=None: counted)
    q, k, v = qkv(1, 4, 50, 60, seed=2, dim=64)
    mask = torch.ones(1, 1, 1, 60, dtype=torch.bool)
    with torch.inference_mode():
        assert torch.equal(attention.attention(q, k, v), F.scaled_dot_product_attention(q, k, v))
        with attention.native_dot_products():
            attention.attention(q, k, v)
            attention.attention(q[..., :32], k[..., :32], v[..., :32])
            attention.attention(q, k, v, attn_mask=mask)  # masked: PyTorch's
            attention.attention(q[..., :16], k[..., :16], v[..., :16])  # head size 16
            attention.attention(q.double(), k.double(), v.double())  # float64
            attention.attention(q.bfloat16(), k.bfloat16(), v.bfloat16())
        attention.attention(q, k, v)  # switched off again after the block
    with attention.native_dot_products():  # autograd on: PyTorch's
        attention.attention(q.requires_grad_(), k, v)
    assert calls == [(4, 50, 60, 64), (4, 50, 60, 32)]


def test_auto_precision_switches_it_on_only_on_the_cpu():
    with autocast("cpu", "auto"):
        assert attention._state.native
    for device, precision in (("cpu", "fp32"), ("cuda", "auto")):
        context = autocast(device, precision)
        assert isinstance(context, torch.autocast) and not context._enabled  # fp32
        with context:
            assert not getattr(attention._state, "native", False)
    assert not getattr(attention._state, "native", False)


@pytest.mark.parametrize("cls", [MambaGlue, LightGlue])
def test_shipped_weights_with_native_attention_match_the_fixed_pair(kernel, monkeypatch, cls):
    monkeypatch.setattr(native, "attention", lambda kind=None: kernel)
    data = fixed_pair()
    with attention.native_dot_products():
        m0 = shipped_matches0(cls, data)
    recorded = RECORDED[cls.default_conf["name"]]
    matched = (m0 > -1) | (recorded > -1)
    assert (m0[matched] == recorded[matched]).mean() > 0.95
    assert (m0 > -1).sum() >= 50


def test_fp32_kernel_only_where_a_pair_runs_on_one_thread(monkeypatch):
    """It runs on the calling thread: on more, PyTorch's kernel (heads split over the threads)."""
    kernel = native_kernel("fp32")
    monkeypatch.setattr(native, "attention", lambda kind=None: kernel)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        assert attention._kernel(32) is kernel and attention._kernel(64) is kernel
        torch.set_num_threads(2)
        assert attention._kernel(32) is None
    finally:
        torch.set_num_threads(threads)
