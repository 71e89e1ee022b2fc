"""The metrics of a model or parser on prepared examples: the paper's score, strict PCP and PCK
for every iteration, and the same as plain data for JSON files."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from ..core.part_tree import PartTree
from ..data.prepared import Prepared
from ..evaluation.metrics import (
    PARSE_STICKS,
    double_counting,
    limb_end_pairs,
    pck,
    perplexity_score,
    sticks_from_part_tree,
    strict_pcp,
    summarize_double_counting,
    summarize_pck,
    summarize_pcp,
)
from ..parsing.model import PoseModel
from ..parsing.parser import IterativeParser, evaluate_parser
from .learn import evaluate

__all__ = ["evaluation_batch", "metrics_json", "metrics_of", "report"]


def metrics_of(tree: PartTree, data: Prepared, joints: np.ndarray, log_prob: np.ndarray) -> dict:
    """The paper's score, strict PCP per stick and PCK@0.1 per joint of predicted ``joints``
    ``(N, J, 2)`` on ``data``, given ``log_prob`` ``(N,)``: ``log P(L_gt | I)`` of every example.

    Examples:
        Predicting the ground truth itself, with probability 1:

        >>> import numpy as np
        >>> from torchparse.learning import DataConfig, PipelineConfig
        >>> from torchparse.learning.report import metrics_of
        >>> from torchparse.learning.sources import load_split
        >>> config = PipelineConfig(DataConfig(train_images=2, image_size=(48, 40)))
        >>> data = load_split(config, "train")
        >>> metrics = metrics_of(config.data.tree(), data, data.joints, np.zeros(len(data)))
        >>> metrics["pcp"]["overall"], metrics["pck"]["overall"], metrics["score"]["num_scored"]
        (100.0, 100.0, 2)
    """
    sticks = PARSE_STICKS if tree.keypoints == PartTree.human10().keypoints else sticks_from_part_tree(tree)
    correct, valid = strict_pcp(joints, data.joints, sticks, data.labelled)
    pck_correct, pck_valid = pck(joints, data.joints, data.labelled, alpha=0.1)
    _, known = tree.part_ends(data.joints, data.labelled)
    metrics = {
        "score": perplexity_score(log_prob),
        "num_latent_poses": int((~known.all(1)).sum()),
        "pcp": summarize_pcp(correct, valid, [s.name for s in sticks]),
        "pck": summarize_pck(pck_correct, pck_valid, list(tree.keypoints)),
    }
    pairs = limb_end_pairs(tree)
    if pairs:
        counted, scored = double_counting(joints, data.joints, pairs, data.labelled)
        metrics["double_counting"] = summarize_double_counting(counted, scored, list(pairs))
    return {**metrics, "predictions": joints}


def evaluation_batch(device: str | torch.device, given: int | None = None) -> int:
    """Images per evaluation batch: ``given``, else 1 on the CPU (padding a batch to its largest
    image costs more than batching saves there: 0.44 s against 0.87 s per PARSE test image at
    batch 8) and 8 on a GPU.

    Examples:
        >>> from torchparse.learning.report import evaluation_batch
        >>> evaluation_batch("cpu"), evaluation_batch("cuda:0"), evaluation_batch("cpu", given=4)
        (1, 8, 4)
    """
    return given if given is not None else (1 if torch.device(device).type == "cpu" else 8)


def report(
    model: PoseModel | IterativeParser,
    data: Prepared,
    batch_size: int,
    progress: Callable | None = None,
    on_final: Callable | None = None,
) -> list[dict]:
    """Metrics of every iteration (one entry for an edge model alone); ``progress`` wraps the
    batches (``progress(iterable, total, desc)``); ``on_final`` sees a parser's final result of
    every batch (:func:`~torchparse.parsing.parser.evaluate_parser`; an edge model alone has none).

    Examples:
        An untrained edge model on two synthetic images:

        >>> from torchparse.learning import DataConfig, PipelineConfig
        >>> from torchparse.learning.pipeline import new_edge_model
        >>> from torchparse.learning.report import report
        >>> from torchparse.learning.sources import load_split
        >>> config = PipelineConfig(DataConfig(train_images=2, image_size=(48, 40)))
        >>> data = load_split(config, "train")
        >>> metrics = report(new_edge_model(config, data, channels=1), data, batch_size=1)
        >>> len(metrics), sorted(metrics[0]), metrics[0]["predictions"].shape
        (1, ['double_counting', 'num_latent_poses', 'pck', 'pcp', 'predictions', 'score'], (2, 14, 2))
    """
    if isinstance(model, IterativeParser):
        results = evaluate_parser(model, data, batch_size, progress, on_final)
        tree = model.edge_model.tree
    else:
        results = [evaluate(model, data, batch_size, progress)]
        tree = model.tree
    return [metrics_of(tree, data, r["joints"], r["log_prob"]) for r in results]


def metrics_json(metrics: list[dict]) -> list[dict]:
    """The report of every iteration as plain data (for ``--metrics`` and ``test_metrics.json``).

    Examples:
        >>> from torchparse.learning.report import metrics_json
        >>> metrics_json([{"pcp": {"overall": 50.0}, "predictions": None}])
        [{'iteration': 0, 'pcp': {'overall': 50.0}}]
    """
    return [{"iteration": i, **{k: v for k, v in m.items() if k != "predictions"}} for i, m in enumerate(metrics)]
