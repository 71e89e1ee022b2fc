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

    Examples:
        >>> import numpy as np
        >>> from torchparse.data import Example
        >>> joints = np.array([[3.0, 2.0], [np.nan, np.nan]])  # the second joint is not labelled
        >>> flags = np.array([True, False])
        >>> ex = Example(np.zeros((4, 6, 3), np.uint8), joints, visible=flags, labelled=flags, name="a.png")
        >>> ex.image.shape, ex.labelled.tolist(), ex.meta
        ((4, 6, 3), [True, False], {})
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

    Examples:
        >>> from torchparse.data import JointDataset, SyntheticFigures
        >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
        >>> isinstance(data, JointDataset), len(data), len(data.joint_names)
        (True, 4, 14)
        >>> data.joint_names[0], data.joint_names[data.mirror_map[0]]
        ('right_ankle', 'left_ankle')
    """

    joint_names: Sequence[str] = ()
    mirror_map: Sequence[int] = ()

    def __len__(self) -> int:
        raise NotImplementedError

    def __getitem__(self, index: int) -> Example:
        raise NotImplementedError
