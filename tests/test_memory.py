"""memory.bound_heap / trim / bound: after bound_heap a freed big block is reused from the heap (no
new mapping, so no page faults), trim returns freed pages to the system, so the resident size
falls back to what is in use, and bound trims only past its slack (#41's fix for an unbounded,
slow peak RSS)."""

import subprocess
import sys

import pytest

PROBE = """
import ctypes, sys
import numpy as np
from mambaglue_loc import memory

FIELDS = "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"

class Info(ctypes.Structure):
    _fields_ = [(k, ctypes.c_size_t) for k in FIELDS.split()]

libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = Info

def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 >> 20

if sys.argv[1] == "bound":
    assert memory.bound_heap() and memory.bound_heap()  # idempotent
keep = [np.ones(1 << 10, np.uint8) for _ in range(1000)]  # small long-lived blocks
already = libc.mallinfo2().hblkhd  # blocks the imports mapped
blocks = [np.ones(8 << 20, np.uint8) for _ in range(8)]  # 64 MiB of big temporaries
mapped = (libc.mallinfo2().hblkhd - already) >> 20
keep += [np.ones(1 << 10, np.uint8) for _ in range(1000)]  # pin the heap's top
before = rss_mib()
del blocks
getattr(memory, sys.argv[2])()
print(mapped, before - rss_mib())
"""


def probe(mode: str, release: str = "trim", mib: int = 64) -> tuple[int, int]:
    """(MiB of `mib` MiB of big blocks in their own mappings, MiB of RSS given back after
    freeing them and calling memory.`release`)."""
    script = PROBE.replace("range(8)", f"range({mib // 8})")
    out = subprocess.run(
        [sys.executable, "-c", script, mode, release], capture_output=True, text=True, check=True
    )
    mapped, released = out.stdout.split()
    return int(mapped), int(released)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_big_blocks_come_from_the_heap_and_trim_returns_them():
    mapped, released = probe("default")
    assert mapped == 64  # glibc's defaults: each 8 MiB block is its own mapping
    mapped, released = probe("bound")
    assert mapped == 0  # from the heap, where a later block reuses them
    assert released >= 56  # and trim() returned their pages though the heap's top is in use


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_bound_trims_only_past_its_slack():
    from mambaglue_loc import memory

    assert probe("bound", "bound", 64)[1] < 8  # 64 MiB of growth: kept for the next pair
    big = memory.SLACK_MIB + 64
    assert probe("bound", "bound", big)[1] >= big - 8  # past the slack: given back


GELU_SHAPES = """
import os
import sys
import torch
import torch.nn.functional as F
from mambaglue_loc import memory

if sys.argv[1] == "default":  # oneDNN's own default, set first: bound_heap keeps a user's value
    os.environ["ONEDNN_PRIMITIVE_CACHE_CAPACITY"] = "1024"
memory.bound_heap()
torch.set_num_threads(1)
with torch.inference_mode():
    F.gelu(torch.randn(1, 8, 256))
    memory.trim()
    before = memory._resident_mib()
    for n in range(300, 1324):  # a new shape each call, as pruned pairs bring
        F.gelu(torch.randn(1, n, 256))
    memory.trim()
print(memory._resident_mib() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_gelu_of_many_shapes_keeps_little_after_bound_heap():
    """PyTorch's CPU GELU (oneDNN) keeps a compiled kernel per shape; bound_heap caps that."""

    def growth(mode: str) -> int:
        run = [sys.executable, "-c", GELU_SHAPES, mode]
        return int(subprocess.run(run, capture_output=True, text=True, check=True).stdout)

    if growth("default") < 16:
        pytest.skip("this torch build's GELU keeps no per-shape kernels: nothing to bound")
    assert growth("bound") < 12
