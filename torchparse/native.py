"""The max-plus taps of the most likely pose as a small C kernel on the CPU.

A max-plus correlation of a ``(B, T, H, W)`` map with an ``L``-tap kernel is, in torch
operations, ``L`` whole-map additions and maxima: memory-bound, and most of the time of the MAP
pass. The kernel in ``maxplus.c`` does the same arithmetic in one sweep (the running maximum stays
in the cache), and gives the same numbers bit for bit.

It is compiled on first use with the system's C compiler (``$CC``, else ``cc``/``gcc``), into
``$TORCHPARSE_CACHE`` (default ``~/.cache/torchparse``), keyed by the source, the compiler and the
processor; without a compiler, or with ``TORCHPARSE_NATIVE=0``, :func:`available` is ``False`` and
message passing runs the torch loop instead (on every other device it always does). Nothing here
is needed for gradients: it serves inference only.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["available", "window_max"]

logger = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("maxplus.c")
_PORTABLE = ["-O3", "-shared", "-fPIC", "-fno-fast-math"]
_FLAG_SETS = ([*_PORTABLE, "-march=native"], _PORTABLE)  # the second for compilers refusing -march=native
_DTYPES = {torch.float32: "window_max_f32", torch.float64: "window_max_f64"}
_lock = threading.Lock()


def available() -> bool:
    """Whether the compiled kernel can be used (compiling it on the first call)."""
    return _library() is not None


def window_max(ext: Tensor, taps: Tensor, n: int, offsets: Sequence[int]) -> Tensor:
    """``out[c, r, p, i] = max_q taps[q] + ext[c, r, p + offsets[c % len(offsets)] + q, i]``.

    Args:
        ext: contiguous CPU ``(planes, rows, n_ext, inner)``, float32 or float64, padded so that
            every index read lies inside it, holding no NaN and no ``+inf`` (``-inf`` is fine).
        taps: ``(L,)`` of the same dtype, no NaN and no ``+inf``.
        n: outputs per line.
        offsets: non-negative offsets, one per plane ``c % len(offsets)``.

    Returns:
        ``(planes, rows, n, inner)``.
    """
    library = _library()
    if library is None:
        raise RuntimeError("the compiled max-plus kernel is not available (see torchparse.native)")
    if ext.dim() != 4 or not ext.is_contiguous() or ext.device.type != "cpu" or ext.dtype not in _DTYPES:
        raise ValueError(f"ext must be a contiguous 4-d float32/float64 CPU tensor, got {ext.dtype} {tuple(ext.shape)}")
    planes, rows, n_ext, inner = ext.shape
    taps = taps.to(ext.dtype).contiguous()
    length = taps.shape[0]
    offsets = [int(v) for v in offsets]
    if length < 1 or n < 1 or not offsets or planes % len(offsets):
        raise ValueError(f"need taps, outputs and one offset per plane modulo a period, got {length}, {n}, {offsets}")
    if min(offsets) < 0 or max(offsets) + n + length - 1 > n_ext:
        raise ValueError(f"offsets {offsets}, n = {n} and {length} taps reach outside a line of {n_ext}")
    starts = torch.tensor(offsets, dtype=torch.int64)
    out = ext.new_empty(planes, rows, n, inner)
    pointers = ext.data_ptr(), out.data_ptr(), taps.data_ptr()
    sizes = length, planes, rows, n_ext, n, inner
    getattr(library, _DTYPES[ext.dtype])(*pointers, *sizes, starts.data_ptr(), len(starts))
    return out


@functools.cache
def _library() -> ctypes.CDLL | None:
    if os.environ.get("TORCHPARSE_NATIVE", "1") == "0":
        logger.debug("TORCHPARSE_NATIVE=0: the max-plus taps run as torch operations")
        return None
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        logger.info("no C compiler found: the max-plus taps run as torch operations (slower MAP on the CPU)")
        return None
    with _lock:
        library, error = None, None
        for flags in _FLAG_SETS:
            try:
                library = ctypes.CDLL(str(_compiled(compiler, flags)))
                break
            except (OSError, RuntimeError, subprocess.SubprocessError) as failure:  # RuntimeError: no home folder
                error = failure
        if library is None:
            logger.warning("the max-plus kernel could not be built (%s): torch operations are used instead", error)
            return None
    arguments = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 6 + [ctypes.c_void_p, ctypes.c_int64]
    for name in _DTYPES.values():
        function = getattr(library, name)
        function.argtypes, function.restype = arguments, None
    return library


def _compiled(compiler: str, flags: list[str]) -> Path:
    """The shared library for this source, compiler, flags and processor, built once (atomically,
    so that concurrent processes never load a half-written file)."""
    key = hashlib.sha256()
    key.update(_SOURCE.read_bytes())
    key.update(" ".join([compiler, *flags, platform.machine(), platform.system()]).encode())
    key.update(_processor_flags().encode())
    cache = Path(os.environ.get("TORCHPARSE_CACHE") or Path.home() / ".cache" / "torchparse")
    path = cache / f"maxplus-{key.hexdigest()[:16]}.so"
    if path.exists():
        return path
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as scratch:
        built = Path(scratch) / path.name
        subprocess.run([compiler, *flags, str(_SOURCE), "-o", str(built)], check=True, capture_output=True, timeout=120)
        os.replace(built, path)
    logger.debug("compiled %s", path)
    return path


def _processor_flags() -> str:
    """What ``-march=native`` depends on: a library built for one processor may not run on another
    sharing the cache."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()
