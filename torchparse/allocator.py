"""Process-wide tuning of the C allocator for CPU inference (glibc only; scripts opt in).

Message passing creates and frees hundreds of maps of about a megabyte per pass. With glibc's
defaults each of them comes from a fresh ``mmap`` (or from heap memory trimmed back to the
system), so every new tensor first takes a page fault per 4 KiB page: on PARSE-size images
that made a sum-product pass about 1.5x slower (56 -> 37 ms measured on 2 cores).
:func:`keep_freed_memory` lets freed blocks be reused instead. It changes the whole process, so
the library never calls it on import; ``train.py``, ``eval.py``, ``python -m torchparse`` and
the benchmark do, and so may any program that parses many images.

The freed heap it keeps is not only reused: over photos of many sizes it fragments (a freed
block too small for the next photo's maps stays, and the heap grows past it), so that one
process over LSP-extended photos grew by about 0.75 MB a photo with nothing of the photos kept.
:class:`FreedMemoryLimit` bounds that: a process that parses photo after photo returns the freed
heap to the system (:func:`release_freed_memory`) whenever its resident size outgrows what its
largest photo took, so that a folder of any length parses in about the memory of its largest
photo, and the page faults of a release are paid only once in many photos.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

__all__ = ["FreedMemoryLimit", "keep_freed_memory", "release_freed_memory", "resident_bytes"]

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


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def release_freed_memory() -> bool:
    """Return the heap's freed memory to the system (glibc's ``malloc_trim(0)``): the resident size
    falls to what is in use, and the next allocations page-fault again. Returns whether it ran
    (``False`` off glibc).

    Examples:
        >>> from torchparse.allocator import release_freed_memory
        >>> isinstance(release_freed_memory(), bool)
        True
    """
    libc = _libc()
    trim = getattr(libc, "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    trim(0)
    return True


def resident_bytes() -> int | None:
    """The process's resident size in bytes (``None`` where ``/proc/self/statm`` is not there).

    Examples:
        >>> from torchparse.allocator import resident_bytes
        >>> size = resident_bytes()
        >>> size is None or size > 0
        True
    """
    try:
        with open("/proc/self/statm") as statm:
            pages = int(statm.read().split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return pages * os.sysconf("SC_PAGE_SIZE")


class FreedMemoryLimit:
    """Keeps a process that parses photo after photo within about the memory of its largest photo.

    Around each photo (:meth:`photo`, given its pixel count): before a photo larger than any
    before it, the freed heap is released, so that its resident size after it is what the
    largest photo takes; after any other photo, the freed heap is released when the resident
    size exceeds that by more than ``margin`` (a fraction). So the resident size stays under
    ``(1 + margin)`` times the largest photo's, plus one photo's maps, however many photos are
    parsed; the releases (each costs a photo's page faults) happen only as the heap fragments.

    Args:
        margin: how far the resident size may exceed the largest photo's before a release.
        resident: the resident size in bytes (default :func:`resident_bytes`; ``None``: unknown,
            nothing is done).
        release: returns the freed heap to the system (default :func:`release_freed_memory`).

    Examples:
        >>> from torchparse.allocator import FreedMemoryLimit
        >>> sizes, released = iter([500, 400, 560, 700]), []
        >>> limit = FreedMemoryLimit(0.25, resident=lambda: next(sizes), release=lambda: released.append(1))
        >>> for pixels in (1000, 10, 10, 10):  # the largest photo first: 500 bytes resident after it
        ...     with limit.photo(pixels):
        ...         pass
        >>> limit.limit, len(released)  # 625 bytes allowed: the 700 after the last photo were released
        (625.0, 2)
    """

    def __init__(
        self,
        margin: float = 0.25,
        resident: Callable[[], int | None] = resident_bytes,
        release: Callable[[], object] = release_freed_memory,
    ) -> None:
        if not margin >= 0:
            raise ValueError(f"margin must be >= 0, got {margin!r}")
        self.margin = float(margin)
        self._resident, self._release = resident, release
        self.largest = 0  # pixels of the largest photo so far
        self.limit: float | None = None  # bytes resident allowed after a photo
        self.releases = 0

    @contextmanager
    def photo(self, pixels: int) -> Iterator[None]:
        """Around the parse of one photo of ``pixels`` pixels."""
        largest = pixels > self.largest
        if largest:
            self.largest = pixels
            self._free()
        yield
        size = self._resident()
        if size is None:
            return
        if largest:
            self.limit = max(self.limit or 0.0, size * (1 + self.margin))
        elif self.limit is not None and size > self.limit:
            self._free()

    def _free(self) -> None:
        self._release()
        self.releases += 1
        logger.debug("released the freed heap (release %d)", self.releases)
