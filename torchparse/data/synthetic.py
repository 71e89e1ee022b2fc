"""Synthetic articulated figures: a fast, deterministic, embedded data set for any :class:`PartTree`.

Every image shows one figure over clutter. Each part is a filled rotated rectangle from its
proximal to its distal end (the ends that :meth:`PartTree.part_ends` gives for the returned
joints), ``width_ratio * length`` wide, in a colour with some texture. Left/right symmetric parts
share a colour, as clothes do; the other parts get colours of their own. The background is full of
distracting edges (rectangles, bars, lines, ellipses, noise texture in random colours), so edges
alone are ambiguous and colour helps, the situation of Ramanan (NIPS 2006).

Poses are sampled by walking the tree root first from a canonical rest pose (a built-in one for
the 14 PARSE joints, a procedural one for any other tree): the root is placed at a random
position with a random tilt away from pointing down the image, every child hangs from its parent
rotated by a random joint angle, and part lengths get a global scale and small per-part jitter.

Angles follow torchparse's convention: angle 0 points down the image (+y) and positive angles turn
counter-clockwise as displayed (y down), so the direction of angle ``a`` is ``(x, y) = (sin a, cos a)``.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np

from ..core.part_tree import PartTree
from .base import Example, JointDataset

__all__ = [
    "HUMAN_ANGLE_RANGES",
    "HUMAN_REST_POSE",
    "SyntheticFigures",
    "Texture",
    "generic_rest_pose",
    "part_rectangles",
    "render_figure",
]

# Rest pose of the 14 PARSE joints, (x, y) in template units: a frontal figure (the person's left
# on the image right), arms hanging at the sides, torso 50 long from the neck to the hip midpoint.
HUMAN_REST_POSE: dict[str, tuple[float, float]] = {
    "neck": (0.0, 0.0), "head_top": (0.0, -24.0),
    "right_shoulder": (-15.0, 4.0), "left_shoulder": (15.0, 4.0),
    "right_elbow": (-19.0, 33.0), "left_elbow": (19.0, 33.0),
    "right_wrist": (-21.0, 60.0), "left_wrist": (21.0, 60.0),
    "right_hip": (-9.0, 50.0), "left_hip": (9.0, 50.0),
    "right_knee": (-11.0, 92.0), "left_knee": (11.0, 92.0),
    "right_ankle": (-12.0, 132.0), "left_ankle": (12.0, 132.0),
}  # fmt: skip

# Joint angle ranges (radians) relative to the rest pose of the parts of PartTree.human10();
# positive turns the person's left limbs outwards (their rest pose is on the image right).
HUMAN_ANGLE_RANGES: dict[str, tuple[float, float]] = {
    "torso": (0.0, 0.0), "head": (-0.35, 0.35),
    "left_upper_arm": (-0.6, 2.6), "right_upper_arm": (-2.6, 0.6),
    "left_lower_arm": (-2.3, 2.3), "right_lower_arm": (-2.3, 2.3),
    "left_upper_leg": (-0.3, 0.8), "right_upper_leg": (-0.8, 0.3),
    "left_lower_leg": (-0.6, 0.6), "right_lower_leg": (-0.6, 0.6),
}  # fmt: skip

DEFAULT_ANGLE_RANGE = 0.7  # half range (radians) of the joints of trees without a built-in table
TEXTURES = ("flat", "noise", "stripes")
DRAW_ORDERS = ("root_first", "random", "tree")


@dataclass(frozen=True)
class Texture:
    """How a part's pixels vary around its colour: a brightness factor per pixel.

    Attributes:
        kind: ``"flat"`` (exactly the colour), ``"noise"`` (factor ``1 + amplitude * N(0, 1)``
            per pixel) or ``"stripes"`` (factor ``1 +- amplitude`` in bands ``period / 2`` pixels
            wide).
        amplitude: relative brightness change.
        period: stripe period in pixels.
        across: stripes run across the part (bands along its axis) rather than along it.

    Examples:
        >>> import numpy as np
        >>> from torchparse import PartSpec, PartTree
        >>> from torchparse.data.synthetic import Texture, render_figure
        >>> stick = PartTree(["top", "bottom"], [PartSpec("stick", None, ("top",), ("bottom",), 0.4)], [0, 1])
        >>> image = render_figure(np.zeros((30, 20, 3), np.uint8), np.array([[10.0, 5.0], [10.0, 25.0]]), stick,
        ...                       np.array([[100, 100, 100]], np.uint8), textures=[Texture("stripes", 0.2, period=8.0)])
        >>> image[5:13, 10, 0].tolist()  # down the part: bands 4 pixels long, 100 * (1 + 0.2) and 100 * (1 - 0.2)
        [120, 120, 120, 120, 80, 80, 80, 80]
    """

    kind: str = "flat"
    amplitude: float = 0.0
    period: float = 6.0
    across: bool = True


# ------------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------------


def _rotation(angle: float) -> np.ndarray:
    """``(2, 2)`` matrix turning ``(x, y)`` vectors by ``angle``, counter-clockwise as displayed."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, s], [-s, c]])


def part_rectangles(ends: np.ndarray, width_ratios: Sequence[float]) -> np.ndarray:
    """Corners of the part rectangles.

    Args:
        ends: ``(K, 2, 2)`` part ends ``[part, (proximal, distal), (x, y)]``.
        width_ratios: ``K`` widths as fractions of the lengths.

    Returns:
        ``(K, 4, 2)`` corners ``(x, y)`` in order around the rectangle: proximal +side, distal
        +side, distal -side, proximal -side.

    Examples:
        >>> import numpy as np
        >>> from torchparse.data.synthetic import part_rectangles
        >>> part_rectangles(np.array([[[0.0, 0.0], [0.0, 10.0]]]), [0.4]).tolist()  # 10 long, 4 wide
        [[[2.0, 0.0], [2.0, 10.0], [-2.0, 10.0], [-2.0, 0.0]]]
    """
    ends = np.asarray(ends, dtype=np.float64)
    axis = ends[:, 1] - ends[:, 0]
    length = np.linalg.norm(axis, axis=-1, keepdims=True)
    unit = np.divide(axis, length, out=np.tile([0.0, 1.0], (len(ends), 1)), where=length > 0)
    half = unit[:, ::-1] * [1.0, -1.0] * (0.5 * length * np.asarray(width_ratios, dtype=np.float64)[:, None])
    p, d = ends[:, 0], ends[:, 1]
    return np.stack([p + half, d + half, d - half, p - half], axis=1)


def _indices(tree: PartTree, names: Sequence[str]) -> list[int]:
    return [tree.keypoints.index(n) for n in names]


def _walk(tree: PartTree) -> list[int]:
    """Parts with every parent before its children (roots first, then breadth first)."""
    order = [k for k, p in enumerate(tree.parents) if p < 0]
    for k in order:
        order.extend(c for c, p in enumerate(tree.parents) if p == k)
    if len(order) != len(tree):
        raise ValueError(f"parts {sorted(set(tree.names) - {tree.names[k] for k in order})} are on a cycle")
    return order


def _keypoint_sides(tree: PartTree) -> np.ndarray:
    """``(J,)`` side of each keypoint in the rest pose: 0 if it is its own mirror image, else +1 / -1
    (+1 for names with "left", as a frontal person's left is on the image right; else by index)."""
    sides = np.zeros(len(tree.keypoints))
    for j, m in enumerate(tree.keypoint_mirror):
        if m != j:
            name, other = tree.keypoints[j].lower(), tree.keypoints[m].lower()
            if ("left" in name) != ("left" in other):
                sides[j] = 1.0 if "left" in name else -1.0
            else:
                sides[j] = 1.0 if j < m else -1.0
    return sides


def _outwards(direction: np.ndarray) -> np.ndarray:
    """The unit normal of a direction ``(x, y)`` that points to the image right (or down), where a
    frontal figure has its +1 side (see :func:`_keypoint_sides`)."""
    normal = direction[::-1] * [1.0, -1.0]
    return -normal if (normal[0], normal[1]) < (0, 0) else normal


def generic_rest_pose(tree: PartTree, root_length: float = 40.0) -> np.ndarray:
    """A procedural rest pose for any tree, walking it root first.

    The root points down from the origin; a child whose proximal keypoints its parent does not
    place hangs from the parent's distal end (left/right keypoints at its sides). A child joined
    near its parent's proximal end points back (or sideways, for left/right parts); one joined
    further on continues the parent's direction (turned slightly outwards for left/right parts).
    Children are 0.75 times their parent's length (at least 0.3 times the root's); ends with
    several keypoints spread them across.

    Returns:
        ``(J, 2)`` keypoints ``(x, y)`` in template units (keypoints of no part at the origin).

    Examples:
        >>> from torchparse import PartSpec, PartTree
        >>> from torchparse.data.synthetic import generic_rest_pose
        >>> leg = PartTree(["hip", "knee", "foot"], [PartSpec("thigh", None, ("hip",), ("knee",)),
        ...                                          PartSpec("shin", "thigh", ("knee",), ("foot",))], [0, 1, 2])
        >>> generic_rest_pose(leg).tolist()  # the shin continues the thigh, 0.75 times as long
        [[0.0, 0.0], [0.0, 40.0], [0.0, 70.0]]
    """
    sides = _keypoint_sides(tree)
    pos = np.zeros((len(tree.keypoints), 2))
    placed = np.zeros(len(tree.keypoints), dtype=bool)
    direction = np.zeros((len(tree), 2))
    length = np.zeros(len(tree))
    ends = np.zeros((len(tree), 2, 2))
    for k in _walk(tree):
        spec, p = tree.parts[k], tree.parents[k]
        prox, dist = _indices(tree, spec.proximal), _indices(tree, spec.distal)
        if p < 0:
            base, size, hang = np.array([0.0, 1.0]), root_length, np.zeros(2)
            half = 0.5 * spec.width_ratio * root_length
        else:
            base, size, hang = direction[p], max(0.75 * length[p], 0.3 * root_length), ends[p, 1]
            half = 0.5 * tree.parts[p].width_ratio * length[p]
        across = _outwards(base)
        for j in prox:
            if not placed[j]:
                pos[j], placed[j] = hang + sides[j] * half * across, True
        anchor = pos[prox].mean(0)
        # turning by a positive angle moves towards base's plain normal; outwards may be the other way
        side = float(np.sign(sides[prox + dist].sum())) * float(np.sign((base[::-1] * [1.0, -1.0]) @ across))
        turn = 0.0 if p < 0 else side * 0.35
        if p >= 0 and np.linalg.norm(anchor - ends[p, 0]) < np.linalg.norm(anchor - ends[p, 1]):
            turn = math.pi if side == 0 else side * math.pi / 2
        d = _rotation(turn) @ base
        across = _outwards(d)
        spread = 0.3 * spec.width_ratio * size if len(dist) > 1 else 0.0
        for j in dist:
            if not placed[j]:
                pos[j], placed[j] = anchor + size * d + sides[j] * spread * across, True
        ends[k] = anchor, pos[dist].mean(0)
        axis = ends[k, 1] - ends[k, 0]
        length[k] = np.linalg.norm(axis)
        direction[k] = axis / length[k] if length[k] > 0 else d
    return pos


# ------------------------------------------------------------------------------------------------
# Drawing
# ------------------------------------------------------------------------------------------------


def _texture_factor(texture: Texture, xs: np.ndarray, ys: np.ndarray, ends: np.ndarray, rng) -> np.ndarray | None:
    """``(n,)`` float32 brightness factors of pixels ``(xs, ys)`` of a part with ends ``(2, 2)``;
    ``None`` for a flat texture."""
    if texture.kind == "flat" or texture.amplitude == 0:
        return None
    if texture.kind == "noise":
        return 1.0 + texture.amplitude * rng.standard_normal(len(xs), dtype=np.float32)
    axis = ends[1] - ends[0]
    axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
    if not texture.across:
        axis = axis[::-1] * [1.0, -1.0]
    u = (xs - ends[0, 0]) * axis[0] + (ys - ends[0, 1]) * axis[1]
    band = np.floor(2.0 * u / texture.period).astype(np.int64) % 2
    return np.where(band == 0, 1.0 + texture.amplitude, 1.0 - texture.amplitude).astype(np.float32)


def render_figure(
    background: np.ndarray,
    joints: np.ndarray,
    part_tree: PartTree,
    colours: np.ndarray,
    order: Sequence[int] | None = None,
    textures: Sequence[Texture] | None = None,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Draw a figure's parts as filled rotated rectangles over a background.

    Args:
        background: ``(H, W, 3)`` uint8 RGB, not modified.
        joints: ``(J, 2)`` keypoints ``(x, y)``, pixel centres at integers; the rectangles run
            between the ends that ``part_tree.part_ends(joints)`` gives.
        part_tree: the parts and their width ratios.
        colours: ``(K, 3)`` uint8 RGB colour per part.
        order: parts in drawing order (later ones cover earlier ones); default part order. Parts
            left out are not drawn.
        textures: a :class:`Texture` per part; default flat.
        rng: source of the noise texture; default a fixed one.

    Returns:
        ``(H, W, 3)`` uint8 RGB image.

    Examples:
        >>> import numpy as np
        >>> from torchparse import PartSpec, PartTree
        >>> from torchparse.data.synthetic import render_figure
        >>> stick = PartTree(["top", "bottom"], [PartSpec("stick", None, ("top",), ("bottom",), 0.4)], [0, 1])
        >>> joints = np.array([[10.0, 5.0], [10.0, 25.0]])  # a part 20 long down the image, 8 wide
        >>> image = render_figure(np.zeros((30, 20, 3), np.uint8), joints, stick, np.array([[255, 0, 0]], np.uint8))
        >>> image.shape, image[15, 10].tolist(), image[15, 16].tolist(), image[2, 10].tolist()
        ((30, 20, 3), [255, 0, 0], [0, 0, 0], [0, 0, 0])
    """
    ends, _ = part_tree.part_ends(joints)
    image = background.copy()
    order = range(len(part_tree)) if order is None else order
    widths = [p.width_ratio for p in part_tree.parts]
    _paint_parts(image, ends, widths, colours, order, textures, np.random.default_rng(0) if rng is None else rng)
    return image


def _paint_parts(image, ends, widths, colours, order, textures, rng) -> None:
    """Paint part rectangles in place, in ``order``, each within its bounding box (see
    :func:`render_figure`); ``ends`` ``(K, 2, 2)``, ``widths`` ``K`` width ratios."""
    H, W = image.shape[:2]
    corners = part_rectangles(ends, widths)
    for k in order:
        x0, y0 = np.maximum(np.floor(corners[k].min(0)).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(corners[k].max(0)).astype(int) + 1, [W, H])
        if x1 <= x0 or y1 <= y0:
            continue
        mask = np.zeros((y1 - y0, x1 - x0), dtype=np.uint8)
        cv2.fillConvexPoly(mask, np.round((corners[k] - [x0, y0]) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        ys, xs = np.nonzero(mask)
        ys += y0
        xs += x0
        factor = None if textures is None else _texture_factor(textures[k], xs, ys, ends[k], rng)
        if factor is None:
            image[ys, xs] = colours[k]
        else:
            image[ys, xs] = np.clip(colours[k].astype(np.float32) * factor[:, None], 0, 255).astype(np.uint8)


def _clutter_shape(image: np.ndarray, u: np.ndarray, colour: tuple[int, ...], bar_length: float) -> None:
    """Draw one distractor in place, a rectangle, limb-like bar, line or ellipse, from ``u`` ``(8,)``
    uniform numbers in ``[0, 1)``."""
    H, W = image.shape[:2]
    kind = int(u[0] * 5)
    cx, cy = (u[1] * 1.2 - 0.1) * W, (u[2] * 1.2 - 0.1) * H
    angle = 180.0 * u[3]
    thickness = 1 + int(u[4] * 3)
    if kind <= 2:  # rectangles: filled, outlined, limb-like bars
        if kind == 2:
            length = bar_length * (0.5 + u[5])
            size = (length, length * (0.2 + 0.4 * u[6]))
        else:
            size = ((0.05 + 0.45 * u[5]) * W, (0.05 + 0.45 * u[6]) * H)
        box = np.round(cv2.boxPoints(((cx, cy), size, angle)) * 16).astype(np.int32)
        if kind == 1:
            cv2.polylines(image, [box], True, colour, thickness, cv2.LINE_AA, 4)
        else:
            cv2.fillConvexPoly(image, box, colour, cv2.LINE_AA, 4)
    elif kind == 3:
        reach = (0.1 + 0.5 * u[5]) * max(H, W)
        end = (int(cx + reach * math.cos(math.radians(angle))), int(cy + reach * math.sin(math.radians(angle))))
        cv2.line(image, (int(cx), int(cy)), end, colour, thickness, cv2.LINE_AA)
    else:
        axes = (int((0.03 + 0.27 * u[5]) * W) + 1, int((0.03 + 0.27 * u[6]) * H) + 1)
        cv2.ellipse(
            image, (int(cx), int(cy)), axes, angle, 0, 360, colour, -1 if u[7] < 0.5 else thickness, cv2.LINE_AA
        )


def _background(H: int, W: int, clutter: int, bar_length: float, rng) -> np.ndarray:
    """``(H, W, 3)`` uint8 clutter: a colour blended with smooth colour noise, then ``clutter``
    random distractor shapes (limb-like bars about ``bar_length`` long among them)."""
    coarse = rng.uniform(0, 255, (H // 16 + 2, W // 16 + 2, 3)).astype(np.float32)
    smooth = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR)
    mix = rng.uniform(0.2, 0.7)
    image = (rng.uniform(0, 255, 3).astype(np.float32) * (1 - mix) + smooth * mix).astype(np.uint8)
    params, colours = rng.random((clutter, 8)), rng.integers(0, 256, (clutter, 3)).tolist()
    for u, colour in zip(params, colours, strict=True):
        _clutter_shape(image, u, colour, bar_length)
    return image


def _noise_table(std: float) -> np.ndarray:
    """``(256,)`` int16 Gaussian quantiles of standard deviation ``std``: indexing it with uniform
    bytes gives (quantised) Gaussian pixel noise, much faster than sampling normals."""
    normal = NormalDist(0.0, max(std, 1e-12))
    return np.round([normal.inv_cdf((u + 0.5) / 256) for u in range(256)]).astype(np.int16)


# ------------------------------------------------------------------------------------------------
# The data set
# ------------------------------------------------------------------------------------------------


class SyntheticFigures(JointDataset):
    """Deterministic synthetic articulated figures of any part tree over clutter.

    Image ``i`` depends only on ``(seed, i)`` and the settings, not on what was generated before;
    its pose, colours and background come from separate random streams, so e.g. changing
    ``clutter`` keeps the poses. Joints are always inside the image, all visible and labelled.

    Args:
        num_images: number of images.
        seed: seed of the whole set.
        image_size: ``(H, W)``.
        part_tree: the figure; default :meth:`PartTree.human10`.
        lengths: rest lengths of the parts in template units (a mapping by part name, or ``K``
            numbers); default the rest pose's. A length scales the part's own distal keypoints
            about its anchor (and what hangs from them). The figure is scaled to the image anyway,
            so only ratios matter.
        clutter: number of distractor shapes in the background.
        noise: standard deviation of additive pixel noise (0..255 scale).
        textures: texture kinds to pick from per colour (``"flat"``, ``"noise"``, ``"stripes"``).
        tilt: standard deviation (radians) of the figure's turn away from its rest orientation
            (for the human: the torso pointing down the image).
        size: range of the rest figure's height as a fraction of the image height (figures that
            would not fit are shrunk).
        length_jitter: per-part length scale is uniform in ``1 +- length_jitter``.
        angle_ranges: joint angle ranges (radians) relative to the rest pose, by part name: a
            ``(low, high)`` pair or a half range; defaults :data:`HUMAN_ANGLE_RANGES` for the
            human joints, else ``+-0.7`` (the root: 0, as ``tilt`` turns it).
        rest_pose: canonical keypoint positions ``(x, y)`` (a mapping by keypoint name or a
            ``(J, 2)`` array); default :data:`HUMAN_REST_POSE` for trees over the PARSE joints,
            else :func:`generic_rest_pose`. A child's proximal keypoints that its parent does
            not place (the human shoulders) move rigidly with the parent.
        draw_order: ``"root_first"`` (roots behind, other parts in random order), ``"random"`` or
            ``"tree"`` (parents before children).

    Examples have ``meta`` with ``colours`` ``(K, 3)`` uint8, ``textures`` (a :class:`Texture` per
    part), ``draw_order`` (part indices, back to front), ``part_ends`` ``(K, 2, 2)`` and ``scale``
    (pixels per template unit).

    Examples:
        >>> from torchparse.data import SyntheticFigures
        >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
        >>> ex = data[3]
        >>> len(data), ex.image.shape, ex.joints.shape, ex.meta["part_ends"].shape, bool(ex.visible.all()), ex.name
        (4, (48, 40, 3), (14, 2), (10, 2, 2), True, 'synthetic_0_00003.png')
        >>> bool((SyntheticFigures(4, image_size=(48, 40), seed=0)[3].image == ex.image).all())  # (seed, i) only
        True
    """

    def __init__(
        self,
        num_images: int,
        seed: int = 0,
        image_size: tuple[int, int] = (160, 128),
        part_tree: PartTree | None = None,
        lengths: Mapping[str, float] | Sequence[float] | None = None,
        clutter: int = 30,
        noise: float = 4.0,
        textures: Sequence[str] = TEXTURES,
        tilt: float = 0.25,
        size: tuple[float, float] = (0.55, 0.9),
        length_jitter: float = 0.1,
        angle_ranges: Mapping[str, float | tuple[float, float]] | None = None,
        rest_pose: Mapping[str, tuple[float, float]] | np.ndarray | None = None,
        draw_order: str = "root_first",
    ) -> None:
        self.part_tree = tree = PartTree.human10() if part_tree is None else part_tree
        self.num_images, self.seed = operator.index(num_images), operator.index(seed)
        self.image_size = (operator.index(image_size[0]), operator.index(image_size[1]))
        self.clutter, self.noise, self.tilt = operator.index(clutter), float(noise), float(tilt)
        self.textures = (textures,) if isinstance(textures, str) else tuple(textures)
        self.size = (float(size[0]), float(size[1]))
        self.length_jitter, self.draw_order = float(length_jitter), draw_order
        self._check_settings()
        self.joint_names = tree.keypoints
        self.mirror_map = tree.keypoint_mirror
        self._rest = self._rest_pose(rest_pose)
        self._angles = self._angle_ranges(angle_ranges)
        self._plan()
        self._factor = self._length_factors(lengths)
        template = self._pose(0.0, np.zeros(len(tree)), self._factor)
        self._template_height = float(np.ptp(self._outline(template)[:, 1]))
        if not self._template_height > 0:
            raise ValueError("the rest pose has no height")
        self._groups = [min(k, m) for k, m in enumerate(tree.mirror_parts)]
        self._widths = [p.width_ratio for p in tree.parts]
        self._noise = _noise_table(self.noise)

    # -- set-up -------------------------------------------------------------------------------------

    def _check_settings(self) -> None:
        """Raise ValueError naming the setting that is out of range."""
        if self.num_images < 0 or min(self.image_size) < 8:
            raise ValueError(f"need num_images >= 0 and image sides >= 8, got {self.num_images}, {self.image_size}")
        if self.clutter < 0 or self.noise < 0 or self.tilt < 0:
            raise ValueError(f"clutter, noise and tilt must be >= 0, got {self.clutter}, {self.noise}, {self.tilt}")
        if not 0 < self.size[0] <= self.size[1]:
            raise ValueError(f"size must be a range 0 < low <= high, got {self.size}")
        if not 0 <= self.length_jitter < 1:
            raise ValueError(f"length_jitter must be in [0, 1), got {self.length_jitter}")
        if not self.textures or any(t not in TEXTURES for t in self.textures):
            raise ValueError(f"textures must be among {TEXTURES}, got {self.textures}")
        if self.draw_order not in DRAW_ORDERS:
            raise ValueError(f"draw_order must be one of {DRAW_ORDERS}, got {self.draw_order!r}")

    def _rest_pose(self, rest_pose) -> np.ndarray:
        """``(J, 2)`` canonical keypoints from the argument or the defaults."""
        names = self.part_tree.keypoints
        if rest_pose is None:
            if all(n in HUMAN_REST_POSE for n in names):
                rest_pose = HUMAN_REST_POSE
            else:
                return generic_rest_pose(self.part_tree)
        if isinstance(rest_pose, Mapping):
            missing = [n for n in names if n not in rest_pose]
            if missing:
                raise ValueError(f"rest_pose lacks keypoints {missing}")
            rest_pose = [rest_pose[n] for n in names]
        rest = np.asarray(rest_pose, dtype=np.float64)
        if rest.shape != (len(names), 2) or not np.isfinite(rest).all():
            raise ValueError(f"rest_pose must be {len(names)} finite (x, y) points, got shape {rest.shape}")
        return rest

    def _angle_ranges(self, angle_ranges) -> np.ndarray:
        """``(K, 2)`` joint angle ranges ``(low, high)`` in radians."""
        tree, given = self.part_tree, dict(angle_ranges or {})
        unknown = [n for n in given if n not in tree.names]
        if unknown:
            raise ValueError(f"angle_ranges names parts {unknown} that are not among {list(tree.names)}")
        human = all(n in HUMAN_REST_POSE for n in tree.keypoints)
        out = np.zeros((len(tree), 2))
        for k, (name, parent) in enumerate(zip(tree.names, tree.parents, strict=True)):
            r = given.get(name, HUMAN_ANGLE_RANGES.get(name) if human else None)
            if r is None:
                r = 0.0 if parent < 0 else DEFAULT_ANGLE_RANGE
            lo, hi = (-float(r), float(r)) if np.isscalar(r) else (float(r[0]), float(r[1]))
            if not lo <= hi:
                raise ValueError(f"angle range of part {name!r} must have low <= high, got {r}")
            out[k] = lo, hi
        return out

    def _plan(self) -> None:
        """Which keypoints each part places: proximal ones from its parent's frame (``_attach``),
        distal ones from its own (``_own``); keypoints of no part follow the figure's frame."""
        tree = self.part_tree
        placed = np.zeros(len(tree.keypoints), dtype=bool)
        self._order = _walk(tree)
        self._prox = [_indices(tree, p.proximal) for p in tree.parts]
        self._dist = [_indices(tree, p.distal) for p in tree.parts]
        self._attach, self._own = [[] for _ in tree.parts], [[] for _ in tree.parts]
        for k in self._order:
            for j in self._prox[k]:
                if not placed[j]:
                    self._attach[k].append(j)
                    placed[j] = True
            for j in self._dist[k]:
                if not placed[j]:
                    self._own[k].append(j)
                    placed[j] = True
        self._free = np.flatnonzero(~placed)

    def _length_factors(self, lengths) -> np.ndarray:
        """``(K,)`` scale of each part's own keypoints relative to the rest pose."""
        tree = self.part_tree
        if lengths is None:
            return np.ones(len(tree))
        if isinstance(lengths, Mapping):
            unknown = [n for n in lengths if n not in tree.names]
            if unknown:
                raise ValueError(f"lengths names parts {unknown} that are not among {list(tree.names)}")
        ends, _ = tree.part_ends(self._rest)
        rest = np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1)
        factor = np.ones(len(tree))
        for k, name in enumerate(tree.names):
            want = lengths.get(name) if isinstance(lengths, Mapping) else lengths[k]
            if want is None:
                continue
            if not want > 0 or not rest[k] > 0:
                raise ValueError(f"part {name!r} needs a positive length and rest length, got {want}, {rest[k]}")
            factor[k] = want / rest[k]
        return factor

    # -- sampling -----------------------------------------------------------------------------------

    def _pose(self, tilt: float, deltas: np.ndarray, scales: np.ndarray) -> np.ndarray:
        """Keypoints ``(J, 2)`` in template units for a figure turned by ``tilt``, joints turned by
        ``deltas`` ``(K,)`` and parts scaled by ``scales`` ``(K,)``, root anchored near the origin.

        A frame maps a rest point ``r`` to ``anchor + scale * R(angle) (r - rest_anchor)``.
        """
        rest = self._rest
        pts = np.zeros_like(rest)
        world = (_rotation(tilt), 1.0, np.zeros(2), np.zeros(2))
        frames: dict[int, tuple] = {}
        angle = np.zeros(len(self.part_tree))
        for k in self._order:
            p = self.part_tree.parents[k]
            rot, scale, rest_anchor, anchor = world if p < 0 else frames[p]
            for j in self._attach[k]:
                pts[j] = anchor + scale * rot @ (rest[j] - rest_anchor)
            angle[k] = (tilt if p < 0 else angle[p]) + deltas[k]
            frame = (_rotation(angle[k]), scales[k], rest[self._prox[k]].mean(0), pts[self._prox[k]].mean(0))
            for j in self._own[k]:
                pts[j] = frame[3] + frame[1] * frame[0] @ (rest[j] - frame[2])
            frames[k] = frame
        for j in self._free:
            pts[j] = world[0] @ rest[j]
        return pts

    def _outline(self, joints: np.ndarray) -> np.ndarray:
        """``(J + 4K, 2)`` the joints and all rectangle corners of a figure."""
        ends, _ = self.part_tree.part_ends(joints)
        corners = part_rectangles(ends, [p.width_ratio for p in self.part_tree.parts])
        return np.concatenate([joints, corners.reshape(-1, 2)])

    def sample_joints(self, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """A random pose placed in the image: ``(J, 2)`` joints ``(x, y)`` with the figure (all its
        rectangles) inside the image, and the scale in pixels per template unit.

        Examples:
            >>> import numpy as np
            >>> from torchparse.data import SyntheticFigures
            >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
            >>> joints, scale = data.sample_joints(np.random.default_rng(0))
            >>> joints.shape, bool(((joints >= 0) & (joints <= [39, 47])).all()), scale > 0
            ((14, 2), True, True)
        """
        K, (H, W) = len(self.part_tree), self.image_size
        tilt = self.tilt * rng.standard_normal()
        deltas = rng.uniform(self._angles[:, 0], self._angles[:, 1])
        scales = self._factor * (1.0 + self.length_jitter * rng.uniform(-1.0, 1.0, K))
        pts = self._pose(tilt, deltas, scales)
        outline = self._outline(pts)
        low, high = outline.min(0), outline.max(0)
        margin = 1.0
        fit = min(
            (W - 1 - 2 * margin) / max(high[0] - low[0], 1e-9), (H - 1 - 2 * margin) / max(high[1] - low[1], 1e-9)
        )
        scale = min(rng.uniform(*self.size) * H / self._template_height, fit)
        shift_low = margin - scale * low
        shift_high = np.array([W - 1, H - 1]) - margin - scale * high
        shift = rng.uniform(shift_low, np.maximum(shift_high, shift_low))
        return scale * pts + shift, float(scale)

    def sample_colours(self, rng: np.random.Generator) -> tuple[np.ndarray, list[Texture]]:
        """``(K, 3)`` uint8 RGB part colours and a texture per part, shared by mirror-image parts.

        Groups of mirror-image parts get evenly spread hues (in random order, with jitter under
        a third of the spacing), so different groups always differ in colour.

        Examples:
            >>> import numpy as np
            >>> from torchparse.data import SyntheticFigures
            >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
            >>> colours, textures = data.sample_colours(np.random.default_rng(0))
            >>> colours.shape, colours.dtype, len(textures)
            ((10, 3), dtype('uint8'), 10)
            >>> all((colours[i] == colours[j]).all() for i, j in data.part_tree.symmetric_pairs)  # left = right
            True
        """
        groups = sorted(set(self._groups))
        G = len(groups)
        hues = (rng.uniform(0, 180) + (rng.permutation(G) + rng.uniform(-0.3, 0.3, G)) * 180.0 / G) % 180
        hsv = np.stack([hues, rng.uniform(120, 255, G), rng.uniform(110, 255, G)], -1)
        rgb = cv2.cvtColor(np.round(hsv).astype(np.uint8)[None], cv2.COLOR_HSV2RGB)[0]
        textures = {}
        for g in groups:
            kind = self.textures[int(rng.integers(len(self.textures)))]
            amp = rng.uniform(0.1, 0.25) if kind == "stripes" else rng.uniform(0.04, 0.12)
            textures[g] = Texture(kind, float(amp), float(rng.uniform(4.0, 10.0)), bool(rng.random() < 0.5))
        colours = np.stack([rgb[groups.index(g)] for g in self._groups])
        return colours, [textures[g] for g in self._groups]

    def _draw_order(self, rng: np.random.Generator) -> list[int]:
        if self.draw_order == "tree":
            return list(self._order)
        if self.draw_order == "random":
            return [int(k) for k in rng.permutation(len(self.part_tree))]
        roots = [k for k in self._order if self.part_tree.parents[k] < 0]
        rest = [k for k in self._order if self.part_tree.parents[k] >= 0]
        return roots + [rest[int(i)] for i in rng.permutation(len(rest))]

    # -- access ---------------------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.num_images

    def __getitem__(self, index: int) -> Example:
        i = operator.index(index)
        if i < 0:
            i += self.num_images
        if not 0 <= i < self.num_images:
            raise IndexError(f"image {index} of {self.num_images}")
        pose_seq, colour_seq, image_seq = np.random.SeedSequence([self.seed, i]).spawn(3)
        joints, scale = self.sample_joints(np.random.default_rng(pose_seq))
        rng = np.random.default_rng(colour_seq)
        colours, textures = self.sample_colours(rng)
        order = self._draw_order(rng)
        H, W = self.image_size
        ends, _ = self.part_tree.part_ends(joints)
        bar = float(np.median(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=-1)))
        rng = np.random.default_rng(image_seq)
        image = _background(H, W, self.clutter, bar, rng)
        _paint_parts(image, ends, self._widths, colours, order, textures, rng)
        if self.noise > 0:
            noisy = self._noise[rng.integers(0, 256, image.shape, dtype=np.uint8)]
            noisy += image
            image = np.clip(noisy, 0, 255, out=noisy).astype(np.uint8)
        J = len(self.joint_names)
        meta = {"colours": colours, "textures": textures, "draw_order": order, "part_ends": ends, "scale": scale}
        return Example(image, joints, np.ones(J, bool), np.ones(J, bool), f"synthetic_{self.seed}_{i:05d}.png", meta)

    def __repr__(self) -> str:
        return (
            f"SyntheticFigures({self.num_images}, seed={self.seed}, image_size={self.image_size}, "
            f"parts={list(self.part_tree.names)})"
        )
