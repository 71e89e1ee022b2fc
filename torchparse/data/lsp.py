"""Leeds Sports Pose (LSP): people in sports images with 14 labelled joints."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from .base import PARSE_JOINTS, PARSE_MIRROR, Example, JointDataset
from .images import read_rgb
from .matfile import load_mat
from .parse import check_index, report_unlabelled_images

__all__ = ["LSPDataset", "LSPExtendedDataset"]

logger = logging.getLogger(__name__)

# Standard protocol: train on images 1..1000, test on 1001..2000 (1-based, inclusive).
_SPLITS = {"train": (1, 1000), "test": (1001, 2000), "all": (1, 2000)}


class LSPDataset(JointDataset):
    """LSP images with their 14 joints, in the order of :data:`PARSE_JOINTS`.

    ``joints.mat`` holds ``joints`` of shape ``(3, 14, N)``: ``(x, y, flag)``, joint, image, 1-based;
    flag 1 marks an occluded joint. Joints come back 0-based, labelled unless their coordinates
    are NaN, visible where the flag is 0 (and labelled). Only images with labels are used: the
    split's images beyond ``N`` are not there
    (the LSP training half has ``N = 1000``, so its ``"test"`` split is empty, which is an error).

    Args:
        root: the LSP folder (``images/im0001.jpg`` .. and ``joints.mat``).
        split: ``"train"`` (images 1..1000), ``"test"`` (1001..2000) or ``"all"`` (those present).

    Attributes:
        indices: 0-based image numbers of this split (``im0001.jpg`` is 0).
        names: their file names.

    Raises:
        FileNotFoundError: naming the missing folder, label file or image.
        ValueError: for an unknown split, a split with no labelled images here, or bad labels.

    Examples:
        >>> from torchparse.data import LSPDataset
        >>> len(LSPDataset.joint_names), LSPDataset.joint_names[LSPDataset.mirror_map[6]]
        (14, 'left_wrist')
        >>> LSPDataset("no_such_folder")
        Traceback (most recent call last):
        ...
        FileNotFoundError: LSP folder not found: no_such_folder
        >>> LSPDataset("no_such_folder", split="val")
        Traceback (most recent call last):
        ...
        ValueError: unknown LSP split 'val'; expected one of ['all', 'test', 'train']
    """

    joint_names = PARSE_JOINTS
    mirror_map = PARSE_MIRROR

    def __init__(self, root: str | os.PathLike, split: str = "train") -> None:
        if split not in _SPLITS:
            raise ValueError(f"unknown LSP split {split!r}; expected one of {sorted(_SPLITS)}")
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise FileNotFoundError(f"LSP folder not found: {self.root}")
        labels = self.root / "joints.mat"
        if not labels.is_file():
            raise FileNotFoundError(f"LSP labels not found: {labels} (is {self.root} the LSP folder?)")
        joints = load_mat(labels).get("joints")
        if isinstance(joints, np.ndarray) and joints.ndim == 3 and joints.shape[:2] == (14, 3):
            raise ValueError(
                f"{labels} has LSP-extended's layout (14, 3, N), whose flags mean the opposite: "
                "read it with LSPExtendedDataset"
            )
        if not isinstance(joints, np.ndarray) or joints.ndim != 3 or joints.shape[:2] != (3, 14):
            shape = getattr(joints, "shape", None)
            raise ValueError(f"{labels}: expected a variable 'joints' of shape (3, 14, N), got {shape}")
        n_labelled = joints.shape[2]
        first, last = _SPLITS[split]
        self.indices = list(range(first - 1, min(last, n_labelled)))
        if not self.indices:
            raise ValueError(
                f"LSP split {split!r} (images {first}..{last}) has no images here: {labels} labels only "
                f"images 1..{n_labelled} (this looks like a partial copy of LSP, e.g. its training half)"
            )
        self.names = [f"im{i + 1:04d}.jpg" for i in self.indices]
        image_dir = self.root / "images"
        n_labels = n_labelled
        missing = [n for n in self.names if not (image_dir / n).is_file()]
        if len(missing) == len(self.names):
            raise FileNotFoundError(
                f"none of the {len(missing)} LSP image(s) of split {split!r} found, first: {image_dir / missing[0]}"
            )
        if missing:  # reported here, skipped by batch runs when read
            logger.warning(
                "%d LSP image(s) of split %r not found, first: %s", len(missing), split, image_dir / missing[0]
            )
        report_unlabelled_images(image_dir, n_labels, "LSP")
        self._image_dir = image_dir
        arr = np.asarray(joints, dtype=np.float64).transpose(2, 1, 0)  # (N, 14, 3)
        flags = arr[:, :, 2]
        if not np.isin(flags, (0, 1)).all():
            raise ValueError(f"{labels}: occlusion flags must be 0 or 1, found {np.unique(flags).tolist()}")
        self._joints = np.ascontiguousarray(arr[:, :, :2]) - 1.0
        self._visible = flags == 0

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> Example:
        i = check_index(index, len(self))
        k = self.indices[i]
        joints = self._joints[k].copy()
        labelled = np.isfinite(joints).all(-1)  # a NaN coordinate: the joint is not labelled
        return Example(
            image=read_rgb(self._image_dir / self.names[i]),
            joints=np.where(labelled[:, None], joints, np.nan),
            visible=self._visible[k] & labelled,
            labelled=labelled,
            name=self.names[i],
            meta={"index": k},
        )


class LSPExtendedDataset(JointDataset):
    """LSP-extended (Johnson & Everingham 2011) images with their 14 joints, in the order of
    :data:`PARSE_JOINTS`; a training set (it has no test split).

    ``joints.mat`` holds ``joints`` of shape ``(14, 3, N)``: joint, ``(x, y, flag)``, image,
    1-based; flag 1 marks an annotated joint, flag 0 one without a label (its coordinates are
    junk). Joints come back 0-based; unannotated ones are ``nan`` and not labelled (visibility is
    not recorded, so every labelled joint counts as visible). The crowd-sourced labels are noisier
    than LSP's.

    Args:
        root: the folder (``images/im00001.jpg`` .. and ``joints.mat``).
        limit: use only the first ``limit`` images.

    Raises:
        FileNotFoundError: naming the missing folder, label file or images.
        ValueError: for labels of another layout.

    Examples:
        >>> from torchparse.data import LSPExtendedDataset
        >>> LSPExtendedDataset("no_such_folder")
        Traceback (most recent call last):
        ...
        FileNotFoundError: LSP-extended folder not found: no_such_folder
    """

    joint_names = PARSE_JOINTS
    mirror_map = PARSE_MIRROR

    def __init__(self, root: str | os.PathLike, limit: int | None = None) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"LSP-extended folder not found: {self.root}")
        labels = self.root / "joints.mat"
        if not labels.is_file():
            raise FileNotFoundError(
                f"LSP-extended labels not found: {labels} (is {self.root} the LSP-extended folder?)"
            )
        joints = load_mat(labels).get("joints")
        if not isinstance(joints, np.ndarray) or joints.ndim != 3 or joints.shape[:2] != (14, 3):
            shape = getattr(joints, "shape", None)
            hint = " (that is LSP's layout: read it with LSPDataset)" if shape and tuple(shape[:2]) == (3, 14) else ""
            raise ValueError(f"{labels}: expected a variable 'joints' of shape (14, 3, N), got {shape}{hint}")
        arr = np.asarray(joints, dtype=np.float64).transpose(2, 0, 1)  # (N, 14, 3)
        if limit is not None:
            arr = arr[:limit]
        flags = arr[:, :, 2]
        if not np.isin(flags, (0, 1)).all():
            raise ValueError(f"{labels}: annotation flags must be 0 or 1, found {np.unique(flags).tolist()}")
        labelled = flags == 1
        self._joints = np.where(labelled[..., None], arr[:, :, :2] - 1.0, np.nan)
        self.names = [f"im{i + 1:05d}.jpg" for i in range(len(arr))]
        self._image_dir = self.root / "images"
        missing = [n for n in self.names if not (self._image_dir / n).is_file()]
        if len(missing) == len(self.names):
            raise FileNotFoundError(
                f"none of the {len(missing)} LSP-extended images found, first: {self._image_dir / missing[0]}"
            )
        if missing:
            logger.warning("%d LSP-extended image(s) not found, first: %s", len(missing), self._image_dir / missing[0])

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> Example:
        i = check_index(index, len(self))
        joints = self._joints[i].copy()
        labelled = np.isfinite(joints).all(-1)
        return Example(
            image=read_rgb(self._image_dir / self.names[i]),
            joints=joints,
            visible=labelled.copy(),
            labelled=labelled,
            name=self.names[i],
            meta={"index": i},
        )
