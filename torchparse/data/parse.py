"""Ramanan's PARSE data set: 305 people images with 14 labelled joints."""

from __future__ import annotations

import logging
import operator
import os
from pathlib import Path

import numpy as np

from .base import PARSE_JOINTS, PARSE_MIRROR, Example, JointDataset
from .images import read_rgb
from .matfile import load_mat

__all__ = ["ParseDataset"]

logger = logging.getLogger(__name__)

# Standard protocol: train on images 1..100, test on 101..305 (1-based, inclusive).
_SPLITS = {"train": (1, 100), "test": (101, 305), "all": (1, 305)}


def report_unlabelled_images(folder: Path, n_labels: int, what: str) -> None:
    """Warn about ``imNNNN.jpg`` files beyond the labelled ones (they are not used)."""
    extra = sorted(p.name for p in folder.glob("im*.jpg") if p.stem[2:].isdigit() and int(p.stem[2:]) > n_labels)
    if extra:
        logger.warning(
            "%d %s image(s) in %s have no labels and are not used, first: %s", len(extra), what, folder, extra[0]
        )


def check_index(index: int, length: int) -> int:
    """``index`` as a non-negative int below ``length`` (negative ones count from the end)."""
    i = operator.index(index)
    if i < 0:
        i += length
    if not 0 <= i < length:
        raise IndexError(f"index {index} out of range for a data set of {length} examples")
    return i


class ParseDataset(JointDataset):
    """The PARSE images with their 14 joints (order :data:`PARSE_JOINTS`, person's left/right).

    Index ``i`` of ``labels.mat``'s ``ptsAll`` is joint ``i`` of :data:`PARSE_JOINTS` (PARSE's own
    ``segmentTypes`` names the same joints by the image's side). Joints come back 0-based (MATLAB's
    ``(x, y)`` minus one), visible and labelled unless their coordinates are NaN.

    Args:
        root: the PARSE folder (``im0001.jpg`` .. ``im0305.jpg`` and ``labels.mat``).
        split: ``"train"`` (images 1..100), ``"test"`` (101..305) or ``"all"``.

    Attributes:
        indices: 0-based image numbers of this split (``im0001.jpg`` is 0).
        names: their file names.

    Raises:
        FileNotFoundError: naming the missing folder, label file or image.
        ValueError: for an unknown split or labels of an unexpected shape.

    Examples:
        >>> from torchparse.data import PARSE_JOINTS, ParseDataset
        >>> ParseDataset.joint_names == PARSE_JOINTS, ParseDataset.joint_names[:2]
        (True, ('right_ankle', 'right_knee'))
        >>> ParseDataset("no_such_folder", split="test")
        Traceback (most recent call last):
        ...
        FileNotFoundError: PARSE folder not found: no_such_folder
    """

    joint_names = PARSE_JOINTS
    mirror_map = PARSE_MIRROR

    def __init__(self, root: str | os.PathLike, split: str = "train") -> None:
        if split not in _SPLITS:
            raise ValueError(f"unknown PARSE split {split!r}; expected one of {sorted(_SPLITS)}")
        self.root = Path(root)
        self.split = split
        if not self.root.is_dir():
            raise FileNotFoundError(f"PARSE folder not found: {self.root}")
        labels = self.root / "labels.mat"
        if not labels.is_file():
            raise FileNotFoundError(f"PARSE labels not found: {labels} (is {self.root} the PARSE folder?)")
        pts = load_mat(labels).get("ptsAll")
        if not isinstance(pts, np.ndarray) or pts.ndim != 3 or pts.shape[:2] != (14, 2):
            shape = getattr(pts, "shape", None)
            raise ValueError(f"{labels}: expected a variable 'ptsAll' of shape (14, 2, N), got {shape}")
        first, last = _SPLITS[split]
        if pts.shape[2] < last:
            raise ValueError(f"{labels}: ptsAll labels {pts.shape[2]} images, split {split!r} needs {first}..{last}")
        self.indices = list(range(first - 1, last))
        self.names = [f"im{i + 1:04d}.jpg" for i in self.indices]
        n_labels = pts.shape[2]
        missing = [n for n in self.names if not (self.root / n).is_file()]
        if len(missing) == len(self.names):
            raise FileNotFoundError(
                f"none of the {len(missing)} PARSE image(s) of split {split!r} found, first: {self.root / missing[0]}"
            )
        if missing:  # reported here, skipped by batch runs when read
            logger.warning(
                "%d PARSE image(s) of split %r not found, first: %s", len(missing), split, self.root / missing[0]
            )
        report_unlabelled_images(self.root, n_labels, "PARSE")
        # (14, 2, N) -> (N, 14, 2), 1-based -> 0-based
        self._joints = np.ascontiguousarray(pts.transpose(2, 0, 1), dtype=np.float64) - 1.0

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int) -> Example:
        i = check_index(index, len(self))
        k = self.indices[i]
        joints = self._joints[k].copy()
        labelled = np.isfinite(joints).all(-1)  # a NaN coordinate: the joint is not labelled
        return Example(
            image=read_rgb(self.root / self.names[i]),
            joints=np.where(labelled[:, None], joints, np.nan),
            visible=labelled.copy(),
            labelled=labelled,
            name=self.names[i],
            meta={"index": k},
        )
