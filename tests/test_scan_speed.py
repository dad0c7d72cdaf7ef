"""The selective-scan paths (the native fused loop and the chunked scan for inference, the
recursion for autograd) agree with the sequential reference, including strong decays and lengths
that are not a multiple of the chunk; without the native loop the scan falls back to PyTorch."""

import logging
import os

import pytest
import torch

from mambaglue_loc.models import native
from mambaglue_loc.models.scan import (
    _chunked_scan,
    _native_scan,
    selective_scan,
    selective_scan_reference,
)


def scan_inputs(b, length, d, n, seed, strong=False):
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(b, length, d, generator=g)
    shift = 0.0 if strong else -3.0  # strong: dt ~ softplus(N(0, 1)), decays down to ~e^-40
    delta = torch.nn.functional.softplus(torch.randn(b, length, d, generator=g) + shift)
    A = -torch.rand(d, n, generator=g) * (8 if strong else 3) - 0.01
    B, C = torch.randn(b, length, n, generator=g), torch.randn(b, length, n, generator=g)
    D = torch.randn(d, generator=g)
    return u, delta, A, B, C, D


@pytest.mark.parametrize("length", [1, 5, 16, 17, 31, 33, 100, 257])
@pytest.mark.parametrize("strong", [False, True])
def test_inference_path_equals_reference(length, strong):
    args = scan_inputs(2, length, 5, 3, seed=length, strong=strong)
    expected = selective_scan_reference(*args)
    with torch.inference_mode():
        fast = selective_scan(*args).double()
    assert torch.allclose(fast, expected, atol=1e-4)
    for chunk in (1, 4, 64):  # the chunk size changes nothing but speed
        inner = _chunked_scan(*args[:5], chunk=chunk) + args[0] * args[5]
        assert torch.allclose(inner.double(), expected, atol=1e-4)


def test_inference_does_not_touch_inputs():
    args = scan_inputs(1, 40, 4, 2, seed=1)
    copies = [t.clone() for t in args]
    with torch.no_grad():
        selective_scan(*args)
    assert all(torch.equal(a, c) for a, c in zip(args, copies, strict=True))


def test_training_path_gradients_equal_reference():
    args = [t.double().requires_grad_() for t in scan_inputs(2, 23, 4, 3, seed=2)]
    weight = torch.linspace(-1, 1, 23, dtype=torch.float64)[None, :, None]
    (selective_scan(*[t.float() for t in args]).double() * weight).sum().backward()
    fast = [t.grad.clone() for t in args]
    for t in args:
        t.grad = None
    (selective_scan_reference(*args) * weight).sum().backward()
    for got, want in zip(fast, args, strict=True):
        assert torch.allclose(got, want.grad, atol=1e-3, rtol=1e-4)


def test_both_paths_agree():
    args = scan_inputs(1, 300, 8, 4, seed=3)
    with torch.no_grad():
        inference = selective_scan(*args)
    training = selective_scan(*[t.clone().requires_grad_() for t in args]).detach()
    assert torch.allclose(inference, training, atol=1e-4)


@pytest.fixture
def fresh_loader():
    """The loader decides once per process: forget that decision before and after the test."""
    native.clear()
    yield
    native.clear()


@pytest.fixture
def kernel():
    if os.environ.get("MAMBAGLUE_NATIVE") == "0" or native._compiler() is None:
        pytest.skip("no native scan here: MAMBAGLUE_NATIVE=0 or no C compiler")
    kernel = native.scan()
    assert kernel is not None, "a C compiler is here, yet the native scan did not build"
    return kernel


@pytest.mark.parametrize(
    "shape", [(1, 1, 5, 3), (2, 1, 64, 8), (2, 33, 17, 3), (2, 257, 64, 8), (3, 100, 1, 1)]
)
@pytest.mark.parametrize("strong", [False, True])
def test_native_scan_equals_reference(kernel, shape, strong):
    args = scan_inputs(*shape, seed=shape[1], strong=strong)
    expected = selective_scan_reference(*args)
    with torch.inference_mode():
        fast = selective_scan(*args)
        assert torch.equal(fast, _native_scan(kernel, *args))  # the native loop is what ran
    assert torch.allclose(fast.double(), expected, atol=1e-4)


def test_native_scan_equals_chunked_scan_on_strided_inputs(kernel):
    """At the model's size, on views like the model's (u transposed, B and C split off)."""
    u, delta, A, B, C, D = scan_inputs(2, 1024, 64, 8, seed=4)
    u = u.transpose(1, 2).contiguous().transpose(1, 2)
    B, C = torch.cat([B, C], -1).split(8, -1)
    assert not (u.is_contiguous() or B.is_contiguous())
    with torch.no_grad():
        chunked = _chunked_scan(u, delta, A, B, C) + u * D
        assert torch.allclose(selective_scan(u, delta, A, B, C, D), chunked, atol=1e-4)


def test_native_scan_leaves_denormals_on(kernel):
    """Built with -ffast-math, but not linked with it: loading it must not switch the process to
    flush-to-zero (gcc < 13 links crtfastmath.o into -ffast-math shared libraries)."""
    tiny = float("1e-320")
    assert tiny * 0.5 > 0.0
    assert (torch.tensor([1e-40]) * 0.5).item() > 0.0


def test_native_library_is_cached_under_xdg_cache_home(kernel, fresh_loader, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert native.scan() is not None
    assert [p.suffix for p in (tmp_path / "mambaglue_loc").iterdir()] == [".so"]  # no leftovers


@pytest.mark.parametrize(
    "env", [{"MAMBAGLUE_NATIVE": "0"}, {"CC": "/nonexistent/cc"}, {"CC": "cc -fno-such-flag"}]
)
def test_without_native_scan_falls_back_to_pytorch(
    env, fresh_loader, tmp_path, monkeypatch, caplog
):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # empty cache: it has to compile
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    args = scan_inputs(2, 37, 6, 3, seed=5)
    with caplog.at_level(logging.INFO, logger=native.logger.name), torch.inference_mode():
        first, second = selective_scan(*args), selective_scan(*args)
    assert native.scan() is None and native.attention() is None
    assert torch.equal(first, torch.addcmul(_chunked_scan(*args[:5]), args[0], args[5]))
    assert torch.equal(first, second)
    assert torch.allclose(first.double(), selective_scan_reference(*args), atol=1e-4)
    assert len(caplog.records) == 1 and "fall back to PyTorch" in caplog.text
