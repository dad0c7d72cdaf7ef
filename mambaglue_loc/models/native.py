"""Compile and load the CPU kernels, `mamba_kernel.c`, `attention_kernel.c` and
`assignment_kernel.c`, with the system C compiler, as one library.

`mamba_branch()`, `attention()` and `assignment_maxima()` return a kernel as a ctypes function
(the call releases the GIL), or None where env `MAMBAGLUE_NATIVE=0`, no compiler is found (`$CC`,
else `cc` or `gcc`) or it fails; then one log line says that they fall back to PyTorch.
`attention()` is also None on a CPU with neither AVX-512 (BF16 or VNNI) nor AVX2. It is decided
once per process.

The library is cached in `$XDG_CACHE_HOME/mambaglue_loc` (default `~/.cache/mambaglue_loc`), a
fresh temporary directory where that is not writable, under a name keyed by the source, the
compiler, the flags and the CPU. The target is -march=native; env `MAMBAGLUE_MARCH` names
another (e.g. x86-64-v3: AVX2 only), which the tests use to check the kernels of other CPU kinds
on this one. It is built under a temporary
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

SOURCES = [
    Path(__file__).with_name(name)
    for name in ("mamba_kernel.c", "attention_kernel.c", "assignment_kernel.c")
]
BASE_FLAGS = ["-O3", "-ffast-math", "-fPIC"]
# Linked in a separate step, without -ffast-math: gcc < 13 would link crtfastmath.o into the
# library, which turns on flush-to-zero for the whole process when the library is loaded.
LINK_FLAGS = ["-shared", "-lm"]

ATTENTION_KINDS = ("bf16", "int8", "fp32")  # in order of preference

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


def compile_flags() -> list[str]:
    return [*BASE_FLAGS, f"-march={os.environ.get('MAMBAGLUE_MARCH') or 'native'}"]


def _build(cc: list[str]) -> Path:
    """The compiled library, from the cache or compiled now; raises where compilation fails."""
    sources = [source.read_bytes() for source in SOURCES]
    flags = compile_flags()
    key = hashlib.sha256(repr((sources, cc, flags, LINK_FLAGS, _cpu())).encode())
    cache = _cache_dir()
    library = cache / f"kernels-{key.hexdigest()[:16]}.so"
    if library.exists():
        return library
    with tempfile.TemporaryDirectory(dir=cache) as work:
        objects = [str(Path(work, source.stem + ".o")) for source in SOURCES]
        lib = Path(work, "kernels.so")
        commands = [
            [*cc, *flags, "-c", str(source), "-o", obj]
            for source, obj in zip(SOURCES, objects, strict=True)
        ]
        for command in [*commands, [*cc, *objects, "-o", str(lib), *LINK_FLAGS]]:
            subprocess.run(command, check=True, capture_output=True, text=True, timeout=120)
        os.replace(lib, library)
    return library


@functools.cache
def _load() -> ctypes.CDLL | None:
    if os.environ.get("MAMBAGLUE_NATIVE") == "0":
        logger.info("MAMBAGLUE_NATIVE=0: the Mamba branch and attention fall back to PyTorch")
        return None
    cc = _compiler()
    if cc is None:
        logger.warning(
            "no C compiler found ($CC, cc, gcc): the Mamba branch and attention fall back "
            "to PyTorch"
        )
        return None
    try:
        library = ctypes.CDLL(str(_build(cc)))
    except (OSError, subprocess.SubprocessError) as error:
        lines = str(error).splitlines()
        if isinstance(error, subprocess.CalledProcessError):  # the compiler's first error
            lines = [line for line in error.stderr.splitlines() if "error" in line] or lines
        logger.warning(
            "native kernels unavailable (%s): the Mamba branch and attention fall back to PyTorch",
            lines[0],
        )
        return None
    branch = library.mambaglue_mamba_branch
    pointer, size = ctypes.c_void_p, ctypes.c_long
    branch.argtypes = [*[pointer] * 11, size, pointer, *[size] * 6, pointer, pointer, size]
    branch.restype = ctypes.c_int
    library.mambaglue_mamba_lanes.restype = ctypes.c_long
    for kind in ATTENTION_KINDS:
        attention = getattr(library, f"mambaglue_attention_{kind}")
        attention.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_long] * 4 + [ctypes.c_float]
        attention.restype = ctypes.c_int
    maxima = library.mambaglue_assignment_maxima
    maxima.argtypes = [pointer] * 7 + [size] * 3 + [pointer]
    maxima.restype = ctypes.c_int
    return library


def _library() -> ctypes.CDLL | None:
    with _lock:
        return _load()


@functools.cache
def assignment_maxima():
    """The row and column maxima of the match assignment `f(sim, c0, c1, values0, indices0,
    values1, indices1, batch, M, N, work) -> 0` (see assignment_kernel.c), or None: no
    library."""
    library = _library()
    return None if library is None else library.mambaglue_assignment_maxima


@functools.cache
def mamba_branch():
    """The fused Mamba branch `f(u0, conv_w, conv_b, x_w, dt_w, dt_b, A2, D, start, length, out,
    stride, work, rows, segments, d, n, R, K, parallel, thread_num, threads) -> status` (see
    mamba_kernel.c), taking data pointers, sizes and `openmp()`, or None: fall back to
    PyTorch."""
    library = _library()
    return None if library is None else library.mambaglue_mamba_branch


@functools.cache
def attention(kind: str | None = None):
    """The attention `f(q, k, v, out, batch, M, N, dim, scale) -> status` (see
    attention_kernel.c) with `kind` ("bf16": AVX-512-BF16, "int8": AVX-512-VNNI, "fp32": AVX2) dot
    products; by default the first of ATTENTION_KINDS this CPU has (bf16 keeps more of the matches).
    None: no library, or a CPU without those instructions."""
    library = _library()
    if library is None:
        return None
    for name in ATTENTION_KINDS if kind is None else (kind,):
        kernel = getattr(library, f"mambaglue_attention_{name}")
        if kernel(None, None, None, None, 0, 0, 0, 0, 1.0) != -1:  # -1: not built for this CPU
            return kernel
    logger.info("no %s attention on this CPU: PyTorch's fp32 kernel runs", kind or "native")
    return None


@functools.cache
def openmp() -> tuple[int | None, int | None]:
    """The addresses of `GOMP_parallel` and `omp_get_thread_num` in the GNU OpenMP runtime that
    PyTorch's CPU threads run on, for the Mamba branch to split its sequences over those
    threads; (None, None) where PyTorch runs on another (the branch then takes one thread)."""
    import torch

    if "OpenMP" not in torch.__config__.parallel_info():
        return None, None
    try:
        with open("/proc/self/maps") as f:
            loaded = {line.split()[-1] for line in f if "libgomp" in line.rsplit("/", 1)[-1]}
    except OSError:
        return None, None
    torch_lib = str(Path(torch.__file__).parent / "lib")
    for path in sorted(loaded, key=lambda p: not p.startswith(torch_lib)):  # torch's first
        try:
            runtime = ctypes.CDLL(path)
            return tuple(
                ctypes.cast(getattr(runtime, name), ctypes.c_void_p).value
                for name in ("GOMP_parallel", "omp_get_thread_num")
            )
        except (OSError, AttributeError):
            continue
    return None, None


VECTOR_UNITS = {16: "AVX-512", 8: "AVX2", 4: "SSE"}


def _attention_path(kind: str | None) -> str:
    if kind is None:
        return "PyTorch fp32"
    if kind == "fp32":
        return "native fp32 kernel on one thread, PyTorch's on more"
    return f"native {kind} dot products"


def paths() -> str:
    """Which CPU paths run, for benchmark reports: e.g. "Mamba branch: native, 8 floats a
    vector (AVX2); attention: PyTorch fp32"."""
    library = _library()
    if library is None:
        return "Mamba branch and attention: PyTorch (no native kernels)"
    lanes = library.mambaglue_mamba_lanes()
    unit = VECTOR_UNITS.get(lanes, "")
    kernel = attention()
    kind = next(
        (k for k in ATTENTION_KINDS if kernel is getattr(library, f"mambaglue_attention_{k}")), None
    )
    return (
        f"Mamba branch: native, {lanes} floats a vector ({unit}); attention under precision "
        f"auto: {_attention_path(kind)}"
    )


def clear() -> None:
    """Forget the decisions: the next call builds or loads again (tests)."""
    for cached in (_load, mamba_branch, attention, assignment_maxima, openmp):
        cached.cache_clear()
