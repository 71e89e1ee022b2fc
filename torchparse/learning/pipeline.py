"""Training the whole pipeline in one call (:func:`train_pipeline`): the edge model, then the
region model on label images from the edge model's parses of the training images (in-sample, or
out of fold with ``region.folds = K``), then the metrics on the test (or validation) split.

Everything a run writes goes to its output folder: ``edge.pt`` (checkpointed after every epoch
and, on Ctrl-C, inside one), the pipeline ``model.pt``, the fold models ``folds/``, pictures of
the learned filters and the metrics as JSON. A run that stopped continues where it stopped with
``resume=True`` and the same settings, giving the weights it would have given without the stop.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..data.prepared import Prepared, subset
from ..evaluation.viz import save_filter_image
from ..parsing.checkpoint import load_checkpoint, read_checkpoint
from ..parsing.model import PoseModel, RegionModel
from ..parsing.parser import IterativeParser, evaluate_parser, region_data
from ..parsing.pose import PartGeometry, fit_geometry
from ..unary.features import EdgeFeatures
from .config import PipelineConfig, SettingsError
from .learn import evaluate, train, unreachable_poses
from .report import evaluation_batch, metrics_json, metrics_of, report
from .sources import load_split, mirrors, training_data
from .stacking import assign_folds, out_of_fold_region_data

__all__ = [
    "PipelineResult",
    "edge_model_of",
    "new_edge_model",
    "region_subset",
    "saved_config",
    "train_pipeline",
]

logger = logging.getLogger(__name__)

RUN_FILES = ("edge.pt", "model.pt", "folds")
"""What in an output folder makes it hold a run."""


@dataclass
class PipelineResult:
    """What :func:`train_pipeline` gives back.

    Attributes:
        model: the trained pipeline, an :class:`~torchparse.parsing.parser.IterativeParser`
            (the edge model alone, a :class:`~torchparse.parsing.model.PoseModel`, when
            ``region.epochs`` is 0).
        edge_history, region_history: the mean training loss of every epoch of each model
            (including those before a resume; the region's is empty without a region model).
        train_images: the training examples (with mirror images) the edge model trained on.
        split: the split the metrics are of, ``"test"`` or ``"validation"``.
        metrics: the metrics of every iteration on it (see
            :func:`~torchparse.learning.report.report`); ``None`` in a process other than the
            first of a distributed run, or when the split cannot be read (``no_metrics`` says why).
        metrics_images: the images the metrics are over.
        cross_validation: with folds, the metrics of every iteration of the fold pipelines on
            the training images each held out; else ``None``.
        no_metrics: why ``metrics`` is ``None`` when the split could not be read.
    """

    model: IterativeParser | PoseModel
    edge_history: list[float]
    region_history: list[float]
    train_images: int
    split: str
    metrics: list[dict] | None = None
    metrics_images: int = 0
    cross_validation: list[dict] | None = None
    no_metrics: str | None = None


def saved_config(out: str | Path) -> PipelineConfig:
    """The settings of the run in folder ``out``, read from its ``edge.pt`` (the form every
    version of the checkpoints saved them in: see
    :meth:`~torchparse.learning.config.PipelineConfig.from_dict`).

    Raises:
        SettingsError: when ``out`` holds no run or its checkpoint cannot be read.
    """
    path = Path(out) / "edge.pt"
    if not path.exists():
        raise SettingsError([f"{{resume}}: no run to continue in {out} (no edge.pt)"])
    try:
        saved = read_checkpoint(path)
    except (FileNotFoundError, ValueError) as err:
        raise SettingsError([str(err)]) from None
    return PipelineConfig.from_dict(saved.get("run_config", {}), out=str(out))


def _rank() -> int:
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _claim_out(out: Path, overwrite: bool, rank: int) -> None:
    """A new run may not write over another one in ``out`` unless ``overwrite`` (then it is deleted)."""
    held = [name for name in RUN_FILES if (out / name).exists()]
    if not held:
        return
    if not overwrite:
        raise SettingsError(
            [
                f"{out} already holds a run ({', '.join(held)}): {{resume}} continues it, {{overwrite}} deletes it "
                "and starts over, or pass another {out}"
            ]
        )
    if rank == 0:
        shutil.rmtree(out / "folds", ignore_errors=True)
        for path in [out / "edge.pt", out / "model.pt", *out.glob("*_metrics.json"), *out.glob("filters-*.png")]:
            path.unlink(missing_ok=True)
        logger.warning("overwrite: deleted the run in %s", out)


def _load(path: Path, device: str) -> tuple[PoseModel, dict]:
    try:
        return load_checkpoint(path, device)
    except (FileNotFoundError, ValueError) as err:
        raise SettingsError([str(err)]) from None


def train_pipeline(config: PipelineConfig, progress: Callable | None = None) -> PipelineResult:
    """Train the whole pipeline as ``config`` says, writing its checkpoints, filter pictures and
    metrics to ``config.output_folder()``, and give back the trained parser and its metrics.

    The edge model's part geometry is fitted on the training poses, then it minimises the mean
    of ``-log P(L_gt | I)``; the region model trains on label images from parses of the training
    images (the final edge model's, or with ``region.folds`` out-of-fold ones); both are
    checkpointed after every epoch. With ``config.resume`` the run in the output folder goes on
    from where it stopped (the stage, the epoch, the batch), the saved settings must equal
    ``config``'s (:func:`saved_config` reads them); without it a folder that holds a run is
    refused unless ``config.overwrite``. Under ``torch.distributed`` every process trains on its
    share of each batch and the first one writes the files and reports.

    Args:
        config: the run's settings.
        progress: an optional wrapper of the long loops, ``progress(iterable, total, desc)``
            (as :func:`~torchparse.learning.learn.train` takes).

    Returns:
        The trained parser, the losses and the metrics (:class:`PipelineResult`).

    Raises:
        SettingsError: before any training, naming the settings the run cannot use (and for a
            data folder that is not the data set's, or an unreadable checkpoint).
        TrainingInterruptedError: after Ctrl-C, once the state is saved; resuming continues it.

    Examples:
        A tiny run on synthetic figures (one epoch of each model, one re-parse):

        >>> import tempfile
        >>> from torchparse.learning import DataConfig, ModelConfig, PipelineConfig, RegionConfig, TrainConfig
        >>> from torchparse.learning import train_pipeline
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     config = PipelineConfig(
        ...         DataConfig(train_images=4, test_images=2, image_size=(48, 40)),
        ...         model=ModelConfig(orientations=4),
        ...         training=TrainConfig(epochs=1, batch_size=4),
        ...         region=RegionConfig(epochs=1, iterations=1),
        ...         out=folder,
        ...     )
        ...     result = train_pipeline(config)
        >>> type(result.model).__name__, len(result.edge_history), len(result.region_history), result.split
        ('IterativeParser', 1, 1, 'test')
        >>> len(result.metrics), result.metrics_images, "overall" in result.metrics[-1]["pcp"]  # Iter 0 and 1
        (2, 2, True)
    """
    config = replace(config, out=config.output_folder())
    out = Path(config.out)
    edge_path, pipeline_path = out / "edge.pt", out / "model.pt"
    rank = _rank()
    device = config.device
    edge_resume = region_resume = None
    if config.resume and config.overwrite:
        raise SettingsError(
            ["{resume} continues the run in the output folder and {overwrite} deletes it: ask for one of them"]
        )
    if config.resume:
        saved = saved_config(out)
        differ = saved.settings_differ(config)
        if differ:
            saved_values, given = saved.to_dict(), config.to_dict()
            raise SettingsError(
                [
                    f"{{resume}}: the run in {out} was started with "
                    + "; ".join(f"{{{name}}} {saved_values[name]}, not {given[name]}" for name in differ)
                ]
            )
        edge_model, edge_resume = _load(edge_path, device)
        logger.info("resuming from epoch %d of %s", edge_resume["epoch"], edge_path)
        if pipeline_path.exists():
            region_model, region_resume = _load(pipeline_path, device)
    config.check()
    if not config.resume:
        _claim_out(out, config.overwrite, rank)
    torch.manual_seed(config.seed)
    features = config.features.edge_features()
    train_data = training_data(config, features, progress)
    smallest = min(min(size) for size in train_data.sizes)
    if config.model.stride > smallest:
        raise SettingsError(
            [f"{{stride}} {config.model.stride} is larger than the smallest training image side ({smallest} px)"]
        )
    if edge_resume is None:
        edge_model = _initial_edge_model(config, train_data, features.channels)
    edge_model.to(device)
    train_data = _reachable_poses(edge_model, train_data)
    payload = {
        "run_config": config.to_dict(),
        "parser": {"iterations": config.region.iterations, "features": features.to_dict()},
    }
    edge_history = train(
        edge_model,
        train_data,
        config.training,
        edge_path,
        edge_resume,
        progress,
        payload,
        augment=config.augment,
        check_poses=False,  # _reachable_poses has just checked them against this model
    )
    logger.info("edge model: %s (losses per epoch: %s)", edge_path, ", ".join(f"{h:.3f}" for h in edge_history))
    if rank == 0:
        save_filter_image(edge_model.crf, out / "filters-edge.png")
    model: PoseModel | IterativeParser = edge_model
    region_history: list[float] = []
    batch = evaluation_batch(device)
    if config.region.epochs > 0:
        colour = config.region.colour
        if region_resume is None:
            region_model = RegionModel(edge_model, colour)
        region_model.to(device)
        parser = IterativeParser(edge_model, region_model, config.region.iterations, features)
        if config.region.folds >= 2:
            region_train = _stacked_region_data(config, edge_model.geometry, train_data, features, progress, payload)
        else:
            chosen = region_subset(train_data, config.region.images, config.seed)
            logger.info("label images of %d training images from the edge model's parses", len(chosen))
            region_train = region_data(parser, chosen, batch, progress=progress)
        region_history = train(
            region_model,
            region_train,
            config.region_training(),
            pipeline_path,
            region_resume,
            progress,
            payload,
        )
        logger.info(
            "region model: %s (losses per epoch: %s)", pipeline_path, ", ".join(f"{h:.3f}" for h in region_history)
        )
        logger.info(
            "learned edge-feature weights per part: %s", [round(float(w), 3) for w in region_model.edge_weight.detach()]
        )
        if rank == 0:
            save_filter_image(region_model.crf, out / "filters-region.png")
        model = parser
    split = "validation" if config.data.validation else "test"
    result = PipelineResult(model, edge_history, region_history, len(train_data), split)
    if rank != 0:
        return result
    if config.region.folds >= 2 and config.region.epochs > 0:
        result.cross_validation = _cross_validation(config, train_data, features)
        (out / "cross_validation_metrics.json").write_text(json.dumps(metrics_json(result.cross_validation), indent=1))
    try:
        test_data = load_split(config, split, mirror=mirrors(config) and split == "validation", features=features)
    except SettingsError:
        raise
    except ValueError as err:  # e.g. LSP's test half is not in this copy
        logger.warning("no %s metrics: %s", split, err)
        result.no_metrics = str(err)
        return result
    result.metrics = report(model, test_data, batch, progress)
    result.metrics_images = len(test_data)
    (out / f"{split}_metrics.json").write_text(json.dumps(metrics_json(result.metrics), indent=1))
    return result


def region_subset(data: Prepared, count: int | None, seed: int) -> Prepared:
    """The region model's training images: all of ``data``, or a seeded random ``count`` of them
    (``region.images``: its inputs, label images at full resolution, are kept in memory).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.prepared import Prepared
        >>> from torchparse.learning.pipeline import region_subset
        >>> data = Prepared([torch.zeros(1, 4, 6)] * 5, np.zeros((5, 2, 2)), np.ones((5, 2), bool), list("abcde"))
        >>> len(region_subset(data, None, 0)), len(region_subset(data, 3, 0)), region_subset(data, 3, 0).names
        (5, 3, ['a', 'b', 'e'])
    """
    if count is None or count >= len(data):
        return data
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))[:count]
    return subset(data, sorted(order.tolist()))


def _reachable_poses(model: PoseModel, data: Prepared) -> Prepared:
    """Leave out (with a warning) the training images whose labelled parts the model cannot join
    through their latent ones."""
    bad = set(unreachable_poses(model, data))
    if bad:
        logger.warning(
            "%d training images are left out: their labelled poses lie outside the model's support (%s)",
            len(bad),
            _some_names([data.names[i] for i in sorted(bad)]),
        )
    return subset(data, [i for i in range(len(data)) if i not in bad])


def _some_names(names: list[str], most: int = 10) -> str:
    """The first ``most`` of ``names`` and how many more (a log line, not a page of names).

    Examples:
        >>> _some_names(list("abc"), 2)
        'a, b and 1 more'
    """
    shown = ", ".join(names[:most])
    return shown if len(names) <= most else f"{shown} and {len(names) - most} more"


# the settings an --init checkpoint must share with the run: what its weights and geometry mean
_INIT_SHARED = (
    "dataset", "part_tree", "features", "edge_blur", "conv_width", "conv_depth", "feature_channels",
    "feature_stride", "orientations", "stride", "orientation_prior",
)  # fmt: skip


def _initial_edge_model(config: PipelineConfig, data: Prepared, channels: int) -> PoseModel:
    """The edge model training starts from: ``config.model.init``'s trained one, else a new one."""
    if config.model.init is None:
        return new_edge_model(config, data, channels)
    model, saved = _load(Path(config.model.init), "cpu")
    if not isinstance(model, PoseModel) or isinstance(model, RegionModel):
        raise SettingsError([f"{{init}} {config.model.init} holds a {type(model).__name__}, not an edge model"])
    theirs, mine = PipelineConfig.from_dict(saved.get("run_config", {})).to_dict(), config.to_dict()
    differ = [name for name in _INIT_SHARED if theirs[name] != mine[name]]
    if differ:
        raise SettingsError(
            [
                f"{{init}} {config.model.init} was trained with "
                + "; ".join(f"{{{name}}} {theirs[name]}, not {mine[name]}" for name in differ)
            ]
        )
    logger.info("edge model: starting from the trained model of %s", config.model.init)
    return model


def new_edge_model(config: PipelineConfig, data: Prepared, channels: int) -> PoseModel:
    """An untrained edge model whose part geometry is fitted on the poses of ``data``
    (``channels``: of the features it reads, e.g. ``config.features.edge_features().channels``).

    Examples:
        >>> from torchparse.learning import DataConfig, PipelineConfig
        >>> from torchparse.learning.pipeline import new_edge_model
        >>> from torchparse.learning.sources import load_split
        >>> config = PipelineConfig(DataConfig(train_images=2, image_size=(48, 40)))
        >>> model = new_edge_model(config, load_split(config, "train"), channels=1)
        >>> type(model).__name__, model.num_orientations, model.stride
        ('PoseModel', 12, 2)
    """
    settings = config.model
    geometry = fit_geometry(
        config.data.tree(),
        data.joints,
        data.labelled,
        settings.orientations,
        settings.stride,
        settings.bin_size,
        settings.margin_bins,
        settings.bin_coverage,
    )
    return edge_model_of(config, geometry, channels)


def edge_model_of(config: PipelineConfig, geometry: PartGeometry, channels: int) -> PoseModel:
    """An untrained edge model of a run with the given part geometry.

    Examples:
        >>> from torchparse.learning import DataConfig, PipelineConfig
        >>> from torchparse.learning.pipeline import edge_model_of, new_edge_model
        >>> from torchparse.learning.sources import load_split
        >>> config = PipelineConfig(DataConfig(train_images=2, image_size=(48, 40)))
        >>> fitted = new_edge_model(config, load_split(config, "train"), channels=1)
        >>> model = edge_model_of(config, fitted.geometry, channels=3)
        >>> model.num_orientations, model.tree.names[:2], model.geometry is fitted.geometry
        (12, ('torso', 'head'), True)
    """
    return PoseModel(
        config.data.tree(),
        geometry,
        config.model.orientations,
        config.model.stride,
        channels,
        orientation_prior=config.model.orientation_prior,
        features=config.features.module(),
    )


def _cross_validation(config: PipelineConfig, data: Prepared, features: EdgeFeatures) -> list[dict]:
    """Metrics of every iteration of the fold pipelines (``OUT/folds/``) on the training images
    each held out: a K-fold cross-validation that costs one more parse of the training set. The
    fold region models are trained on first re-parses only, the final one on every re-parse."""
    folds = config.region.folds
    fold_of = assign_folds(data.names, folds, config.seed)
    folds_dir = Path(config.out) / "folds"
    batch = evaluation_batch(config.device)
    order, per_fold = [], []
    for fold in range(folds):
        held = np.flatnonzero(fold_of == fold)
        region_path = folds_dir / f"region-{fold}.pt"
        model, _ = _load(region_path if region_path.exists() else folds_dir / f"edge-{fold}.pt", config.device)
        part = subset(data, held)
        if isinstance(model, RegionModel):
            parser = IterativeParser(model.edge_model, model, config.region.iterations, features)
            per_fold.append(evaluate_parser(parser, part, batch))
        else:
            per_fold.append([evaluate(model, part, batch)])
        order.extend(held.tolist())
    ordered = subset(data, order)
    return [
        metrics_of(
            config.data.tree(),
            ordered,
            np.concatenate([f[i]["joints"] for f in per_fold]),
            np.concatenate([f[i]["log_prob"] for f in per_fold]),
        )
        for i in range(len(per_fold[0]))
    ]


def _stacked_region_data(
    config: PipelineConfig,
    geometry: PartGeometry,
    data: Prepared,
    features: EdgeFeatures,
    progress: Callable | None,
    payload: dict,
) -> Prepared:
    """The region model's training inputs out of fold (``region.folds = K``): every re-parse the
    parser will run, each from fold models that never saw the image; fold models are checkpointed
    in ``OUT/folds/`` and picked up again on resume.

    The fold models are made to parse as the final models will: they share the final edge model's
    part geometry (fitted on all training poses: a few numbers per part), and each trains for
    ``K / (K - 1)`` times the epochs on its ``(K - 1) / K`` of the images, as many optimiser steps
    as the final model takes (with fewer steps their pairwise terms stay flatter, their parses
    blurrier, and a region model trained on those parses misreads the final edge model's)."""
    region, device = config.region, config.device
    folds_dir = Path(config.out) / "folds"
    scale = region.folds / (region.folds - 1)

    def fitted(path: Path, model: PoseModel, part: Prepared, epochs: int, region_stage: bool = False) -> None:
        resume = None
        if config.resume and path.exists():
            saved, resume = _load(path, device)
            model.load_state_dict(saved.state_dict())
        stage = config.region_training() if region_stage else config.training
        train(model, part, replace(stage, epochs=epochs), path, resume, progress, payload)

    def train_edge(fold: int, part: Prepared) -> PoseModel:
        model = edge_model_of(config, geometry, features.channels).to(device)
        fitted(folds_dir / f"edge-{fold}.pt", model, part, math.ceil(config.training.epochs * scale))
        return model

    def train_region(fold: int, model: RegionModel, part: Prepared) -> None:
        fitted(folds_dir / f"region-{fold}.pt", model, part, math.ceil(region.epochs * scale), region_stage=True)

    def make_parser(edge: PoseModel) -> IterativeParser:
        return IterativeParser(edge, RegionModel(edge, region.colour).to(device), region.iterations, features)

    fold_of = assign_folds(data.names, region.folds, config.seed)
    count = region.iterations if region.stacked_iterations is None else region.stacked_iterations
    logger.info("region model inputs out of %d folds, for %d re-parses", region.folds, count)
    return out_of_fold_region_data(
        data, fold_of, train_edge, train_region, make_parser, max(count, 1), evaluation_batch(device)
    )
