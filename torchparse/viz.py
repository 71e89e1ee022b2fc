"""Pictures of a model's part filters, in the style of the paper's Fig. 6."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from .crf import TreeCRF

__all__ = ["filter_image", "save_filter_image"]

logger = logging.getLogger(__name__)

_BACKGROUND = (60, 80, 130)  # RGB; not a grey, so it cannot be mistaken for a weight
_TEXT = (255, 255, 255)
_ANCHOR = (255, 200, 0)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_FONT_SCALE = 0.35
_MARGIN = 6


def _tile(weights: np.ndarray, peak: float, scale: int) -> np.ndarray:
    """``(h, w)`` weights -> uint8 grey ``(h*scale, w*scale)``: 0 -> 128, +peak -> 255, -peak -> 1."""
    grey = 128.0 + 127.0 * (weights / peak if peak > 0 else np.zeros_like(weights))
    grey = np.clip(np.rint(grey), 1, 255).astype(np.uint8)
    return np.repeat(np.repeat(grey, scale, 0), scale, 1)


def _label_lines(name: str) -> list[str]:
    return [w for w in name.replace("_", " ").split(" ") if w] or [name]


def filter_image(crf: TreeCRF, scale: int = 4, channels: str = "all", normalize: str = "tile") -> np.ndarray:
    """A grid picture of every part's filter ``beta_i``: light = positive, dark = negative.

    One column per part, in the skeleton's order, with the part's name under it (split into
    lines at underscores). Each tile shows the filter ``(h, w)`` upright as stored: row 0, the
    anchor end, at the top (a tick above the tile marks the anchor column ``w // 2``), so the part
    hangs downwards as at orientation 0. Grey levels are symmetric about zero: weight 0 is
    mid-grey (128), ``+m`` is 255 and ``-m`` is 1, with ``m`` the largest absolute weight of the
    tile (``normalize="tile"``), of the part over all its channels (``"part"``) or of the whole
    model (``"global"``); an all-zero tile is plain mid-grey. Pixels are enlarged ``scale`` times
    by nearest neighbour. The background is a dull blue, never a grey.

    Args:
        crf: the model; reads ``crf.parts[i].filter`` ``(C_i, h_i, w_i)`` and
            ``crf.skeleton.names``.
        scale: enlargement factor, a positive integer.
        channels: ``"all"`` (row ``r`` of tiles shows channel ``r`` of each part's filter, i.e.
            feature channel ``crf.part_channels[i][r]``; parts with fewer channels leave the
            cell empty), ``"mean"`` (one row, the mean over channels) or ``"first"`` (channel 0).
        normalize: ``"tile"``, ``"part"`` or ``"global"``: the scope of ``m`` above.

    Returns:
        uint8 RGB image ``(height, width, 3)``.

    Raises:
        ValueError: for a bad ``scale``, ``channels`` or ``normalize``.
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    if channels not in ("all", "mean", "first"):
        raise ValueError(f"channels must be 'all', 'mean' or 'first', got {channels!r}")
    if normalize not in ("tile", "part", "global"):
        raise ValueError(f"normalize must be 'tile', 'part' or 'global', got {normalize!r}")
    scale = int(scale)
    names = list(crf.skeleton.names)
    filters = [part.filter.detach().cpu().double().numpy() for part in crf.parts]  # (C, h, w) each
    if channels == "mean":
        filters = [f.mean(0, keepdims=True) for f in filters]
    elif channels == "first":
        filters = [f[:1] for f in filters]
    peaks_global = max(float(np.abs(f).max()) for f in filters)

    rows = max(f.shape[0] for f in filters)
    cell_h = max(f.shape[1] for f in filters) * scale
    (_, text_h), baseline = cv2.getTextSize("Ag", _FONT, _FONT_SCALE, 1)
    line_h = text_h + baseline + 2
    lines = [_label_lines(n) for n in names]
    col_w = [
        max(f.shape[2] * scale, *(cv2.getTextSize(s, _FONT, _FONT_SCALE, 1)[0][0] for s in ls)) + 2 * _MARGIN
        for f, ls in zip(filters, lines, strict=True)
    ]
    tick = max(2, scale // 2)
    row_h = cell_h + tick + 1 + _MARGIN
    height = _MARGIN + rows * row_h + max(len(ls) for ls in lines) * line_h + _MARGIN
    width = sum(col_w)
    out = np.empty((height, width, 3), dtype=np.uint8)
    out[:] = _BACKGROUND

    x0 = 0
    for f, ls, cw in zip(filters, lines, col_w, strict=True):
        part_peak = float(np.abs(f).max())
        _, h, w = f.shape
        left = x0 + (cw - w * scale) // 2
        for r in range(f.shape[0]):
            peak = {"tile": float(np.abs(f[r]).max()), "part": part_peak, "global": peaks_global}[normalize]
            top = _MARGIN + r * row_h + tick + 1
            out[top : top + h * scale, left : left + w * scale] = _tile(f[r], peak, scale)[..., None]
            ax = left + (w // 2) * scale
            out[top - tick - 1 : top - 1, ax : ax + scale] = _ANCHOR
        y = _MARGIN + rows * row_h + text_h
        for s in ls:
            (tw, _), _ = cv2.getTextSize(s, _FONT, _FONT_SCALE, 1)
            cv2.putText(out, s, (x0 + (cw - tw) // 2, y), _FONT, _FONT_SCALE, _TEXT, 1, cv2.LINE_AA)
            y += line_h
        x0 += cw
    return out


def save_filter_image(crf: TreeCRF, path: str | Path, **kwargs: object) -> Path:
    """Write :func:`filter_image` to ``path`` with OpenCV (RGB converted to BGR).

    Args:
        crf: the model.
        path: the file to write; its extension picks the format, and it should be ``.png``
            (lossless; JPEG would blur the weights).
        **kwargs: passed to :func:`filter_image` (``scale``, ``channels``, ``normalize``).

    Returns:
        The path written.

    Raises:
        OSError: when OpenCV cannot write the file (missing folder, unknown extension).
    """
    path = Path(path)
    image = filter_image(crf, **kwargs)  # type: ignore[arg-type]
    try:
        ok = cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    except cv2.error as error:
        raise OSError(f"could not write the filter image to {path}: {error}") from error
    if not ok:
        raise OSError(f"could not write the filter image to {path}")
    logger.info("wrote the filter image (%d x %d) to %s", image.shape[1], image.shape[0], path)
    return path
