"""Softmax attention for the model: PyTorch's fused kernel, or, on the CPU within
`native_dot_products()`, the native kernel of `attention_kernel.c`, which takes its dot products
in bf16 where the CPU has AVX-512-BF16 (2.2x the speed of the fp32 kernel at 2,048
keypoints, docs/throughput.md), else in int8 where it has AVX-512-VNNI (2.8x at 2,048 keypoints,
head size 64; 2.2x at 1,024, 32; docs/latency.md), else in fp32 where it has AVX2 (nothing
rounded: 1.2x at 2,048 keypoints on AMD Zen 3, one thread; docs/latency.md).

A switch, not always on: the bf16 and int8 kernels round q, k, v and the probabilities, so
matches move a little. `precision: auto`, the presets' default, turns it on for inference on the
CPU (`mambaglue_loc.precision.autocast`); `fp32` keeps PyTorch's kernel. Training (autograd),
masked (padded) batches, head sizes other than 32 and 64, other dtypes and CPUs without AVX2
always take PyTorch's. The switch is per thread, as the worker threads of
`match_features` each enter it.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import torch
import torch.nn.functional as F

from . import native

_state = threading.local()
MAX_KEYS = 65536  # attention_kernel.c's MAXKEYS: int8's int32 sums


@contextlib.contextmanager
def native_dot_products() -> Iterator[None]:
    """Within this thread's block, attention on the CPU takes the native kernel."""
    previous = getattr(_state, "native", False)
    _state.native = True
    try:
        yield
    finally:
        _state.native = previous


def attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    attn_mask: torch.Tensor | None = None,
    scale: float | None = None,
) -> torch.Tensor:
    """`F.scaled_dot_product_attention(q, k, v, attn_mask, scale=scale)`; q, k, v: (..., L, d)."""
    if _native_applies(q, k, v, attn_mask):
        kernel = _kernel(q.shape[-1])
        if kernel is not None:
            return _native_attention(kernel, q, k, v, scale)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, scale=scale)


def _kernel(head_size: int):
    """The native kernel for a head size. The bf16 path at 64 has not run on a CPU yet (it was
    written on one without AVX-512-BF16; tests/test_attention_kernel.py runs it where there is
    one): until it has, head size 64 takes int8 on every CPU that has VNNI, else fp32. The fp32
    kernel runs on the calling thread and is 1.1-1.2x PyTorch's on one: on more threads
    PyTorch's, which splits the heads over them, is faster."""
    if head_size == 64:
        kernel = native.attention("int8") or native.attention("fp32")
    else:
        kernel = native.attention()
    if kernel is not None and kernel is native.attention("fp32") and torch.get_num_threads() > 1:
        return None
    return kernel


def _native_applies(q, k, v, attn_mask) -> bool:
    return (
        getattr(_state, "native", False)
        and attn_mask is None
        and not torch.is_grad_enabled()
        and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in (q, k, v))
        and q.shape[-1] == k.shape[-1] == v.shape[-1] in (32, 64)
        and q.shape[:-2] == k.shape[:-2] == v.shape[:-2]
        and 0 < k.shape[-2] == v.shape[-2] <= MAX_KEYS
    )


def _native_attention(kernel, q, k, v, scale: float | None) -> torch.Tensor:
    *batch, m, d = q.shape
    n = k.shape[-2]
    q, k, v = (t.reshape(-1, t.shape[-2], d).contiguous() for t in (q, k, v))
    out = torch.empty_like(q)
    scale = d**-0.5 if scale is None else scale
    # named in profiles, with the shape (benchmark/operations.py counts its FLOPs from it)
    with torch.profiler.record_function(f"mambaglue::attention {q.shape[0]}x{m}x{n}x{d}"):
        status = kernel(
            q.data_ptr(), k.data_ptr(), v.data_ptr(), out.data_ptr(), q.shape[0], m, n, d, scale
        )
    if status != 0:
        raise MemoryError(f"native attention failed (status {status}) on {q.shape[0]} x {m} x {n}")
    return out.view(*batch, m, d)
