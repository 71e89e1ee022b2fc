"""Command-line entry points: ``train.py`` / ``python -m torchparse train`` and ``eval.py`` /
``python -m torchparse eval``. Scripts configure logging and print; the library only logs."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from .data import CocoKeypoints, LSPDataset, MirroredDataset, ParseDataset, SyntheticFigures
from .data.base import JointDataset
from .features import edge_map, oriented_edge_map, soften
from .learn import Prepared, TrainConfig, evaluate, load_checkpoint, prepare, train
from .metrics import (
    PARSE_STICKS,
    pck,
    perplexity_score,
    sticks_from_part_tree,
    strict_pcp,
    summarize_pck,
    summarize_pcp,
)
from .model import PoseModel
from .pose import PartTree, fit_geometry
from .viz import save_filter_image

logger = logging.getLogger("torchparse")

DATASETS = ("synthetic", "parse", "lsp", "coco")


@dataclass
class RunConfig:
    """Everything ``train.py`` needs; saved in the checkpoint so that ``eval.py`` can rebuild the data."""

    dataset: str = "synthetic"
    root: str | None = None
    out: str = "runs/edge"
    epochs: int = 9
    batch_size: int = 8
    lr: float = 0.02
    weight_decay: float = 1e-3
    optimizer: str = "adam"
    seed: int = 0
    orientations: int = 12
    stride: int = 2
    bin_size: int = 1
    margin_bins: int = 1
    features: str = "edges"
    edge_blur: float = 0.0
    mirror: bool = True
    train_images: int = 160
    test_images: int = 100
    image_size: tuple[int, int] = (112, 96)
    clutter: int = 12
    figure_size: tuple[float, float] = (0.7, 0.85)
    train_json: str = "train.json"
    test_json: str = "test.json"
    part_tree: str | None = None


# -- data ------------------------------------------------------------------------------------------


def part_tree_for(config: RunConfig) -> PartTree:
    if config.part_tree:
        return PartTree.from_dict(json.loads(Path(config.part_tree).read_text()))
    if config.dataset == "coco":
        raise SystemExit("--dataset coco needs --part-tree FILE.json (parts over the data set's keypoint names)")
    return PartTree.human10()


def dataset_split(config: RunConfig, split: str, root: str | None = None) -> JointDataset:
    """The examples of one split (``train`` or ``test``) of the configured data set."""
    root = root or config.root
    if config.dataset == "synthetic":
        seed = config.seed if split == "train" else config.seed + 1_000_003
        count = config.train_images if split == "train" else config.test_images
        return SyntheticFigures(
            count,
            seed=seed,
            image_size=tuple(config.image_size),
            part_tree=part_tree_for(config),
            clutter=config.clutter,
            size=tuple(config.figure_size),
        )
    if root is None:
        raise SystemExit(f"--dataset {config.dataset} needs --root PATH (the data set's folder)")
    if config.dataset == "parse":
        return ParseDataset(root, split)
    if config.dataset == "lsp":
        return LSPDataset(root, split)
    if config.dataset == "coco":
        name = config.train_json if split == "train" else config.test_json
        return CocoKeypoints(Path(root) / "images", Path(root) / name)
    raise SystemExit(f"unknown dataset {config.dataset!r}; choose from {DATASETS}")


def featurizer(config: RunConfig):
    if config.features == "edges":
        return lambda image: soften(edge_map(image), config.edge_blur)
    if config.features.startswith("oriented"):
        bins = int(config.features[len("oriented") :] or 4)
        return lambda image: soften(oriented_edge_map(image, bins), config.edge_blur)
    raise SystemExit(f"--features must be 'edges' or 'orientedN', got {config.features!r}")


def in_channels(config: RunConfig) -> int:
    return 1 if config.features == "edges" else int(config.features[len("oriented") :] or 4)


def load_split(config: RunConfig, split: str, root: str | None = None, mirror: bool = False) -> Prepared:
    data = dataset_split(config, split, root)
    if mirror:
        data = MirroredDataset(data)
    return prepare(list(_progress(data, len(data), f"features ({split})")), featurizer(config))


def complete_poses(data: Prepared, tree: PartTree) -> Prepared:
    """Keep the examples whose every part has both ends labelled (training needs whole poses)."""
    _, known = tree.part_ends(data.joints, data.labelled)
    keep = np.flatnonzero(known.all(1))
    if len(keep) < len(data):
        logger.warning(
            "%d of %d training images have unlabelled parts and are left out", len(data) - len(keep), len(data)
        )
    return Prepared(
        [data.features[i] for i in keep], data.joints[keep], data.labelled[keep], [data.names[i] for i in keep]
    )


# -- progress, logging -----------------------------------------------------------------------------


def _progress(iterable, total: int, desc: str):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but a bare progress bar is not worth a crash
        return iterable
    return tqdm(iterable, total=total, desc=desc, leave=False, dynamic_ncols=True, disable=not sys.stderr.isatty())


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(asctime)s %(levelname)s %(message)s"
    )


# -- metrics ---------------------------------------------------------------------------------------


def report(model: PoseModel, data: Prepared, batch_size: int) -> dict:
    """The paper's score, strict PCP per stick and PCK@0.1 per joint on prepared examples."""
    result = evaluate(model, data, batch_size)
    sticks = PARSE_STICKS if model.tree.keypoints == PartTree.human10().keypoints else sticks_from_part_tree(model.tree)
    correct, valid = strict_pcp(result["joints"], data.joints, sticks, data.labelled)
    pck_correct, pck_valid = pck(result["joints"], data.joints, data.labelled, alpha=0.1)
    log_prob = result["log_prob"]
    return {
        "score": perplexity_score(log_prob[~np.isnan(log_prob)]),
        "num_unlabelled_poses": int(np.isnan(log_prob).sum()),
        "pcp": summarize_pcp(correct, valid, [s.name for s in sticks]),
        "pck": summarize_pck(pck_correct, pck_valid, list(model.tree.keypoints)),
        "predictions": result["joints"],
    }


def print_report(metrics: dict, title: str) -> None:
    score = metrics["score"]
    print(f"\n== {title} ==")
    unlabelled = metrics["num_unlabelled_poses"]
    print(
        f"paper's score, mean -log P(L_gt | I): {score['mean_neg_log_prob']:.3f} over {score['num_scored']} images"
        f" ({score['num_unsupported']} with a ground-truth pose outside the model's support are left out"
        + (f", {unlabelled} with unlabelled parts too)" if unlabelled else ")")
    )
    print(f"{'strict PCP':<22}{'%':>7}")
    for name, value in metrics["pcp"].items():
        print(f"  {name:<20}{value:>7.1f}")
    print(f"{'PCK@0.1':<22}{'%':>7}")
    for name, value in metrics["pck"].items():
        print(f"  {name:<20}{value:>7.1f}")


# -- train -----------------------------------------------------------------------------------------


def _train_parser() -> argparse.ArgumentParser:
    defaults = RunConfig()
    p = argparse.ArgumentParser(prog="train.py", description="Train the edge-based deformable model (Theta^e).")
    p.add_argument("--dataset", choices=DATASETS, default=defaults.dataset)
    p.add_argument("--root", help="data set folder (PARSE, lsp-train or a COCO folder with images/ and *.json)")
    p.add_argument("--out", default=defaults.out, help="output folder; the checkpoint is OUT/model.pt")
    p.add_argument("--resume", action="store_true", help="continue from OUT/model.pt")
    for name in (
        "epochs",
        "batch_size",
        "seed",
        "orientations",
        "stride",
        "bin_size",
        "margin_bins",
        "train_images",
        "test_images",
        "clutter",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(defaults, name))
    for name in ("lr", "weight_decay", "edge_blur"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(defaults, name))
    p.add_argument("--optimizer", choices=("adam", "sgd"), default=defaults.optimizer)
    p.add_argument("--features", default=defaults.features, help="'edges' (paper) or 'orientedN' (N edge channels)")
    p.add_argument("--no-mirror", dest="mirror", action="store_false", help="do not add mirrored training images")
    p.add_argument("--image-size", type=int, nargs=2, default=defaults.image_size, metavar=("H", "W"))
    p.add_argument(
        "--figure-size",
        type=float,
        nargs=2,
        default=defaults.figure_size,
        metavar=("MIN", "MAX"),
        help="synthetic figures' height as a fraction of the image",
    )
    p.add_argument("--train-json", default=defaults.train_json)
    p.add_argument("--test-json", default=defaults.test_json)
    p.add_argument("--part-tree", help="JSON part tree (needed for --dataset coco)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--verbose", action="store_true")
    return p


def train_main(argv: Sequence[str] | None = None) -> int:
    args = _train_parser().parse_args(argv)
    _setup_logging(args.verbose)
    config = RunConfig(**{f.name: getattr(args, f.name) for f in fields(RunConfig) if hasattr(args, f.name)})
    config.image_size, config.figure_size = tuple(config.image_size), tuple(config.figure_size)
    torch.manual_seed(config.seed)
    out = Path(config.out)
    checkpoint_path = out / "model.pt"
    resume = None
    if args.resume:
        if not checkpoint_path.exists():
            raise SystemExit(f"--resume: no checkpoint at {checkpoint_path}")
        model, resume = load_checkpoint(checkpoint_path, args.device)
        saved = resume.get("run_config", {})
        config = RunConfig(**{**saved, "epochs": config.epochs, "out": config.out})
        config.image_size, config.figure_size = tuple(config.image_size), tuple(config.figure_size)
        logger.info("resuming from epoch %d of %s", resume["epoch"], checkpoint_path)
    mirror = config.mirror and config.dataset != "synthetic"
    train_data = complete_poses(load_split(config, "train", mirror=mirror), part_tree_for(config))
    logger.info("%d training images%s", len(train_data), " (with mirrors)" if mirror else "")
    if resume is None:
        tree = part_tree_for(config)
        geometry = fit_geometry(
            tree,
            train_data.joints,
            train_data.labelled,
            config.orientations,
            config.stride,
            config.bin_size,
            config.margin_bins,
        )
        model = PoseModel(tree, geometry, config.orientations, config.stride, in_channels(config))
    model.to(args.device)
    train_config = TrainConfig(
        config.epochs, config.batch_size, config.lr, config.weight_decay, config.optimizer, config.seed
    )
    history = train(
        model,
        train_data,
        train_config,
        checkpoint_path,
        resume,
        progress=_progress,
        extra_payload={"run_config": _plain(config)},
    )
    logger.info("saved %s (losses per epoch: %s)", checkpoint_path, ", ".join(f"{h:.3f}" for h in history))
    save_filter_image(model.crf, out / "filters.png")
    logger.info("filters drawn in %s", out / "filters.png")
    try:
        test_data = load_split(config, "test")
    except ValueError as err:  # e.g. LSP's test half is not in this copy
        print(f"no test metrics: {err}")
        return 0
    print_report(report(model, test_data, config.batch_size), f"{config.dataset} test ({len(test_data)} images)")
    return 0


def _plain(config: RunConfig) -> dict:
    data = asdict(config)
    data["image_size"] = list(config.image_size)
    data["figure_size"] = list(config.figure_size)
    return data


# -- eval ------------------------------------------------------------------------------------------


def _eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eval.py", description="Evaluate a trained model on a data set split.")
    p.add_argument("--checkpoint", required=True, help="a model.pt written by train.py")
    p.add_argument("--dataset", choices=DATASETS, help="default: the one the model was trained on")
    p.add_argument("--root", help="data set folder (default: the training root)")
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--predictions", help="write the MAP joints of every image to this JSON file")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="cpu")
    p.add_argument("--verbose", action="store_true")
    return p


def eval_main(argv: Sequence[str] | None = None) -> int:
    args = _eval_parser().parse_args(argv)
    _setup_logging(args.verbose)
    model, checkpoint = load_checkpoint(args.checkpoint, args.device)
    saved = dict(checkpoint.get("run_config", {}))
    if args.dataset and args.dataset != saved.get("dataset"):
        saved = {**saved, "dataset": args.dataset, "root": None}
    config = RunConfig(**saved)
    data = load_split(config, args.split, root=args.root)
    metrics = report(model, data, args.batch_size)
    print_report(metrics, f"{config.dataset} {args.split} ({len(data)} images)")
    if args.predictions:
        entries = [
            {"image": name, "joints": [[float(x), float(y)] for x, y in joints]}
            for name, joints in zip(data.names, metrics["predictions"], strict=True)
        ]
        Path(args.predictions).write_text(json.dumps(entries, indent=1))
        print(f"MAP joints of {len(entries)} images written to {args.predictions}")
    return 0
