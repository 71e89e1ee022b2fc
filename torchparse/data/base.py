"""What every data set returns: an image with its labelled joints."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

__all__ = ["PARSE_JOINTS", "PARSE_MIRROR", "Example", "JointDataset"]

# Joint order of PARSE and LSP (0-based); "right" is the person's right.
PARSE_JOINTS = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
    "neck", "head_top",
)  # fmt: skip
# Joint permutation of a horizontal flip.
PARSE_MIRROR = (5, 4, 3, 2, 1, 0, 11, 10, 9, 8, 7, 6, 12, 13)


@dataclass
class Example:
    """One labelled image.

    Attributes:
        image: ``(H, W, 3)`` uint8 RGB.
        joints: ``(J, 2)`` float64 ``(x, y)`` in 0-based pixel coordinates of this image
            (pixel centres at integers); ``nan`` where a joint is not labelled at all.
        visible: ``(J,)`` bool; False for joints that are missing or marked occluded.
        labelled: ``(J,)`` bool; False only where the joint has no coordinates (COCO ``v = 0``).
        name: the image's file name (no folder).
        meta: anything else a data set wants to keep (e.g. a COCO annotation id).
    """

    image: np.ndarray
    joints: np.ndarray
    visible: np.ndarray
    labelled: np.ndarray
    name: str
    meta: dict = field(default_factory=dict)


class JointDataset:
    """Base of the data sets: indexable, sized, with joint names and a mirror map.

    Subclasses set ``joint_names`` and ``mirror_map`` (``mirror_map[j]`` is the joint that joint
    ``j`` becomes under a horizontal flip) and implement ``__len__`` and ``__getitem__``.
    """

    joint_names: Sequence[str] = ()
    mirror_map: Sequence[int] = ()

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> Example:
        raise NotImplementedError
