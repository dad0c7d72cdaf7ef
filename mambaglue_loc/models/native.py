"""Compile and load the fused selective scan, `scan_kernel.c`, with the system C compiler.

`load()` returns the kernel as a ctypes function (the call releases the GIL), or None where
env `MAMBAGLUE_NATIVE=0`, no compiler is found (`$CC`, else `cc` or `gcc`) or it fails; then
one log line says that the scan falls back to PyTorch. It is decided once per process.

The library is cached in `$XDG_CACHE_HOME/mambaglue_loc` (default `~/.cache/mambaglue_loc`), a
fresh temporary directory where that is not writable, under a name keyed by the source, the
compiler, the flags and the CPU (the flags are -march=native). It is built under a temporary
name and renamed into place, so concurrent processes never load a partial file.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

logger = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("scan_kernel.c")
COMPILE_FLAGS = ["-O3", "-ffast-math", "-march=native", "-fPIC"]
# Linked in a separate step, without -ffast-math: gcc < 13 would link crtfastmath.o into the
# library, which turns on flush-to-zero for the whole process when the library is loaded.
LINK_FLAGS = ["-shared", "-lm"]

_lock = threading.Lock()


def _compiler() -> list[str] | None:
    if os.environ.get("CC"):
        return shlex.split(os.environ["CC"])
    found = shutil.which("cc") or shutil.which("gcc")
    return [found] if found else None


def _cpu() -> str:
    """What -march=native depends on: the CPU's feature flags."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _cache_dir() -> Path:
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "mambaglue_loc"
    try:
        root.mkdir(parents=True, exist_ok=True)
        if os.access(root, os.W_OK):
            return root
    except OSError:
        pass
    return Path(tempfile.mkdtemp(prefix="mambaglue_loc-"))


def _build(cc: list[str]) -> Path:
    """The compiled library, from the cache or compiled now; raises where compilation fails."""
    source = SOURCE.read_bytes()
    key = hashlib.sha256(repr((source, cc, COMPILE_FLAGS, LINK_FLAGS, _cpu())).encode())
    cache = _cache_dir()
    library = cache / f"scan_kernel-{key.hexdigest()[:16]}.so"
    if library.exists():
        return library
    with tempfile.TemporaryDirectory(dir=cache) as work:
        obj, lib = Path(work, "scan_kernel.o"), Path(work, "scan_kernel.so")
        for command in (
            [*cc, *COMPILE_FLAGS, "-c", str(SOURCE), "-o", str(obj)],
            [*cc, str(obj), "-o", str(lib), *LINK_FLAGS],
        ):
            subprocess.run(command, check=True, capture_output=True, text=True, timeout=120)
        os.replace(lib, library)
    return library


@functools.cache
def _load():
    if os.environ.get("MAMBAGLUE_NATIVE") == "0":
        logger.info("MAMBAGLUE_NATIVE=0: the selective scan falls back to PyTorch")
        return None
    cc = _compiler()
    if cc is None:
        logger.warning(
            "no C compiler found ($CC, cc, gcc): the selective scan falls back to PyTorch"
        )
        return None
    try:
        kernel = ctypes.CDLL(str(_build(cc))).mambaglue_selective_scan
    except (OSError, subprocess.SubprocessError) as error:
        lines = str(error).splitlines()
        if isinstance(error, subprocess.CalledProcessError):  # the compiler's first error
            lines = [line for line in error.stderr.splitlines() if "error" in line] or lines
        logger.warning(
            "native selective scan unavailable (%s): the scan falls back to PyTorch", lines[0]
        )
        return None
    kernel.argtypes = [ctypes.c_void_p] * 8 + [ctypes.c_long] * 4
    kernel.restype = None
    return kernel


def load():
    """The fused scan `f(u, delta, A2, B, C, D, y, h, batch, L, d, n)` (see scan_kernel.c),
    taking data pointers and sizes, or None: fall back to PyTorch."""
    with _lock:
        return _load()
