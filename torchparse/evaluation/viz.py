"""Pictures: a model's part filters (the paper's Fig. 6) and parses of images (Figs. 2-4)."""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
from torch import Tensor

from ..core.crf import TreeCRF
from .calibration import expected_calibration_error, reliability

__all__ = [
    "figure_scale",
    "filter_image",
    "parse_colour_image",
    "parse_figure",
    "parse_overlay",
    "part_colours",
    "reliability_diagram",
    "save_filter_image",
    "save_rgb",
]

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


def parse_overlay(
    image: np.ndarray, maps: Tensor | np.ndarray, colours: np.ndarray | None = None, opacity: float = 0.7
) -> np.ndarray:
    """The parse map blended over the photo: RGB uint8 ``(H, W, 3)``.

    The photo is turned grey (so that the parts' colours are the only colours) and each pixel is
    mixed with the coverage-weighted mean colour of the parts over it, ``opacity`` times its
    total coverage (clipped to 1): where no part is, the grey photo shows unchanged.

    Args:
        image: RGB uint8 ``(H, W, 3)``.
        maps: parse maps ``(K, H, W)`` in ``[0, 1]``.
        colours: ``(K, 3)`` RGB (default :func:`part_colours`).
        opacity: the colour's weight at full coverage, in ``[0, 1]``.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.viz import parse_overlay
        >>> image, maps = np.full((4, 5, 3), 100, np.uint8), np.zeros((2, 4, 5))
        >>> maps[1, :2] = 1.0  # part 1 covers the top two rows
        >>> out = parse_overlay(image, maps, opacity=0.5)
        >>> out[0, 0].tolist(), out[3, 0].tolist()  # half part 1's (60, 180, 75), half grey; the grey photo
        ([80, 140, 88], [100, 100, 100])
    """
    maps = maps.detach().cpu().numpy() if isinstance(maps, Tensor) else np.asarray(maps)
    if maps.ndim != 3 or maps.shape[1:] != image.shape[:2]:
        raise ValueError(f"parse maps must be (K, H, W) with the image's H, W {image.shape[:2]}, got {maps.shape}")
    colours = part_colours(maps.shape[0]) if colours is None else colours
    return _blend(_grey(image), *_parse_layer(maps, colours, opacity))


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)


def _parse_layer(maps: np.ndarray, colours: np.ndarray, opacity: float) -> tuple[np.ndarray, np.ndarray]:
    """The parse map as a colour layer: ``alpha * hue`` ``(H, W, 3)`` and ``alpha`` ``(H, W, 1)``, float32."""
    maps = maps.astype(np.float32)
    coverage = maps.sum(0)
    mixed = np.einsum("khw,kc->hwc", maps, colours.astype(np.float32))  # = coverage * mean colour
    alpha = opacity * np.clip(coverage, 0.0, 1.0)
    return mixed * (alpha / np.maximum(coverage, 1e-6))[..., None], alpha[..., None]


def _blend(base: np.ndarray, layer: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(base.astype(np.float32) * (1 - alpha) + layer), 0, 255).astype(np.uint8)


def _stick(canvas: np.ndarray, axis: np.ndarray, colour, thickness: int, opacity: float, outline: bool) -> None:
    """Draw one part's axis ``(2, 2)`` (pixel ``(x, y)``, sub-pixel accurate) into ``canvas`` at
    ``opacity``, blending only the stick's own box."""
    if not np.isfinite(axis).all() or opacity <= 0:
        return
    height, width = canvas.shape[:2]
    pad = thickness + 3
    x0, y0 = (max(0, int(np.floor(v)) - pad) for v in axis.min(0))
    x1, y1 = (min(side, int(np.ceil(v)) + pad + 1) for v, side in zip(axis.max(0), (width, height), strict=True))
    if x1 <= x0 or y1 <= y0:
        return  # outside the picture
    box = canvas[y0:y1, x0:x1]
    drawn = box.copy()
    # 4 fractional bits: the stick is placed to a sixteenth of a pixel
    p, q = ((round((x - x0) * 16), round((y - y0) * 16)) for x, y in axis)
    if outline:  # a dark rim keeps a stick visible on a light or same-coloured background
        cv2.line(drawn, p, q, (20, 20, 20), thickness + 2, cv2.LINE_AA, 4)
    cv2.line(drawn, p, q, tuple(int(c) for c in colour), thickness, cv2.LINE_AA, 4)
    cv2.addWeighted(drawn, float(opacity), box, 1.0 - float(opacity), 0.0, dst=box)


def figure_scale(height: int, panel_height: int = 400) -> float:
    """The default enlargement of a photo ``height`` pixels tall in :func:`parse_figure`: up to
    ``panel_height`` pixels, a larger photo kept at its own size (never shrunk or blown up).

    Examples:
        >>> from torchparse.evaluation.viz import figure_scale
        >>> figure_scale(200), figure_scale(224), figure_scale(1200)
        (2.0, 1.7857142857142858, 1.0)
    """
    return max(1.0, panel_height / max(1, height))


def parse_figure(
    image: np.ndarray,
    maps: Tensor | np.ndarray,
    best: np.ndarray,
    samples: np.ndarray | None = None,
    titles: Sequence[str] | None = None,
    *,
    names: Sequence[str] | None = None,
    confidence: Sequence[float] | np.ndarray | None = None,
    scale: float = 1.0,
    sample_opacity: float = 0.45,
    note: str | None = None,
    boxes: np.ndarray | None = None,
) -> np.ndarray:
    """The paper's Fig. 4 for one image, as a report figure: the photo, the parse map over it, the
    MAP pose over it and (when given) sampled poses over it, side by side, with a legend.

    Every panel is the photo enlarged ``scale`` times (bicubic); the sticks are drawn at that
    size, not enlarged. The parse panel is :func:`parse_overlay`. In the pose panel each part's
    stick is drawn with opacity ``0.2 + 0.8 * confidence`` (so an unsure part is visibly
    fainter; all opaque without ``confidence``); the samples are thin and translucent
    (``sample_opacity`` each). The legend under the panels names each part in its colour, with
    its confidence as a percentage when given, and ``note`` (if any) on a line of its own.

    Several people are drawn with ``best`` ``(P, K, 2, 2)`` (one MAP pose each), ``confidence``
    ``(P, K)`` and ``boxes`` ``(P, 4)``: each person's box is outlined in a colour of its own and
    numbered ``1 .. P`` in the pose panel (the legend then names the parts without confidences).

    Args:
        image: RGB uint8 ``(H, W, 3)``.
        maps: parse maps ``(K, H, W)``.
        best: the MAP pose's part axes ``(K, 2, 2)`` (see :func:`~torchparse.parsing.pose.part_axes`),
            or ``(P, K, 2, 2)`` for ``P`` people.
        samples: optional sampled poses' axes ``(n, K, 2, 2)`` (``None`` or ``n = 0``: no panel).
        titles: the panels' titles, one per panel (4 may be given without samples: the last is unused).
        names: the ``K`` part names for the legend (default ``part 0``, ``part 1``, ...).
        confidence: ``(K,)`` each part's confidence in ``[0, 1]`` (e.g.
            :func:`~torchparse.core.distribution.part_confidence`).
        scale: enlargement of the photo, ``>= 1`` for a small one (see :func:`figure_scale`).
        sample_opacity: the opacity of each sampled pose's sticks, in ``(0, 1]``.
        note: a line of text under the legend (e.g. the entropy).
        boxes: optional ``(P, 4)`` boxes ``(x0, y0, x1, y1)`` of the people, outlined and numbered.

    Returns:
        RGB uint8 ``(titles + H s + legend, P W s + gaps, 3)`` on white, ``P`` the panels (3 or 4);
        a title wider than its panel is wrapped onto more lines (or drawn smaller), never over
        the next panel.

    Raises:
        ValueError: for a ``scale`` or ``sample_opacity`` out of range, or sizes that do not match.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.viz import parse_figure
        >>> image, maps = np.zeros((40, 30, 3), np.uint8), np.zeros((2, 40, 30))
        >>> best = np.array([[[15.0, 5.0], [15.0, 20.0]], [[15.0, 20.0], [25.0, 30.0]]])  # K = 2 axes (x, y)
        >>> figure = parse_figure(image, maps, best, samples=best[None].repeat(3, 0), names=["body", "tail"])
        >>> figure.dtype, figure.shape[1]  # 4 panels 30 pixels wide, 3 gaps of 4
        (dtype('uint8'), 132)
        >>> larger = parse_figure(image, maps, best, confidence=[0.9, 0.2], scale=2.0)
        >>> larger.shape[1]  # 3 panels (no samples) 60 pixels wide, 2 gaps of 8
        196
        >>> boxes = np.array([[10.0, 3, 27, 32], [13, 6, 29, 35]])  # two people, numbered 1 and 2
        >>> two = parse_figure(image, maps, np.stack([best, best + 3]), boxes=boxes)
        >>> two.shape == parse_figure(image, maps, best).shape
        True
    """
    best = np.asarray(best, dtype=np.float64)
    people = best if best.ndim == 4 else best[None]
    num_parts = people.shape[1]
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    if not 0 < sample_opacity <= 1:
        raise ValueError(f"sample_opacity must be in (0, 1], got {sample_opacity!r}")
    names = [f"part {i}" for i in range(num_parts)] if names is None else list(names)
    if len(names) != num_parts:
        raise ValueError(f"{len(names)} names for {num_parts} parts")
    if boxes is not None:
        boxes = np.asarray(boxes, dtype=np.float64)
        if boxes.shape != (len(people), 4):
            raise ValueError(f"boxes must be (P, 4) = {(len(people), 4)}, got {boxes.shape}")
    opacities = np.ones((len(people), num_parts))
    if confidence is not None:
        confidence = np.clip(np.asarray(confidence, dtype=np.float64), 0.0, 1.0).reshape(len(people), -1)
        if confidence.shape[1] != num_parts:
            raise ValueError(f"{confidence.shape[1]} confidences for {num_parts} parts")
        opacities = 0.2 + 0.8 * confidence
        confidence = confidence[0] if len(people) == 1 else None  # the legend's, for one person
    colours = part_colours(num_parts)
    height, width = image.shape[:2]
    out_h, out_w = max(1, round(height * scale)), max(1, round(width * scale))
    big = image if scale == 1 else cv2.resize(image, (out_w, out_h), interpolation=cv2.INTER_CUBIC)

    def placed(axes: np.ndarray) -> np.ndarray:  # pixel centres stay centres: x' = (x + 0.5) s - 0.5
        return (axes + 0.5) * np.array([out_w / width, out_h / height]) - 0.5

    maps = maps.detach().cpu().numpy() if isinstance(maps, Tensor) else np.asarray(maps)
    if maps.shape != (num_parts, height, width):
        raise ValueError(f"parse maps must be (K, H, W) = {(num_parts, height, width)}, got {maps.shape}")
    layer, alpha = _parse_layer(maps, colours, 0.7)
    if scale != 1:  # the colour layer enlarged smoothly, over the bicubic photo's detail
        layer = cv2.resize(layer, (out_w, out_h), interpolation=cv2.INTER_LINEAR)
        alpha = cv2.resize(alpha, (out_w, out_h), interpolation=cv2.INTER_LINEAR)[..., None]
    overlay = _blend(_grey(big), layer, alpha)
    thickness = max(2, round(min(out_h, out_w) / 90))
    pose = big.copy()
    for person, opacity in zip(people, opacities, strict=True):
        for axis, colour, alpha in zip(placed(person), colours, opacity, strict=True):
            _stick(pose, axis, colour, thickness, alpha, outline=True)
    if boxes is not None:
        _number_boxes(pose, placed(boxes.reshape(-1, 2, 2)).reshape(-1, 4), thickness, max(0.4, min(1.2, out_h / 650)))
    panels = [big, overlay, pose]
    if samples is not None and len(samples):
        drawn = (big.astype(np.float32) * 0.75).astype(np.uint8)  # dimmed: the thin sticks stand out
        for sample in np.asarray(samples, dtype=np.float64):
            for axis, colour in zip(placed(sample), colours, strict=True):
                _stick(drawn, axis, colour, max(1, thickness // 2), sample_opacity, outline=False)
        panels.append(drawn)
    count = len(samples) if samples is not None else 0
    if titles is None:
        unsure = " (faint: unsure)" if opacities.size and opacities.min() < 1 else ""
        titles = ["input", "parse map", f"MAP pose{unsure}", f"{count} sample{'s' * (count != 1)}"]
    titles = list(titles)
    if len(titles) < len(panels):
        raise ValueError(f"{len(titles)} titles for {len(panels)} panels")

    font = max(0.4, min(1.2, out_h / 650))
    (_, text_h), baseline = cv2.getTextSize("Ag", _FONT, font, 1)
    line_h = text_h + baseline + max(4, round(text_h * 0.6))
    gap = max(4, round(4 * scale))
    total_w = len(panels) * out_w + (len(panels) - 1) * gap
    legend = _legend(names, colours, confidence, note, total_w, font, line_h, text_h)
    # each title within its own panel: wrapped at spaces, a smaller font for a word wider than it
    fitted = [_fitted_text(title, out_w - 4, font) for title in titles[: len(panels)]]
    title_h = line_h * max(len(lines) for lines, _ in fitted)
    out = np.full((title_h + out_h + legend.shape[0], total_w, 3), 255, np.uint8)
    for k, (panel, (lines, size)) in enumerate(zip(panels, fitted, strict=True)):
        x0 = k * (out_w + gap)
        out[title_h : title_h + out_h, x0 : x0 + out_w] = panel
        for r, line in enumerate(lines):
            base = (r + 1) * line_h - baseline - 2
            cv2.putText(out, line, (x0 + 2, base), _FONT, size, (0, 0, 0), 1, cv2.LINE_AA)
    out[title_h + out_h :] = legend
    return out


def _fitted_text(text: str, width: int, font: float, smallest: float = 0.25) -> tuple[list[str], float]:
    """``text`` as lines no wider than ``width`` pixels, and the font scale they are drawn at:
    broken at spaces at ``font``; a word wider than ``width`` shrinks the font (to ``smallest``
    at most), and one wider still is cut, ending in ``.``."""
    words = text.split() or [""]

    def wide(s: str, size: float) -> int:
        return cv2.getTextSize(s, _FONT, size, 1)[0][0]

    widest = max(wide(word, font) for word in words)
    if widest > width:
        font = max(smallest, font * width / widest)
    lines: list[str] = []
    for word in words:
        while wide(word, font) > width and len(word) > 1:
            word = word[:-2] + "." if len(word) > 2 else word[:1]
        if lines and wide(f"{lines[-1]} {word}", font) <= width:
            lines[-1] = f"{lines[-1]} {word}"
        else:
            lines.append(word)
    return lines, font


def _number_boxes(canvas: np.ndarray, boxes: np.ndarray, thickness: int, font: float) -> None:
    """Outline each box ``(x0, y0, x1, y1)`` of ``boxes`` ``(P, 4)`` (the canvas's pixels) in a
    colour of its own and write its number ``1 .. P`` at its top left corner."""
    colours = part_colours(max(len(boxes), 1))
    for k, (box, colour) in enumerate(zip(boxes, colours, strict=False)):
        if not np.isfinite(box).all():
            continue
        x0, y0, x1, y1 = (round(float(v)) for v in box)
        colour = tuple(int(c) for c in colour)
        cv2.rectangle(canvas, (x0, y0), (x1, y1), colour, max(1, thickness // 2), cv2.LINE_AA)
        label = str(k + 1)
        (w, h), base = cv2.getTextSize(label, _FONT, font, 1)
        top = max(y0, h + base + 2)
        cv2.rectangle(canvas, (x0, top - h - base - 2), (x0 + w + 4, top), colour, -1)
        cv2.putText(canvas, label, (x0 + 2, top - base), _FONT, font, (255, 255, 255), 1, cv2.LINE_AA)


def _legend(
    names: list[str],
    colours: np.ndarray,
    confidence: np.ndarray | None,
    note: str | None,
    width: int,
    font: float,
    line_h: int,
    text_h: int,
) -> np.ndarray:
    """Rows of ``[swatch] name (confidence %)`` wrapped to ``width``, then ``note``: RGB on white."""
    labels = [name.replace("_", " ") for name in names]
    if confidence is not None:
        labels = [f"{label} {100 * c:.0f}%" for label, c in zip(labels, confidence, strict=True)]
    swatch, space = text_h + 2, max(8, text_h)
    entries = [(label, swatch + 4 + cv2.getTextSize(label, _FONT, font, 1)[0][0]) for label in labels]
    rows: list[list[tuple[int, str, int]]] = [[]]
    x = 4
    for k, (label, w) in enumerate(entries):
        if rows[-1] and x + w > width - 4:
            rows.append([])
            x = 4
        rows[-1].append((k, label, x))
        x += w + space
    lines = len(rows) + (1 if note else 0)
    out = np.full((lines * line_h + 4, width, 3), 255, np.uint8)
    for r, row in enumerate(rows):
        base = (r + 1) * line_h - (line_h - text_h) // 2
        for k, label, x in row:
            top = base - text_h - 1
            cv2.rectangle(out, (x, top), (x + swatch, top + swatch), tuple(int(c) for c in colours[k]), -1)
            cv2.rectangle(out, (x, top), (x + swatch, top + swatch), (90, 90, 90), 1)
            cv2.putText(out, label, (x + swatch + 4, base), _FONT, font, (0, 0, 0), 1, cv2.LINE_AA)
    if note:
        base = lines * line_h - (line_h - text_h) // 2
        cv2.putText(out, note, (4, base), _FONT, font, (60, 60, 60), 1, cv2.LINE_AA)
    return out


def save_rgb(image: np.ndarray, path: str | Path, what: str = "the image") -> Path:
    """Write an RGB uint8 image with OpenCV; raises :class:`OSError` naming ``what`` if it cannot.
    A PNG is written with the "up" filter at zlib level 1: on the parse command's pictures about
    a third smaller than OpenCV's default and a little faster to write (lossless all the same).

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
        png = path.suffix.lower() == ".png"
        options = [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP, cv2.IMWRITE_PNG_COMPRESSION, 1] if png else []
        ok = cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR), options)
    except cv2.error as error:
        raise OSError(f"could not write {what} to {path}: {error}") from error
    if not ok:
        raise OSError(f"could not write {what} to {path}")
    return path


_SERIES = ((230, 110, 40), (40, 200, 120), (240, 220, 60), (200, 90, 220))  # RGB of the 1st, 2nd, ... series


def reliability_diagram(
    panels: Mapping[str, Mapping[str, tuple]], bins: int = 10, panel_size: int = 150, columns: int = 4
) -> np.ndarray:
    """A reliability diagram: for each panel (e.g. the pooled sticks, then each part), predicted
    probability (x) against observed frequency (y) in ``bins`` equal-width bins, one line per
    series (e.g. raw and calibrated), its dots sized by the bin's count, the diagonal of perfect
    calibration, and each series' expected calibration error in the legend.

    Args:
        panels: ``{title: {series: (confidence, correct, valid)}}``; ``confidence`` and ``correct``
            of any one shape, ``valid`` a bool mask of the items to count or ``None``.
        bins: bins of :func:`~torchparse.evaluation.calibration.reliability`.
        panel_size: each panel's plot side in pixels.
        columns: panels per row.

    Returns:
        ``(H, W, 3)`` uint8 RGB (write it with :func:`save_rgb`).

    Convention:
        x grows to the right, observed frequency upwards, both from 0 to 1.

    Examples:
        >>> import numpy as np
        >>> from torchparse.evaluation.viz import reliability_diagram
        >>> conf = np.linspace(0, 1, 50)
        >>> image = reliability_diagram({"pooled": {"raw": (conf, conf > 0.5, None)}}, panel_size=100)
        >>> image.shape, image.dtype
        ((142, 130, 3), dtype('uint8'))
    """
    if not panels:
        raise ValueError("panels is empty: nothing to draw")
    if panel_size < 40 or columns < 1:
        raise ValueError(f"panel_size must be >= 40 and columns >= 1, got {panel_size} and {columns}")
    pad_left, pad_top, pad = 22, 18, 8
    series_count = max(len(s) for s in panels.values())
    legend = 12 * series_count + 4
    cell_w, cell_h = panel_size + pad_left + pad, panel_size + pad_top + legend + pad
    rows = math.ceil(len(panels) / columns)
    ncols = min(columns, len(panels))
    canvas = np.full((rows * cell_h, ncols * cell_w, 3), 255, np.uint8)
    grey, text = (190, 190, 190), (40, 40, 40)
    for k, (title, series) in enumerate(panels.items()):
        x0, y0 = (k % columns) * cell_w + pad_left, (k // columns) * cell_h + pad_top

        def point(px: float, py: float, x0=x0, y0=y0) -> tuple[int, int]:
            return round(x0 + px * panel_size), round(y0 + (1 - py) * panel_size)

        cv2.rectangle(canvas, point(0, 0), point(1, 1), grey, 1)
        for g in (0.25, 0.5, 0.75):
            cv2.line(canvas, point(g, 0), point(g, 1), (235, 235, 235), 1)
            cv2.line(canvas, point(0, g), point(1, g), (235, 235, 235), 1)
        cv2.line(canvas, point(0, 0), point(1, 1), grey, 1, cv2.LINE_AA)
        cv2.putText(canvas, title, (x0, y0 - 5), _FONT, _FONT_SCALE, text, 1, cv2.LINE_AA)
        for tick in (0, 1):
            cv2.putText(canvas, str(tick), (x0 - 10, point(0, tick)[1] + 4), _FONT, 0.3, text, 1, cv2.LINE_AA)
        for j, (label, (confidence, correct, valid)) in enumerate(series.items()):
            colour = _SERIES[j % len(_SERIES)]
            table = reliability(confidence, correct, valid, bins)
            used = table["count"] > 0
            total = max(int(table["count"].sum()), 1)
            points = [point(c, a) for c, a in zip(table["confidence"][used], table["accuracy"][used], strict=True)]
            if len(points) > 1:
                cv2.polylines(canvas, [np.array(points, np.int32)], False, colour, 1, cv2.LINE_AA)
            for (px, py), n in zip(points, table["count"][used], strict=True):
                cv2.circle(canvas, (px, py), max(2, round(2 + 6 * math.sqrt(n / total))), colour, -1, cv2.LINE_AA)
            ece = expected_calibration_error(confidence, correct, valid, bins)
            y_text = y0 + panel_size + 12 + 12 * j
            cv2.putText(canvas, f"{label}: ECE {ece:.3f} (n {total})", (x0, y_text), _FONT, 0.3, colour, 1, cv2.LINE_AA)
    return canvas
