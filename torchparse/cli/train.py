"""``train.py`` / ``python -m torchparse train``: the edge model, then the region model on label
images from the edge model's parses of the training images (in-sample, or out of fold with
``--folds K``), then the metrics on the test (or validation) split."""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch

from ..core.part_tree import PartTree
from ..data.augment import RandomSimilarity
from ..data.prepared import Prepared, concat_prepared, subset
from ..evaluation.viz import save_filter_image
from ..learning.learn import TrainConfig, TrainingInterruptedError, evaluate, train, unreachable_poses
from ..learning.stacking import assign_folds, out_of_fold_region_data
from ..parsing.model import PoseModel, RegionModel
from ..parsing.parser import IterativeParser, evaluate_parser, region_data
from ..parsing.pose import PartGeometry, fit_geometry
from ..parsing.region import ColourSettings
from ..unary.features import EdgeFeatures
from .common import HelpFormatter, UsageError, given_options, load_model, progress_bar, run_command, start
from .config import (
    DATASETS,
    MODULE_FEATURES,
    RunConfig,
    config_from,
    feature_module_for,
    featurizer,
    part_tree_for,
    plain_config,
)
from .datasets import load_split
from .reporting import evaluation_batch, metrics_json, metrics_of, print_report, report

__all__ = ["edge_model_of", "new_edge_model", "train_config", "train_main"]

logger = logging.getLogger(__name__)


_HELP = {
    "epochs": "passes of the edge model over the training images",
    "region_epochs": "passes of the region model over its training inputs; 0 stops after the edge model",
    "iterations": "region re-parses the pipeline runs after the edge model's parse",
    "batch_size": "training images per optimiser step",
    "seed": "seed of everything random: initial weights, batch order, augmentation, synthetic images",
    "orientations": "part orientations T (states every 360/T degrees)",
    "stride": "pixels between the positions a part may take",
    "bin_size": "states per bin of the learned offset histograms",
    "margin_bins": "bins added on each side of the offsets seen in training",
    "train_images": "--dataset synthetic: training figures",
    "test_images": "--dataset synthetic: test figures",
    "clutter": "--dataset synthetic: clutter strokes per image",
    "colour_bins": "bins per channel of the per-image colour histograms of the region model",
    "conv_width": "--features conv: channels of the CNN's full-resolution stem, doubled at each halving",
    "conv_depth": "--features conv: residual blocks of dilated convolutions at the output resolution",
    "feature_channels": "--features conv or gradients: channels of the feature map the part filters read",
    "feature_stride": "--features conv or gradients: pixels per feature-map pixel; must divide --stride",
    "lr": "learning rate (Adam or SGD)",
    "weight_decay": "weight decay of the edge model (and of the region model unless --region-weight-decay)",
    "edge_blur": "--features edges / orientedN: Gaussian blur (sigma, pixels) of the edge maps",
    "colour_prior": "pseudo-counts of the colour histograms' prior (the image's own colours)",
    "bin_coverage": "fraction of the training offsets the pairwise bins must cover (1: all of them)",
    "augment_rotation": "turn each training image of the edge model by a random angle up to this many degrees, "
    "drawn afresh every batch (0: none)",
    "augment_scale": "scale each training image of the edge model by a random factor between 1/S and S (1: none)",
}


def _parser() -> argparse.ArgumentParser:
    defaults = RunConfig()
    p = argparse.ArgumentParser(
        prog="train.py",
        description="Train the iterative parser: the edge model Theta^e, then the region model Theta^r on "
        "label images from the edge model's parses of the training images.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--dataset", choices=DATASETS, default=defaults.dataset, help="the data set to train and test on")
    p.add_argument(
        "--root",
        help="data set folder (PARSE, lsp-train, lspet or a COCO folder with images/ and *.json; default: none, "
        "needed by all but --dataset synthetic)",
    )
    p.add_argument(
        "--extra",
        action="append",
        default=[],
        metavar="DATASET=ROOT",
        help="more training data, e.g. lsp=../shared/data/lsp-train, or lsp=../shared/data/lsp-train@900 for its "
        "first 900 images (repeatable; test stays the main data set; default: none)",
    )
    p.add_argument(
        "--longest-side", type=int, help="scale every image to this longer side (pixels; default: their own size)"
    )
    p.add_argument(
        "--crop-margin",
        type=float,
        help="crop every training image to the box around its labelled joints, widened on each side by this "
        "fraction of the box's longer side (wide photos then cost what their person does; default: no crop)",
    )
    p.add_argument(
        "--extra-images", type=int, help="use only the first N images of each --extra data set (default: all)"
    )
    p.add_argument("--out", help="output folder: OUT/edge.pt, then the pipeline OUT/model.pt (default: runs/DATASET)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in OUT (its unfinished stage, with its own settings; options given must agree)",
    )
    p.add_argument(
        "--force", action="store_true", help="start over in an OUT that holds a run, deleting its checkpoints"
    )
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
        "conv_width",
        "conv_depth",
        "feature_channels",
        "feature_stride",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=getattr(defaults, name), help=_HELP.get(name))
    for name in (
        "lr",
        "weight_decay",
        "edge_blur",
        "colour_prior",
        "bin_coverage",
        "augment_rotation",
        "augment_scale",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=getattr(defaults, name), help=_HELP.get(name))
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
    p.add_argument("--region-lr", type=float, help="learning rate of the region model (default: --lr)")
    p.add_argument(
        "--region-images",
        type=int,
        help="train the region model on a seeded random N of the training images (its inputs are full-resolution "
        "label images, kept in memory; default: all)",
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
    p.add_argument("--optimizer", choices=("adam", "sgd"), default=defaults.optimizer, help="the optimiser")
    p.add_argument(
        "--schedule",
        choices=("constant", "cosine"),
        default=defaults.schedule,
        help="learning rate over the run: constant, or falling to 0 along half a cosine (default: %(default)s)",
    )
    p.add_argument(
        "--features",
        default=defaults.features,
        help="'edges' (paper), 'orientedN' (N edge channels), or a feature module trained with the model: 'conv' "
        "(a small CNN: --conv-width, --conv-depth) or 'gradients' (oriented gradients), each with "
        "--feature-channels and --feature-stride (default: %(default)s)",
    )
    p.add_argument(
        "--no-mirror", dest="mirror", action="store_false", help="do not add mirrored training images (default: add)"
    )
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        default=defaults.image_size,
        metavar=("H", "W"),
        help="--dataset synthetic: image height and width",
    )
    p.add_argument(
        "--figure-size",
        type=float,
        nargs=2,
        default=defaults.figure_size,
        metavar=("MIN", "MAX"),
        help="--dataset synthetic: the figures' height as a fraction of the image, drawn between MIN and MAX",
    )
    p.add_argument("--train-json", default=defaults.train_json, help="--dataset coco: the training annotations")
    p.add_argument("--test-json", default=defaults.test_json, help="--dataset coco: the test annotations")
    p.add_argument("--part-tree", help="JSON part tree (default: the 10-part human; needed for --dataset coco)")
    p.add_argument("--device", default="cpu", help="torch device to train on, e.g. cuda or cuda:1")
    p.add_argument("--verbose", action="store_true", help="log debugging detail")
    return p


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
    if config.crop_margin is not None and config.crop_margin < 0:
        problems.append(f"--crop-margin must be >= 0, got {config.crop_margin}")
    if config.region_lr is not None and not config.region_lr > 0:
        problems.append(f"--region-lr must be positive, got {config.region_lr}")
    if config.region_images is not None and config.region_images < 1:
        problems.append(f"--region-images must be >= 1, got {config.region_images}")
    if config.validation < 0:
        problems.append(f"--validation must be >= 0, got {config.validation}")
    if config.features in MODULE_FEATURES and config.stride % config.feature_stride:
        problems.append(f"--feature-stride {config.feature_stride} must divide --stride {config.stride}")
    if config.augment_rotation < 0 or config.augment_scale < 1:
        problems.append(
            f"--augment-rotation must be >= 0 and --augment-scale >= 1, got {config.augment_rotation} and "
            f"{config.augment_scale}"
        )
    if not 0 < config.bin_coverage <= 1:
        problems.append(f"--bin-coverage must be in (0, 1], got {config.bin_coverage}")
    try:
        TrainConfig(
            config.epochs,
            config.batch_size,
            config.lr,
            config.weight_decay,
            config.optimizer,
            config.seed,
            config.schedule,
        )
    except ValueError as err:
        problems.append(str(err))
    if problems:
        raise UsageError("error: " + "; ".join(problems))


def _mirrors(config: RunConfig) -> bool:
    """Whether the training (and validation) images get their mirror images."""
    return config.mirror and config.dataset != "synthetic"


def _training_data(config: RunConfig, features: EdgeFeatures) -> Prepared:
    """The training images of the main data set and every ``--extra`` one (mirrored if asked),
    those that label no part left out."""
    mirror = _mirrors(config)
    parts = [load_split(config, "train", mirror=mirror, features=features)]
    for item in config.extra:
        name, root, count = extra_dataset(item)
        extra_config = config_from(plain_config(config), dataset=name, validation=0)
        limit = count or config.extra_images
        parts.append(load_split(extra_config, "train", root, mirror, features, limit, option=f"--extra {name}="))
    data = parts[0] if len(parts) == 1 else concat_prepared(parts)
    data = labelled_poses(data, part_tree_for(config))
    logger.info("%d training images%s", len(data), " (with mirrors)" if mirror else "")
    return data


def extra_dataset(item: str) -> tuple[str, str, int | None]:
    """``(dataset, root, count)`` of an ``--extra DATASET=ROOT[@N]`` (``N``: its first ``N`` images).

    Examples:
        >>> from torchparse.cli.train import extra_dataset
        >>> extra_dataset("lsp=../shared/data/lsp-train@900"), extra_dataset("lspet=data/lspet")
        (('lsp', '../shared/data/lsp-train', 900), ('lspet', 'data/lspet', None))
    """
    name, _, root = item.partition("=")
    root, at, count = root.rpartition("@") if "@" in root else (root, "", "")
    if name not in DATASETS or not root or (at and not (count.isdigit() and int(count) > 0)):
        raise UsageError(f"--extra must be DATASET=ROOT or DATASET=ROOT@N with DATASET in {DATASETS}, got {item!r}")
    return name, root, int(count) if at else None


def region_subset(data: Prepared, count: int | None, seed: int) -> Prepared:
    """The region model's training images: all of ``data``, or a seeded random ``count`` of them
    (``--region-images``: its inputs, label images at full resolution, are kept in memory).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared
        >>> from torchparse.cli.train import region_subset
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> len(region_subset(data, None, 0)), len(region_subset(data, 3, 0)), region_subset(data, 3, 0).names
        (5, 3, ['a', 'b', 'e'])
    """
    if count is None or count >= len(data):
        return data
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))[:count]
    return subset(data, sorted(order.tolist()))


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


def train_main(argv: Sequence[str] | None = None) -> int:
    """``train.py``; under ``torchrun`` (``WORLD_SIZE`` > 1) every process trains on its share of
    each batch with DistributedDataParallel (gloo on CPU, nccl on GPU), rank 0 writes the files.

    Examples:
        Nonsensical options end the run, each named (exit status 1), before any work:

        >>> import tempfile
        >>> from torchparse.cli import train_main
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         train_main(["--out", folder, "--stride", "0", "--folds", "1"])
        ...     except SystemExit as stop:
        ...         print(stop)
        error: --stride must be >= 1, got 0; --folds must be 0 (in-sample parses) or at least 2, got 1
    """
    args = _parser().parse_args(argv)
    given = given_options(_parser(), argv)
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        cuda = args.device.startswith("cuda")
        if cuda:
            args.device = f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
            torch.cuda.set_device(args.device)
        torch.distributed.init_process_group("nccl" if cuda else "gloo")
    rank = torch.distributed.get_rank() if distributed else 0
    start(args.verbose)
    if rank != 0:  # one process speaks for the run
        logging.getLogger().setLevel(logging.WARNING)
    try:
        return run_command(lambda a: _train_run(a, rank, given), args)
    except TrainingInterruptedError as stopped:
        print(f"{stopped}; run the same command with --resume to continue")
        return 130
    finally:
        if distributed:
            torch.distributed.destroy_process_group()


_RUN_FILES = ("edge.pt", "model.pt", "folds")


def _claim_out(out: Path, force: bool, rank: int) -> None:
    """A new run may not write over another one in ``out`` unless ``--force`` (then it is deleted)."""
    held = [name for name in _RUN_FILES if (out / name).exists()]
    if not held:
        return
    if not force:
        raise UsageError(
            f"error: {out} already holds a run ({', '.join(held)}): --resume continues it, --force deletes it and "
            "starts over, or pass another --out"
        )
    if rank == 0:
        shutil.rmtree(out / "folds", ignore_errors=True)
        for path in [out / "edge.pt", out / "model.pt", *out.glob("*_metrics.json"), *out.glob("filters-*.png")]:
            path.unlink(missing_ok=True)
        logger.warning("--force: deleted the run in %s", out)


def _resumed_config(saved: dict, config: RunConfig, given: set[str]) -> RunConfig:
    """The settings of the run being resumed; the options given on the command line must agree.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError
        >>> from torchparse.cli.config import plain_config
        >>> from torchparse.cli.train import _resumed_config
        >>> saved = plain_config(RunConfig(epochs=4, lr=0.002, out="runs/a"))
        >>> _resumed_config(saved, RunConfig(out="runs/a"), {"out", "resume"}).epochs  # from the saved run
        4
        >>> try:
        ...     _resumed_config(saved, RunConfig(epochs=6, out="runs/a"), {"epochs", "out", "resume"})
        ... except UsageError as err:
        ...     print(err)  # doctest: +ELLIPSIS
        error: --resume: the run in runs/a was started with --epochs 4, not 6; ...
    """
    resumed = config_from(saved, out=config.out)
    names = {f.name for f in fields(RunConfig)} - {"out"}
    differ = [
        f"--{name.replace('_', '-')} {getattr(resumed, name)}, not {getattr(config, name)}"
        for name in sorted(given & names)
        if getattr(resumed, name) != getattr(config, name)
    ]
    if differ:
        raise UsageError(
            f"error: --resume: the run in {config.out} was started with {'; '.join(differ)}; leave these options "
            "out to continue it as it was, or start another run (another --out, or --force)"
        )
    return resumed


def _train_run(args: argparse.Namespace, rank: int, given: set[str] = frozenset()) -> int:
    """The run of :func:`train_main` in process ``rank`` (0 writes the files and reports);
    ``given``: the options set on the command line."""
    config = config_from(vars(args))
    config.out = config.out or f"runs/{config.dataset}"
    progress = progress_bar if rank == 0 else None
    out = Path(config.out)
    edge_path, pipeline_path = out / "edge.pt", out / "model.pt"
    edge_resume = region_resume = None
    if args.resume and args.force:
        raise UsageError("error: --resume continues the run in OUT and --force deletes it: pass one of them")
    if args.resume:
        if not edge_path.exists():
            raise UsageError(f"error: --resume: no run to continue in {out} (no edge.pt)")
        edge_model, edge_resume = load_model(edge_path, args.device)
        config = _resumed_config(edge_resume.get("run_config", {}), config, given)
        logger.info("resuming from epoch %d of %s", edge_resume["epoch"], edge_path)
        if pipeline_path.exists():
            region_model, region_resume = load_model(pipeline_path, args.device)
    _check_settings(config)
    if not args.resume:
        _claim_out(out, args.force, rank)
    torch.manual_seed(config.seed)
    features = featurizer(config)
    train_data = _training_data(config, features)
    smallest = min(min(size) for size in train_data.sizes)
    if config.stride > smallest:
        raise UsageError(f"--stride {config.stride} is larger than the smallest training image side ({smallest} px)")
    if edge_resume is None:
        edge_model = new_edge_model(config, train_data, features.channels)
    edge_model.to(args.device)
    train_data = reachable_poses(edge_model, train_data)
    payload = {
        "run_config": plain_config(config),
        "parser": {"iterations": config.iterations, "features": features.to_dict()},
    }

    history = train(
        edge_model,
        train_data,
        train_config(config, config.epochs),
        edge_path,
        edge_resume,
        progress,
        payload,
        augment=augmentation(config),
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
            chosen = region_subset(train_data, config.region_images, config.seed)
            logger.info("label images of %d training images from the edge model's parses", len(chosen))
            region_train = region_data(parser, chosen, evaluation_batch(args.device), progress=progress)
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
    metrics = report(model, test_data, evaluation_batch(args.device), progress)
    print_report(metrics, f"{config.dataset} {split} ({len(test_data)} images)")
    (out / f"{split}_metrics.json").write_text(json.dumps(metrics_json(metrics), indent=1))
    return 0


def augmentation(config: RunConfig) -> RandomSimilarity | None:
    """The random turns and scalings of the edge model's training images (``--augment-rotation``,
    ``--augment-scale``), or ``None``.

    Examples:
        >>> from torchparse.cli import RunConfig
        >>> from torchparse.cli.train import augmentation
        >>> augmentation(RunConfig(augment_rotation=15, augment_scale=1.2))
        RandomSimilarity(rotation=15, scale=1.2)
        >>> augmentation(RunConfig()) is None
        True
    """
    if config.augment_rotation == 0 and config.augment_scale == 1:
        return None
    return RandomSimilarity(config.augment_rotation, config.augment_scale)


def train_config(config: RunConfig, epochs: int, region: bool = False) -> TrainConfig:
    """The optimiser settings of a run, for ``epochs`` epochs (of the region model: ``region``).

    Examples:
        >>> from torchparse.cli import RunConfig
        >>> from torchparse.cli.train import train_config
        >>> train_config(RunConfig(region_weight_decay=0.5), 3, region=True)
        TrainConfig(epochs=3, batch_size=8, lr=0.02, weight_decay=0.5, optimizer='adam', seed=0, schedule='constant')
    """
    decay = config.region_weight_decay if region and config.region_weight_decay is not None else config.weight_decay
    lr = config.region_lr if region and config.region_lr is not None else config.lr
    return TrainConfig(epochs, config.batch_size, lr, decay, config.optimizer, config.seed, config.schedule)


def new_edge_model(config: RunConfig, data: Prepared, channels: int) -> PoseModel:
    """An untrained edge model whose part geometry is fitted on the poses of ``data``.

    Examples:
        >>> from torchparse.cli import RunConfig, load_split
        >>> from torchparse.cli.train import new_edge_model
        >>> config = RunConfig(train_images=2, image_size=(48, 40))
        >>> model = new_edge_model(config, load_split(config, "train"), channels=1)
        >>> type(model).__name__, model.num_orientations, model.stride
        ('PoseModel', 12, 2)
    """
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
    """An untrained edge model of a run with the given part geometry.

    Examples:
        >>> from torchparse.cli import RunConfig, load_split
        >>> from torchparse.cli.train import edge_model_of, new_edge_model
        >>> config = RunConfig(train_images=2, image_size=(48, 40))
        >>> fitted = new_edge_model(config, load_split(config, "train"), channels=1)
        >>> model = edge_model_of(config, fitted.geometry, channels=3)
        >>> model.num_orientations, model.tree.names[:2], model.geometry is fitted.geometry
        (12, ('torso', 'head'), True)
    """
    return PoseModel(
        part_tree_for(config),
        geometry,
        config.orientations,
        config.stride,
        channels,
        orientation_prior=config.orientation_prior,
        features=feature_module_for(config),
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
        model, _ = load_model(region_path if region_path.exists() else folds_dir / f"edge-{fold}.pt", device)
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
            saved, resume = load_model(path, args.device)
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
