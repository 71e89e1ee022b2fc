"""A run's settings (:class:`RunConfig`, saved in every checkpoint so that ``eval.py`` can rebuild
the data) and what follows from them alone: the part tree and the edge features.

:data:`DATASETS` names the data sets a run can use (``--dataset``).

Examples:
    >>> from torchparse.cli import DATASETS
    >>> DATASETS
    ('synthetic', 'parse', 'lsp', 'lspet', 'coco')
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from torch import nn

from ..core.part_tree import PartTree
from ..unary.conv import ConvFeatures
from ..unary.features import EdgeFeatures
from ..unary.gradients import OrientedGradients
from .common import UsageError

__all__ = ["DATASETS", "MODULE_FEATURES", "RunConfig", "config_from", "featurizer", "part_tree_for", "plain_config"]

DATASETS = ("synthetic", "parse", "lsp", "lspet", "coco")

MODULE_FEATURES = ("conv", "gradients")
"""``--features`` that name a feature module trained with the model (it reads the image itself)."""


@dataclass
class RunConfig:
    """Everything ``train.py`` needs; saved in the checkpoint so that ``eval.py`` can rebuild the data.

    Examples:
        >>> from torchparse.cli import RunConfig
        >>> config = RunConfig()
        >>> config.dataset, config.epochs, config.image_size
        ('synthetic', 9, (112, 96))
        >>> RunConfig(dataset="lsp", epochs=3).epochs
        3
    """

    dataset: str = "synthetic"
    root: str | None = None
    out: str | None = None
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
    conv_width: int = 16
    conv_depth: int = 6
    feature_channels: int = 16
    feature_stride: int = 4
    augment_rotation: float = 0.0
    augment_scale: float = 1.0
    schedule: str = "constant"
    region_images: int | None = None
    region_lr: float | None = None
    crop_margin: float | None = None


def config_from(saved: dict, **overrides) -> RunConfig:
    """The :class:`RunConfig` of plain data ``saved`` (e.g. a checkpoint's ``run_config``) with
    ``overrides``; names that are not settings are ignored.

    Examples:
        >>> from torchparse.cli.config import config_from
        >>> config = config_from({"epochs": 3, "image_size": [64, 48], "resume": True}, seed=7)
        >>> config.epochs, config.image_size, config.seed
        (3, (64, 48), 7)
    """
    names = {f.name for f in fields(RunConfig)}
    config = RunConfig(**{k: v for k, v in {**saved, **overrides}.items() if k in names})
    config.image_size, config.figure_size = tuple(config.image_size), tuple(config.figure_size)
    config.extra = tuple(config.extra)
    return config


def plain_config(config: RunConfig) -> dict:
    """``config`` as plain data (lists for its tuples), as checkpoints store it.

    Examples:
        >>> from torchparse.cli.config import RunConfig, config_from, plain_config
        >>> data = plain_config(RunConfig())
        >>> data["image_size"], data["extra"]
        ([112, 96], [])
        >>> config_from(data) == RunConfig()
        True
    """
    data = asdict(config)
    data["image_size"] = list(config.image_size)
    data["figure_size"] = list(config.figure_size)
    data["extra"] = list(config.extra)
    return data


def part_tree_for(config: RunConfig) -> PartTree:
    """The part tree of a run: ``--part-tree FILE.json`` or the 10-part human.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError, part_tree_for
        >>> part_tree_for(RunConfig()).names[:3]
        ('torso', 'head', 'left_upper_arm')
        >>> try:
        ...     part_tree_for(RunConfig(dataset="coco"))
        ... except UsageError as err:
        ...     print(err)
        --dataset coco needs --part-tree FILE.json (parts over the data set's keypoint names)
    """
    if config.part_tree:
        try:
            return PartTree.from_dict(json.loads(Path(config.part_tree).read_text()))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise UsageError(f"--part-tree {config.part_tree}: {err}") from None
    if config.dataset == "coco":
        raise UsageError("--dataset coco needs --part-tree FILE.json (parts over the data set's keypoint names)")
    return PartTree.human10()


def featurizer(config: RunConfig) -> EdgeFeatures:
    """The edge features of a run (``--features``, ``--edge-blur``); the image itself (``"rgb"``)
    for a feature module (``--features conv`` or ``gradients``), which computes its own.

    Examples:
        >>> from torchparse.cli.config import RunConfig, UsageError, featurizer
        >>> featurizer(RunConfig())
        EdgeFeatures(kind='edges', blur=1.0)
        >>> try:
        ...     featurizer(RunConfig(features="bad"))
        ... except UsageError as err:
        ...     print(err)  # doctest: +ELLIPSIS
        --features / --edge-blur: edge features must be 'edges', 'orientedN' (...) or 'rgb', got 'bad'
        >>> featurizer(RunConfig(features="conv"))
        EdgeFeatures(kind='rgb', blur=0.0)
    """
    if config.features in MODULE_FEATURES:
        return EdgeFeatures("rgb")
    try:
        return EdgeFeatures(config.features, config.edge_blur)
    except ValueError as err:
        raise UsageError(f"--features / --edge-blur: {err}") from None


def feature_module_for(config: RunConfig) -> nn.Module | None:
    """The feature module a run's model trains (``--features conv`` or ``gradients``), else ``None``.

    Examples:
        >>> from torchparse.cli.config import RunConfig, feature_module_for
        >>> feature_module_for(RunConfig(features="conv", conv_width=8, conv_depth=2)).receptive_field
        49
        >>> feature_module_for(RunConfig()) is None
        True
    """
    if config.features == "conv":
        return ConvFeatures(config.conv_width, config.conv_depth, config.feature_channels, config.feature_stride)
    if config.features == "gradients":
        return OrientedGradients(bins=config.feature_channels, stride=config.feature_stride)
    return None
