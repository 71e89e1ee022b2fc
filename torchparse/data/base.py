"""What every data set returns: an image with its labelled joints."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

# The joints of PARSE and LSP are the human model's keypoints too: defined with its parts.
from ..core.skeleton import PARSE_JOINTS, PARSE_MIRROR

__all__ = ["PARSE_JOINTS", "PARSE_MIRROR", "Example", "JointDataset"]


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
