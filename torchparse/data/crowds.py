"""Canvases of several people made from single-person labelled images, ground truth known.

:class:`CrowdCanvases` sets ``n`` people (each a crop of one labelled image around its figure)
at random sizes and places on one canvas, for measuring how well a parser finds every person in
a photo (:func:`torchparse.evaluation.metrics.score_crowds`). :func:`joint_boxes` gives the
person boxes, from joints, that the canvases and the scores use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .base import JointDataset
from .parse import check_index
from .transforms import crop_to_joints

__all__ = ["Crowd", "CrowdCanvases", "joint_boxes"]


def joint_boxes(
    joints: np.ndarray,
    labelled: np.ndarray | None = None,
    margin: float = 0.1,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Each person's box from its joints: the tight box around its labelled joints, widened on
    every side by ``margin`` times the tight box's longer side, then (with ``size``) clipped to
    the image.

    Args:
        joints: ``(P, J, 2)`` joints ``(x, y)``; ``nan`` marks an unlabelled joint.
        labelled: optional ``(P, J)`` bool, False for unlabelled joints (besides ``nan``).
        margin: the widening, a fraction of the tight box's longer side, ``>= 0``.
        size: ``(H, W)`` of the image, to clip to its pixel edges ``[-0.5, W - 0.5] x
            [-0.5, H - 0.5]``; ``None``: not clipped.

    Returns:
        ``(P, 4)`` float64 ``(x0, y0, x1, y1)``, ``x0 <= x1`` and ``y0 <= y1``; a row of ``nan``
        for a person without a labelled joint.

    Convention:
        Coordinates are 0-based pixels with pixel centres at integers, ``(x, y)`` order, as in
        :class:`~torchparse.data.Example`; a box's area is ``(x1 - x0) * (y1 - y0)``, so the tight
        box of a single joint is empty.

    Examples:
        >>> import numpy as np
        >>> from torchparse.data import joint_boxes
        >>> joints = np.array([[[10.0, 20.0], [30.0, 60.0], [np.nan, np.nan]]])  # tight box 20 x 40
        >>> joint_boxes(joints, margin=0.25).tolist()  # widened by 0.25 * 40 = 10 on every side
        [[0.0, 10.0, 40.0, 70.0]]
        >>> joint_boxes(joints, margin=0.25, size=(50, 100)).tolist()  # clipped to y <= 49.5
        [[0.0, 10.0, 40.0, 49.5]]
    """
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[-1] != 2:
        raise ValueError(f"joints must have shape (P, J, 2) holding (x, y), got {joints.shape}")
    known = np.isfinite(joints).all(-1)
    if labelled is not None:
        labelled = np.asarray(labelled)
        if labelled.dtype != np.bool_ or labelled.shape != joints.shape[:2]:
            raise ValueError(
                f"labelled must be a bool array of shape (P, J) = {joints.shape[:2]}, "
                f"got {labelled.dtype} {labelled.shape}"
            )
        known &= labelled
    if not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    inside = known[..., None]
    with np.errstate(invalid="ignore"):
        low = np.where(inside, joints, np.inf).min(1)  # (P, 2)
        high = np.where(inside, joints, -np.inf).max(1)
        pad = margin * (high - low).max(-1, keepdims=True)
        boxes = np.concatenate([low - pad, high + pad], -1)
    boxes[~known.any(1)] = np.nan
    if size is not None:
        height, width = size
        if height < 1 or width < 1:
            raise ValueError(f"size must be (H, W) of at least one pixel, got {size}")
        limits = np.array([width, height, width, height], dtype=np.float64) - 0.5
        boxes = np.clip(boxes, -0.5, limits)
    return boxes


@dataclass
class Crowd:
    """One canvas of :class:`CrowdCanvases`: ``P`` people of ``J`` joints.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB.
        joints: ``(P, J, 2)`` float64 ``(x, y)`` in the canvas's pixels; ``nan`` where a joint is
            not labelled.
        labelled: ``(P, J)`` bool, False where a joint has no coordinates.
        visible: ``(P, J)`` bool, the source's visibility, and False where a person pasted later
            covers the joint.
        boxes: ``(P, 4)`` float64 ``(x0, y0, x1, y1)``, each person's :func:`joint_boxes`.
        sources: ``(P,)`` int64 the people's indices in the source data set.
        scales: ``(P,)`` float64 each person's resize factor (the geometric mean of its width's
            and height's).
        name: the canvas's name; ``source_names`` the source examples' names.

    People come in the order they were pasted: a later one lies over an earlier one where their
    rectangles overlap.

    Convention:
        0-based pixel coordinates, pixel centres at integers, ``(x, y)`` order, as in
        :class:`~torchparse.data.Example`.

    Examples:
        >>> from torchparse.data import CrowdCanvases, SyntheticFigures
        >>> crowd = CrowdCanvases(SyntheticFigures(3, image_size=(96, 80), seed=0), 1, people=(3,))[0]
        >>> crowd.num_people, crowd.joints.shape, crowd.sources.shape, len(crowd.source_names)
        (3, (3, 14, 2), (3,), 3)
    """

    image: np.ndarray
    joints: np.ndarray
    labelled: np.ndarray
    visible: np.ndarray
    boxes: np.ndarray
    sources: np.ndarray
    scales: np.ndarray
    name: str
    source_names: tuple[str, ...]

    @property
    def num_people(self) -> int:
        """``P``, the number of people on the canvas."""
        return len(self.joints)


class CrowdCanvases:
    """Canvases of several people, each person a labelled image of a source data set cropped
    around its figure, resized and placed at random: deterministic from ``seed``.

    Canvas ``i`` holds ``people[i % len(people)]`` people, distinct examples of ``source``; over
    the canvases every source example is used about equally often (each canvas takes the least
    used ones, ties broken at random). Each person is its example cropped to its labelled joints
    widened by ``margin`` (:func:`~torchparse.data.crop_to_joints`), resized by a factor drawn
    log-uniformly from ``scale_range`` (area interpolation down, linear up) and placed at a
    uniform random position with the whole crop on the canvas. A layout (every person's factor
    and position) is drawn whole and redrawn until no two crops overlap by more than
    ``max_overlap`` of the smaller one's area, ``tries`` times at most; so a layout is drawn from
    the independent draws conditioned on fitting, and canvases of many people lean to smaller
    ones where large ones do not fit.

    Background: the first person's whole source image, resized to cover the canvas (its aspect
    kept, centred), blurred by a Gaussian of ``background_blur`` times the canvas's longer side
    (its colours without its edges, so that the background adds no figure-like structure). Each
    crop is blended into it over ``feather`` pixels at its border, so that no crop's rectangle
    leaves a straight edge; people are pasted in order, a later one over an earlier one. A crop
    keeps whatever else its margin shows: a bystander of the source photo there is no labelled
    person of the canvas, and a detector that finds it scores a false detection.

    Args:
        source: the single-person :class:`~torchparse.data.JointDataset` (e.g. an
            :class:`~torchparse.data.ImageRange` of PARSE or LSP).
        count: the number of canvases.
        people: the numbers of people per canvas, cycled over the canvases.
        size: ``(H, W)`` of every canvas in pixels.
        scale_range: ``(low, high)``: the resize factors of the people (of their source size).
        margin: the crop around each figure, a fraction of its joints' box's longer side.
        box_margin: the margin of the people's :func:`joint_boxes`.
        max_overlap: the largest share of the smaller crop's area two crops may share, in
            ``[0, 1]``.
        background_blur: the background's Gaussian sigma, a fraction of the canvas's longer side.
        feather: the width in pixels of each crop's blend into the background (0: none).
        tries: layouts drawn per canvas before giving up.
        seed: the seed of every draw; canvas ``i`` depends on ``seed`` and ``i`` only (and on
            the source assignment, which depends on ``seed``, ``count`` and ``people``).

    Attributes:
        assignments: per canvas, ``(n,)`` int64 the source indices of its people.

    Raises:
        ValueError: for bad arguments, a source smaller than the largest number of people, and
            (when a canvas is read) a source example without a labelled joint or a canvas whose
            people cannot be placed in ``tries`` layouts.

    Convention:
        A canvas's joints and boxes are 0-based pixels of the canvas, pixel centres at integers,
        ``(x, y)`` order; a resize by ``f`` maps ``x`` to ``(x + 0.5) f - 0.5``.

    Examples:
        >>> from torchparse.data import CrowdCanvases, SyntheticFigures
        >>> source = SyntheticFigures(6, image_size=(96, 80), seed=0)
        >>> crowds = CrowdCanvases(source, count=4, people=(1, 2), size=(200, 260), scale_range=(0.5, 1.5))
        >>> crowd = crowds[1]
        >>> len(crowds), crowd.image.shape, crowd.joints.shape, crowd.labelled.shape, crowd.boxes.shape
        (4, (200, 260, 3), (2, 14, 2), (2, 14), (2, 4))
        >>> [c.num_people for c in crowds], bool((crowds[1].image == crowd.image).all())  # deterministic
        ([1, 2, 1, 2], True)
        >>> sorted(int(i) for c in crowds for i in c.sources)  # every source example used once
        [0, 1, 2, 3, 4, 5]
    """

    def __init__(
        self,
        source: JointDataset,
        count: int,
        people: Sequence[int] = (1, 2, 3, 4),
        size: tuple[int, int] = (600, 800),
        scale_range: tuple[float, float] = (1 / 3, 3.0),
        margin: float = 0.2,
        box_margin: float = 0.1,
        max_overlap: float = 0.1,
        background_blur: float = 0.1,
        feather: int = 4,
        tries: int = 1000,
        seed: int = 0,
    ) -> None:
        people = tuple(int(n) for n in people)
        if count < 0:
            raise ValueError(f"count must be non-negative, got {count}")
        if not people or min(people) < 1:
            raise ValueError(f"people must be a non-empty sequence of counts >= 1, got {people}")
        if len(size) != 2 or min(size) < 8:
            raise ValueError(f"size must be (H, W) of at least 8 pixels each, got {size}")
        low, high = scale_range
        if not 0 < low <= high:
            raise ValueError(f"scale_range must be (low, high) with 0 < low <= high, got {scale_range}")
        if not margin >= 0 or not box_margin >= 0:
            raise ValueError(f"margin and box_margin must be >= 0, got {margin} and {box_margin}")
        if not 0 <= max_overlap <= 1:
            raise ValueError(f"max_overlap must lie in [0, 1], got {max_overlap}")
        if not background_blur >= 0 or feather < 0 or tries < 1:
            raise ValueError(
                f"background_blur and feather must be >= 0 and tries >= 1, got {background_blur}, {feather}, {tries}"
            )
        if len(source) < max(people):
            raise ValueError(f"the source has {len(source)} examples, fewer than the {max(people)} people asked for")
        self.source = source
        self.count = int(count)
        self.people = people
        self.size = (int(size[0]), int(size[1]))
        self.scale_range = (float(low), float(high))
        self.margin = float(margin)
        self.box_margin = float(box_margin)
        self.max_overlap = float(max_overlap)
        self.background_blur = float(background_blur)
        self.feather = int(feather)
        self.tries = int(tries)
        self.seed = int(seed)
        self.joint_names = tuple(getattr(source, "joint_names", ()))
        self.mirror_map = tuple(getattr(source, "mirror_map", ()))
        self.assignments = self._assign()

    def _assign(self) -> list[np.ndarray]:
        """The source indices of every canvas: the least used examples first, ties at random."""
        rng = np.random.default_rng(self.seed)
        uses = np.zeros(len(self.source))
        out = []
        for i in range(self.count):
            n = self.people[i % len(self.people)]
            order = np.argsort(uses + rng.random(len(uses)), kind="stable")  # uses are integers
            picked = order[:n]
            uses[picked] += 1
            out.append(picked.astype(np.int64))
        return out

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> Crowd:
        i = check_index(index, self.count)
        rng = np.random.default_rng([self.seed, i])
        sources = self.assignments[i]
        examples = [self.source[int(s)] for s in sources]
        crops = []
        for s, ex in zip(sources, examples, strict=True):
            if not (np.asarray(ex.labelled, bool) & np.isfinite(ex.joints).all(-1)).any():
                raise ValueError(f"source example {int(s)} ({ex.name}) has no labelled joint: it has no figure to crop")
            crops.append(crop_to_joints(ex, self.margin))
        shapes = [c.image.shape[:2] for c in crops]
        sizes, corners = self._layout(shapes, rng, i)
        height, width = self.size
        canvas = self._background(examples[0].image)
        joints, visible, scales, rects = [], [], [], []
        for crop, (h, w), (top, left) in zip(crops, sizes, corners, strict=True):
            source_h, source_w = crop.image.shape[:2]
            shrink = h * w < source_h * source_w
            image = cv2.resize(crop.image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            alpha = _feather_mask(h, w, self.feather)[..., None]
            region = canvas[top : top + h, left : left + w].astype(np.float32)
            canvas[top : top + h, left : left + w] = np.rint(alpha * image + (1 - alpha) * region).astype(np.uint8)
            factor = np.array([w / source_w, h / source_h])
            joints.append((np.asarray(crop.joints, np.float64) + 0.5) * factor - 0.5 + np.array([left, top]))
            visible.append(np.asarray(crop.visible, bool).copy())
            scales.append(float(np.sqrt(factor.prod())))
            rects.append((left - 0.5, top - 0.5, left + w - 0.5, top + h - 0.5))
        for k in range(len(crops)):
            for x0, y0, x1, y1 in rects[k + 1 :]:
                x, y = joints[k][:, 0], joints[k][:, 1]
                with np.errstate(invalid="ignore"):
                    visible[k] &= ~((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))
        joints_array = np.stack(joints)
        labelled = np.stack([np.asarray(c.labelled, bool) for c in crops])
        return Crowd(
            image=canvas,
            joints=joints_array,
            labelled=labelled,
            visible=np.stack(visible) & labelled,
            boxes=joint_boxes(joints_array, labelled, self.box_margin, (height, width)),
            sources=sources.copy(),
            scales=np.array(scales),
            name=f"crowd_{self.seed}_{i:05d}.png",
            source_names=tuple(ex.name for ex in examples),
        )

    def _layout(
        self, shapes: list[tuple[int, int]], rng: np.random.Generator, index: int
    ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """Every crop's resized ``(h, w)`` and its ``(top, left)`` on the canvas."""
        height, width = self.size
        low, high = (math.log(v) for v in self.scale_range)
        for _ in range(self.tries):
            factors = np.exp(rng.uniform(low, high, len(shapes)))
            sizes = [(max(1, round(h * f)), max(1, round(w * f))) for (h, w), f in zip(shapes, factors, strict=True)]
            if any(h > height or w > width for h, w in sizes):
                continue
            corners = [(int(rng.integers(0, height - h + 1)), int(rng.integers(0, width - w + 1))) for h, w in sizes]
            if self._fits(sizes, corners):
                return sizes, corners
        raise ValueError(
            f"canvas {index}: could not place {len(shapes)} people on a {height} x {width} canvas in {self.tries} "
            f"layouts (scale_range {self.scale_range}, max_overlap {self.max_overlap}): make the canvas larger, "
            "the scales smaller or max_overlap larger"
        )

    def _fits(self, sizes: list[tuple[int, int]], corners: list[tuple[int, int]]) -> bool:
        for a in range(len(sizes)):
            for b in range(a):
                (ha, wa), (ta, la) = sizes[a], corners[a]
                (hb, wb), (tb, lb) = sizes[b], corners[b]
                across = max(0, min(la + wa, lb + wb) - max(la, lb))
                down = max(0, min(ta + ha, tb + hb) - max(ta, tb))
                if across * down > self.max_overlap * min(ha * wa, hb * wb):
                    return False
        return True

    def _background(self, image: np.ndarray) -> np.ndarray:
        height, width = self.size
        source_h, source_w = image.shape[:2]
        # the centred part of the image with the canvas's aspect
        cover = max(height / source_h, width / source_w)
        h, w = min(source_h, max(1, round(height / cover))), min(source_w, max(1, round(width / cover)))
        top, left = (source_h - h) // 2, (source_w - w) // 2
        part = image[top : top + h, left : left + w]
        sigma = self.background_blur * max(height, width)
        if sigma <= 0:
            return cv2.resize(part, (width, height), interpolation=cv2.INTER_LINEAR)
        # blurred at a resolution where sigma is 2 pixels, then enlarged: the same picture, far cheaper
        shrink = min(1.0, 2.0 / sigma)
        small = (max(1, round(width * shrink)), max(1, round(height * shrink)))
        blurred = cv2.GaussianBlur(
            cv2.resize(part, small, interpolation=cv2.INTER_AREA),
            (0, 0),
            sigmaX=sigma * shrink,
            borderType=cv2.BORDER_REFLECT,
        )
        return cv2.resize(blurred, (width, height), interpolation=cv2.INTER_LINEAR)


def _feather_mask(height: int, width: int, feather: int) -> np.ndarray:
    """``(height, width)`` float32 weights of a crop: rising linearly from ``1 / (feather + 1)``
    at its border to 1 at ``feather`` pixels in."""
    ys = np.minimum(np.arange(height), np.arange(height)[::-1])
    xs = np.minimum(np.arange(width), np.arange(width)[::-1])
    inward = np.minimum(ys[:, None], xs[None, :]).astype(np.float32)
    return np.minimum(1.0, (inward + 1) / (feather + 1)).astype(np.float32)
