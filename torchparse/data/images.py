"""Reading users' image files: clear errors for what cannot be read, conversions for what can.

``read_rgb`` accepts 8- and 16-bit images with 1, 3 or 4 channels (grayscale is repeated, alpha
dropped, 16 bits scaled to 8) and says so in the log; it refuses missing, truncated and
undecodable files with an :class:`ImageReadError` that names the file and the reason.
``image_paths`` expands folders into their image files, and ``ImageFiles`` reads a list of them
for a :class:`torch.utils.data.DataLoader` (with worker processes), passing a failure on as a value
so that one bad file does not stop a batch run.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

__all__ = ["IMAGE_SUFFIXES", "ImageFiles", "ImageReadError", "image_paths", "read_rgb"]

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
"""File endings that :func:`image_paths` takes from a folder."""


class ImageReadError(ValueError):
    """An image file that is missing, truncated or not an image (the message names it).

    Examples:
        >>> import pathlib, tempfile
        >>> from torchparse.data import ImageReadError, read_rgb
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = pathlib.Path(d, "notes.png").write_text("not an image")
        ...     read_rgb(pathlib.Path(d, "notes.png"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchparse.data.images.ImageReadError: cannot read ...notes.png: not an image OpenCV can decode
        >>> issubclass(ImageReadError, ValueError)
        True
    """


def _truncated(data: bytes) -> str | None:
    """Why a JPEG or PNG file is cut short, or ``None`` (OpenCV decodes such files partially, silently)."""
    # (lenient: some cameras append data after the end marker, so it is looked for anywhere)
    if data[:3] == b"\xff\xd8\xff" and data.rfind(b"\xff\xd9") <= 2:
        return "truncated JPEG (no end-of-image marker)"
    if data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" not in data:
        return "truncated PNG (no IEND chunk)"
    return None


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as ``(H, W, 3)`` uint8 RGB.

    Grayscale images are repeated into three channels, an alpha channel is dropped and 16-bit
    values are scaled to 8 bits; each conversion is logged (warning) with the file name.

    Raises:
        FileNotFoundError: the file does not exist (or is a folder).
        ImageReadError: the file is empty, truncated, not an image, or of an unsupported kind.

    Examples:
        >>> import tempfile, cv2, numpy as np
        >>> from torchparse.data import read_rgb
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = cv2.imwrite(f"{d}/grey.png", np.full((5, 4), 200, np.uint8))  # one channel
        ...     image = read_rgb(f"{d}/grey.png")
        >>> image.shape, image.dtype, image[0, 0].tolist()
        ((5, 4, 3), dtype('uint8'), [200, 200, 200])
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"image not found: {path}" + (" (it is a folder)" if os.path.isdir(path) else ""))
    data = Path(path).read_bytes()
    if not data:
        raise ImageReadError(f"cannot read {path}: the file is empty")
    reason = _truncated(data)
    if reason:
        raise ImageReadError(f"cannot read {path}: {reason}")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise ImageReadError(f"cannot read {path}: not an image OpenCV can decode")
    return _to_rgb8(image, path)


def _to_rgb8(image: np.ndarray, path: str) -> np.ndarray:
    notes = []
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
        notes.append("16-bit values scaled to 8 bits")
    elif image.dtype != np.uint8:
        raise ImageReadError(f"cannot read {path}: {image.dtype} pixels are not supported (8- or 16-bit only)")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        image = cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2RGB)
        notes.append("grayscale repeated into RGB")
    elif image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        notes.append("alpha channel dropped")
    elif image.ndim == 3 and image.shape[2] == 3:
        image = image[:, :, ::-1]
    else:
        raise ImageReadError(f"cannot read {path}: images of shape {image.shape} are not supported")
    if notes:
        logger.warning("%s: %s", path, ", ".join(notes))
    return np.ascontiguousarray(image)


def image_paths(sources: Sequence[str | os.PathLike]) -> list[Path]:
    """Files as given, folders replaced by their image files (sorted by name).

    Raises:
        FileNotFoundError: a folder holds no image file (files that are missing are left for
            :func:`read_rgb` to report, so that a batch run can skip them).

    Examples:
        >>> import pathlib, tempfile
        >>> from torchparse.data import image_paths
        >>> with tempfile.TemporaryDirectory() as d:
        ...     for name in ("b.png", "a.JPG", "notes.txt"):
        ...         _ = pathlib.Path(d, name).write_bytes(b"")
        ...     print([p.name for p in image_paths([d, "missing.jpg"])])
        ['a.JPG', 'b.png', 'missing.jpg']
    """
    paths: list[Path] = []
    for source in sources:
        source = Path(source)
        if source.is_dir():
            found = sorted(p for p in source.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
            if not found:
                raise FileNotFoundError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder {source}")
            paths.extend(found)
        else:
            paths.append(source)
    return paths


class ImageFiles:
    """Images of a list of files for a DataLoader: item ``i`` is ``(path, image, error)`` with the
    RGB uint8 image, or ``None`` and the reason it could not be read.

    Examples:
        >>> import tempfile, cv2, numpy as np
        >>> from torchparse.data import ImageFiles
        >>> with tempfile.TemporaryDirectory() as d:
        ...     _ = cv2.imwrite(f"{d}/a.png", np.zeros((6, 8, 3), np.uint8))
        ...     files = ImageFiles([f"{d}/a.png", f"{d}/missing.png"])
        ...     (_, image, error), (_, none, reason) = files[0], files[1]
        >>> len(files), image.shape, error, none, reason.startswith("image not found")
        (2, (6, 8, 3), None, None, True)
    """

    def __init__(self, paths: Sequence[str | os.PathLike]) -> None:
        self.paths = [Path(p) for p in paths]

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> tuple[str, np.ndarray | None, str | None]:
        path = self.paths[index]
        try:
            return str(path), read_rgb(path), None
        except (OSError, ImageReadError) as err:
            return str(path), None, str(err)
