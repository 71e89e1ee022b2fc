"""``eval.py`` / ``python -m torchparse eval``: the paper's score, strict PCP and PCK of every
iteration of a trained or shipped model on a data set split."""

from __future__ import annotations

import argparse
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..evaluation.calibration import (
    Calibration,
    PCPConfidence,
    calibration_report,
    load_calibration,
    posterior_pcp_confidence,
    sticks_of,
)
from ..evaluation.metrics import strict_pcp
from ..evaluation.viz import reliability_diagram, save_rgb
from ..learning.config import PipelineConfig
from ..parsing.parser import IterativeParser
from ..parsing.pretrained import PRETRAINED, pretrained_path
from ..parsing.scales import ScaleSearch, evaluate_scale_search
from ..unary.features import EdgeFeatures
from .common import (
    HelpFormatter,
    UsageError,
    add_scale_search_options,
    load_any,
    progress_bar,
    require_non_negative,
    run_command,
    start,
)
from .config import DATASETS, config_from
from .datasets import load_split
from .reporting import evaluation_batch, metrics_json, metrics_of, print_report, report

__all__ = ["eval_main"]

logger = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eval.py", description="Evaluate a trained model on a data set split.", formatter_class=HelpFormatter
    )
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a model.pt (pipeline) or edge.pt written by train.py")
    source.add_argument("--pretrained", choices=PRETRAINED, help="a model shipped with torchparse")
    p.add_argument("--dataset", choices=DATASETS, help="default: the one the model was trained on")
    p.add_argument("--root", help="data set folder (default: the folder the model was trained on)")
    p.add_argument(
        "--split",
        default="test",
        choices=("train", "test", "all", "validation"),
        help="the split to evaluate; 'validation': the last --validation images of the training split (default: "
        "%(default)s)",
    )
    p.add_argument(
        "--validation",
        type=int,
        help="with --split validation: how many of the training split's last images (default: the run's own "
        "--validation, when the model was trained on the same data set)",
    )
    p.add_argument("--iterations", type=int, help="region re-parses (default: the model's)")
    p.add_argument(
        "--predictions", help="write the final iteration's MAP joints of every image to this JSON file (default: none)"
    )
    p.add_argument("--metrics", help="write the metrics of every iteration to this JSON file (default: none)")
    p.add_argument(
        "--batch-size", type=int, help="images per batch (default: 1 on the CPU, where batching does not pay; 8 on GPU)"
    )
    p.add_argument(
        "--scale-search",
        action="store_true",
        help="parse every image over a pyramid of scales, the person's height a latent variable (as the parse "
        "command does; default: at the image's own scale, as the model was trained)",
    )
    add_scale_search_options(p)
    p.add_argument(
        "--calibration",
        action="store_true",
        help="also measure the confidences of the final iteration: expected calibration error of each stick's and "
        "the person's probability of being right, before and after the model's calibration (the file beside its "
        "weights), and the precision and recall of the low_confidence flag",
    )
    p.add_argument(
        "--reliability",
        help="with --calibration: write the reliability diagram (pooled, person, each part) to this PNG (default: "
        "none)",
    )
    p.add_argument("--seed", type=int, default=0, help="with --calibration: random seed of the posterior samples")
    p.add_argument("--device", default="cpu", help="torch device to evaluate on, e.g. cuda")
    p.add_argument("--verbose", action="store_true", help="log debugging detail")
    return p


def eval_main(argv: Sequence[str] | None = None) -> int:
    """``eval.py``: the paper's score, strict PCP and PCK of every iteration on a split.

    Examples:
        A bad option ends the run with its name (exit status 1), before any model is read:

        >>> from torchparse.cli import eval_main
        >>> try:
        ...     eval_main(["--pretrained", "parse", "--iterations", "-1"])
        ... except SystemExit as stop:
        ...     print(stop)
        --iterations must be >= 0, got -1
    """
    args = _parser().parse_args(argv)
    start(args.verbose)
    return run_command(_eval_run, args)


def _scale_search_report(model, data, args: argparse.Namespace) -> list[dict]:
    """The metrics of the parser's final iteration searched over scales (one column)."""
    if not isinstance(model, IterativeParser):
        raise UsageError("error: --scale-search needs a pipeline model.pt (an edge model alone is not a parser)")
    try:
        search = ScaleSearch(model, tuple(args.heights), reparse_scales=args.reparse_scales or None)
    except ValueError as err:
        raise UsageError(f"error: --heights / --reparse-scales: {err}") from None
    found = evaluate_scale_search(search, data, progress_bar)
    return [metrics_of(model.edge_model.tree, data, found["joints"], found["log_prob"])]


def _calibration_of(args: argparse.Namespace, model: IterativeParser) -> Calibration:
    """The calibration beside the model's weights, else the identity (the model's own probabilities)."""
    weights = Path(args.checkpoint) if args.checkpoint else pretrained_path(args.pretrained)
    found = load_calibration(weights)
    if found is None:
        print(f"no calibration beside {weights}: 'calibrated' below is the model's own probabilities")
        return Calibration.identity([s.name for s in sticks_of(model.edge_model.tree)])
    return found


def _collector(collected: dict, calibration: Calibration, device, seed: int):
    """A hook of :func:`~torchparse.parsing.parser.evaluate_parser` that keeps the raw confidences
    of every final parse, at the model's own temperature and at the calibration's."""
    generator = torch.Generator(device).manual_seed(seed)

    def collect(final, index: list[int]) -> None:
        n = calibration.num_samples
        own = posterior_pcp_confidence(final, n, generator)
        tempered = (
            own
            if calibration.temperature == 1
            else posterior_pcp_confidence(final, n, generator, temperature=calibration.temperature)
        )
        for b, i in enumerate(index):
            collected[i] = (own.parts[b], own.person[b], tempered.parts[b], tempered.person[b])

    return collect


def _calibration_figures(model, data, predictions, collected: dict, calibration: Calibration, args) -> dict:
    """Print (and draw) the calibration of the final iteration's confidences; their figures."""
    sticks = sticks_of(model.edge_model.tree)
    names = [s.name for s in sticks]
    rows = [collected[i] for i in range(len(data))]
    own = PCPConfidence(np.stack([r[0] for r in rows]), np.array([r[1] for r in rows]))
    tempered = PCPConfidence(np.stack([r[2] for r in rows]), np.array([r[3] for r in rows]))
    correct, valid = strict_pcp(predictions, data.joints, sticks, data.labelled)
    calibrated = calibration(tempered, names)
    raw = Calibration.identity(names, flag_threshold=calibration.flag_threshold)
    found = {
        "raw": calibration_report(own, correct, valid, raw, names),
        "calibrated": calibration_report(calibrated, correct, valid, calibration, names),
        "temperature": calibration.temperature,
        "num_samples": calibration.num_samples,
        "fitted_on": calibration.fitted_on,
    }
    print(
        f"calibration of the final iteration's confidences ({calibration.num_samples} posterior samples an image; "
        f"calibrated: temperature {calibration.temperature:g} and the maps beside the weights)"
    )
    print(f"{'expected calibration error':<28}{'raw':>9}{'calibrated':>12}")
    r, c = found["raw"], found["calibrated"]
    print(f"{'  sticks pooled':<28}{r['part_ece']:>9.3f}{c['part_ece']:>12.3f}   ({r['sticks']} sticks)")
    for name in names:
        print(f"{'  ' + name:<28}{r['per_part_ece'][name]:>9.3f}{c['per_part_ece'][name]:>12.3f}")
    print(f"{'  person (>= 80 % right)':<28}{r['person_ece']:>9.3f}{c['person_ece']:>12.3f}   ({r['images']} images)")
    print(
        f"low_confidence (expected share of right sticks < {calibration.flag_threshold:g}): {c['flagged']} flagged, "
        f"{c['bad']} images with fewer than half their sticks right; precision {100 * c['flag_precision']:.0f} %, "
        f"recall {100 * c['flag_recall']:.0f} %"
    )
    if args.reliability:
        panels = {
            "sticks pooled": {"raw": (own.parts, correct, valid), "calibrated": (calibrated.parts, correct, valid)},
            "person": {
                "raw": (own.person, c["person_correct"], None),
                "calibrated": (calibrated.person, c["person_correct"], None),
            },
        }
        for s, name in enumerate(names):
            panels[name] = {
                "raw": (own.parts[:, s], correct[:, s], valid[:, s]),
                "calibrated": (calibrated.parts[:, s], correct[:, s], valid[:, s]),
            }
        save_rgb(reliability_diagram(panels), args.reliability, "the reliability diagram")
        print(f"reliability diagram written to {args.reliability}")
    for side in (found["raw"], found["calibrated"]):
        side.pop("person_correct")
    return found


def _data_root(args: argparse.Namespace, config: PipelineConfig) -> str | None:
    """The data set folder to read: ``--root``, else the one the model was trained on, which must
    then be found from here."""
    dataset, root = config.data.dataset, config.data.root
    if args.root is not None or dataset == "synthetic":
        return args.root
    if root is not None and not Path(root).is_dir():
        raise UsageError(
            f"error: the {dataset} folder this model was trained on, {root}, is not found from {Path.cwd()}: "
            f"pass --root with the {dataset} folder"
        )
    return root


def _eval_run(args: argparse.Namespace) -> int:
    """The run of :func:`eval_main`; 1 when images of the split could not be read."""
    require_non_negative(args, "iterations")
    if args.batch_size is not None and args.batch_size < 1:
        raise UsageError(f"error: --batch-size must be at least 1, got {args.batch_size}")
    model, checkpoint = load_any(args.checkpoint, args.pretrained, args.device)
    saved = dict(checkpoint.get("run_config", {}))
    if args.dataset and args.dataset != saved.get("dataset"):
        saved = {**saved, "dataset": args.dataset, "root": None, "validation": 0}
    if args.validation is not None:
        saved = {**saved, "validation": args.validation}
    config = config_from(saved)
    if args.split == "validation" and not config.data.validation:
        raise UsageError("error: --split validation needs --validation N (the run held out no images of this data set)")
    if isinstance(model, IterativeParser):
        if args.iterations is not None:
            model.iterations = args.iterations
        features = model.features
    else:
        features = EdgeFeatures(
            **checkpoint.get("parser", {}).get(
                "features", {"kind": config.features.kind, "blur": config.features.edge_blur}
            )
        )
    data = load_split(config, args.split, root=_data_root(args, config), features=features)
    logger.info(
        "evaluating %s on %d images of the %s %s split",
        args.checkpoint or args.pretrained,
        len(data),
        config.data.dataset,
        args.split,
    )
    title = f"{config.data.dataset} {args.split} ({len(data)} images)"
    calibration, collected = None, None
    if args.calibration or args.reliability:
        if args.scale_search or not isinstance(model, IterativeParser):
            raise UsageError("error: --calibration needs a pipeline model parsed at the images' own scale")
        calibration, collected = _calibration_of(args, model), {}
    if args.scale_search:
        metrics = _scale_search_report(model, data, args)
        title += f", over scales {args.heights[0]}..{args.heights[1]}"
    else:
        hook = None if collected is None else _collector(collected, calibration, model.edge_model.device, args.seed)
        metrics = report(model, data, evaluation_batch(args.device, args.batch_size), progress_bar, hook)
    print_report(metrics, title)
    if collected is not None:
        found = _calibration_figures(model, data, metrics[-1]["predictions"], collected, calibration, args)
        metrics[-1]["calibration"] = found
    if args.metrics:
        Path(args.metrics).write_text(json.dumps(metrics_json(metrics), indent=1))
    if args.predictions:
        entries = [
            {"image": name, "joints": [[float(x), float(y)] for x, y in joints]}
            for name, joints in zip(data.names, metrics[-1]["predictions"], strict=True)
        ]
        Path(args.predictions).write_text(json.dumps(entries, indent=1))
        print(f"MAP joints of {len(entries)} images (iteration {len(metrics) - 1}) written to {args.predictions}")
    if data.skipped:
        print(f"skipped {len(data.skipped)} images that could not be read (see the log above)")
        return 1
    return 0
