"""Prepared examples and their minibatches: what training, evaluation and parsing read.

``prepare`` computes the features of labelled examples once into a :class:`Prepared`;
``subset`` and ``concat_prepared`` pick and join examples; ``batches`` cuts them into index
lists and ``pad_batch`` stacks a batch's feature maps of different sizes.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .base import Example

__all__ = ["Prepared", "batches", "concat_prepared", "pad_batch", "prepare", "subset"]

logger = logging.getLogger(__name__)


@dataclass
class Prepared:
    """Examples with their features computed once: all lists of the same length ``N``.

    Attributes:
        features: ``N`` tensors ``(C, h, w)``.
        joints: ``(N, J, 2)`` float64 keypoints; labelled: ``(N, J)`` bool.
        names: image names.
        images: the RGB uint8 images ``(h, w, 3)`` when kept (the region model needs them).
        edge_unaries: for a region model's examples, the edge responses ``phi^e`` ``(K, T, h', w')``
            to use instead of its own edge model's (out-of-fold responses, see
            :mod:`torchparse.learning.stacking`); ``None``: computed by the region model's edge model.
        skipped: why examples of the source were left out (e.g. an image file that cannot be read).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared
        >>> features = [torch.zeros(1, 4, 6), torch.zeros(1, 5, 3)]  # two examples, J = 2 keypoints
        >>> data = Prepared(features, np.zeros((2, 2, 2)), np.ones((2, 2), bool), ["a", "b"])
        >>> len(data), data.sizes, data.images, data.edge_unaries
        (2, [(4, 6), (5, 3)], None, None)
    """

    features: list[Tensor]
    joints: np.ndarray
    labelled: np.ndarray
    names: list[str]
    images: list[np.ndarray] | None = None
    skipped: list[str] = field(default_factory=list)
    edge_unaries: list[Tensor] | None = None

    def __len__(self) -> int:
        return len(self.features)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """Each example's real ``(h, w)``.

        Examples:
            >>> import numpy as np, torch
            >>> from torchparse.data.prepared import Prepared
            >>> Prepared([torch.zeros(3, 4, 6)], np.zeros((1, 2, 2)), np.ones((1, 2), bool), ["a"]).sizes
            [(4, 6)]
        """
        return [tuple(f.shape[-2:]) for f in self.features]

    def size(self, i: int) -> tuple[int, int]:
        """Example ``i``'s real ``(h, w)`` (without building :attr:`sizes` for all of them).

        Examples:
            >>> import numpy as np, torch
            >>> from torchparse.data.prepared import Prepared
            >>> Prepared([torch.zeros(3, 4, 6)], np.zeros((1, 2, 2)), np.ones((1, 2), bool), ["a"]).size(0)
            (4, 6)
        """
        return tuple(self.features[i].shape[-2:])


def prepare(
    examples: Sequence[Example], featurize: Callable[[np.ndarray], Tensor], keep_images: bool = False
) -> Prepared:
    """Compute features ``(C, h, w)`` of every example's image with ``featurize`` (and keep the
    images themselves if asked).

    Examples:
        >>> from torchparse import EdgeFeatures
        >>> from torchparse.data import SyntheticFigures
        >>> from torchparse.data.prepared import prepare
        >>> data = prepare(list(SyntheticFigures(4, image_size=(48, 40), seed=0)), EdgeFeatures(), keep_images=True)
        >>> len(data), data.features[0].shape, data.joints.shape, data.labelled.shape, data.images[0].shape
        (4, torch.Size([1, 48, 40]), (4, 14, 2), (4, 14), (48, 40, 3))
    """
    feats = [featurize(e.image) for e in examples]
    joints = np.stack([e.joints for e in examples]) if examples else np.zeros((0, 0, 2))
    labelled = np.stack([e.labelled for e in examples]) if examples else np.zeros((0, 0), bool)
    labelled = labelled & np.isfinite(joints).all(-1)  # a joint without coordinates cannot be labelled
    _report_joints_outside(examples, joints, labelled)
    images = [e.image for e in examples] if keep_images else None
    return Prepared(feats, joints, labelled, [e.name for e in examples], images)


def _report_joints_outside(examples: Sequence[Example], joints: np.ndarray, labelled: np.ndarray) -> None:
    """Warn (naming an example) about labelled joints outside their image: their parts' anchors
    are clamped into the image when poses are encoded."""
    outside = []
    for i, example in enumerate(examples):
        height, width = example.image.shape[:2]
        x, y = joints[i, :, 0], joints[i, :, 1]
        off = labelled[i] & ((x < -0.5) | (y < -0.5) | (x > width - 0.5) | (y > height - 0.5))
        if off.any():
            j = int(np.flatnonzero(off)[0])
            outside.append(f"{example.name}: joint {j} at ({x[j]:.1f}, {y[j]:.1f}) in a {width} x {height} image")
    if outside:
        logger.warning(
            "%d of %d images have labelled joints outside the image, e.g. %s; their parts are clamped into the image",
            len(outside),
            len(examples),
            outside[0],
        )


def concat_prepared(parts: Sequence[Prepared]) -> Prepared:
    """One :class:`Prepared` holding the examples of all ``parts`` in order (same keypoint set).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared, concat_prepared, subset
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> both = concat_prepared([data, subset(data, [0])])
        >>> len(both), both.names, both.joints.shape
        (6, ['a', 'b', 'c', 'd', 'e', 'a'], (6, 2, 2))
    """
    if len({p.joints.shape[1:] for p in parts}) > 1:
        raise ValueError(f"cannot join data sets with different keypoints: {[p.joints.shape[1:] for p in parts]}")
    images = None if any(p.images is None for p in parts) else [im for p in parts for im in p.images]
    given = [p.edge_unaries is not None for p in parts]
    if any(given) and not all(given):
        raise ValueError("cannot join examples with and without edge_unaries")
    return Prepared(
        [f for p in parts for f in p.features],
        np.concatenate([p.joints for p in parts]),
        np.concatenate([p.labelled for p in parts]),
        [n for p in parts for n in p.names],
        images,
        edge_unaries=[u for p in parts for u in p.edge_unaries] if all(given) else None,
    )


def subset(data: Prepared, keep: Sequence[int]) -> Prepared:
    """The examples ``keep`` of ``data``, in that order.

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared, subset
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> some = subset(data, [3, 0])
        >>> some.names, some.joints.shape, len(some.features)
        (['d', 'a'], (2, 2, 2), 2)
    """
    keep = [int(i) for i in keep]
    return Prepared(
        [data.features[i] for i in keep],
        data.joints[keep],
        data.labelled[keep],
        [data.names[i] for i in keep],
        None if data.images is None else [data.images[i] for i in keep],
        edge_unaries=None if data.edge_unaries is None else [data.edge_unaries[i] for i in keep],
    )


def pad_batch(features: Sequence[Tensor]) -> Tensor:
    """Stack ``(C, h, w)`` maps into ``(B, C, H, W)``, zero-padding bottom and right.

    Examples:
        >>> import torch
        >>> from torchparse.data.prepared import pad_batch
        >>> batch = pad_batch([torch.ones(1, 2, 3), torch.ones(1, 3, 2)])
        >>> batch.shape, batch[0, 0].int().tolist()
        (torch.Size([2, 1, 3, 3]), [[1, 1, 1], [1, 1, 1], [0, 0, 0]])
    """
    height = max(f.shape[-2] for f in features)
    width = max(f.shape[-1] for f in features)
    return torch.stack([F.pad(f, (0, width - f.shape[-1], 0, height - f.shape[-2])) for f in features])


def batches(data: Prepared, batch_size: int, order: Sequence[int] | None = None) -> Iterator[list[int]]:
    """Index lists of consecutive minibatches over ``order`` (default: data order).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared, batches
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> list(batches(data, 2)), list(batches(data, 3, order=[4, 2, 0]))
        ([[0, 1], [2, 3], [4]], [[4, 2, 0]])
    """
    order = list(range(len(data))) if order is None else list(order)
    for start in range(0, len(order), batch_size):
        yield order[start : start + batch_size]


def tracked_batches(
    data: Prepared, batch_size: int, progress: Callable | None = None, desc: str = "batches"
) -> Iterable[list[int]]:
    """:func:`batches` in data order, through ``progress(iterable, total, desc)`` when given
    (e.g. the commands' progress bars).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared, tracked_batches
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> seen = []
        >>> list(tracked_batches(data, 2, lambda it, total, desc: seen.append((total, desc)) or it, "parsing"))
        [[0, 1], [2, 3], [4]]
        >>> seen
        [(3, 'parsing')]
    """
    index = list(batches(data, batch_size))
    return index if progress is None else progress(index, len(index), desc)
