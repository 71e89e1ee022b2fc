"""Two small C kernels for inference on the CPU: the max-plus taps of the most likely pose, and
the orientation sum of the parse maps.

A max-plus correlation of a ``(B, T, H, W)`` map with an ``L``-tap kernel is, in torch
operations, ``L`` whole-map additions and maxima: memory-bound, and most of the time of the MAP
pass. The kernel in ``maxplus.c`` does the same arithmetic in one sweep (the running maximum stays
in the cache), and gives the same numbers bit for bit. The parse maps' sum over orientations of
marginal spectra times rectangle spectra is bound by reading the rectangles' spectra; the kernel
in ``paintsum.c`` reads half of them, each once for two products (the rectangles at ``t`` and
``t + T/2`` are point reflections of each other), in the same arithmetic up to rounding.

They are compiled on first use with the system's C compiler (``$CC``, else ``cc``/``gcc``), into
``$TORCHPARSE_CACHE`` (default ``~/.cache/torchparse``), keyed by the sources, the compiler and
the processor; without a compiler, or with ``TORCHPARSE_NATIVE=0``, :func:`available` is
``False`` and the torch operations run instead (on every other device they always do). Nothing
here is needed for gradients: it serves inference only.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["available", "blocked", "paint_sum", "reflected_phases", "window_max"]

logger = logging.getLogger(__name__)

_SOURCES = tuple(Path(__file__).with_name(name) for name in ("maxplus.c", "paintsum.c"))
_PORTABLE = ["-O3", "-shared", "-fPIC", "-fno-fast-math"]
_FLAG_SETS = ([*_PORTABLE, "-march=native"], _PORTABLE)  # the second for compilers refusing -march=native
_DTYPES = {torch.float32: "window_max_f32", torch.float64: "window_max_f64"}
_PAINT = {torch.complex64: "paint_sum_f32", torch.complex128: "paint_sum_f64"}
# the kernels' blocks of frequencies (paintsum.c's BLOCK) and their largest number of phases
PAINT_BLOCK, PAINT_MAX_PHASES = 64, 16
# how far (in units of eps) a rectangle at t + T/2 may be from that at t turned by pi for the
# half-spectra sum: the rotation's rounding (0 in float32 here, 1e-16 in float64), below that of
# the transforms themselves
REFLECTION_ROUNDING = 8
_lock = threading.Lock()


def available() -> bool:
    """Whether the compiled kernels can be used (compiling them on the first call)."""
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


def paint_sum(spectrum: Tensor, masks: Tensor, ramps: Tensor, flip: Tensor) -> Tensor:
    """The parse maps' orientation sum from half the rectangles' spectra (see ``paintsum.c``):
    ``out[b, k, p] = sum_{t < T/2} spectrum[b, k, t] * M[k, t, p]
    + ramps[k, p] * sum_{t < T/2} spectrum[b, k, t + T/2] * conj(M[k, t, q])`` over ``q`` with
    ``flip[k, q] = p``.

    Args:
        spectrum: contiguous CPU ``(B, K, T, F)`` complex64/complex128 (``T`` even).
        masks: the spectra ``M``, planar and blocked: ``(K, blocks, T/2, S, 2, PAINT_BLOCK)`` real
            of the matching precision, ``blocks * PAINT_BLOCK >= F`` (zero-padded).
        ramps: ``(K, blocks, S, 2, PAINT_BLOCK)`` likewise.
        flip: long ``(K, S)``, a permutation of the ``S <= PAINT_MAX_PHASES`` phases per part.

    Returns:
        ``(B, K, S, F)`` of the spectrum's dtype.
    """
    library = _library()
    if library is None:
        raise RuntimeError("the compiled kernels are not available (see torchparse.native)")
    if spectrum.dim() != 4 or spectrum.dtype not in _PAINT or spectrum.device.type != "cpu":
        raise ValueError(f"spectrum must be a 4-d complex CPU tensor, got {spectrum.dtype} {tuple(spectrum.shape)}")
    batch, parts, num_t, freqs = spectrum.shape
    real = spectrum.real.dtype
    blocks, phases = -(-freqs // PAINT_BLOCK), flip.shape[-1]
    if num_t % 2 or phases > PAINT_MAX_PHASES or tuple(flip.shape) != (parts, phases) or flip.dtype != torch.int64:
        raise ValueError(
            f"need an even T, at most {PAINT_MAX_PHASES} phases and a long flip (K, S); got {num_t}, "
            f"{phases}, {flip.dtype} {tuple(flip.shape)}"
        )
    expected = {
        "masks": (masks, (parts, blocks, num_t // 2, phases, 2, PAINT_BLOCK)),
        "ramps": (ramps, (parts, blocks, phases, 2, PAINT_BLOCK)),
    }
    for name, (tensor, shape) in expected.items():
        if tuple(tensor.shape) != shape or tensor.dtype != real or not tensor.is_contiguous():
            raise ValueError(f"{name} must be contiguous {real} {shape}, got {tensor.dtype} {tuple(tensor.shape)}")
    if not torch.equal(flip.sort(-1).values, torch.arange(phases).expand(parts, phases)):  # the kernel indexes by it
        raise ValueError(f"flip must hold a permutation of the {phases} phases per part, got {flip.tolist()}")
    spectrum, flip = spectrum.contiguous(), flip.contiguous()
    out = spectrum.new_empty(batch, parts, phases, freqs)
    pointers = spectrum.data_ptr(), masks.data_ptr(), ramps.data_ptr(), flip.data_ptr(), out.data_ptr()
    if getattr(library, _PAINT[spectrum.dtype])(*pointers, batch, parts, num_t // 2, phases, freqs):
        raise RuntimeError(f"paint_sum refused {phases} phases (the kernel holds at most {PAINT_MAX_PHASES})")
    return out


def reflected_phases(step: int, size: tuple[int, int], centre2: tuple[int, int]) -> tuple[list[int], Tensor]:
    """How the polyphase spectra of a 2-d signal turned by pi about ``centre2 / 2`` (twice the
    centre, per axis) follow from the signal's own: phase ``p = a * step + b`` of the turned
    signal is ``ramps[p]`` times the conjugate of phase ``source[p]``'s spectrum, on the circular
    grid ``size = (P, Q)`` (rfft2 layout, ``(P, Q//2 + 1)``).

    Along an axis the turned phase ``a`` is phase ``r = (c2 - a) mod s`` reversed and shifted by
    ``q = (c2 - a - r) / s`` cells, whose spectrum is ``exp(-2 pi i k q / P)`` times the conjugate.

    Returns:
        ``source`` (``step * step`` phase indices) and ``ramps`` complex128 ``(s*s, P, Q//2 + 1)``.
    """
    rows, cols = (
        torch.arange(size[0], dtype=torch.float64)[:, None],
        torch.arange(size[1] // 2 + 1, dtype=torch.float64),
    )
    per_axis = [[((c2 - a) % step, (c2 - a - (c2 - a) % step) // step) for a in range(step)] for c2 in centre2]
    source, ramps = [], []
    for ra, qa in per_axis[0]:
        for rb, qb in per_axis[1]:
            source.append(ra * step + rb)
            angle = -2 * math.pi * (rows * qa / size[0] + cols * qb / size[1])
            ramps.append(torch.polar(torch.ones_like(angle), angle))
    return source, torch.stack(ramps)


def blocked(x: Tensor) -> Tensor:
    """The layout :func:`paint_sum` reads: complex ``x`` ``(K, ..., F)`` as real
    ``(K, blocks, ..., 2, PAINT_BLOCK)``, planar (real row, imaginary row), the frequencies
    zero-padded to whole blocks."""
    planar = torch.view_as_real(x.resolve_conj()).movedim(-1, -2)
    freqs = planar.shape[-1]
    padded = F.pad(planar, (0, -(-freqs // PAINT_BLOCK) * PAINT_BLOCK - freqs)).unflatten(-1, (-1, PAINT_BLOCK))
    return padded.movedim(-2, 1).contiguous()


@functools.cache
def _library() -> ctypes.CDLL | None:
    if os.environ.get("TORCHPARSE_NATIVE", "1") == "0":
        logger.debug("TORCHPARSE_NATIVE=0: the MAP's max-plus taps and the parse maps run as torch operations")
        return None
    compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        logger.info("no C compiler found: the MAP and the parse maps run as torch operations (slower on the CPU)")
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
            logger.warning("the C kernels could not be built (%s): torch operations are used instead", error)
            return None
    arguments = [ctypes.c_void_p] * 3 + [ctypes.c_int64] * 6 + [ctypes.c_void_p, ctypes.c_int64]
    for name in _DTYPES.values():
        function = getattr(library, name)
        function.argtypes, function.restype = arguments, None
    for name in _PAINT.values():
        function = getattr(library, name)
        function.argtypes, function.restype = [ctypes.c_void_p] * 5 + [ctypes.c_int64] * 5, ctypes.c_int
    return library


def _compiled(compiler: str, flags: list[str]) -> Path:
    """The shared library for these sources, compiler, flags and processor, built once
    (atomically, so that concurrent processes never load a half-written file)."""
    key = hashlib.sha256()
    for source in _SOURCES:
        key.update(source.read_bytes())
    key.update(" ".join([compiler, *flags, platform.machine(), platform.system()]).encode())
    key.update(_processor_flags().encode())
    cache = Path(os.environ.get("TORCHPARSE_CACHE") or Path.home() / ".cache" / "torchparse")
    path = cache / f"native-{key.hexdigest()[:16]}.so"
    if path.exists():
        return path
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as scratch:
        built = Path(scratch) / path.name
        command = [compiler, *flags, *map(str, _SOURCES), "-o", str(built)]
        subprocess.run(command, check=True, capture_output=True, timeout=120)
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
