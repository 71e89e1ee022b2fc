"""A compiled PyTorch operator for the most likely pose on the CPU: ``torchparse::window_max``.

A max-plus correlation of a ``(B, T, H, W)`` map with an ``L``-tap kernel is, in torch
operations, ``L`` whole-map additions and maxima: memory-bound, and most of the time of the MAP
pass. The operator (``csrc/maxplus.cpp``) does the same arithmetic in one sweep (the running
maximum stays in registers), on torch's thread pool, and gives the same numbers bit for bit;
without it a full parse of the shipped model takes about 18 % longer (``bench/native_share.py``).

It is built on first use by :func:`torch.utils.cpp_extension.load` (a C++ compiler and ninja
are needed) into torch's extension cache (``$TORCH_EXTENSIONS_DIR``), one build per source and
processor, with ``-march=native`` or, where the compiler refuses it, without; without a compiler
or ninja, or with ``TORCHPARSE_NATIVE=0``, :func:`available` is ``False`` and the torch
operations run instead (on every other device they always do). Nothing here is needed for
gradients: it serves inference only.
"""

from __future__ import annotations

import functools
import hashlib
import logging
import os
import platform
import shutil
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor

__all__ = ["available", "window_max"]

logger = logging.getLogger(__name__)

_SOURCE = Path(__file__).parents[1] / "csrc" / "maxplus.cpp"
_lock = threading.Lock()


def available() -> bool:
    """Whether the operator can be used (building and loading it on the first call).

    Examples:
        >>> isinstance(available(), bool)
        True
    """
    return _loaded()


@functools.lru_cache(maxsize=1)
def _loaded() -> bool:
    if os.environ.get("TORCHPARSE_NATIVE", "1") == "0":
        logger.debug("TORCHPARSE_NATIVE=0: the MAP's max-plus taps run as torch operations")
        return False
    if _registered():  # loaded already in this process
        return True
    from torch.utils import cpp_extension

    _find_ninja()
    failure: Exception | None = None
    key = _build_key()
    default_root = cpp_extension.get_default_build_root()
    if not any(_built(f"torchparse_maxplus_{name}_{key}", default_root) for name in ("native", "portable")):
        # a build takes 10-30 s, which would otherwise pass without a word in a first parse
        logger.info(
            "compiling the native operator torchparse::window_max once for this processor (about 20 s; "
            "kept in torch's extension cache, TORCHPARSE_NATIVE=0 skips it)"
        )
    # -march=native first; a compiler that refuses it builds the portable flags instead
    for name, flags in (("native", ["-march=native"]), ("portable", [])):
        try:
            with _lock:
                cpp_extension.load(
                    name=f"torchparse_maxplus_{name}_{key}",
                    sources=[str(_SOURCE)],
                    extra_cflags=["-O3", "-fno-fast-math", *flags],
                    is_python_module=False,
                    verbose=False,
                )
            break
        except Exception as err:  # no compiler, no ninja, a refused flag: try the next, then torch ops
            failure = err
    else:
        logger.warning("the max-plus operator could not be built (%s): torch operations are used instead", failure)
        return False
    return _registered()


def _built(name: str, default_root: str) -> bool:
    """Whether torch's extension cache holds a built library of the extension ``name``
    (``default_root``: ``cpp_extension.get_default_build_root()``)."""
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    if root is None:
        # cpp_extension's own layout of its default root: one folder per Python and accelerator
        accelerator = "cpu" if torch.version.cuda is None else f"cu{torch.version.cuda.replace('.', '')}"
        if torch.version.hip is not None:
            accelerator = f"rocm{torch.version.hip.replace('.', '')}"
        python = f"py{sys.version_info.major}{sys.version_info.minor}{getattr(sys, 'abiflags', '')}"
        root = os.path.join(default_root, f"{python}_{accelerator}")
    return any(Path(root, name).glob("*.so"))


def _registered() -> bool:
    """Whether ``torchparse::window_max`` is registered with the dispatcher."""
    try:
        torch.ops.torchparse.window_max  # noqa: B018 (resolving the name is the check)
    except (AttributeError, RuntimeError):
        return False
    return True


def _find_ninja() -> None:
    """Put the ``ninja`` of the Python package on ``PATH`` when none is there (an environment used
    without activating it), as the extension build runs it by name."""
    if shutil.which("ninja") is not None:
        return
    try:
        import ninja
    except ImportError:
        return
    os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])
    logger.debug("ninja from %s", ninja.BIN_DIR)


def _build_key() -> str:
    """What a build depends on besides its source's contents (which the extension cache checks
    itself): the processor, as ``-march=native`` builds for this one, and the source's place, so
    that two copies of torchparse (two checkouts, two environments) do not rebuild each other's."""
    flags = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                flags = line
                break
    except OSError:
        pass
    key = f"{platform.machine()} {flags} {torch.__version__} {_SOURCE.resolve()}"
    return hashlib.sha256(key.encode()).hexdigest()[:12]


def window_max(ext: Tensor, taps: Tensor, n: int, offsets: Sequence[int]) -> Tensor:
    """``out[c, r, p, i] = max_q taps[q] + ext[c, r, p + offsets[c % len(offsets)] + q, i]``.

    Args:
        ext: contiguous CPU ``(planes, rows, n_ext, inner)``, float32 or float64, padded so that
            every index read lies inside it, holding no NaN and no ``+inf`` (``-inf`` is fine).
        taps: ``(L,)``, no NaN and no ``+inf`` (converted to ``ext``'s dtype).
        n: outputs per line.
        offsets: non-negative offsets, one per plane ``c % len(offsets)``.

    Returns:
        ``(planes, rows, n, inner)``. Bad shapes, dtypes or offsets raise ``RuntimeError``
        naming the problem.

    Examples:
        >>> ext = torch.tensor([0.0, 5.0, 1.0, 4.0, 2.0, 3.0]).view(1, 1, 6, 1)
        >>> taps = torch.tensor([0.0, -1.0])
        >>> expected = torch.maximum(ext[:, :, :5] + taps[0], ext[:, :, 1:] + taps[1])  # the definition, n = 5
        >>> expected.flatten().tolist(), not available() or torch.equal(window_max(ext, taps, 5, [0]), expected)
        ([4.0, 5.0, 3.0, 4.0, 2.0], True)
    """
    if not available():
        raise RuntimeError("the max-plus operator is not available (see torchparse.core.native)")
    return torch.ops.torchparse.window_max(ext, taps.to(ext.dtype), int(n), [int(v) for v in offsets])
