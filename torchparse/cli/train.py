"""``train.py`` / ``python -m torchparse train``: the options parsed into a
:class:`~torchparse.learning.config.PipelineConfig`, the pipeline trained by
:func:`~torchparse.learning.pipeline.train_pipeline`, its metrics printed."""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from dataclasses import replace

import torch

from ..learning.config import PipelineConfig
from ..learning.learn import TrainingInterruptedError
from ..learning.pipeline import PipelineResult, saved_config, train_pipeline
from .common import HelpFormatter, UsageError, given_options, progress_bar, run_command, start
from .config import DATASETS, option_name, usage_errors
from .reporting import print_report

__all__ = ["options_config", "train_main"]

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
    defaults = PipelineConfig().to_dict()
    p = argparse.ArgumentParser(
        prog="train.py",
        description="Train the iterative parser: the edge model Theta^e, then the region model Theta^r on "
        "label images from the edge model's parses of the training images.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--dataset", choices=DATASETS, default=defaults["dataset"], help="the data set to train and test on")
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
        p.add_argument("--" + name.replace("_", "-"), type=int, default=defaults[name], help=_HELP.get(name))
    for name in (
        "lr",
        "weight_decay",
        "edge_blur",
        "colour_prior",
        "bin_coverage",
        "augment_rotation",
        "augment_scale",
    ):
        p.add_argument("--" + name.replace("_", "-"), type=float, default=defaults[name], help=_HELP.get(name))
    p.add_argument(
        "--folds",
        type=int,
        default=defaults["folds"],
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
        "--init",
        help="start the edge model from this edge checkpoint's trained weights and part geometry (e.g. an "
        "earlier run's OUT/edge.pt), with a fresh optimiser and schedule; its features, state grid and part "
        "tree must be this run's (default: an untrained model)",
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
        default=defaults["validation"],
        help="hold out the last N images of the training split (and their mirrors) and report on them instead of "
        "the test split, to choose settings (default: %(default)s)",
    )
    p.add_argument(
        "--labels",
        choices=("soft", "binary"),
        default=defaults["labels"],
        help="label images: the clipped colour log-ratio (soft) or the paper's test P(fg) > P(bg) (binary)",
    )
    p.add_argument("--optimizer", choices=("adam", "sgd"), default=defaults["optimizer"], help="the optimiser")
    p.add_argument(
        "--schedule",
        choices=("constant", "cosine"),
        default=defaults["schedule"],
        help="learning rate over the run: constant, or falling to 0 along half a cosine (default: %(default)s)",
    )
    p.add_argument(
        "--features",
        default=defaults["features"],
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
        default=tuple(defaults["image_size"]),
        metavar=("H", "W"),
        help="--dataset synthetic: image height and width",
    )
    p.add_argument(
        "--figure-size",
        type=float,
        nargs=2,
        default=tuple(defaults["figure_size"]),
        metavar=("MIN", "MAX"),
        help="--dataset synthetic: the figures' height as a fraction of the image, drawn between MIN and MAX",
    )
    p.add_argument("--train-json", default=defaults["train_json"], help="--dataset coco: the training annotations")
    p.add_argument("--test-json", default=defaults["test_json"], help="--dataset coco: the test annotations")
    p.add_argument("--part-tree", help="JSON part tree (default: the 10-part human; needed for --dataset coco)")
    p.add_argument("--device", default="cpu", help="torch device to train on, e.g. cuda or cuda:1")
    p.add_argument("--verbose", action="store_true", help="log debugging detail")
    return p


def options_config(argv: Sequence[str] | None = None) -> PipelineConfig:
    """The :class:`~torchparse.learning.config.PipelineConfig` that ``train.py argv`` runs
    (without ``--resume``'s settings read from the output folder).

    Examples:
        >>> from torchparse.cli.train import options_config
        >>> config = options_config(["--epochs", "2", "--region-lr", "0.05", "--augment-rotation", "15"])
        >>> config.training.epochs, config.region.lr, config.augment
        (2, 0.05, RandomSimilarity(rotation=15.0, scale=1.0))
    """
    args = _parser().parse_args(argv)
    return _config_of(args)


def _config_of(args: argparse.Namespace) -> PipelineConfig:
    with usage_errors():
        return PipelineConfig.from_dict(vars(args), resume=args.resume, overwrite=args.force, device=args.device)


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


def _resumed_config(saved: PipelineConfig, config: PipelineConfig, given: set[str]) -> PipelineConfig:
    """The settings of the run being resumed; the options given on the command line must agree.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError
        >>> from torchparse.cli.train import _resumed_config
        >>> saved = RunConfig(epochs=4, lr=0.002, out="runs/a")
        >>> _resumed_config(saved, RunConfig(out="runs/a"), {"out", "resume"}).training.epochs  # from the saved run
        4
        >>> try:
        ...     _resumed_config(saved, RunConfig(epochs=6, out="runs/a"), {"epochs", "out", "resume"})
        ... except UsageError as err:
        ...     print(err)  # doctest: +ELLIPSIS
        error: --resume: the run in runs/a was started with --epochs 4, not 6; ...
    """
    resumed = replace(saved, out=config.out, resume=config.resume, overwrite=config.overwrite, device=config.device)
    before, now = resumed.to_dict(), config.to_dict()
    differ = [
        f"{option_name(name)} {before[name]}, not {now[name]}"
        for name in sorted(given & set(before) - {"out"})
        if before[name] != now[name]
    ]
    if differ:
        raise UsageError(
            f"error: --resume: the run in {config.out} was started with {'; '.join(differ)}; leave these options "
            "out to continue it as it was, or start another run (another --out, or --force)"
        )
    return resumed


def _train_run(args: argparse.Namespace, rank: int, given: set[str] = frozenset()) -> int:
    """The run of :func:`train_main` in process ``rank`` (0 reports); ``given``: the options set
    on the command line."""
    config = _config_of(args)
    config = replace(config, out=config.output_folder())
    if args.resume and args.force:
        raise UsageError("error: --resume continues the run in OUT and --force deletes it: pass one of them")
    with usage_errors():
        if args.resume:
            config = _resumed_config(saved_config(config.out), config, given)
        result = train_pipeline(config, progress_bar if rank == 0 else None)
    if rank == 0:
        _print_result(config, result)
    return 0


def _print_result(config: PipelineConfig, result: PipelineResult) -> None:
    dataset = config.data.dataset
    if result.cross_validation is not None:
        title = f"{dataset} cross-validation ({result.train_images} training images, {config.region.folds} folds)"
        print_report(result.cross_validation, title)
    if result.metrics is None:
        print(f"no test metrics: {result.no_metrics}")
        return
    print_report(result.metrics, f"{dataset} {result.split} ({result.metrics_images} images)")
