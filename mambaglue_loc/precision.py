"""Mixed precision, shared by training and inference: bf16 where the hardware has it.

On CPUs with AMX or AVX-512-BF16, bf16 matrix products run several times faster than fp32
(measured in docs/latency.md); elsewhere bf16 autocast would be emulated and slow, so it is
switched off. `auto` on the CPU rounds only attention, to bf16 or, on CPUs with AVX-512-VNNI but
not BF16, to int8 (models/attention.py): autocast rounds every layer's output, and PyTorch's fused
attention gains nothing from it.
"""

from __future__ import annotations

import contextlib
from functools import lru_cache
from pathlib import Path

import torch

from .models.attention import native_dot_products

PRECISIONS = ("fp32", "bf16", "fp16", "auto")


@lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def autocast(device: torch.device | str, precision: str) -> contextlib.AbstractContextManager:
    """fp32 | bf16 (autocast: CUDA, or a CPU with native bf16) | fp16 (autocast, CUDA) | auto
    (the matchers' default): fp32 but for what was measured to keep the matches, which so far
    is attention's dot products in bf16 on a CPU with AVX-512-BF16, in int8 on one with
    AVX-512-VNNI only, in our fp32 kernel on one with AVX2 only (`models/attention.py`; not
    autocast, which rounds every layer). On CUDA
    auto is fp32: fp16 there is not measured."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    device = torch.device(device)
    if precision == "auto":
        if device.type == "cpu":
            return native_dot_products()
        precision = "fp32"
    if precision == "fp16" and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.float16)
    if precision == "bf16" and (device.type == "cuda" or cpu_has_bf16()):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return torch.autocast(device.type, enabled=False)
