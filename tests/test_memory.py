"""memory.bound_heap: after it, large blocks get their own mapping even once glibc's dynamic
threshold would have sent them to the heap (the cause of #41's unbounded peak RSS)."""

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
if sys.argv[1] == "bound":
    assert memory.bound_heap() and memory.bound_heap()  # idempotent
block = np.ones(16 << 20, np.uint8)
del block  # glibc now raises its mmap threshold to 16 MiB, unless it was fixed
before = libc.mallinfo2().hblkhd
block = np.ones(8 << 20, np.uint8)
print((libc.mallinfo2().hblkhd - before) >> 20)
"""


def mapped_mib(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", PROBE, mode], capture_output=True, text=True, check=True
    )
    return int(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_large_blocks_stay_mapped_after_bound_heap():
    assert mapped_mib("default") == 0  # the 8 MiB block came from the heap
    assert mapped_mib("bound") == 8  # its own mapping: unmapped, returned, when freed
