"""Keep the C heap of a long matching run bounded (glibc's malloc; a no-op elsewhere).

Why (issue 41, measured; docs/throughput.md): glibc raises its mmap threshold each time a
block it had mmapped is freed (the "dynamic mmap threshold", up to 32 MiB). After the first
2048 x 2048 distance matrix (16 MiB) is freed, every later temporary of that size comes from
the main heap instead of its own mapping, and that heap fragments and never shrinks: on 300
random pairs with NN-ratio the main arena held 3148 MiB of which 89 MiB were in use
(mallinfo2), peak RSS 3414 MiB; with the threshold fixed at 256 KiB the arena stayed at 112 MiB,
peak 444 MiB.
Setting M_MMAP_THRESHOLD explicitly turns the dynamic adjustment off (mallopt(3)), so large
blocks are always mapped and unmapped on free, whatever thread allocates them.
Why 4 MiB, not lower: a mapping costs page faults each time it is touched afresh. MambaGlue at
2048 keypoints (1 thread, 5 pairs, CPU time) took 992/889 ms per pair at 256 KiB (98k faults a
pair) against 779/765 ms with glibc's defaults and 765/809 ms at 4 MiB (31k faults): 4 MiB maps
the big blocks (NN's 16 MiB distance matrices, attention scores) and leaves the 1-2 MiB
activations to the heap, which reuses them.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

logger = logging.getLogger(__name__)

M_MMAP_THRESHOLD = -3  # from <malloc.h>
MMAP_THRESHOLD = 4 * 1024 * 1024  # bytes: blocks this large or larger get their own mapping

_done = False


def bound_heap() -> bool:
    """Fix glibc's mmap threshold at MMAP_THRESHOLD for this process (once); whether it was set.

    Returns False (and changes nothing) where the C library is not glibc.
    """
    global _done
    if _done:
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        logger.debug("No glibc mallopt here: the heap is left to the C library's defaults")
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    _done = mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    return _done
