"""The native maxima of the match assignment (`models/assignment_kernel.c`): the same indices as
PyTorch's log-softmaxes and maxima, values within float rounding, masked pairs included; taken
only without autograd."""

import os

import pytest
import torch
import torch.nn.functional as F

from mambaglue_loc.models import mambaglue, native


@pytest.fixture
def kernel():
    if os.environ.get("MAMBAGLUE_NATIVE") == "0" or native._compiler() is None:
        pytest.skip("no native kernels here: MAMBAGLUE_NATIVE=0 or no C compiler")
    assert native.assignment_maxima() is not None
    return native.assignment_maxima()


def pytorch_maxima(sim, certainty0, certainty1):
    work = F.log_softmax(sim, 2) + F.log_softmax(sim, 1) + certainty1
    values0, indices0 = work.max(2)
    values1, indices1 = (work + certainty0).max(1)
    return values0, indices0, values1, indices1


@pytest.mark.parametrize(
    "b, m, n, spread",
    [(1, 1, 1, 6), (1, 1, 7, 6), (2, 37, 45, 6), (1, 1024, 700, 6), (2, 30, 25, 1e6)],
)
def test_equals_pytorch(kernel, b, m, n, spread):
    """Also at similarities of 1e6 (a sharp model), where one float step is 0.06: the log-softmax
    terms must be formed as PyTorch forms them."""
    g = torch.Generator().manual_seed(m + n)
    sim = torch.randn(b, m, n, generator=g) * spread
    certainty0 = F.logsigmoid(torch.randn(b, m, 1, generator=g))
    certainty1 = F.logsigmoid(torch.randn(b, 1, n, generator=g))
    with torch.inference_mode():
        got = mambaglue._native_maxima(sim, certainty0, certainty1)
    expected = pytorch_maxima(sim, certainty0, certainty1)
    for value, index, ref_value, ref_index in ((0, 1, 0, 1), (2, 3, 2, 3)):
        assert torch.equal(got[index], expected[ref_index])
        torch.testing.assert_close(got[value], expected[ref_value], atol=1e-5, rtol=1e-5)


def test_masked_pairs_and_the_model_path(kernel):
    """A padded batch as the model masks it, and MatchAssignment.match with and without it."""
    g = torch.Generator().manual_seed(3)
    assignment = mambaglue.MatchAssignment(32).eval()
    x0, x1 = torch.randn(2, 50, 32, generator=g), torch.randn(2, 60, 32, generator=g)
    mask0, mask1 = torch.ones(2, 50, dtype=torch.bool), torch.ones(2, 60, dtype=torch.bool)
    mask0[1, 40:], mask1[0, 51:] = False, False
    with torch.inference_mode():
        native_matches = assignment.match(x0, x1, 0.1, mask0, mask1)
    with torch.inference_mode(), pytest.MonkeyPatch.context() as patch:
        patch.setattr(native, "assignment_maxima", lambda: None)
        pytorch_matches = assignment.match(x0, x1, 0.1, mask0, mask1)
    for a, b in zip(native_matches, pytorch_matches, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_not_under_autograd(kernel):
    sim = torch.randn(1, 4, 5, requires_grad=True)
    assert mambaglue._native_maxima(sim, torch.zeros(1, 4, 1), torch.zeros(1, 1, 5)) is None
