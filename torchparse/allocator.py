"""Process-wide tuning of the C allocator for CPU inference (glibc only; scripts opt in).

Message passing creates and frees hundreds of maps of about a megabyte per pass. With glibc's
defaults each of them comes from a fresh ``mmap`` (or from heap memory trimmed back to the
system), so every new tensor first takes a page fault per 4 KiB page: on PARSE-size images
that made a sum-product pass about 1.5x slower (56 -> 37 ms measured on 2 cores).
:func:`keep_freed_memory` lets freed blocks be reused instead. It changes the whole process, so
the library never calls it on import; ``train.py``, ``eval.py``, ``python -m torchparse`` and
the benchmark do, and so may any program that parses many images.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import sys

__all__ = ["keep_freed_memory"]

logger = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# glibc's largest allowed mmap threshold on 64-bit systems (blocks beyond it are mapped anyway)
_MMAP_THRESHOLD_MAX = 32 * 2**20


def keep_freed_memory(trim_threshold: int = 2**30) -> bool:
    """Serve blocks up to 32 MiB from the heap and keep up to ``trim_threshold`` bytes of freed
    heap for reuse rather than returning them to the system.

    The process's resident size then stays near its peak instead of shrinking after each
    parse. Returns whether the settings were applied (``False`` off glibc, e.g. on macOS or
    with musl, where nothing changes).

    Examples:
        >>> from torchparse.allocator import keep_freed_memory
        >>> applied = keep_freed_memory()  # True on glibc (most Linux systems), False elsewhere
        >>> isinstance(applied, bool)
        True
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    applied = bool(mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD_MAX)) and bool(
        mallopt(_M_TRIM_THRESHOLD, min(int(trim_threshold), 2**31 - 1))
    )
    logger.debug("malloc: mmap threshold 32 MiB, trim threshold %d bytes: %s", trim_threshold, applied)
    return applied
