"""The native Mamba branch (`models/mamba_kernel.c`): what runs at inference on the CPU equals
the branch in PyTorch in float64 up to float32 rounding, for odd lengths, padded batches and
strong decays; sizes it does not take fall back; without a compiler everything falls back to
PyTorch with one log line."""

import copy
import logging
import os
import platform

import pytest
import torch

from mambaglue_loc.models import native
from mambaglue_loc.models.mambaglue import LearnableFourierPositionalEncoding, MambaBranch, Mixer


@pytest.fixture
def kernel():
    if os.environ.get("MAMBAGLUE_NATIVE") == "0" or native._compiler() is None:
        pytest.skip("no native kernels here: MAMBAGLUE_NATIVE=0 or no C compiler")
    kernel = native.mamba_branch()
    assert kernel is not None, "a C compiler is here, yet the native Mamba branch did not build"
    return kernel


@pytest.fixture
def fresh_loader():
    """The loader decides once per process: forget that decision before and after the test."""
    native.clear()
    yield
    native.clear()


def branch(dim, d_state, conv_kernel, seed, strong=False):
    torch.manual_seed(seed)
    module = MambaBranch(dim, d_state, conv_kernel)
    with torch.no_grad():
        for p in module.parameters():  # all away from their initial values
            p.add_(torch.randn_like(p) * 0.3)
        if strong:  # steps ~softplus(3): decays exp(delta A) down to ~e^-60
            module.dt_proj.bias.add_(3.0)
            module.A_log.add_(1.0)
    return module.eval()


def in_float64(module, x, mask):
    """The branch in PyTorch, in float64 (the native kernel takes float32 only)."""
    with torch.no_grad():
        return copy.deepcopy(module).double()(x.double(), mask)


def assert_close(out, expected):
    """Within float32's rounding, relative to the largest output (the scan sums many terms)."""
    scale = expected.abs().max().item()
    torch.testing.assert_close(out.double(), expected, atol=2e-5 * scale, rtol=1e-4)


@pytest.mark.parametrize(
    "b,length,dim,d_state,conv_kernel",
    [(1, 1, 64, 8, 4), (2, 2, 64, 8, 4), (1, 3, 32, 4, 3), (2, 257, 128, 8, 4)]
    + [(1, 1024, 128, 8, 4)],
)
@pytest.mark.parametrize("strong", [False, True])
def test_native_branch_equals_pytorch(kernel, b, length, dim, d_state, conv_kernel, strong):
    module = branch(dim, d_state, conv_kernel, seed=length, strong=strong)
    x = torch.randn(b, length, dim)
    with torch.inference_mode():
        out = module(x, None)
        assert torch.equal(out, module._native(kernel, module.in_proj(x), None))  # it ran
    assert out.shape == (b, length, dim)
    assert_close(out, in_float64(module, x, None))


def test_native_branch_on_a_padded_batch(kernel):
    """Padding at the end of each sequence (the model's layout): the valid rows equal PyTorch's,
    the padding rows are zeros."""
    module = branch(128, 8, 4, seed=3)
    x = torch.randn(3, 50, 128)
    mask = torch.ones(3, 50, dtype=torch.bool)
    mask[1, 20:], mask[2, 1:] = False, False
    with torch.inference_mode():
        out = module(x, mask)
        assert torch.equal(out, module._native(kernel, module.in_proj(x), mask))
    assert_close(out[mask], in_float64(module, x, mask)[mask])
    assert not out[~mask].any()


# 18 channels: no whole vector on any target; 64 / 16: 4 + 32 projections, more than it keeps
@pytest.mark.parametrize("dim,d_state", [(36, 8), (64, 16)])
def test_sizes_the_kernel_does_not_take_fall_back(kernel, dim, d_state):
    module = branch(dim, d_state, 4, seed=4)
    x = torch.randn(2, 40, dim)
    with torch.inference_mode():
        assert module._native(kernel, module.in_proj(x), None) is None
        out = module(x, None)
    assert_close(out, in_float64(module, x, None))


def test_changed_weights_are_read_again(kernel):
    """The kernel's weight layouts are kept between calls, while the weights are unchanged."""
    module = branch(64, 8, 4, seed=5)
    x = torch.randn(1, 30, 64)
    with torch.inference_mode():
        module(x, None)
    with torch.no_grad():
        module.x_proj.weight.mul_(2.0)
    with torch.inference_mode():
        out = module(x, None)
    assert_close(out, in_float64(module, x, None))


def test_native_kernels_leave_denormals_on(kernel):
    """Built with -ffast-math, but not linked with it: loading it must not switch the process to
    flush-to-zero (gcc < 13 links crtfastmath.o into -ffast-math shared libraries)."""
    tiny = float("1e-320")
    assert tiny * 0.5 > 0.0
    assert (torch.tensor([1e-40]) * 0.5).item() > 0.0


def test_native_library_is_cached_under_xdg_cache_home(kernel, fresh_loader, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert native.mamba_branch() is not None
    assert [p.suffix for p in (tmp_path / "mambaglue_loc").iterdir()] == [".so"]  # no leftovers


@pytest.mark.parametrize(
    "env", [{"MAMBAGLUE_NATIVE": "0"}, {"CC": "/nonexistent/cc"}, {"CC": "cc -fno-such-flag"}]
)
def test_without_native_kernels_falls_back_to_pytorch(
    env, fresh_loader, tmp_path, monkeypatch, caplog
):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # empty cache: it has to compile
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    module = branch(64, 8, 4, seed=6)
    x = torch.randn(2, 37, 64)
    with caplog.at_level(logging.INFO, logger=native.logger.name), torch.inference_mode():
        first, second = module(x, None), module(x, None)
    assert native.mamba_branch() is None and native.attention() is None
    assert torch.equal(first, second)
    assert_close(first, in_float64(module, x, None))
    assert len(caplog.records) == 1 and "fall back to PyTorch" in caplog.text


@pytest.mark.parametrize("march,lanes", [("x86-64-v3", 8), ("x86-64", 4)])
def test_builds_for_other_cpu_kinds_equal_pytorch(
    kernel, march, lanes, fresh_loader, tmp_path, monkeypatch
):
    """The build an AVX2-only or an SSE-only x86 CPU gets (MAMBAGLUE_MARCH, run on this one):
    its vectors as wide as those registers, the same outputs; native attention in fp32 on AVX2,
    none on SSE."""
    if platform.machine() != "x86_64":
        pytest.skip("x86 targets")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setenv("MAMBAGLUE_MARCH", march)
    assert native.paths().startswith(f"Mamba branch: native, {lanes} floats")
    attention = native.attention()
    assert attention is native.attention("fp32") if lanes == 8 else attention is None
    for b, length, dim in [(1, 1, 64), (2, 257, 128)]:
        module = branch(dim, 8, 4, seed=length, strong=True)
        x = torch.randn(b, length, dim)
        with torch.inference_mode():
            out = module._native(native.mamba_branch(), module.in_proj(x), None)
        assert_close(out, in_float64(module, x, None))


@pytest.mark.parametrize("threads", [1, 2])
def test_mixer_has_the_kernel_write_into_the_update_input(kernel, threads):
    """The inference path of the mixer: the kernel writes its columns of the update MLP's input
    in place, both images in one call split over PyTorch's threads (images of different
    lengths, as after pruning), and `single` on one image: the same as PyTorch's path."""
    torch.manual_seed(8)
    mixer = Mixer(64, 4, True, 8, 4).eval()
    with torch.no_grad():
        for p in mixer.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    posenc = LearnableFourierPositionalEncoding(2, 16)
    x0, x1 = torch.randn(1, 40, 64), torch.randn(1, 33, 64)
    e0, e1 = (posenc(torch.rand(1, x.shape[1], 2)) for x in (x0, x1))
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            assert mixer.mamba.update_inputs([x0, x1], [x0, x1]) is not None  # it runs
            out0, out1 = mixer(x0, x1, e0, e1)
            single = mixer.single(x1, e1)
    finally:
        torch.set_num_threads(before)
    with torch.no_grad():
        reference = copy.deepcopy(mixer).double()
        args = [t.double() for t in (x0, x1, e0, e1)]
        expected0, expected1 = reference(*args)
    for out, expected in [(out0, expected0), (out1, expected1), (single, expected1)]:
        assert_close(out, expected)
