"""The PyTorch selective-scan paths (the chunked scan for inference, the recursion for autograd)
agree with the sequential reference, including strong decays and lengths that are not a
multiple of the chunk. (The native branch, scan included: test_mamba_kernel.py.)"""

import pytest
import torch

from mambaglue_loc.models.scan import _chunked_scan, selective_scan, selective_scan_reference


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
