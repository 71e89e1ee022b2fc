"""The metrics of a model or parser on prepared examples, and their report: a table on stdout
(one column per iteration, as the paper's Table 1) and plain data for JSON files."""

from __future__ import annotations

import numpy as np
import torch

from ..data.prepared import Prepared
from ..evaluation.metrics import (
    PARSE_STICKS,
    pck,
    perplexity_score,
    sticks_from_part_tree,
    strict_pcp,
    summarize_pck,
    summarize_pcp,
)
from ..learning.learn import evaluate
from ..parsing.model import PoseModel
from ..parsing.parser import IterativeParser, evaluate_parser
from ..parsing.pose import PartTree

__all__ = ["evaluation_batch", "metrics_json", "metrics_of", "print_report", "report"]


def metrics_of(tree: PartTree, data: Prepared, joints: np.ndarray, log_prob: np.ndarray) -> dict:
    """The paper's score, strict PCP per stick and PCK@0.1 per joint of predicted ``joints``
    ``(N, J, 2)`` on ``data``, given ``log_prob`` ``(N,)``: ``log P(L_gt | I)`` of every example."""
    sticks = PARSE_STICKS if tree.keypoints == PartTree.human10().keypoints else sticks_from_part_tree(tree)
    correct, valid = strict_pcp(joints, data.joints, sticks, data.labelled)
    pck_correct, pck_valid = pck(joints, data.joints, data.labelled, alpha=0.1)
    _, known = tree.part_ends(data.joints, data.labelled)
    return {
        "score": perplexity_score(log_prob),
        "num_latent_poses": int((~known.all(1)).sum()),
        "pcp": summarize_pcp(correct, valid, [s.name for s in sticks]),
        "pck": summarize_pck(pck_correct, pck_valid, list(tree.keypoints)),
        "predictions": joints,
    }


def evaluation_batch(device: str | torch.device, given: int | None = None) -> int:
    """Images per evaluation batch: ``given``, else 1 on the CPU (padding a batch to its largest
    image costs more than batching saves there: 0.44 s against 0.87 s per PARSE test image at
    batch 8) and 8 on a GPU."""
    return given if given is not None else (1 if torch.device(device).type == "cpu" else 8)


def report(model: PoseModel | IterativeParser, data: Prepared, batch_size: int) -> list[dict]:
    """Metrics of every iteration (one entry for an edge model alone)."""
    if isinstance(model, IterativeParser):
        results = evaluate_parser(model, data, batch_size)
        tree = model.edge_model.tree
    else:
        results = [evaluate(model, data, batch_size)]
        tree = model.tree
    return [metrics_of(tree, data, r["joints"], r["log_prob"]) for r in results]


def print_report(metrics: list[dict], title: str) -> None:
    """One column per iteration (Iter 0 = edge model), as the paper's Table 1."""
    columns = [f"Iter {i}" for i in range(len(metrics))]
    first = metrics[0]["score"]
    print(f"\n== {title} ==")
    print(
        f"paper's score (mean -log P(L_gt | I)) over {first['num_scored']} images; {first['num_unsupported']} "
        "ground-truth poses outside the model's support are counted apart"
        + (
            f"; {metrics[0]['num_latent_poses']} poses with unlabelled parts marginalise them"
            if metrics[0]["num_latent_poses"]
            else ""
        )
    )
    header = f"{'':<22}" + "".join(f"{c:>9}" for c in columns)
    print(header)
    print(f"{'  -log P(L_gt | I)':<22}" + "".join(f"{m['score']['mean_neg_log_prob']:>9.2f}" for m in metrics))
    print(f"{'  unsupported':<22}" + "".join(f"{m['score']['num_unsupported']:>9d}" for m in metrics))
    for section, key in (("strict PCP %", "pcp"), ("PCK@0.1 %", "pck")):
        print(section)
        for name in metrics[0][key]:
            print(f"  {name:<20}" + "".join(f"{m[key][name]:>9.1f}" for m in metrics))


def metrics_json(metrics: list[dict]) -> list[dict]:
    """The report of every iteration as plain data (for ``--metrics`` and ``test_metrics.json``)."""
    return [{"iteration": i, **{k: v for k, v in m.items() if k != "predictions"}} for i, m in enumerate(metrics)]
