"""Pictures: a model's part filters (the paper's Fig. 6) and parses of images (Figs. 2-4)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
from torch import Tensor

from ..core.crf import TreeCRF

__all__ = ["filter_image", "parse_colour_image", "parse_figure", "part_colours", "save_filter_image", "save_rgb"]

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
        crf: the model; reads ``crf.filter_bank.filters[i]`` ``(C_i, h_i, w_i)`` and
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

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.evaluation.viz import filter_image
        >>> crf = tp.TreeCRF(tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)]), 1, num_orientations=4)
        >>> image = filter_image(crf, scale=4)
        >>> image.ndim, image.dtype, int((image == 128).all(-1).sum())  # new filters: (3*2 + 2*2) * 4 * 4 mid-grey
        (3, dtype('uint8'), 160)
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or scale < 1:
        raise ValueError(f"scale must be a positive integer, got {scale!r}")
    if channels not in ("all", "mean", "first"):
        raise ValueError(f"channels must be 'all', 'mean' or 'first', got {channels!r}")
    if normalize not in ("tile", "part", "global"):
        raise ValueError(f"normalize must be 'tile', 'part' or 'global', got {normalize!r}")
    scale = int(scale)
    names = list(crf.skeleton.names)
    filters = [f.detach().cpu().double().numpy() for f in crf.filter_bank.filters]  # (C, h, w) each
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

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import cv2
        >>> import torchparse as tp
        >>> from torchparse.evaluation.viz import filter_image, save_filter_image
        >>> crf = tp.TreeCRF(tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)]), 1, num_orientations=4)
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_filter_image(crf, Path(folder) / "filters.png", scale=2)
        ...     path.name, cv2.imread(str(path)).shape == filter_image(crf, scale=2).shape
        ('filters.png', True)
    """
    path = Path(path)
    image = filter_image(crf, **kwargs)  # type: ignore[arg-type]
    save_rgb(image, path, "the filter image")
    logger.info("wrote the filter image (%d x %d) to %s", image.shape[1], image.shape[0], path)
    return path


# -- parses ----------------------------------------------------------------------------------------

_PALETTE = (
    (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
    (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (220, 190, 255),
    (170, 110, 40), (255, 250, 200), (128, 0, 0), (170, 255, 195), (128, 128, 0), (255, 215, 180),
)  # fmt: skip


def part_colours(num_parts: int) -> np.ndarray:
    """A distinct RGB colour per part, ``(K, 3)`` uint8 (the palette repeats after 18 parts).

    Examples:
        >>> from torchparse.evaluation.viz import part_colours
        >>> part_colours(3).tolist()
        [[230, 25, 75], [60, 180, 75], [255, 225, 25]]
        >>> colours = part_colours(20)
        >>> colours.shape, colours[18].tolist() == colours[0].tolist()
        ((20, 3), True)
    """
    return np.array([_PALETTE[i % len(_PALETTE)] for i in range(num_parts)], dtype=np.uint8)


def parse_colour_image(maps: Tensor | np.ndarray, colours: np.ndarray | None = None) -> np.ndarray:
    """Colour-coded parse of one image: parse maps ``(K, H, W)`` in ``[0, 1]`` -> RGB uint8
    ``(H, W, 3)``, each pixel the sum of the parts' colours weighted by their coverage (black =
    background), as the paper's Figs. 2-4.

    Examples:
        >>> import torch
        >>> from torchparse.evaluation.viz import parse_colour_image
        >>> maps = torch.zeros(2, 4, 5)  # K = 2 parts
        >>> maps[1, :2] = 1.0  # part 1 covers the top two rows
        >>> image = parse_colour_image(maps)
        >>> image.shape, image[0, 0].tolist(), image[3, 0].tolist()  # part 1's colour; black background
        ((4, 5, 3), [60, 180, 75], [0, 0, 0])
    """
    maps = maps.detach().cpu().numpy() if isinstance(maps, Tensor) else np.asarray(maps)
    if maps.ndim != 3:
        raise ValueError(f"parse maps must be (K, H, W), got {maps.shape}")
    colours = part_colours(maps.shape[0]) if colours is None else colours
    blend = np.einsum("khw,kc->hwc", maps.astype(np.float64), colours.astype(np.float64))
    return np.clip(np.rint(blend), 0, 255).astype(np.uint8)


def _draw_sticks(canvas: np.ndarray, segments: np.ndarray, colours: np.ndarray, thickness: int) -> None:
    for (a, b), colour in zip(segments, colours, strict=True):
        p = (round(float(a[0])), round(float(a[1])))
        q = (round(float(b[0])), round(float(b[1])))
        cv2.line(canvas, p, q, tuple(int(c) for c in colour), thickness, cv2.LINE_AA)


def parse_figure(
    image: np.ndarray,
    maps: Tensor | np.ndarray,
    best: np.ndarray,
    samples: np.ndarray | None = None,
    titles: tuple[str, str, str, str] = ("input", "parse", "best pose", "samples"),
) -> np.ndarray:
    """The paper's Fig. 4 for one image: input, parse map, MAP pose, sampled poses, side by side.

    Args:
        image: RGB uint8 ``(H, W, 3)``.
        maps: parse maps ``(K, H, W)``.
        best: the MAP pose's part axes ``(K, 2, 2)`` (see :func:`~torchparse.parsing.pose.part_axes`).
        samples: optional sampled poses' axes ``(n, K, 2, 2)``.

    Returns:
        RGB uint8 ``(H + title, 4 W + gaps, 3)``.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.viz import parse_figure
        >>> image, maps = np.zeros((40, 30, 3), np.uint8), np.zeros((2, 40, 30))
        >>> best = np.array([[[15.0, 5.0], [15.0, 20.0]], [[15.0, 20.0], [25.0, 30.0]]])  # K = 2 axes (x, y)
        >>> figure = parse_figure(image, maps, best, samples=best[None].repeat(3, 0))
        >>> figure.shape, figure.dtype  # 16 rows of titles, 4 panels and 3 gaps of 4 pixels
        ((56, 132, 3), dtype('uint8'))
    """
    colours = part_colours(len(best))
    height, width = image.shape[:2]
    thickness = max(1, round(min(height, width) / 80))
    pose = image.copy()
    _draw_sticks(pose, best, colours, thickness + 1)
    drawn = (image.astype(np.float64) * 0.5).astype(np.uint8)
    for sample in [] if samples is None else samples:
        _draw_sticks(drawn, sample, colours, thickness)
    panels = [image, parse_colour_image(maps, colours), pose, drawn]
    title_height, gap = 16, 4
    out = np.full((height + title_height, 4 * width + 3 * gap, 3), 255, np.uint8)
    for k, (panel, title) in enumerate(zip(panels, titles, strict=True)):
        x0 = k * (width + gap)
        out[title_height:, x0 : x0 + width] = panel
        cv2.putText(out, title, (x0 + 2, title_height - 4), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def save_rgb(image: np.ndarray, path: str | Path, what: str = "the image") -> Path:
    """Write an RGB uint8 image with OpenCV; raises :class:`OSError` naming ``what`` if it cannot.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import cv2
        >>> import numpy as np
        >>> from torchparse.evaluation.viz import save_rgb
        >>> red = np.zeros((4, 6, 3), np.uint8)
        >>> red[..., 0] = 255
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = save_rgb(red, Path(folder) / "red.png")
        ...     cv2.imread(str(path))[0, 0].tolist()  # OpenCV reads it back as BGR
        [0, 0, 255]
    """
    path = Path(path)
    try:
        ok = cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    except cv2.error as error:
        raise OSError(f"could not write {what} to {path}: {error}") from error
    if not ok:
        raise OSError(f"could not write {what} to {path}")
    return path
