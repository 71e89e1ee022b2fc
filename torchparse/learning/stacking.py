"""Out-of-fold (stacked) training inputs of the region model.

The region model learns how far to trust colour models made from a parse. If the parses of its
training images come from an edge model trained on those very images, they are far better than
any parse of a new image, and the region model learns to trust colour models (and edge responses)
that a test image will not give it. Here the training images are split into folds; for each fold
an edge model is trained on the other folds and parses the held-out fold, and a region model
trained on the other folds' held-out inputs re-parses it for the later iterations. Every input
of an image therefore comes from models that never saw the image (nor its mirror image).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from ..data.prepared import Prepared, concat_prepared, subset
from ..data.transforms import MIRROR_SUFFIX
from ..parsing.model import PoseModel, RegionModel
from ..parsing.parser import IterativeParser, region_data

__all__ = ["assign_folds", "out_of_fold_region_data", "source_name"]

logger = logging.getLogger(__name__)


def source_name(name: str) -> str:
    """The name of the photograph an example comes from: a mirror image's without its suffix.

    Examples:
        >>> from torchparse.learning.stacking import source_name
        >>> source_name("im0001.jpg#mirror"), source_name("im0001.jpg")
        ('im0001.jpg', 'im0001.jpg')
    """
    return name[: -len(MIRROR_SUFFIX)] if name.endswith(MIRROR_SUFFIX) else name


def assign_folds(names: list[str], folds: int, seed: int = 0) -> np.ndarray:
    """A fold ``0 .. folds - 1`` for every example, ``(N,)`` int.

    Examples of one photograph (an image and its mirror image) share a fold; the photographs are
    dealt to the folds in a seeded random order, so fold sizes differ by at most one photograph.

    Raises:
        ValueError: for fewer than 2 folds, or more folds than photographs.

    Examples:
        >>> import numpy as np
        >>> from torchparse.learning.stacking import assign_folds
        >>> names = ["a.jpg", "b.jpg", "c.jpg", "a.jpg#mirror", "b.jpg#mirror", "c.jpg#mirror"]
        >>> fold = assign_folds(names, 2, seed=0)
        >>> fold.shape, bool((fold[:3] == fold[3:]).all()), sorted(np.bincount(fold[:3]).tolist())
        ((6,), True, [1, 2])
    """
    sources = sorted({source_name(n) for n in names})
    if folds < 2 or folds > len(sources):
        raise ValueError(f"folds must be in 2..{len(sources)} (the number of photographs), got {folds}")
    order = np.random.default_rng(seed).permutation(len(sources))
    fold_of_source = {sources[i]: rank % folds for rank, i in enumerate(order)}
    return np.array([fold_of_source[source_name(n)] for n in names], dtype=np.int64)


def out_of_fold_region_data(
    data: Prepared,
    fold_of: np.ndarray,
    train_edge: Callable[[int, Prepared], PoseModel],
    train_region: Callable[[int, RegionModel, Prepared], None],
    make_parser: Callable[[PoseModel], IterativeParser],
    iterations: int = 1,
    batch_size: int = 8,
) -> Prepared:
    """The region model's training inputs of every example and every re-parse, out of fold.

    For each fold ``f``: ``train_edge(f, examples of the other folds)`` returns an edge model,
    whose parses of fold ``f`` give its first re-parse's label images and its edge responses;
    for ``iterations > 1``, ``train_region(f, region_model, inputs)`` trains (in place) the
    region model of ``make_parser(edge_model_f)`` on the other folds' first-re-parse inputs, and
    that parser re-parses fold ``f`` for re-parses ``2 .. iterations``.

    Args:
        data: training examples with their images.
        fold_of: ``(N,)`` fold of every example (see :func:`assign_folds`).
        train_edge: the edge models' trainer (checkpointing is its own).
        train_region: the region models' trainer (checkpointing is its own).
        make_parser: the pipeline around an edge model (a fresh region model, the run's features).
        iterations: re-parses the final region model will run.

    Returns:
        ``iterations * N`` examples with ``edge_unaries`` (see :func:`~torchparse.parsing.parser.region_data`).

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.learning import prepare
        >>> from torchparse.learning.stacking import out_of_fold_region_data
        >>> figures = list(tp.data.SyntheticFigures(4, image_size=(48, 40), seed=0))
        >>> data, tree = prepare(figures, tp.EdgeFeatures(), keep_images=True), tp.PartTree.human10()
        >>> edge = lambda fold, part: tp.PoseModel(tree, tp.fit_geometry(tree, part.joints, part.labelled, 4, 4), 4, 4)
        >>> parser = lambda edge_model: tp.IterativeParser(edge_model, tp.RegionModel(edge_model))
        >>> out = out_of_fold_region_data(data, [0, 1, 0, 1], edge, None, parser)  # 1 iteration: no train_region
        >>> len(out), out.features[0].shape, out.edge_unaries[0].shape  # features: edges and 6 label images
        (4, torch.Size([7, 48, 40]), torch.Size([10, 4, 12, 10]))
    """
    fold_of = np.asarray(fold_of)
    if fold_of.shape != (len(data),):
        raise ValueError(f"fold_of must have one fold per example ({len(data)}), got shape {fold_of.shape}")
    folds = sorted(set(fold_of.tolist()))
    held = {f: np.flatnonzero(fold_of == f) for f in folds}
    rest = {f: np.flatnonzero(fold_of != f) for f in folds}
    parsers, first = {}, {}
    for f in folds:
        logger.info(
            "fold %d of %d: edge model on %d examples, parsing %d", f + 1, len(folds), len(rest[f]), len(held[f])
        )
        parsers[f] = make_parser(train_edge(f, subset(data, rest[f])))
        first[f] = region_data(parsers[f], subset(data, held[f]), batch_size, 1, with_edge_unaries=True)
    if iterations == 1:
        return concat_prepared([first[f] for f in folds])
    out = []
    for f in folds:
        logger.info(
            "fold %d of %d: region model, re-parsing %d examples %d times", f + 1, len(folds), len(held[f]), iterations
        )
        train_region(f, parsers[f].region_model, concat_prepared([first[g] for g in folds if g != f]))
        out.append(region_data(parsers[f], subset(data, held[f]), batch_size, iterations, with_edge_unaries=True))
    return concat_prepared(out)
