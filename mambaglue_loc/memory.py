"""Keep the C heap of a long matching run small and its reuse fast (glibc's malloc; a no-op
elsewhere).

Why (issue 41, measured; docs/throughput.md): with glibc's defaults the heap fragments and never
shrinks. Its mmap threshold rises each time a mapped block is freed (up to 32 MiB), so after the
first 2048 x 2048 distance matrix every later one comes from the main heap, interleaved with
small long-lived blocks: on 300 random NN-ratio pairs the main arena held 3148 MiB of which
89 MiB were in use (mallinfo2), peak RSS 3414 MiB.

What this does instead: every block below `HEAP_BLOCK_LIMIT` comes from the heap (no mapping,
no page faults when a freed block is reused) and free() never trims the heap, so a pair's
temporaries reuse the memory of the previous pair's. Small blocks carved out of a freed big one
still make the next big block extend the heap, so the resident size creeps up within a run;
`bound()` after each pair returns every free page to the system (malloc_trim(0): whole free pages
anywhere in every arena, not only at the top) once it has grown by `SLACK_MIB` since the last
time, which bounds the peak at that slack above the size after the last trim, whatever the number
of pairs. The slack, 128 MiB: with pairs side by side on worker threads the high-water mark
keeps growing (two pairs' temporaries coincide now and then), and at 256 MiB NN-ratio's peak went
from 695 MiB at 1,000 random pairs to 957 at 10,000; at 128 MiB it was 863 and 833 MiB at 1,000
and 3,000, and MambaGlue's query pairs ran as fast (80 pairs, 2 threads: 3.98-4.13 pairs/s
against 3.77-3.90 at 256 MiB). At 64 MiB, on one thread, it trimmed after nearly every MambaGlue
pair and faulted 17 k pages a pair back in (64 query pairs: 19.6 s against 14.9 s at 256 MiB).
The first fix (a fixed 4 MiB mmap threshold: big blocks mapped and
unmapped each time) bounded the peak as well but paid a page fault per 4 KiB of every big
temporary (docs/throughput.md has the figures).

The same call also bounds oneDNN's primitive cache, which PyTorch's CPU GELU fills with one
just-in-time compiled kernel per input shape (about 43 KiB each, 1,024 kept by default). With
pruning, nearly every pair brings new shapes: MambaGlue's resident size crept by ~28 MiB over
4,000 random pairs (2 threads, 1,024 keypoints), and 1,024 GELUs of distinct shapes kept 44 MiB
against 5-8 MiB with the cache at ONEDNN_CACHE_CAPACITY. It sets the environment variable oneDNN
reads when it first builds a primitive, unless the user has set it: so it takes effect only if
no oneDNN primitive ran in the process before (as in `match_features`, whose chunk matcher calls
`bound_heap` before its model runs).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

logger = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # from <malloc.h>
HEAP_BLOCK_LIMIT = 256 * 1024 * 1024  # bytes: smaller blocks come from the heap, and are reused
NEVER_TRIM = 2**31 - 1  # free() leaves the heap's top alone; trim() returns pages instead
SLACK_MIB = 128  # growth of the resident size `bound()` lets pass: about one pair's temporaries
ONEDNN_CACHE_CAPACITY = 64  # oneDNN primitives kept: a layer's shapes, not a whole run's
PAGE_BYTES = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

_libc: ctypes.CDLL | None = None
_trimmed_at = 0  # resident MiB after the last trim


def _glibc() -> ctypes.CDLL | None:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
        libc.malloc_trim.argtypes, libc.malloc_trim.restype = [ctypes.c_size_t], ctypes.c_int
    except (OSError, AttributeError):
        logger.debug("No glibc mallopt here: the heap is left to the C library's defaults")
        return None
    return libc


def bound_heap() -> bool:
    """Set this process's malloc to reuse heap blocks and never trim on free (once); whether
    it was set. Returns False (and changes nothing) where the C library is not glibc. Also
    bounds oneDNN's primitive cache (see above), whatever the C library.

    Setting either option explicitly also turns glibc's dynamic thresholds off (mallopt(3)).
    Call `bound()` after each unit of work (or `trim()`), or the freed pages stay with the
    process.
    """
    global _libc, _trimmed_at
    os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", str(ONEDNN_CACHE_CAPACITY))
    if _libc is not None:
        return True
    libc = _glibc()
    if libc is None:
        return False
    reuse = libc.mallopt(M_MMAP_THRESHOLD, HEAP_BLOCK_LIMIT) == 1
    if reuse and libc.mallopt(M_TRIM_THRESHOLD, NEVER_TRIM) == 1:
        _libc, _trimmed_at = libc, _resident_mib()  # the slack counts from here
    return _libc is not None


def trim() -> None:
    """Return every free page of the heap to the system (after `bound_heap`; else nothing)."""
    global _trimmed_at
    if _libc is not None:
        _libc.malloc_trim(0)
        _trimmed_at = _resident_mib()


def bound() -> None:
    """`trim()` if the resident size grew by more than SLACK_MIB since the last trim: cheap
    enough to call after every pair (one read of /proc/self/statm)."""
    if _libc is not None and _resident_mib() > _trimmed_at + SLACK_MIB:
        trim()


def _resident_mib() -> int:
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * PAGE_BYTES >> 20
