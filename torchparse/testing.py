"""A toy articulated model for examples and tests: a two-part chain (a ``body`` from keypoint
``a`` to ``b``, a ``tail`` from ``b`` to ``c``) small enough to enumerate every pose.

Examples:
    >>> import torch
    >>> from torchparse.testing import toy_model, toy_parser
    >>> model = toy_model()  # T = 4 orientations, states every 2 pixels
    >>> model.tree.names, model.num_orientations, model.stride
    (('body', 'tail'), 4, 2)
    >>> model.posterior(torch.zeros(1, 1, 16, 12), [(16, 12)]).marginals.shape  # (B, K, T, H', W')
    torch.Size([1, 2, 4, 8, 6])
    >>> toy_parser().iterations  # an edge model and a region model around it
    1
"""

from __future__ import annotations

import torch

from .core.part_tree import PartSpec, PartTree
from .parsing.model import PoseModel, RegionModel
from .parsing.parser import IterativeParser
from .parsing.pose import PartGeometry

__all__ = ["toy_geometry", "toy_model", "toy_parser", "toy_tree"]


def toy_tree() -> PartTree:
    """Keypoints ``a, b, c``; parts ``body`` (``a`` to ``b``, the root) and ``tail`` (``b`` to ``c``);
    no left-right mirror pairs."""
    specs = [PartSpec("body", None, ("a",), ("b",)), PartSpec("tail", "body", ("b",), ("c",))]
    return PartTree(["a", "b", "c"], specs, [0, 1, 2])


def toy_geometry() -> PartGeometry:
    """Lengths 6 and 4 pixels, widths 3, the tail anchored 6 pixels below the body's anchor, one
    offset bin for the body and three in each direction for the tail."""
    return PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)


def toy_model(num_orientations: int = 4, stride: int = 2, filters: float = 0.0, **options) -> PoseModel:
    """A :class:`~torchparse.PoseModel` of :func:`toy_tree` and :func:`toy_geometry` with every
    filter weight ``filters`` (0: zero filters; 1: each part scores the edges under it, so that
    bright bars in an image are figures); ``options`` go to the model (e.g. ``features=``,
    ``orientation_prior=``)."""
    model = PoseModel(toy_tree(), toy_geometry(), num_orientations, stride=stride, **options)
    if filters:
        with torch.no_grad():
            for weights in model.crf.filter_bank.filters:
                weights.fill_(filters)
    return model


def toy_parser(iterations: int = 1, **options) -> IterativeParser:
    """An :class:`~torchparse.IterativeParser` of a :func:`toy_model` (``options`` go to it, e.g.
    ``filters=1.0``) and a region model around it."""
    model = toy_model(**options)
    return IterativeParser(model, RegionModel(model), iterations=iterations)
