"""Horizontal mirroring of examples and data sets, and mirror maps from joint names."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import replace

import cv2
import numpy as np

from .base import Example, JointDataset
from .parse import check_index

__all__ = ["MIRROR_SUFFIX", "FirstImages", "ImageRange", "MirroredDataset", "mirror_example", "mirror_map_from_names"]

MIRROR_SUFFIX = "#mirror"

_SIDE_SWAP = {"left": "right", "right": "left", "l": "r", "r": "l"}


def _swap_token(token: str) -> str:
    other = _SIDE_SWAP.get(token.lower())
    if other is None:
        return token
    if token.isupper():
        return other.upper()
    return other.capitalize() if token[0].isupper() else other


def mirror_map_from_names(names: Sequence[str]) -> tuple[int, ...]:
    """The joint permutation of a horizontal flip, from left/right in the joint names.

    A name's whole words (separated by ``_`` or spaces) ``left``/``right`` (and ``l``/``r``, any
    case) are swapped: ``left_front_paw`` <-> ``right_front_paw``, ``l_eye`` <-> ``r_eye``. Names
    without a side map to themselves.

    Raises:
        ValueError: if names repeat, or a sided name's partner is not among the names.

    Examples:
        >>> from torchparse.data import mirror_map_from_names
        >>> mirror_map_from_names(["nose", "left_eye", "right_eye", "L paw", "R paw"])
        (0, 2, 1, 4, 3)
        >>> mirror_map_from_names(["nose", "left_eye"])
        Traceback (most recent call last):
        ...
        ValueError: joint 'left_eye' has a side but its mirror partner 'right_eye' is not among ['nose', 'left_eye']
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError(f"joint names repeat: {names}")
    where = {n: j for j, n in enumerate(names)}
    out = []
    for name in names:
        parts = re.split(r"([_ ]+)", name)
        partner = "".join(p if k % 2 else _swap_token(p) for k, p in enumerate(parts))
        if partner not in where:
            raise ValueError(f"joint {name!r} has a side but its mirror partner {partner!r} is not among {names}")
        out.append(where[partner])
    return tuple(out)


def _check_mirror_map(mirror_map: Sequence[int], J: int) -> np.ndarray:
    perm = np.asarray(mirror_map, dtype=np.int64)
    if perm.shape != (J,) or sorted(perm.tolist()) != list(range(J)):
        raise ValueError(f"mirror_map must be a permutation of 0..{J - 1}, got {list(mirror_map)}")
    return perm


def mirror_example(example: Example, mirror_map: Sequence[int]) -> Example:
    """The example flipped left-right.

    The image is flipped horizontally, ``x -> (W - 1) - x`` (0-based pixel centres), and joints,
    ``visible`` and ``labelled`` are permuted so that the new joint ``j`` is the old joint
    ``mirror_map[j]`` (a left wrist becomes the mirrored right wrist). The name gets
    :data:`MIRROR_SUFFIX` and ``meta["mirrored"]`` is True; mirroring a mirrored example removes
    both again, so mirroring twice gives back the original.

    Raises:
        ValueError: if ``mirror_map`` is not a permutation of the example's joints.

    Examples:
        >>> from torchparse.data import SyntheticFigures, mirror_example
        >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
        >>> ex, flipped = data[0], mirror_example(data[0], data.mirror_map)
        >>> flipped.name, bool((flipped.joints[:, 0] == 39 - ex.joints[data.mirror_map, 0]).all())  # x -> (W - 1) - x
        ('synthetic_0_00000.png#mirror', True)
        >>> again = mirror_example(flipped, data.mirror_map)  # mirroring twice gives back the original
        >>> again.name, "mirrored" in again.meta, bool((again.image == ex.image).all())
        ('synthetic_0_00000.png', False, True)
    """
    J = len(example.joints)
    perm = _check_mirror_map(mirror_map, J)
    W = example.image.shape[1]
    joints = np.array(example.joints, dtype=np.float64)[perm]
    joints[:, 0] = (W - 1) - joints[:, 0]
    meta = dict(example.meta)
    mirrored = not meta.get("mirrored", False)
    name = example.name
    if mirrored:
        name = name + MIRROR_SUFFIX
    elif name.endswith(MIRROR_SUFFIX):
        name = name[: -len(MIRROR_SUFFIX)]
    if mirrored:
        meta["mirrored"] = True
    else:
        meta.pop("mirrored", None)
    return Example(
        image=np.ascontiguousarray(example.image[:, ::-1]),
        joints=joints,
        visible=np.asarray(example.visible, dtype=bool)[perm],
        labelled=np.asarray(example.labelled, dtype=bool)[perm],
        name=name,
        meta=meta,
    )


class MirroredDataset(JointDataset):
    """A data set followed by its mirror images: ``len = 2 * len(dataset)``.

    Index ``i < len(dataset)`` is ``dataset[i]``; index ``len(dataset) + i`` is its mirror.

    Args:
        dataset: any :class:`JointDataset` (or indexable, sized thing of examples).
        mirror_map: the flip's joint permutation; the data set's ``mirror_map`` by default.

    Examples:
        >>> from torchparse.data import MirroredDataset, SyntheticFigures
        >>> both = MirroredDataset(SyntheticFigures(4, image_size=(48, 40), seed=0))
        >>> len(both), both[1].name, both[5].name
        (8, 'synthetic_0_00001.png', 'synthetic_0_00001.png#mirror')
    """

    def __init__(self, dataset: JointDataset, mirror_map: Sequence[int] | None = None) -> None:
        self.dataset = dataset
        self.joint_names = tuple(getattr(dataset, "joint_names", ()))
        given = getattr(dataset, "mirror_map", None) if mirror_map is None else mirror_map
        self.mirror_map = tuple(int(j) for j in (given or ()))
        if not self.mirror_map:
            raise ValueError("MirroredDataset needs a mirror_map: the data set has none, so pass one")
        if self.joint_names:
            _check_mirror_map(self.mirror_map, len(self.joint_names))

    def __len__(self) -> int:
        return 2 * len(self.dataset)

    def __getitem__(self, index: int) -> Example:
        n = len(self.dataset)
        i = check_index(index, 2 * n)
        return self.dataset[i] if i < n else mirror_example(self.dataset[i - n], self.mirror_map)


class ImageRange(JointDataset):
    """The examples ``start .. stop - 1`` of a data set (clipped to its length), e.g. a validation
    split carved from the end of a training split.

    Examples:
        >>> from torchparse.data import ImageRange, SyntheticFigures
        >>> tail = ImageRange(SyntheticFigures(4, image_size=(48, 40), seed=0), 3, 10)
        >>> len(tail), tail[0].name
        (1, 'synthetic_0_00003.png')
    """

    def __init__(self, dataset: JointDataset, start: int, stop: int) -> None:
        if not 0 <= start <= stop:
            raise ValueError(f"need 0 <= start <= stop, got start {start}, stop {stop}")
        self.dataset = dataset
        self.start = min(int(start), len(dataset))
        self.stop = min(int(stop), len(dataset))
        self.joint_names = tuple(getattr(dataset, "joint_names", ()))
        self.mirror_map = tuple(getattr(dataset, "mirror_map", ()))

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, index: int) -> Example:
        return self.dataset[self.start + check_index(index, len(self))]


class FirstImages(ImageRange):
    """The first ``count`` examples of a data set (all of them if it has fewer).

    Examples:
        >>> from torchparse.data import FirstImages, SyntheticFigures
        >>> data = SyntheticFigures(4, image_size=(48, 40), seed=0)
        >>> len(FirstImages(data, 2)), len(FirstImages(data, 10)), FirstImages(data, 2)[-1].name
        (2, 4, 'synthetic_0_00001.png')
    """

    def __init__(self, dataset: JointDataset, count: int) -> None:
        if count < 0:
            raise ValueError(f"count must be non-negative, got {count}")
        super().__init__(dataset, 0, count)


def resize_example(example: Example, longest_side: int) -> Example:
    """The example with its image scaled (area interpolation down, linear up) so that its longer
    side is ``longest_side`` pixels, and its joints scaled with it (pixel centres kept).

    Examples:
        >>> import numpy as np
        >>> from torchparse.data import SyntheticFigures, resize_example
        >>> ex = SyntheticFigures(4, image_size=(48, 40), seed=0)[0]
        >>> half = resize_example(ex, 24)
        >>> half.image.shape, half.meta["scale"], bool(np.allclose(half.joints, (ex.joints + 0.5) / 2 - 0.5))
        ((24, 20, 3), [0.5, 0.5], True)
    """
    height, width = example.image.shape[:2]
    scale = longest_side / max(height, width)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    interpolation = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    image = cv2.resize(example.image, size, interpolation=interpolation)
    factor = np.array([size[0] / width, size[1] / height])
    joints = (example.joints + 0.5) * factor - 0.5
    return replace(example, image=image, joints=joints, meta={**example.meta, "scale": factor.tolist()})


class Resized(JointDataset):
    """Every image scaled to the same longer side (a scale normalisation that needs no labels:
    for data sets with one object filling each image, it evens out the object's size).

    Examples:
        >>> from torchparse.data import Resized, SyntheticFigures
        >>> data = Resized(SyntheticFigures(4, image_size=(48, 40), seed=0), 96)
        >>> len(data), data[0].image.shape, data.mirror_map == data.dataset.mirror_map
        (4, (96, 80, 3), True)
    """

    def __init__(self, dataset: JointDataset, longest_side: int) -> None:
        if longest_side < 8:
            raise ValueError(f"longest_side must be at least 8 pixels, got {longest_side}")
        self.dataset = dataset
        self.longest_side = int(longest_side)
        self.joint_names = tuple(getattr(dataset, "joint_names", ()))
        self.mirror_map = tuple(getattr(dataset, "mirror_map", ()))

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Example:
        return resize_example(self.dataset[index], self.longest_side)


def crop_to_joints(example: Example, margin: float) -> Example:
    """The example cropped to the box around its labelled joints, widened on every side by
    ``margin`` times the box's longer side (clipped to the image); joints shifted with it. An
    example with no labelled joint is returned as it is.

    Training on such crops spends the time on the person and a band of background around it
    instead of on a wide photo's far background (LSP's images are framed like this).

    Examples:
        >>> import numpy as np
        >>> from torchparse.data import Example, crop_to_joints
        >>> joints = np.array([[40.0, 30.0], [60.0, 70.0], [np.nan, np.nan]])
        >>> flags = np.array([True, True, False])
        >>> ex = Example(np.zeros((100, 200, 3), np.uint8), joints, flags, flags, "a.png")
        >>> crop = crop_to_joints(ex, margin=0.25)  # box 20 x 40: widened by 10 on every side
        >>> crop.image.shape, crop.joints[:2].tolist(), crop.meta["crop_origin"]
        ((61, 41, 3), [[10.0, 10.0], [30.0, 50.0]], [30, 20])
    """
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    known = example.labelled & np.isfinite(example.joints).all(-1)
    if not known.any():
        return example
    height, width = example.image.shape[:2]
    low, high = example.joints[known].min(0), example.joints[known].max(0)
    pad = margin * float((high - low).max())
    x0, y0 = (max(0, int(np.floor(v - pad))) for v in low)
    x1 = min(width, int(np.ceil(high[0] + pad)) + 1)
    y1 = min(height, int(np.ceil(high[1] + pad)) + 1)
    image = np.ascontiguousarray(example.image[y0:y1, x0:x1])
    joints = example.joints - np.array([x0, y0], dtype=example.joints.dtype)
    return replace(example, image=image, joints=joints, meta={**example.meta, "crop_origin": [x0, y0]})


class CroppedToJoints(JointDataset):
    """Every example cropped around its labelled joints (see :func:`crop_to_joints`).

    Examples:
        >>> from torchparse.data import CroppedToJoints, SyntheticFigures
        >>> data = CroppedToJoints(SyntheticFigures(2, image_size=(96, 80), seed=0), margin=0.1)
        >>> len(data), data[0].image.shape[0] <= 96, data.mirror_map == data.dataset.mirror_map
        (2, True, True)
    """

    def __init__(self, dataset: JointDataset, margin: float) -> None:
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}")
        self.dataset = dataset
        self.margin = float(margin)
        self.joint_names = tuple(getattr(dataset, "joint_names", ()))
        self.mirror_map = tuple(getattr(dataset, "mirror_map", ()))

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Example:
        return crop_to_joints(self.dataset[index], self.margin)
