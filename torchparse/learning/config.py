"""The settings of a training run of the whole pipeline (:class:`PipelineConfig`): one section per
stage, each composed of the stage's own settings object where it has one (:class:`TrainConfig`,
:class:`~torchparse.parsing.region.ColourSettings`,
:class:`~torchparse.data.augment.RandomSimilarity`), so that every setting has one default, here
or in that object.

A run's settings are saved in its checkpoints as flat plain data (:meth:`PipelineConfig.to_dict`):
one entry per setting, named as ``train.py`` names its option (``--region-epochs`` is
``region_epochs``), so that a checkpoint's settings read as the command that made it.
:meth:`PipelineConfig.from_dict` reads that form back, also from checkpoints saved before a
setting existed (it takes its default).

Examples:
    >>> from torchparse.learning import PipelineConfig
    >>> config = PipelineConfig()
    >>> config.data.dataset, config.training.epochs, config.region.epochs, config.region.iterations
    ('synthetic', 9, 6, 2)
    >>> saved = config.to_dict()
    >>> saved["region_epochs"], saved["labels"], saved["image_size"]
    (6, 'soft', [112, 96])
    >>> PipelineConfig.from_dict(saved) == config
    True
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from torch import nn

from ..core.part_tree import PartTree
from ..data.augment import RandomSimilarity
from ..parsing.region import ColourSettings
from ..unary.conv import ConvFeatures
from ..unary.features import EdgeFeatures
from ..unary.gradients import OrientedGradients
from .learn import TrainConfig

__all__ = [
    "DATASETS",
    "MODULE_FEATURES",
    "DataConfig",
    "FeatureConfig",
    "ModelConfig",
    "PipelineConfig",
    "RegionConfig",
    "SettingsError",
]

DATASETS = ("synthetic", "parse", "lsp", "lspet", "coco")
"""The data sets a run can read (:attr:`DataConfig.dataset`)."""

MODULE_FEATURES = ("conv", "gradients")
"""Feature kinds that name a feature module trained with the model (it reads the image itself)."""


class SettingsError(ValueError):
    """Settings (or data folders, or checkpoints) the pipeline cannot run with; every problem
    names the settings it is about.

    ``problems`` are texts in which a setting is written ``{name}`` with its flat name (as
    :meth:`PipelineConfig.to_dict` names it); ``str(err)`` writes each as its place in a
    :class:`PipelineConfig` (``{region_epochs}`` as ``region.epochs``), :meth:`render` in any
    other way (the command line writes ``--region-epochs``).

    Examples:
        >>> from torchparse.learning import SettingsError
        >>> err = SettingsError(["{region_epochs} must be >= 0, got -1", "{stride} must be >= 1, got 0"])
        >>> str(err)
        'region.epochs must be >= 0, got -1; model.stride must be >= 1, got 0'
        >>> err.render(lambda name: "--" + name.replace("_", "-"))
        '--region-epochs must be >= 0, got -1; --stride must be >= 1, got 0'
    """

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__(self.render(setting_path))

    def render(self, spell: Callable[[str], str]) -> str:
        """The problems joined by ``"; "``, each setting written ``spell(flat_name)``."""
        return "; ".join(_PLACEHOLDER.sub(lambda m: spell(m.group(1)), p) for p in self.problems)


_PLACEHOLDER = re.compile(r"\{([a-z_]+)\}")


@dataclass
class DataConfig:
    """Where the training and test images come from, and what is done to them before features.

    Attributes:
        dataset: one of :data:`DATASETS`; ``"synthetic"`` draws figures
            (:class:`~torchparse.data.SyntheticFigures`) and reads no folder.
        root: the data set's folder (PARSE, lsp-train, lspet, or a COCO folder with ``images/``
            and the ``train_json`` / ``test_json`` annotations); needed by all but synthetic.
        extra: more training data, ``"DATASET=ROOT"`` or ``"DATASET=ROOT@N"`` (its first ``N``
            images); the test split stays the main data set's.
        extra_images: the first ``N`` images of each ``extra`` data set that gives no ``@N``.
        longest_side: scale every image to this longer side in pixels (``None``: as it is).
        crop_margin: crop every training image to the box around its labelled joints, widened on
            each side by this fraction of the box's longer side (``None``: no crop).
        mirror: add the mirror image of every training (and validation) photograph; synthetic
            figures get none.
        train_images, test_images, image_size, clutter, figure_size: the synthetic figures: how
            many, ``(H, W)``, clutter strokes per image, the figures' height as a fraction of the
            image between two bounds.
        part_tree: a JSON part tree file (``None``: the 10-part human; needed for coco).
        validation: hold out the last ``N`` images of the training split (and their mirrors),
            and report on them instead of the test split.
    """

    dataset: str = "synthetic"
    root: str | None = None
    extra: tuple[str, ...] = ()
    extra_images: int | None = None
    longest_side: int | None = None
    crop_margin: float | None = None
    mirror: bool = True
    train_images: int = 160
    test_images: int = 100
    image_size: tuple[int, int] = (112, 96)
    clutter: int = 12
    figure_size: tuple[float, float] = (0.7, 0.85)
    train_json: str = "train.json"
    test_json: str = "test.json"
    part_tree: str | None = None
    validation: int = 0

    def __post_init__(self) -> None:
        self.extra = tuple(self.extra)
        self.image_size = tuple(self.image_size)
        self.figure_size = tuple(self.figure_size)

    def tree(self) -> PartTree:
        """The part tree of the run: :attr:`part_tree`'s file or the 10-part human.

        Raises:
            SettingsError: for a file that holds no part tree, or coco without one.

        Examples:
            >>> from torchparse.learning import DataConfig, SettingsError
            >>> DataConfig().tree().names[:3]
            ('torso', 'head', 'left_upper_arm')
            >>> try:
            ...     DataConfig(dataset="coco").tree()
            ... except SettingsError as err:
            ...     print(err)
            data.dataset coco needs data.part_tree FILE.json (parts over the data set's keypoint names)
        """
        if self.part_tree:
            try:
                return PartTree.from_dict(json.loads(Path(self.part_tree).read_text()))
            except (OSError, ValueError, KeyError, TypeError) as err:
                raise SettingsError([f"{{part_tree}} {self.part_tree}: {err}"]) from None
        if self.dataset == "coco":
            raise SettingsError(
                ["{dataset} coco needs {part_tree} FILE.json (parts over the data set's keypoint names)"]
            )
        return PartTree.human10()


@dataclass
class FeatureConfig:
    """What the edge model's filters read.

    Attributes:
        kind: ``"edges"`` (the paper's), ``"orientedN"`` (``N`` edge channels), or a feature
            module trained with the model (:data:`MODULE_FEATURES`): ``"conv"`` (a small CNN,
            :class:`~torchparse.unary.conv.ConvFeatures`) or ``"gradients"``
            (:class:`~torchparse.unary.gradients.OrientedGradients`).
        edge_blur: Gaussian blur (sigma, pixels) of the edge maps of ``edges`` / ``orientedN``.
        conv_width, conv_depth: ``conv``: channels of the CNN's full-resolution stem (doubled
            at each halving) and its residual blocks at the output resolution.
        channels, stride: ``conv`` or ``gradients``: channels of the feature map the part
            filters read, and pixels per feature-map pixel (it must divide the model's stride).

    Examples:
        >>> from torchparse.learning import FeatureConfig
        >>> FeatureConfig().edge_features(), FeatureConfig("conv").edge_features()
        (EdgeFeatures(kind='edges', blur=1.0), EdgeFeatures(kind='rgb', blur=0.0))
        >>> FeatureConfig("conv", conv_width=8, conv_depth=2).module().receptive_field
        49
        >>> FeatureConfig().module() is None
        True
    """

    kind: str = "edges"
    edge_blur: float = 1.0
    conv_width: int = 16
    conv_depth: int = 6
    channels: int = 16
    stride: int = 4

    def edge_features(self) -> EdgeFeatures:
        """The features computed from each image when it is read: its edge maps, or the image
        itself (``"rgb"``) for a feature module, which computes its own."""
        if self.kind in MODULE_FEATURES:
            return EdgeFeatures("rgb")
        try:
            return EdgeFeatures(self.kind, self.edge_blur)
        except ValueError as err:
            raise SettingsError([f"{{features}} / {{edge_blur}}: {err}"]) from None

    def module(self) -> nn.Module | None:
        """A new feature module for the model to train, or ``None`` for edge features."""
        if self.kind == "conv":
            return ConvFeatures(self.conv_width, self.conv_depth, self.channels, self.stride)
        if self.kind == "gradients":
            return OrientedGradients(bins=self.channels, stride=self.stride)
        return None


@dataclass
class ModelConfig:
    """The edge model's state grid and the fit of its part geometry
    (:func:`~torchparse.parsing.pose.fit_geometry`).

    Attributes:
        orientations: part orientations ``T`` (states every ``360 / T`` degrees).
        stride: pixels between the positions a part may take.
        bin_size: states per bin of the learned offset histograms.
        margin_bins: bins added on each side of the offsets seen in training.
        bin_coverage: fraction of the training offsets the pairwise bins must cover.
        orientation_prior: learn a bias for every part and absolute orientation.
        init: an edge checkpoint (``OUT/edge.pt`` of an earlier run) whose trained model the
            edge stage starts from, with a fresh optimiser and learning-rate schedule: its
            weights and its part geometry (the pairwise bins fitted on its own training poses)
            are kept, so its features, state grid and part tree must be these settings'
            (``None``: an untrained model, its geometry fitted on this run's poses).
    """

    orientations: int = 12
    stride: int = 2
    bin_size: int = 1
    margin_bins: int = 1
    bin_coverage: float = 1.0
    orientation_prior: bool = False
    init: str | None = None


@dataclass
class RegionConfig:
    """The region model and the parses it trains on.

    Attributes:
        epochs: passes over its training inputs; 0 ends the pipeline after the edge model.
        iterations: the region re-parses the parser runs after the edge model's parse.
        colour: how colour models are made and turned into label images.
        lr, weight_decay: its optimiser's (``None``: the edge model's, :attr:`PipelineConfig.training`);
            its batch size, optimiser, seed and schedule are the edge model's.
        images: train on a seeded random ``N`` of the training images (its inputs, label images
            at full resolution, are kept in memory; ``None``: all).
        folds: ``K >= 2``: its inputs are out-of-fold parses (``K`` edge and region models, each
            parsing the images it did not train on); 0: the final edge model's own parses.
        stacked_iterations: with folds, the re-parses whose out-of-fold inputs it trains on
            (``None``: every re-parse it will run).
    """

    epochs: int = 6
    iterations: int = 2
    colour: ColourSettings = field(default_factory=ColourSettings)
    lr: float | None = None
    weight_decay: float | None = None
    images: int | None = None
    folds: int = 0
    stacked_iterations: int | None = None


# flat name (as saved, and as train.py's option) -> (section, field) of PipelineConfig
_FLAT = {
    **{f.name: ("data", f.name) for f in fields(DataConfig)},
    "features": ("features", "kind"),
    "edge_blur": ("features", "edge_blur"),
    "conv_width": ("features", "conv_width"),
    "conv_depth": ("features", "conv_depth"),
    "feature_channels": ("features", "channels"),
    "feature_stride": ("features", "stride"),
    **{f.name: ("model", f.name) for f in fields(ModelConfig)},
    **{f.name: ("training", f.name) for f in fields(TrainConfig)},
    "region_epochs": ("region", "epochs"),
    "iterations": ("region", "iterations"),
    "region_lr": ("region", "lr"),
    "region_weight_decay": ("region", "weight_decay"),
    "region_images": ("region", "images"),
    "folds": ("region", "folds"),
    "stacked_iterations": ("region", "stacked_iterations"),
}
# the settings kept in a section's own object, with their flat names
_COLOUR = {"colour_bins": "bins", "colour_prior": "prior", "colour_clip": "clip"}
_AUGMENT = {"augment_rotation": "rotation", "augment_scale": "scale"}


def setting_path(name: str) -> str:
    """Where the setting of flat name ``name`` lives in a :class:`PipelineConfig`.

    Examples:
        >>> from torchparse.learning.config import setting_path
        >>> setting_path("region_epochs"), setting_path("colour_bins"), setting_path("out")
        ('region.epochs', 'region.colour.bins', 'out')
    """
    if name in _FLAT:
        return ".".join(_FLAT[name])
    if name in _COLOUR or name == "labels":
        return f"region.colour.{_COLOUR.get(name, 'soft')}"
    if name in _AUGMENT:
        return f"augment.{_AUGMENT[name]}"
    return name


@dataclass
class PipelineConfig:
    """Everything a training run of the pipeline needs (:func:`~torchparse.learning.pipeline.train_pipeline`):
    the edge model, then the region model on label images from the edge model's parses of the
    training images, then the metrics on the test (or validation) split.

    Attributes:
        data: the images (:class:`DataConfig`).
        features: what the filters read (:class:`FeatureConfig`).
        model: the edge model's state grid and geometry fit (:class:`ModelConfig`).
        training: the edge model's optimisation; its seed also seeds the initial weights,
            augmentation and synthetic images.
        region: the region model and its training parses (:class:`RegionConfig`).
        augment: random turns and scalings of the edge model's training images, drawn afresh
            every batch (``None``: none).
        out: the output folder: ``OUT/edge.pt``, then the pipeline ``OUT/model.pt``, filter
            images and metrics (``None``: ``runs/DATASET``).
        resume: continue the run in ``out`` where it stopped (also inside an epoch); its saved
            settings must equal these.
        overwrite: start over in an ``out`` that holds a run, deleting its checkpoints.
        device: the torch device to train on.

    ``resume``, ``overwrite`` and ``device`` say how to run, not what: :meth:`to_dict` leaves
    them out.

    Examples:
        >>> from torchparse.learning import ModelConfig, PipelineConfig, RegionConfig, TrainConfig
        >>> config = PipelineConfig(training=TrainConfig(epochs=1, batch_size=4), region=RegionConfig(epochs=0))
        >>> config.training.epochs, config.region.epochs, config.output_folder()
        (1, 0, 'runs/synthetic')
        >>> PipelineConfig(model=ModelConfig(stride=0)).check()
        Traceback (most recent call last):
        ...
        torchparse.learning.config.SettingsError: model.stride must be >= 1, got 0
    """

    data: DataConfig = field(default_factory=DataConfig)
    features: FeatureConfig = field(default_factory=FeatureConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    training: TrainConfig = field(default_factory=TrainConfig)
    region: RegionConfig = field(default_factory=RegionConfig)
    augment: RandomSimilarity | None = None
    out: str | None = None
    resume: bool = False
    overwrite: bool = False
    device: str = "cpu"

    @property
    def seed(self) -> int:
        """The run's seed (``training.seed``)."""
        return self.training.seed

    def output_folder(self) -> str:
        """:attr:`out`, or ``runs/DATASET`` when it is ``None``."""
        return self.out or f"runs/{self.data.dataset}"

    def region_training(self) -> TrainConfig:
        """The region model's optimisation: the edge model's with the region's epochs and its own
        learning rate and weight decay where set.

        Examples:
            >>> from torchparse.learning import PipelineConfig, RegionConfig
            >>> region = PipelineConfig(region=RegionConfig(epochs=3, lr=0.05)).region_training()
            >>> region.epochs, region.lr, region.weight_decay, region.batch_size
            (3, 0.05, 0.001, 8)
        """
        region, training = self.region, self.training
        return replace(
            training,
            epochs=region.epochs,
            lr=training.lr if region.lr is None else region.lr,
            weight_decay=training.weight_decay if region.weight_decay is None else region.weight_decay,
        )

    def problems(self) -> list[str]:
        """What is wrong with these settings, each problem naming its settings as
        :class:`SettingsError` does (empty: nothing)."""
        model, region, data = self.model, self.region, self.data
        problems = [
            f"{{{name}}} must be >= {low}, got {value}"
            for name, low, value in (
                ("orientations", 1, model.orientations),
                ("stride", 1, model.stride),
                ("region_epochs", 0, region.epochs),
                ("iterations", 0, region.iterations),
                ("bin_size", 1, model.bin_size),
            )
            if value < low
        ]
        if region.folds < 0 or region.folds == 1:
            problems.append(f"{{folds}} must be 0 (in-sample parses) or at least 2, got {region.folds}")
        if region.weight_decay is not None and region.weight_decay < 0:
            problems.append(f"{{region_weight_decay}} must be >= 0, got {region.weight_decay}")
        if region.stacked_iterations is not None and region.stacked_iterations < 1:
            problems.append(f"{{stacked_iterations}} must be >= 1, got {region.stacked_iterations}")
        if data.crop_margin is not None and data.crop_margin < 0:
            problems.append(f"{{crop_margin}} must be >= 0, got {data.crop_margin}")
        if region.lr is not None and not region.lr > 0:
            problems.append(f"{{region_lr}} must be positive, got {region.lr}")
        if region.images is not None and region.images < 1:
            problems.append(f"{{region_images}} must be >= 1, got {region.images}")
        if data.validation < 0:
            problems.append(f"{{validation}} must be >= 0, got {data.validation}")
        if data.dataset not in DATASETS:
            problems.append(f"{{dataset}} must be one of {DATASETS}, got {data.dataset!r}")
        if self.features.kind in MODULE_FEATURES and model.stride % self.features.stride:
            problems.append(f"{{feature_stride}} {self.features.stride} must divide {{stride}} {model.stride}")
        if not 0 < model.bin_coverage <= 1:
            problems.append(f"{{bin_coverage}} must be in (0, 1], got {model.bin_coverage}")
        return problems

    def check(self) -> None:
        """Raise :class:`SettingsError` naming every problem of :meth:`problems`, if any."""
        problems = self.problems()
        if problems:
            raise SettingsError(problems)

    def to_dict(self) -> dict:
        """The settings as flat plain data (lists for tuples), as checkpoints store them under
        ``run_config``: one entry per setting, named as ``train.py``'s option."""
        flat = {name: getattr(getattr(self, section), part) for name, (section, part) in _FLAT.items()}
        colour = self.region.colour
        flat.update({name: getattr(colour, part) for name, part in _COLOUR.items()})
        flat["labels"] = "soft" if colour.soft else "binary"
        augment = self.augment or RandomSimilarity(0.0, 1.0)
        flat.update({name: float(getattr(augment, part)) for name, part in _AUGMENT.items()})
        flat["out"] = self.out
        for name in ("extra", "image_size", "figure_size"):
            flat[name] = list(flat[name])
        return flat

    @classmethod
    def from_dict(cls, saved: Mapping, strict: bool = False, **runtime) -> PipelineConfig:
        """The settings of flat plain data ``saved`` (:meth:`to_dict`'s form: a checkpoint's
        ``run_config``, or ``train.py``'s options); settings it lacks take their defaults, names
        that are no setting are ignored (``strict``: refused). ``runtime`` gives ``resume``,
        ``overwrite`` and ``device`` (and ``out`` in place of the saved one).

        Raises:
            SettingsError: naming every setting that is out of its range.
            TypeError: with ``strict``, for a name that is no setting.

        Examples:
            >>> from torchparse.learning import PipelineConfig, SettingsError
            >>> config = PipelineConfig.from_dict({"epochs": 3, "image_size": [64, 48], "labels": "binary"})
            >>> config.training.epochs, config.data.image_size, config.region.colour.soft
            (3, (64, 48), False)
            >>> try:
            ...     PipelineConfig.from_dict({"stride": 0, "lr": -1.0})
            ... except SettingsError as err:
            ...     print(err)
            model.stride must be >= 1, got 0; the learning rate must be positive and finite, got -1.0
        """
        if strict:
            unknown = sorted(set(saved) - set(_FLAT) - set(_COLOUR) - set(_AUGMENT) - {"labels", "out"})
            if unknown:
                raise TypeError(f"no such settings: {unknown}")
        sections: dict[str, dict] = {"data": {}, "features": {}, "model": {}, "training": {}, "region": {}}
        for name, (section, part) in _FLAT.items():
            if name in saved:
                sections[section][part] = saved[name]
        problems: list[str] = []  # refusals of the sections' own objects, which check themselves
        built = {}
        for section, kind in (("data", DataConfig), ("features", FeatureConfig), ("model", ModelConfig)):
            built[section] = kind(**sections[section])
        try:
            built["training"] = TrainConfig(**sections["training"])
        except ValueError as err:
            problems.append(str(err))
            built["training"] = TrainConfig()
        colour = {part: saved[name] for name, part in _COLOUR.items() if name in saved}
        labels = saved.get("labels", "soft")
        if labels not in ("soft", "binary"):
            problems.append(f"{{labels}} must be 'soft' or 'binary', got {labels!r}")
        try:
            colour_settings = ColourSettings(**colour, soft=labels != "binary")
        except ValueError as err:
            problems.append(f"{{colour_bins}} / {{colour_prior}}: {err}")
            colour_settings = ColourSettings()
        built["region"] = RegionConfig(**sections["region"], colour=colour_settings)
        rotation = float(saved.get("augment_rotation", 0.0))
        scale = float(saved.get("augment_scale", 1.0))
        augment = None
        if not 0 <= rotation <= 180 or not scale >= 1:
            problems.append(
                f"{{augment_rotation}} must be >= 0 (at most 180) and {{augment_scale}} >= 1, got {rotation} and "
                f"{scale}"
            )
        elif rotation != 0 or scale != 1:
            augment = RandomSimilarity(rotation, scale)
        runtime.setdefault("out", saved.get("out"))
        config = cls(**built, augment=augment, **runtime)
        problems = config.problems() + problems
        if problems:
            raise SettingsError(problems)
        return config

    def settings_differ(self, other: PipelineConfig) -> list[str]:
        """The settings (flat names, :meth:`to_dict`'s) in which ``other`` differs, ``out`` aside.

        Examples:
            >>> from torchparse.learning import PipelineConfig, TrainConfig
            >>> PipelineConfig(training=TrainConfig(epochs=4)).settings_differ(PipelineConfig(out="elsewhere"))
            ['epochs']
        """
        mine, theirs = self.to_dict(), other.to_dict()
        return sorted(name for name in mine if name != "out" and mine[name] != theirs.get(name))
