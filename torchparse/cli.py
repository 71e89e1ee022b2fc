"""Command-line entry points: ``train.py`` / ``python -m torchparse train`` and ``eval.py`` /
``python -m torchparse eval``. Scripts configure logging and print; the library only logs."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from .allocator import keep_freed_memory
from .data import (
    CocoKeypoints,
    FirstImages,
    ImageRange,
    LSPDataset,
    MirroredDataset,
    ParseDataset,
    Resized,
    SyntheticFigures,
)
from .data.base import JointDataset
from .data.images import ImageFiles, ImageReadError, image_paths
from .features import EdgeFeatures
from .learn import (
    Prepared,
    TrainConfig,
    TrainingInterruptedError,
    concat_prepared,
    evaluate,
    load_checkpoint,
    prepare,
    save_checkpoint,
    subset,
    train,
    unreachable_poses,
)
from .metrics import (
    PARSE_STICKS,
    pck,
    perplexity_score,
    sticks_from_part_tree,
    strict_pcp,
    summarize_pck,
    summarize_pcp,
)
from .model import PoseModel, RegionModel
from .parser import IterativeParser, evaluate_parser, region_data
from .pose import PartGeometry, PartTree, fit_geometry, part_axes
from .pretrained import PRETRAINED, pretrained, pretrained_checkpoint
from .region import ColourSettings
from .stacking import assign_folds, out_of_fold_region_data
from .viz import parse_figure, save_filter_image, save_rgb

logger = logging.getLogger("torchparse")

DATASETS = ("synthetic", "parse", "lsp", "coco")


@dataclass
class RunConfig:
    """Everything ``train.py`` needs; saved in the checkpoint so that ``eval.py`` can rebuild the data."""

    dataset: str = "synthetic"
    root: str | None = None
    out: str = "runs/synthetic"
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
    bin_coverage: float = 1.0
    longest_side: int | None = None
    features: str = "edges"
    edge_blur: float = 1.0
    region_epochs: int = 6
    iterations: int = 2
    colour_bins: int = 8
    colour_prior: float = 20.0
    labels: str = "soft"
    mirror: bool = True
    train_images: int = 160
    test_images: int = 100
    image_size: tuple[int, int] = (112, 96)
    clutter: int = 12
    figure_size: tuple[float, float] = (0.7, 0.85)
    train_json: str = "train.json"
    test_json: str = "test.json"
    part_tree: str | None = None
    extra: tuple[str, ...] = ()
    extra_images: int | None = None
    orientation_prior: bool = False
    region_weight_decay: float | None = None
    folds: int = 0
    stacked_iterations: int | None = None
    validation: int = 0


# -- data ------------------------------------------------------------------------------------------


def part_tree_for(config: RunConfig) -> PartTree:
    """The part tree of a run: ``--part-tree FILE.json`` or the 10-part human."""
    if config.part_tree:
        try:
            return PartTree.from_dict(json.loads(Path(config.part_tree).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise SystemExit(f"--part-tree {config.part_tree}: {err}") from None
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


def featurizer(config: RunConfig) -> EdgeFeatures:
    """The edge features of a run (``--features``, ``--edge-blur``)."""
    try:
        return EdgeFeatures(config.features, config.edge_blur)
    except ValueError as err:
        raise SystemExit(f"--features / --edge-blur: {err}") from None


def _check_keypoints(data: JointDataset, tree: PartTree) -> None:
    """The part tree's keypoints must be the data set's joints, in its order (joints are read by index)."""
    names = list(getattr(data, "joint_names", ()))
    if names and names != list(tree.keypoints):
        missing = [k for k in tree.keypoints if k not in names]
        detail = f"the data set has no {missing}" if missing else "they are in another order"
        raise SystemExit(
            f"the part tree's keypoints {list(tree.keypoints)} do not match the data set's {names}: {detail}; "
            "list the data set's keypoints in its own order in the part tree"
        )


def load_split(
    config: RunConfig,
    split: str,
    root: str | None = None,
    mirror: bool = False,
    features: EdgeFeatures | None = None,
    limit: int | None = None,
) -> Prepared:
    """One split's examples with features computed (and images kept); unreadable images are left
    out with the reason in ``skipped``. With ``config.validation = N`` the ``train`` split loses its
    last ``N`` images to the ``validation`` split."""
    data = dataset_split(config, "train" if split == "validation" else split, root)
    _check_keypoints(data, part_tree_for(config))
    if config.validation and split in ("train", "validation"):
        if not 0 < config.validation < len(data):
            raise SystemExit(f"--validation {config.validation}: the training split has {len(data)} images")
        cut = len(data) - config.validation
        data = ImageRange(data, 0, cut) if split == "train" else ImageRange(data, cut, len(data))
    if config.longest_side:
        data = Resized(data, config.longest_side)
    if limit is not None:
        data = FirstImages(data, limit)
    if mirror:
        data = MirroredDataset(data)
    examples, skipped = [], []
    for i in _progress(range(len(data)), len(data), f"features ({split})"):
        try:
            examples.append(data[i])
        except (OSError, ImageReadError) as err:  # one bad file is reported and left out, not fatal
            logger.error("skipped example %d of the %s split: %s", i, split, err)
            skipped.append(str(err))
    if not examples:
        raise SystemExit(f"none of the {len(data)} images of the {split} split could be read")
    prepared = prepare(examples, features or featurizer(config), keep_images=True)
    prepared.skipped = skipped
    return prepared


def labelled_poses(data: Prepared, tree: PartTree) -> Prepared:
    """Keep the examples with at least one labelled part; unlabelled parts are latent (marginalised)."""
    _, known = tree.part_ends(data.joints, data.labelled)
    keep = np.flatnonzero(known.any(1))
    latent = int((~known[keep]).any(1).sum())
    if latent:
        logger.info("%d training images have unlabelled parts, marginalised as latent", latent)
    if len(keep) < len(data):
        logger.warning("%d of %d training images label no part and are left out", len(data) - len(keep), len(data))
    return subset(data, keep)


def reachable_poses(model: PoseModel, data: Prepared) -> Prepared:
    """Leave out (with a warning) the training images whose labelled parts the model cannot join
    through their latent ones."""
    bad = set(unreachable_poses(model, data))
    if bad:
        logger.warning(
            "%d training images are left out: their labelled poses lie outside the model's support (%s)",
            len(bad),
            ", ".join(data.names[i] for i in sorted(bad)),
        )
    return subset(data, [i for i in range(len(data)) if i not in bad])


# -- progress, logging -----------------------------------------------------------------------------


def _progress(iterable, total: int, desc: str, always: bool = False):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but a bare progress bar is not worth a crash
        return iterable
    return tqdm(
        iterable, total=total, desc=desc, leave=always, dynamic_ncols=True, disable=not (always or sys.stderr.isatty())
    )


def _start(verbose: bool) -> None:
    """What every command does first: logging, and the allocator kept from page-faulting on
    every new map (see :mod:`torchparse.allocator`)."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format="%(asctime)s %(levelname)s %(message)s"
    )
    keep_freed_memory()


# -- metrics ---------------------------------------------------------------------------------------


def metrics_of(tree: PartTree, data: Prepared, joints: np.ndarray, log_prob: np.ndarray) -> dict:
    """The paper's score, strict PCP per stick and PCK@0.1 per joint of predicted ``joints``."""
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


# -- train -----------------------------------------------------------------------------------------


def _train_parser() -> argparse.ArgumentParser:
    defaults = RunConfig()
    p = argparse.ArgumentParser(
        prog="train.py",
        description="Train the iterative parser: the edge model Theta^e, then the region model Theta^r on "
        "label images from the edge model's parses of the training images.",
    )
    p.add_argument("--dataset", choices=DATASETS, default=defaults.dataset)
    p.add_argument("--root", help="data set folder (PARSE, lsp-train or a COCO folder with images/ and *.json)")
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="DATASET=ROOT",
        help="more training data, e.g. lsp=../shared/data/lsp-train (repeatable; test stays the main data set)",
    )
    p.add_argument("--longest-side", type=int, help="scale every image to this longer side (pixels)")
    p.add_argument("--extra-images", type=int, help="use only the first N images of each --extra data set")
    p.add_argument("--out", default=defaults.out, help="output folder: OUT/edge.pt, then the pipeline OUT/model.pt")
    p.add_argument("--resume", action="store_true", help="continue from OUT/edge.pt and OUT/model.pt")
    for name in (
        "epochs",
        "region_epochs",
        "iterations",
        "batch_size",
        "seed",
        "orientations",
        "stride",
        "bin_size",
        "margin_bins",
        "train_images",
        "test_images",
        "clutter",
        "colour_bins",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(defaults, name))
    for name in ("lr", "weight_decay", "edge_blur", "colour_prior", "bin_coverage"):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(defaults, name))
    p.add_argument(
        "--folds",
        type=int,
        default=defaults.folds,
        help="train the region model on out-of-fold parses: K edge (and region) models, each parsing the images it "
        "did not train on, for every re-parse the parser runs; 0 parses the training images with the final edge "
        "model itself (default: %(default)s)",
    )
    p.add_argument(
        "--region-weight-decay",
        type=float,
        help="weight decay of the region model's parameters (its pixel-level filters over the label images; "
        "default: --weight-decay)",
    )
    p.add_argument(
        "--orientation-prior",
        action="store_true",
        help="learn a bias for every part and absolute orientation (prefers upright figures; default: off)",
    )
    p.add_argument(
        "--stacked-iterations",
        type=int,
        help="with --folds: the re-parses whose out-of-fold inputs the region model trains on (default: "
        "--iterations, every re-parse it will run)",
    )
    p.add_argument(
        "--validation",
        type=int,
        default=defaults.validation,
        help="hold out the last N images of the training split (and their mirrors) and report on them instead of "
        "the test split, to choose settings (default: %(default)s)",
    )
    p.add_argument(
        "--labels",
        choices=("soft", "binary"),
        default=defaults.labels,
        help="label images: the clipped colour log-ratio (soft) or the paper's test P(fg) > P(bg) (binary)",
    )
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


def _config_from(saved: dict, **overrides) -> RunConfig:
    names = {f.name for f in fields(RunConfig)}
    config = RunConfig(**{k: v for k, v in {**saved, **overrides}.items() if k in names})
    config.image_size, config.figure_size = tuple(config.image_size), tuple(config.figure_size)
    config.extra = tuple(config.extra)
    return config


def _check_settings(config: RunConfig) -> None:
    """Nonsensical options end the run before any work, each named."""
    problems = [
        f"--{name.replace('_', '-')} must be >= {low}, got {getattr(config, name)}"
        for name, low in (("orientations", 1), ("stride", 1), ("region_epochs", 0), ("iterations", 0), ("bin_size", 1))
        if getattr(config, name) < low
    ]
    if config.folds < 0 or config.folds == 1:
        problems.append(f"--folds must be 0 (in-sample parses) or at least 2, got {config.folds}")
    if config.region_weight_decay is not None and config.region_weight_decay < 0:
        problems.append(f"--region-weight-decay must be >= 0, got {config.region_weight_decay}")
    if config.stacked_iterations is not None and config.stacked_iterations < 1:
        problems.append(f"--stacked-iterations must be >= 1, got {config.stacked_iterations}")
    if config.validation < 0:
        problems.append(f"--validation must be >= 0, got {config.validation}")
    if not 0 < config.bin_coverage <= 1:
        problems.append(f"--bin-coverage must be in (0, 1], got {config.bin_coverage}")
    try:
        TrainConfig(config.epochs, config.batch_size, config.lr, config.weight_decay, config.optimizer, config.seed)
    except ValueError as err:
        problems.append(str(err))
    if problems:
        raise SystemExit("error: " + "; ".join(problems))


def _mirrors(config: RunConfig) -> bool:
    """Whether the training (and validation) images get their mirror images."""
    return config.mirror and config.dataset != "synthetic"


def _training_data(config: RunConfig, features: EdgeFeatures) -> Prepared:
    mirror = _mirrors(config)
    parts = [load_split(config, "train", mirror=mirror, features=features)]
    for item in config.extra:
        name, _, root = item.partition("=")
        if name not in DATASETS or not root:
            raise SystemExit(f"--extra must be DATASET=ROOT with DATASET in {DATASETS}, got {item!r}")
        extra_config = _config_from(_plain(config), dataset=name, validation=0)
        parts.append(load_split(extra_config, "train", root, mirror, features, config.extra_images))
    data = parts[0] if len(parts) == 1 else concat_prepared(parts)
    data = labelled_poses(data, part_tree_for(config))
    logger.info("%d training images%s", len(data), " (with mirrors)" if mirror else "")
    return data


def train_main(argv: Sequence[str] | None = None) -> int:
    """``train.py``; under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains on its share of
    each batch with DistributedDataParallel (gloo on CPU, nccl on GPU), rank 0 writes the files."""
    args = _train_parser().parse_args(argv)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        cuda = args.device.startswith("cuda")
        if cuda:
            args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
            torch.cuda.set_device(args.device)
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    rank = torch.distributed.get_rank() if distributed else 0
    _start(args.verbose)
    if rank != 0:  # one process speaks for the run
        logging.getLogger().setLevel(logging.WARNING)
    try:
        return _train_run(args, rank)
    except TrainingInterruptedError as stopped:
        print(f"{stopped}; run the same command with --resume to continue")
        return 130
    finally:
        if distributed:
            torch.distributed.destroy_process_group()


def _train_run(args: argparse.Namespace, rank: int) -> int:
    config = _config_from(vars(args))
    progress = _progress if rank == 0 else None
    torch.manual_seed(config.seed)
    out = Path(config.out)
    edge_path, pipeline_path = out / "edge.pt", out / "model.pt"
    edge_resume = region_resume = None
    if args.resume:
        if not edge_path.exists():
            raise SystemExit(f"--resume: no checkpoint at {edge_path}")
        edge_model, edge_resume = _load(edge_path, args.device)
        keep = {"epochs": config.epochs, "region_epochs": config.region_epochs, "out": config.out}
        config = _config_from(edge_resume.get("run_config", {}), **keep)
        logger.info("resuming from epoch %d of %s", edge_resume["epoch"], edge_path)
        if pipeline_path.exists():
            region_model, region_resume = _load(pipeline_path, args.device)
    _check_settings(config)
    features = featurizer(config)
    train_data = _training_data(config, features)
    smallest = min(min(size) for size in train_data.sizes)
    if config.stride > smallest:
        raise SystemExit(f"--stride {config.stride} is larger than the smallest training image side ({smallest} px)")
    if edge_resume is None:
        edge_model = new_edge_model(config, train_data, features.channels)
    edge_model.to(args.device)
    train_data = reachable_poses(edge_model, train_data)
    payload = {
        "run_config": _plain(config),
        "parser": {"iterations": config.iterations, "features": features.to_dict()},
    }

    history = train(
        edge_model, train_data, train_config(config, config.epochs), edge_path, edge_resume, progress, payload
    )
    logger.info("edge model: %s (losses per epoch: %s)", edge_path, ", ".join(f"{h:.3f}" for h in history))
    if rank == 0:
        save_filter_image(edge_model.crf, out / "filters-edge.png")
    model: PoseModel | IterativeParser = edge_model
    if config.region_epochs > 0:
        colour = ColourSettings(config.colour_bins, config.colour_prior, config.labels == "soft")
        if region_resume is None:
            region_model = RegionModel(edge_model, colour)
        region_model.to(args.device)
        parser = IterativeParser(edge_model, region_model, config.iterations, features)
        if config.folds >= 2:
            region_train = _stacked_region_data(
                config, edge_model.geometry, train_data, features, colour, args, progress, payload
            )
        else:
            logger.info("label images of the training images from the edge model's parses")
            region_train = region_data(parser, train_data, evaluation_batch(args.device))
        history = train(
            region_model,
            region_train,
            train_config(config, config.region_epochs, region=True),
            pipeline_path,
            region_resume,
            progress,
            payload,
        )
        logger.info("region model: %s (losses per epoch: %s)", pipeline_path, ", ".join(f"{h:.3f}" for h in history))
        logger.info(
            "learned edge-feature weights per part: %s", [round(float(w), 3) for w in region_model.edge_weight.detach()]
        )
        if rank == 0:
            save_filter_image(region_model.crf, out / "filters-region.png")
        model = parser
    if rank != 0:
        return 0
    if config.folds >= 2 and config.region_epochs > 0:
        metrics = _cross_validation(config, train_data, features, args.device)
        print_report(
            metrics, f"{config.dataset} cross-validation ({len(train_data)} training images, {config.folds} folds)"
        )
        (out / "cross_validation_metrics.json").write_text(json.dumps(metrics_json(metrics), indent=1))
    split = "validation" if config.validation else "test"
    try:
        test_data = load_split(config, split, mirror=_mirrors(config) and split == "validation", features=features)
    except ValueError as err:  # e.g. LSP's test half is not in this copy
        print(f"no test metrics: {err}")
        return 0
    metrics = report(model, test_data, evaluation_batch(args.device))
    print_report(metrics, f"{config.dataset} {split} ({len(test_data)} images)")
    (out / f"{split}_metrics.json").write_text(json.dumps(metrics_json(metrics), indent=1))
    return 0


def train_config(config: RunConfig, epochs: int, region: bool = False) -> TrainConfig:
    """The optimiser settings of a run, for ``epochs`` epochs (of the region model: ``region``)."""
    decay = config.region_weight_decay if region and config.region_weight_decay is not None else config.weight_decay
    return TrainConfig(epochs, config.batch_size, config.lr, decay, config.optimizer, config.seed)


def new_edge_model(config: RunConfig, data: Prepared, channels: int) -> PoseModel:
    """An untrained edge model whose part geometry is fitted on the poses of ``data``."""
    tree = part_tree_for(config)
    geometry = fit_geometry(
        tree,
        data.joints,
        data.labelled,
        config.orientations,
        config.stride,
        config.bin_size,
        config.margin_bins,
        config.bin_coverage,
    )
    return edge_model_of(config, geometry, channels)


def edge_model_of(config: RunConfig, geometry: PartGeometry, channels: int) -> PoseModel:
    """An untrained edge model of a run with the given part geometry."""
    return PoseModel(
        part_tree_for(config),
        geometry,
        config.orientations,
        config.stride,
        channels,
        orientation_prior=config.orientation_prior,
    )


def _cross_validation(config: RunConfig, data: Prepared, features: EdgeFeatures, device: str) -> list[dict]:
    """Metrics of every iteration of the fold pipelines (``OUT/folds/``) on the training images
    each held out: a K-fold cross-validation that costs one more parse of the training set. The
    fold region models are trained on first re-parses only, the final one on every re-parse."""
    fold_of = assign_folds(data.names, config.folds, config.seed)
    folds_dir = Path(config.out) / "folds"
    order, per_fold = [], []
    for fold in range(config.folds):
        held = np.flatnonzero(fold_of == fold)
        region_path = folds_dir / f"region-{fold}.pt"
        model, _ = _load(region_path if region_path.exists() else folds_dir / f"edge-{fold}.pt", device)
        part = subset(data, held)
        if isinstance(model, RegionModel):
            parser = IterativeParser(model.edge_model, model, config.iterations, features)
            per_fold.append(evaluate_parser(parser, part, evaluation_batch(device)))
        else:
            per_fold.append([evaluate(model, part, evaluation_batch(device))])
        order.extend(held.tolist())
    ordered = subset(data, order)
    return [
        metrics_of(
            part_tree_for(config),
            ordered,
            np.concatenate([f[i]["joints"] for f in per_fold]),
            np.concatenate([f[i]["log_prob"] for f in per_fold]),
        )
        for i in range(len(per_fold[0]))
    ]


def _stacked_region_data(
    config: RunConfig,
    geometry: PartGeometry,
    data: Prepared,
    features: EdgeFeatures,
    colour: ColourSettings,
    args: argparse.Namespace,
    progress,
    payload: dict,
) -> Prepared:
    """The region model's training inputs out of fold (``--folds K``): every re-parse the parser
    will run, each from fold models that never saw the image; fold models are checkpointed in
    ``OUT/folds/`` and picked up again by ``--resume``.

    The fold models are made to parse as the final models will: they share the final edge model's
    part geometry (fitted on all training poses: a few numbers per part), and each trains for
    ``K / (K - 1)`` times the epochs on its ``(K - 1) / K`` of the images, as many optimiser steps
    as the final model takes (with fewer steps their pairwise terms stay flatter, their parses
    blurrier, and a region model trained on those parses misreads the final edge model's)."""
    folds_dir = Path(config.out) / "folds"
    scale = config.folds / (config.folds - 1)

    def fitted(path: Path, model: PoseModel, part: Prepared, epochs: int, region: bool = False) -> None:
        resume = None
        if args.resume and path.exists():
            saved, resume = _load(path, args.device)
            model.load_state_dict(saved.state_dict())
        train(model, part, train_config(config, epochs, region), path, resume, progress, payload)

    def train_edge(fold: int, part: Prepared) -> PoseModel:
        model = edge_model_of(config, geometry, features.channels).to(args.device)
        fitted(folds_dir / f"edge-{fold}.pt", model, part, math.ceil(config.epochs * scale))
        return model

    def train_region(fold: int, model: RegionModel, part: Prepared) -> None:
        fitted(folds_dir / f"region-{fold}.pt", model, part, math.ceil(config.region_epochs * scale), region=True)

    def make_parser(edge: PoseModel) -> IterativeParser:
        return IterativeParser(edge, RegionModel(edge, colour).to(args.device), config.iterations, features)

    fold_of = assign_folds(data.names, config.folds, config.seed)
    count = config.iterations if config.stacked_iterations is None else config.stacked_iterations
    logger.info("region model inputs out of %d folds, for %d re-parses", config.folds, count)
    return out_of_fold_region_data(
        data, fold_of, train_edge, train_region, make_parser, max(count, 1), evaluation_batch(args.device)
    )


def _plain(config: RunConfig) -> dict:
    data = asdict(config)
    data["image_size"] = list(config.image_size)
    data["figure_size"] = list(config.figure_size)
    data["extra"] = list(config.extra)
    return data


# -- eval ------------------------------------------------------------------------------------------


def _eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="eval.py", description="Evaluate a trained model on a data set split.")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="a model.pt (pipeline) or edge.pt written by train.py")
    source.add_argument("--pretrained", choices=PRETRAINED, help="a model shipped with torchparse")
    p.add_argument("--dataset", choices=DATASETS, help="default: the one the model was trained on")
    p.add_argument("--root", help="data set folder (default: the training root)")
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--iterations", type=int, help="region re-parses (default: the model's)")
    p.add_argument("--predictions", help="write the final iteration's MAP joints of every image to this JSON file")
    p.add_argument("--metrics", help="write the metrics of every iteration to this JSON file")
    p.add_argument(
        "--batch-size", type=int, help="images per batch (default: 1 on the CPU, where batching does not pay; 8 on GPU)"
    )
    p.add_argument("--device", default="cpu")
    p.add_argument("--verbose", action="store_true")
    return p


def _require_non_negative(args: argparse.Namespace, *names: str) -> None:
    """End a script naming any of these options that is negative (``None``: not given)."""
    bad = [f"--{n} must be >= 0, got {getattr(args, n)}" for n in names if (getattr(args, n) or 0) < 0]
    if bad:
        raise SystemExit("; ".join(bad))


def _load(path: str | Path, device: str) -> tuple[PoseModel, dict]:
    """:func:`load_checkpoint` for a script: a bad file ends the run with its reason, not a traceback."""
    try:
        return load_checkpoint(path, device)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None


def load_any(
    checkpoint: str | None, pretrained_name: str | None, device: str
) -> tuple[PoseModel | IterativeParser, dict]:
    """A parser (pipeline checkpoint or a shipped model) or an edge model, with its checkpoint dict."""
    if pretrained_name is not None:
        return pretrained(pretrained_name, device), pretrained_checkpoint(pretrained_name)
    model, saved = _load(checkpoint, device)
    if isinstance(model, RegionModel):
        return IterativeParser.from_checkpoint(saved).to(device), saved
    return model, saved


def eval_main(argv: Sequence[str] | None = None) -> int:
    """``eval.py``: the paper's score, strict PCP and PCK of every iteration on a split."""
    args = _eval_parser().parse_args(argv)
    _start(args.verbose)
    _require_non_negative(args, "iterations")
    if args.batch_size is not None and args.batch_size < 1:
        raise SystemExit(f"error: --batch-size must be at least 1, got {args.batch_size}")
    model, checkpoint = load_any(args.checkpoint, args.pretrained, args.device)
    saved = dict(checkpoint.get("run_config", {}))
    if args.dataset and args.dataset != saved.get("dataset"):
        saved = {**saved, "dataset": args.dataset, "root": None}
    config = _config_from(saved)
    if isinstance(model, IterativeParser):
        if args.iterations is not None:
            model.iterations = args.iterations
        features = model.features
    else:
        features = EdgeFeatures(
            **checkpoint.get("parser", {}).get("features", {"kind": config.features, "blur": config.edge_blur})
        )
    data = load_split(config, args.split, root=args.root, features=features)
    metrics = report(model, data, evaluation_batch(args.device, args.batch_size))
    print_report(metrics, f"{config.dataset} {args.split} ({len(data)} images)")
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


# -- parse -----------------------------------------------------------------------------------------


def _parse_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchparse parse",
        description="Parse images: for each, a picture (input, parse map, best pose, samples) and a JSON of the "
        "MAP joints and part poses, named after the image.",
    )
    p.add_argument("images", nargs="+", help="image files or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--checkpoint", help="a pipeline model.pt from train.py (default: the pretrained PARSE model)")
    p.add_argument("--pretrained", default="parse", choices=PRETRAINED)
    p.add_argument("--iterations", type=int, help="region re-parses (default: the model's)")
    p.add_argument("--samples", type=int, default=4, help="sampled poses drawn in the picture")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=2, help="processes that read the images ahead (0: none)")
    p.add_argument("--verbose", action="store_true")
    return p


def _parse_record(parser: IterativeParser, name: str, results: list) -> dict:
    model = parser.region_model if len(results) > 1 else parser.edge_model
    final = results[-1]
    pose = final.map_poses[0].cpu().numpy()
    axes = part_axes(pose, model.geometry.lengths, model.num_orientations, model.stride)
    step = 2 * math.pi / model.num_orientations
    return {
        "image": name,
        "iterations": len(results) - 1,
        "log_partition": [float(r.log_partition[0]) for r in results],
        "joints": {
            k: None if np.isnan(xy).any() else [float(xy[0]), float(xy[1])]
            for k, xy in zip(model.tree.keypoints, final.map_joints[0], strict=True)
        },
        "parts": [
            {
                "name": part_name,
                "anchor": [float(a[0][0]), float(a[0][1])],
                "end": [float(a[1][0]), float(a[1][1])],
                "angle": float(t * step),
                "state": [int(t), int(y), int(x)],
            }
            for part_name, a, (t, y, x) in zip(model.tree.names, axes, pose, strict=True)
        ],
        "convention": "pixels (x, y), 0-based; angle in radians, 0 = pointing down the image, counter-clockwise",
    }


def parse_main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchparse parse``: a Fig. 4-style picture and a JSON per image."""
    args = _parse_parser().parse_args(argv)
    _start(args.verbose)
    _require_non_negative(args, "samples", "iterations", "workers")
    if args.checkpoint:
        parser, _ = load_any(args.checkpoint, None, args.device)
        if not isinstance(parser, IterativeParser):
            raise SystemExit(f"{args.checkpoint} is an edge model only; parse needs a pipeline model.pt")
    else:
        parser = pretrained(args.pretrained, args.device)
    try:
        paths = image_paths(args.images)
    except FileNotFoundError as err:
        raise SystemExit(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator(parser.edge_model._device).manual_seed(args.seed)
    # images are read (and bad files found) in worker processes while the models parse
    loader = DataLoader(ImageFiles(paths), batch_size=None, num_workers=args.workers, collate_fn=_as_read)
    skipped = []
    for path, image, error in _progress(loader, len(paths), "parsing", always=True):
        try:
            if error is not None:
                raise ValueError(error)
            _parse_and_write(parser, path, image, out, args, generator)
        except ValueError as err:  # unreadable, or unusable (e.g. smaller than the parts)
            logger.error("skipped %s: %s", path, err)
            skipped.append(path)
    done = len(paths) - len(skipped)
    print(f"parsed {done} of {len(paths)} images into {out}" + (f"; skipped {len(skipped)}" if skipped else ""))
    return 1 if skipped else 0


def _as_read(item: tuple) -> tuple:
    return item  # (DataLoader would turn the NumPy image into a tensor)


def _parse_and_write(parser: IterativeParser, path: str, image: np.ndarray, out: Path, args, generator) -> None:
    results = parser([image], args.iterations, num_samples=args.samples, generator=generator)
    model = parser.region_model if len(results) > 1 else parser.edge_model
    final = results[-1]
    lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
    best = part_axes(final.map_poses[0].cpu().numpy(), lengths, t, s)
    samples = None if final.samples is None else part_axes(final.samples[:, 0].cpu().numpy(), lengths, t, s)
    stem = Path(path).stem
    save_rgb(parse_figure(image, final.parse_maps[0], best, samples), out / f"{stem}_parse.png")
    (out / f"{stem}.json").write_text(json.dumps(_parse_record(parser, Path(path).name, results), indent=1))


# -- export ----------------------------------------------------------------------------------------


def export_main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchparse export``: a pipeline checkpoint's weights and settings alone."""
    p = argparse.ArgumentParser(
        prog="python -m torchparse export",
        description="Write a pipeline checkpoint's weights and settings alone (no optimiser state): "
        "the file torchparse.pretrained() ships.",
    )
    p.add_argument("checkpoint", help="a pipeline model.pt from train.py")
    p.add_argument("out", help="the file to write, e.g. torchparse/weights/parse.pt")
    p.add_argument(
        "--iterations",
        type=int,
        help="the exported parser's default number of region re-parses (default: the one it was trained with)",
    )
    args = p.parse_args(argv)
    _require_non_negative(args, "iterations")
    model, saved = _load(args.checkpoint, "cpu")
    if not isinstance(model, RegionModel):
        raise SystemExit(f"{args.checkpoint} is an edge model only; export needs a pipeline model.pt")
    parser = IterativeParser.from_checkpoint(saved)
    if args.iterations is not None:
        parser.iterations = args.iterations
    payload = {**parser.checkpoint(), "run_config": saved.get("run_config", {}), "history": saved.get("history", [])}
    save_checkpoint(args.out, payload)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KiB)")
    return 0
