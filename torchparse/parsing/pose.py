"""Part geometry: keypoints to part poses on a model's state grid and back, and the sizes,
offsets and bins measured on training poses, for the part trees of
:mod:`torchparse.core.part_tree` (:class:`PartSpec` and :class:`PartTree`, importable here too).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..core.part import rotated_offsets
from ..core.part_tree import PartSpec, PartTree

__all__ = [
    "PartGeometry",
    "PartSpec",
    "PartTree",
    "decode_poses",
    "encode_poses",
    "fit_geometry",
    "part_axes",
    "part_poses",
]


def angle_of(direction_xy: np.ndarray) -> np.ndarray:
    """Angle in radians of a direction ``(dx, dy)`` in torchparse's convention (0 = +y, CCW as displayed)."""
    direction_xy = np.asarray(direction_xy, dtype=np.float64)
    return np.mod(np.arctan2(direction_xy[..., 0], direction_xy[..., 1]), 2 * math.pi)


def direction_of(angle: np.ndarray) -> np.ndarray:
    """Unit direction ``(dx, dy)`` of angles (radians) in torchparse's convention: ``(..., 2)``."""
    angle = np.asarray(angle, dtype=np.float64)
    return np.stack([np.sin(angle), np.cos(angle)], -1)


@dataclass
class PartGeometry:
    """Sizes and spatial layout of the parts, measured on training poses (the paper's Fig. 5).

    Attributes:
        lengths: ``K`` mean part lengths (pixels, proximal to distal end).
        widths: ``K`` part widths (pixels, odd).
        mean_offsets: ``K`` pairs ``(dy, dx)``: the mean offset of a part's anchor from its parent's
            anchor in the parent's frame (parent at angle 0); ``(0, 0)`` for the root.
        num_bins: ``K`` pairs ``(ny, nx)`` of odd bin counts covering the training deviations.
        bin_size: cells per spatial bin.

    Examples:
        >>> import torchparse as tp
        >>> geometry = tp.PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
        >>> geometry.part_sizes, geometry.num_bins[1]
        ([(7, 3), (5, 3)], (3, 3))
    """

    lengths: list[float]
    widths: list[int]
    mean_offsets: list[tuple[float, float]]
    num_bins: list[tuple[int, int]]
    bin_size: int

    @property
    def part_sizes(self) -> list[tuple[int, int]]:
        """Filter sizes ``(h, w)``: rows from the anchor to the distal end, and the width.

        Examples:
            >>> import torchparse as tp
            >>> geometry = tp.PartGeometry([6.0, 4.4], [3, 1], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> geometry.part_sizes  # round(length) + 1 rows
            [(7, 3), (5, 1)]
        """
        return [(max(1, round(length) + 1), w) for length, w in zip(self.lengths, self.widths, strict=True)]

    def to_dict(self) -> dict:
        """Plain-data form (JSON-able; the inverse of ``from_dict``).

        Examples:
            >>> import torchparse as tp
            >>> geometry = tp.PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> geometry.to_dict()  # doctest: +NORMALIZE_WHITESPACE
            {'lengths': [6.0, 4.0], 'widths': [3, 3], 'mean_offsets': [[0.0, 0.0], [6.0, 0.0]],
             'num_bins': [[1, 1], [3, 3]], 'bin_size': 1}
        """
        return {
            "lengths": list(self.lengths),
            "widths": list(self.widths),
            "mean_offsets": [list(m) for m in self.mean_offsets],
            "num_bins": [list(b) for b in self.num_bins],
            "bin_size": self.bin_size,
        }

    @classmethod
    def from_dict(cls, data: dict) -> PartGeometry:
        """Rebuild from :meth:`to_dict`.

        Examples:
            >>> import json
            >>> import torchparse as tp
            >>> geometry = tp.PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> tp.PartGeometry.from_dict(json.loads(json.dumps(geometry.to_dict()))) == geometry
            True
        """
        return cls(
            [float(v) for v in data["lengths"]],
            [int(v) for v in data["widths"]],
            [tuple(float(v) for v in m) for m in data["mean_offsets"]],
            [tuple(int(v) for v in b) for b in data["num_bins"]],
            int(data["bin_size"]),
        )


def part_poses(tree: PartTree, joints: np.ndarray, labelled: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Continuous part poses from keypoints.

    Args:
        joints: ``(N, J, 2)`` keypoints ``(x, y)``; labelled: ``(N, J)`` bool.

    Returns:
        ``anchors`` ``(N, K, 2)`` as ``(x, y)``, ``angles`` ``(N, K)`` radians, ``lengths``
        ``(N, K)`` and ``known`` ``(N, K)`` (both ends labelled).

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> from torchparse.parsing.pose import part_poses
        >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
        >>> tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
        >>> anchors, angles, lengths, known = part_poses(tree, np.array([[[8.0, 4.0], [8.0, 10.0], [12.0, 10.0]]]))
        >>> anchors.tolist(), np.degrees(angles).tolist(), lengths.tolist()  # 0 = down the image (+y), 90 = +x
        ([[[8.0, 4.0], [8.0, 10.0]]], [[0.0, 90.0]], [[6.0, 4.0]])
    """
    ends, known = tree.part_ends(joints, labelled)
    delta = ends[..., 1, :] - ends[..., 0, :]
    return ends[..., 0, :], angle_of(delta), np.linalg.norm(delta, axis=-1), known


def fit_geometry(
    tree: PartTree,
    joints: np.ndarray,
    labelled: np.ndarray | None,
    num_orientations: int,
    stride: int,
    bin_size: int = 1,
    margin_bins: int = 1,
    coverage: float = 1.0,
) -> PartGeometry:
    """Measure part lengths, widths, mean offsets and bin extents on training keypoints.

    The bin grid of each part is centred on its mean offset and extends over every training
    deviation (after discretisation to the state grid) plus ``margin_bins`` bins on each side.

    Args:
        joints: ``(N, J, 2)`` training keypoints; labelled: ``(N, J)`` bool or ``None``.
        coverage: the fraction of training deviations (per axis, central) the bins must hold;
            below 1, outlying poses (often label noise) fall outside the support and long-tailed
            data gets far fewer bins (cheaper inference). Training leaves such poses out.

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> tree = tp.PartTree.human10()
        >>> joints = np.stack([e.joints for e in SyntheticFigures(20, image_size=(80, 64))])  # (20, 14, 2)
        >>> geometry = tp.fit_geometry(tree, joints, None, num_orientations=12, stride=2)
        >>> len(geometry.lengths), geometry.num_bins[0], all(ny % 2 == nx % 2 == 1 for ny, nx in geometry.num_bins)
        (10, (1, 1), True)
        >>> model = tp.PoseModel(tree, geometry, num_orientations=12, stride=2)
        >>> model.check_supported(model.encode(joints, None, [(80, 64)] * 20)[0])  # every training pose fits
    """
    if not 0 < coverage <= 1:
        raise ValueError(f"coverage must be in (0, 1], got {coverage}")
    anchors, angles, lengths, known = part_poses(tree, joints, labelled)
    k = len(tree)
    if not known.any(0).all():
        missing = [tree.names[i] for i in np.flatnonzero(~known.any(0))]
        raise ValueError(f"no training example labels parts {missing}")
    mean_length = [float(lengths[known[:, i], i].mean()) for i in range(k)]
    widths = [int(2 * max(0, round(tree.parts[i].width_ratio * mean_length[i] / 2)) + 1) for i in range(k)]
    offsets: list[tuple[float, float]] = []
    bins: list[tuple[int, int]] = []
    # unlabelled parts (nan) are never read below; zeros keep the casts quiet
    t_index = np.round(np.nan_to_num(angles) / (2 * math.pi / num_orientations)).astype(int) % num_orientations
    grid = np.floor(np.nan_to_num(anchors) / stride + 0.5).astype(int)  # (N, K, 2) as (x, y) cells
    for i, j in enumerate(tree.parents):
        if j < 0:
            offsets.append((0.0, 0.0))
            bins.append((1, 1))
            continue
        both = known[:, i] & known[:, j]
        if not both.any():
            raise ValueError(f"no training example labels both part {tree.names[i]!r} and its parent")
        d = anchors[both, i] - anchors[both, j]  # (n, 2) as (x, y)
        c, s = np.cos(angles[both, j]), np.sin(angles[both, j])
        # into the parent's frame: the inverse of kornia's rotation used by Part.offsets
        mu = (float(np.mean(s * d[:, 0] + c * d[:, 1])), float(np.mean(c * d[:, 0] - s * d[:, 1])))
        offsets.append(mu)
        expected = rotated_offsets(torch.tensor(mu), num_orientations, stride).numpy()[t_index[both, j]]  # (oy, ox)
        dev_y = grid[both, i, 1] - grid[both, j, 1] - expected[:, 0]
        dev_x = grid[both, i, 0] - grid[both, j, 0] - expected[:, 1]
        bins.append(
            (
                _bins_covering(dev_y, bin_size, margin_bins, coverage),
                _bins_covering(dev_x, bin_size, margin_bins, coverage),
            )
        )
    return PartGeometry(mean_length, widths, offsets, bins, bin_size)


def _bins_covering(deviations: np.ndarray, bin_size: int, margin: int, coverage: float = 1.0) -> int:
    """Odd number of ``bin_size`` bins centred on 0 whose range holds the central ``coverage``
    fraction of the deviations (all of them for 1)."""
    tail = (1.0 - coverage) / 2
    low = math.floor(np.quantile(deviations, tail)) if tail else int(deviations.min())
    high = math.ceil(np.quantile(deviations, 1 - tail)) if tail else int(deviations.max())
    half = max(
        math.ceil((high - (bin_size - 1 - bin_size // 2)) / bin_size),
        math.ceil((-low - bin_size // 2) / bin_size),
        0,
    )
    return 2 * (half + margin) + 1


def encode_poses(
    tree: PartTree,
    joints: np.ndarray,
    labelled: np.ndarray | None,
    num_orientations: int,
    stride: int,
    grid_size: tuple[int, int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints to discrete part poses on the state grid.

    Orientation: nearest of the ``T`` angles; anchor: nearest grid cell (halves rounded up,
    ``floor(x / stride + 0.5)``), clamped into ``grid_size = (H', W')`` when given.

    Returns:
        ``poses`` int64 ``(N, K, 3)`` as ``(t, y, x)`` (zeros for unknown parts) and ``known``
        ``(N, K)``.

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> from torchparse.parsing.pose import encode_poses
        >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
        >>> joints = np.array([[[8.0, 4.0], [8.0, 10.0], [12.0, 10.0]]])  # the tail points along +x
        >>> poses, known = encode_poses(tp.PartTree(["a", "b", "c"], specs, [0, 1, 2]), joints, None, 4, stride=2)
        >>> poses.tolist(), known.tolist()
        ([[[0, 2, 4], [1, 5, 4]]], [[True, True]])
    """
    anchors, angles, _, known = part_poses(tree, joints, labelled)
    t = np.round(np.nan_to_num(angles) / (2 * math.pi / num_orientations)).astype(np.int64) % num_orientations
    cells = np.floor(np.nan_to_num(anchors) / stride + 0.5).astype(np.int64)
    if grid_size is not None:
        cells[..., 1] = cells[..., 1].clip(0, grid_size[0] - 1)
        cells[..., 0] = cells[..., 0].clip(0, grid_size[1] - 1)
    poses = np.stack([t, cells[..., 1], cells[..., 0]], -1)
    return np.where(known[..., None], poses, 0), known


def part_axes(poses: np.ndarray, lengths: Sequence[float], num_orientations: int, stride: int) -> np.ndarray:
    """Discrete part poses ``(..., K, 3)`` as ``(t, y, x)`` to each part's axis, its anchor and far
    end: ``(..., K, 2, 2)`` pixel points ``(x, y)``; part ``i`` runs ``lengths[i]`` pixels from its
    anchor along its orientation.

    Examples:
        >>> import numpy as np
        >>> from torchparse.parsing.pose import part_axes
        >>> axes = part_axes(np.array([[0, 2, 4], [1, 5, 4]]), [6.0, 4.0], num_orientations=4, stride=2)
        >>> axes.shape, axes[0].tolist()
        ((2, 2, 2), [[8.0, 4.0], [8.0, 10.0]])
        >>> bool(np.allclose(axes[1], [[8.0, 10.0], [12.0, 10.0]]))  # t = 1 of 4: a quarter turn, along +x
        True
    """
    poses = np.asarray(poses)
    anchor = np.stack([poses[..., 2], poses[..., 1]], -1).astype(np.float64) * stride  # (x, y)
    direction = direction_of(poses[..., 0] * (2 * math.pi / num_orientations))
    distal = anchor + direction * np.asarray(lengths, dtype=np.float64)[:, None]
    return np.stack([anchor, distal], -2)


def decode_poses(
    tree: PartTree, poses: np.ndarray, lengths: Sequence[float], num_orientations: int, stride: int
) -> np.ndarray:
    """Discrete part poses ``(N, K, 3)`` to keypoints ``(N, J, 2)`` (``nan`` for keypoints no part
    end is), through :func:`part_axes`.

    Examples:
        >>> import numpy as np
        >>> import torchparse as tp
        >>> from torchparse.parsing.pose import decode_poses
        >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
        >>> tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
        >>> decode_poses(tree, np.array([[[0, 2, 4], [0, 5, 4]]]), [6.0, 4.0], num_orientations=4, stride=2).tolist()
        [[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]]
    """
    return tree.joints_from_ends(part_axes(poses, lengths, num_orientations, stride))
