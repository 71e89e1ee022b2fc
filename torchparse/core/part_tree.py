"""Declarative part trees: which keypoints each rectangular part runs between.

A part runs from its proximal end (its anchor, where it joins its parent) to its distal end; each
end is one keypoint or the mean of several (the human torso ends at the hip midpoint). Keypoints
come back from part ends as the mean of every end that is exactly that keypoint.

A :class:`PartTree` is the keypoint-level counterpart of a :class:`~torchparse.Skeleton`: the data
sets and the metrics read it as well as the models, so it sits here, below them; the geometry
that places its parts on a model's state grid is :mod:`torchparse.parsing.pose`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .skeleton import PARSE_JOINTS, PARSE_MIRROR

__all__ = ["PartSpec", "PartTree"]


@dataclass(frozen=True)
class PartSpec:
    """One part of a :class:`PartTree`.

    Attributes:
        name: part name.
        parent: the parent's name, ``None`` for the root.
        proximal: keypoint names averaged for the anchor end.
        distal: keypoint names averaged for the far end.
        width_ratio: part width as a fraction of its length.

    Examples:
        >>> import torchparse as tp
        >>> tp.PartSpec("head", "torso", ("neck",), ("head_top",))
        PartSpec(name='head', parent='torso', proximal=('neck',), distal=('head_top',), width_ratio=0.35)
        >>> tp.PartTree.human10().parts[0].distal  # the torso ends at the hip midpoint
        ('left_hip', 'right_hip')
    """

    name: str
    parent: str | None
    proximal: tuple[str, ...]
    distal: tuple[str, ...]
    width_ratio: float = 0.35


class PartTree:
    """Parts over named keypoints, with left/right symmetry.

    Args:
        keypoints: keypoint names, in the data set's order.
        parts: the parts, root first or in any order (parents are given by name).
        keypoint_mirror: ``keypoint_mirror[j]`` is the keypoint that ``j`` becomes under a
            horizontal flip; symmetric part pairs are found from it.

    Raises:
        ValueError: naming the part or keypoint that is wrong.

    Examples:
        >>> import torchparse as tp
        >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
        >>> tree = tp.PartTree(["a", "b", "c"], specs, keypoint_mirror=[0, 1, 2])
        >>> len(tree), tree.names, tree.parents
        (2, ('body', 'tail'), (-1, 0))
        >>> tp.PartTree(["a", "b"], [tp.PartSpec("body", None, ("a",), ("z",))], [0, 1])
        Traceback (most recent call last):
            ...
        ValueError: part 'body' uses keypoint 'z', which is not among ['a', 'b']
    """

    def __init__(self, keypoints: Sequence[str], parts: Sequence[PartSpec], keypoint_mirror: Sequence[int]) -> None:
        self.keypoints = tuple(keypoints)
        self.parts = tuple(parts)
        self.keypoint_mirror = tuple(int(j) for j in keypoint_mirror)
        if sorted(self.keypoint_mirror) != list(range(len(self.keypoints))):
            raise ValueError(f"keypoint_mirror must be a permutation of 0..{len(self.keypoints) - 1}")
        names = [p.name for p in self.parts]
        for p in self.parts:
            if p.parent is not None and p.parent not in names:
                raise ValueError(f"part {p.name!r} has parent {p.parent!r}, which is not a part")
            for k in (*p.proximal, *p.distal):
                if k not in self.keypoints:
                    raise ValueError(f"part {p.name!r} uses keypoint {k!r}, which is not among {list(self.keypoints)}")
            if not p.proximal or not p.distal:
                raise ValueError(f"part {p.name!r} needs at least one proximal and one distal keypoint")
            if p.width_ratio <= 0:
                raise ValueError(f"part {p.name!r} needs a positive width_ratio, got {p.width_ratio}")
        self.names = tuple(names)
        self.parents = tuple(-1 if p.parent is None else names.index(p.parent) for p in self.parts)
        self._proximal = [[self.keypoints.index(k) for k in p.proximal] for p in self.parts]
        self._distal = [[self.keypoints.index(k) for k in p.distal] for p in self.parts]
        self.mirror_parts = tuple(self._mirror_part(i) for i in range(len(self.parts)))

    def _mirror_part(self, i: int) -> int:
        flip = self.keypoint_mirror
        ends = (sorted(flip[j] for j in self._proximal[i]), sorted(flip[j] for j in self._distal[i]))
        for k in range(len(self.parts)):
            if (sorted(self._proximal[k]), sorted(self._distal[k])) == ends:
                return k
        raise ValueError(f"part {self.names[i]!r} has no mirror image among the parts")

    @property
    def symmetric_pairs(self) -> list[tuple[int, int]]:
        """Index pairs of left/right mirror-image parts.

        Examples:
            >>> import torchparse as tp
            >>> tree = tp.PartTree.human10()
            >>> tree.symmetric_pairs
            [(2, 4), (3, 5), (6, 8), (7, 9)]
            >>> tree.names[2], tree.names[4]
            ('left_upper_arm', 'right_upper_arm')
        """
        return [(i, j) for i, j in enumerate(self.mirror_parts) if i < j]

    def __len__(self) -> int:
        return len(self.parts)

    def part_ends(self, joints: np.ndarray, labelled: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Part end points from keypoints.

        Args:
            joints: ``(..., J, 2)`` keypoints ``(x, y)``.
            labelled: ``(..., J)`` bool; unlabelled keypoints make their parts undetermined.

        Returns:
            ``ends`` ``(..., K, 2, 2)`` as ``[part, (proximal, distal), (x, y)]`` and ``known``
            ``(..., K)``: whether both ends of the part are determined.

        Examples:
            >>> import numpy as np
            >>> import torchparse as tp
            >>> tree = tp.PartTree.human10()
            >>> ends, known = tree.part_ends(np.arange(28.0).reshape(14, 2))
            >>> ends.shape, ends[0].tolist()  # the torso: neck to the midpoint of the hips (joints 2 and 3)
            ((10, 2, 2), [[24.0, 25.0], [5.0, 6.0]])
            >>> int(tree.part_ends(np.arange(28.0).reshape(14, 2), labelled=np.arange(14) != 13)[1].sum())
            9
        """
        joints = np.asarray(joints, dtype=np.float64)
        if labelled is None:
            labelled = np.isfinite(joints).all(-1)
        pts = np.where(labelled[..., None], joints, np.nan)
        ends = np.stack(
            [
                np.stack([pts[..., p, :].mean(-2), pts[..., d, :].mean(-2)], -2)
                for p, d in zip(self._proximal, self._distal, strict=True)
            ],
            -3,
        )
        return ends, np.isfinite(ends).all((-1, -2))

    def joints_from_ends(self, ends: np.ndarray) -> np.ndarray:
        """Keypoints ``(..., J, 2)`` from part ends ``(..., K, 2, 2)``: each keypoint is the mean of
        the ends that are exactly it; ``nan`` for keypoints that no end is.

        Examples:
            >>> import numpy as np
            >>> import torchparse as tp
            >>> tree = tp.PartTree.human10()
            >>> joints = np.arange(28.0).reshape(14, 2)
            >>> bool(np.allclose(tree.joints_from_ends(tree.part_ends(joints)[0]), joints))
            True
        """
        ends = np.asarray(ends, dtype=np.float64)
        total = np.zeros((*ends.shape[:-3], len(self.keypoints), 2))
        count = np.zeros(len(self.keypoints))
        for k in range(len(self.parts)):
            for side, members in enumerate((self._proximal[k], self._distal[k])):
                if len(members) == 1:
                    total[..., members[0], :] += ends[..., k, side, :]
                    count[members[0]] += 1
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(count[:, None] > 0, total / np.maximum(count, 1)[:, None], np.nan)

    def to_dict(self) -> dict:
        """Plain-data form (JSON-able; the inverse of ``from_dict``).

        Examples:
            >>> import torchparse as tp
            >>> tree = tp.PartTree.human10()
            >>> tree.to_dict()["parts"][1]
            {'name': 'head', 'parent': 'torso', 'proximal': ['neck'], 'distal': ['head_top'], 'width_ratio': 0.75}
            >>> tp.PartTree.from_dict(tree.to_dict()).to_dict() == tree.to_dict()
            True
        """
        return {
            "keypoints": list(self.keypoints),
            "keypoint_mirror": list(self.keypoint_mirror),
            "parts": [
                {
                    "name": p.name,
                    "parent": p.parent,
                    "proximal": list(p.proximal),
                    "distal": list(p.distal),
                    "width_ratio": p.width_ratio,
                }
                for p in self.parts
            ],
        }

    @classmethod
    def from_dict(cls, data: dict) -> PartTree:
        """Build from plain data, e.g. a JSON file: ``{"keypoints": [...], "keypoint_mirror": [...],
        "parts": [{"name", "parent", "proximal": [...], "distal": [...], "width_ratio"}, ...]}``.

        Examples:
            >>> import torchparse as tp
            >>> tree = tp.PartTree.from_dict({
            ...     "keypoints": ["a", "b", "c"], "keypoint_mirror": [0, 1, 2],
            ...     "parts": [{"name": "body", "parent": None, "proximal": ["a"], "distal": ["b"]},
            ...               {"name": "tail", "parent": "body", "proximal": ["b"], "distal": ["c"]}]})
            >>> tree.names, tree.parents, tree.parts[1].width_ratio
            (('body', 'tail'), (-1, 0), 0.35)
        """
        parts = [
            PartSpec(
                p["name"], p.get("parent"), tuple(p["proximal"]), tuple(p["distal"]), float(p.get("width_ratio", 0.35))
            )
            for p in data["parts"]
        ]
        return cls(data["keypoints"], parts, data["keypoint_mirror"])

    @classmethod
    def human10(cls) -> PartTree:
        """The paper's 10-part human over the 14 PARSE/LSP joints (part order of ``Skeleton.human10``).

        Examples:
            >>> import torchparse as tp
            >>> tree = tp.PartTree.human10()
            >>> len(tree), len(tree.keypoints), tree.names[:3]
            (10, 14, ('torso', 'head', 'left_upper_arm'))
            >>> tree.names == tp.Skeleton.human10().names
            True
        """

        def side(s: str) -> list[PartSpec]:
            return [
                PartSpec(f"{s}_upper_arm", "torso", (f"{s}_shoulder",), (f"{s}_elbow",), 0.35),
                PartSpec(f"{s}_lower_arm", f"{s}_upper_arm", (f"{s}_elbow",), (f"{s}_wrist",), 0.3),
            ]

        def legs(s: str) -> list[PartSpec]:
            return [
                PartSpec(f"{s}_upper_leg", "torso", (f"{s}_hip",), (f"{s}_knee",), 0.35),
                PartSpec(f"{s}_lower_leg", f"{s}_upper_leg", (f"{s}_knee",), (f"{s}_ankle",), 0.3),
            ]

        parts = [
            PartSpec("torso", None, ("neck",), ("left_hip", "right_hip"), 0.6),
            PartSpec("head", "torso", ("neck",), ("head_top",), 0.75),
            *side("left"),
            *side("right"),
            *legs("left"),
            *legs("right"),
        ]
        return cls(PARSE_JOINTS, parts, PARSE_MIRROR)
