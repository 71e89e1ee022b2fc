"""The examples of a run's data set splits (:class:`~torchparse.learning.config.PipelineConfig`'s
``data``), features computed: what training and evaluation read."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..core.part_tree import PartTree
from ..data import (
    CocoKeypoints,
    CroppedToJoints,
    FirstImages,
    ImageRange,
    LSPDataset,
    LSPExtendedDataset,
    MirroredDataset,
    ParseDataset,
    Resized,
    SyntheticFigures,
)
from ..data.base import JointDataset
from ..data.images import ImageReadError
from ..data.prepared import Prepared, concat_prepared, prepare, subset
from ..unary.features import EdgeFeatures
from .config import DATASETS, PipelineConfig, SettingsError

__all__ = ["dataset_split", "extra_dataset", "load_split", "training_data"]

logger = logging.getLogger(__name__)


def dataset_split(config: PipelineConfig, split: str, root: str | None = None, named: str = "{root}") -> JointDataset:
    """The examples of one split (``train`` or ``test``) of the configured data set, read from
    ``root`` (default: ``config.data.root``); a folder that is not the data set's is a
    :class:`~torchparse.learning.config.SettingsError` naming ``named``, the setting that gave it.

    Raises:
        SettingsError: for a missing or wrong folder of the training split.
        ValueError: for a test split the data set (or this copy of it) does not have.

    Examples:
        >>> from torchparse.learning import DataConfig, PipelineConfig, SettingsError
        >>> from torchparse.learning.sources import dataset_split
        >>> len(dataset_split(PipelineConfig(DataConfig(train_images=3, test_images=2)), "test"))
        2
        >>> try:
        ...     dataset_split(PipelineConfig(DataConfig(dataset="parse")), "train")
        ... except SettingsError as err:
        ...     print(err)
        data.dataset parse needs data.root PATH (the data set's folder)
    """
    data = config.data
    root = root or data.root
    named = f"{named}{root}" if named.endswith("=") else f"{named} {root}"
    if data.dataset == "synthetic":
        if root is not None:
            raise SettingsError([f"{named}: {{dataset}} synthetic draws its images and reads no folder"])
        seed = config.seed if split == "train" else config.seed + 1_000_003
        count = data.train_images if split == "train" else data.test_images
        return SyntheticFigures(
            count,
            seed=seed,
            image_size=tuple(data.image_size),
            part_tree=data.tree(),
            clutter=data.clutter,
            size=tuple(data.figure_size),
        )
    if root is None:
        raise SettingsError([f"{{dataset}} {data.dataset} needs {{root}} PATH (the data set's folder)"])
    if data.dataset == "lspet" and split != "train":
        raise ValueError("LSP-extended is a training set: it has no test split (train on it as an extra data set)")
    try:
        return _read_split(config, split, root)
    except FileNotFoundError as err:
        raise SettingsError([f"{named}: {err}"]) from None
    except ValueError as err:
        if split != "train":  # e.g. a copy of LSP without its test half: the caller decides
            raise
        raise SettingsError([f"{named} is not a {data.dataset} folder: {err}"]) from None


def _read_split(config: PipelineConfig, split: str, root: str) -> JointDataset:
    data = config.data
    if data.dataset == "parse":
        return ParseDataset(root, split)
    if data.dataset == "lsp":
        return LSPDataset(root, split)
    if data.dataset == "lspet":
        return LSPExtendedDataset(root)
    if data.dataset == "coco":
        name = data.train_json if split == "train" else data.test_json
        return CocoKeypoints(Path(root) / "images", Path(root) / name)
    raise SettingsError([f"unknown {{dataset}} {data.dataset!r}; choose from {DATASETS}"])


def _check_keypoints(data: JointDataset, tree: PartTree) -> None:
    """The part tree's keypoints must be the data set's joints, in its order (joints are read by index)."""
    names = list(getattr(data, "joint_names", ()))
    if names and names != list(tree.keypoints):
        missing = [k for k in tree.keypoints if k not in names]
        detail = f"the data set has no {missing}" if missing else "they are in another order"
        raise SettingsError(
            [
                f"the part tree's keypoints {list(tree.keypoints)} do not match the data set's {names}: {detail}; "
                "list the data set's keypoints in its own order in the part tree"
            ]
        )


def load_split(
    config: PipelineConfig,
    split: str,
    root: str | None = None,
    mirror: bool = False,
    features: EdgeFeatures | None = None,
    limit: int | None = None,
    progress: Callable | None = None,
    named: str = "{root}",
) -> Prepared:
    """One split's examples (``train``, ``validation`` or ``test``) with features computed (and
    images kept); unreadable images are left out with the reason in ``skipped``. With
    ``config.data.validation = N`` the ``train`` split loses its last ``N`` images to the
    ``validation`` split.

    Args:
        config: the run's settings (its ``data``, its seed for synthetic figures).
        split: the split.
        root: the folder to read (default: ``config.data.root``).
        mirror: add every image's mirror image.
        features: the features to compute (default: ``config.features.edge_features()``).
        limit: only the first ``limit`` images.
        progress: an optional wrapper of the images read, ``progress(iterable, total, desc)``.
        named: how problems name the setting that gave ``root`` (``{name}`` for a setting).

    Raises:
        SettingsError: for a data set or part tree the run cannot use, or when none of the
            split's images can be read.

    Examples:
        >>> from torchparse.learning import DataConfig, PipelineConfig, SettingsError
        >>> from torchparse.learning.sources import load_split
        >>> data = load_split(PipelineConfig(DataConfig(train_images=3, image_size=(48, 40))), "train")
        >>> len(data), data.skipped
        (3, [])
        >>> try:
        ...     load_split(PipelineConfig(DataConfig(train_images=3, validation=5)), "validation")
        ... except SettingsError as err:
        ...     print(err)
        data.validation 5: the training split has 3 images
    """
    settings = config.data
    data = dataset_split(config, "train" if split == "validation" else split, root, named)
    _check_keypoints(data, settings.tree())
    if settings.validation and split in ("train", "validation"):
        if not 0 < settings.validation < len(data):
            raise SettingsError([f"{{validation}} {settings.validation}: the training split has {len(data)} images"])
        cut = len(data) - settings.validation
        data = ImageRange(data, 0, cut) if split == "train" else ImageRange(data, cut, len(data))
    if settings.crop_margin is not None and split == "train":
        data = CroppedToJoints(data, settings.crop_margin)
    if settings.longest_side:
        data = Resized(data, settings.longest_side)
    if limit is not None:
        data = FirstImages(data, limit)
    if mirror:
        data = MirroredDataset(data)
    examples, skipped = [], []
    indices = range(len(data))
    for i in indices if progress is None else progress(indices, len(data), f"features ({split})"):
        try:
            examples.append(data[i])
        except (OSError, ImageReadError) as err:  # one bad file is reported and left out, not fatal
            logger.error("skipped example %d of the %s split: %s", i, split, err)
            skipped.append(str(err))
    if not examples:
        raise SettingsError([f"none of the {len(data)} images of the {split} split could be read"])
    prepared = prepare(examples, features or config.features.edge_features(), keep_images=True)
    prepared.skipped = skipped
    return prepared


def extra_dataset(item: str) -> tuple[str, str, int | None]:
    """``(dataset, root, count)`` of an entry of ``data.extra``, ``DATASET=ROOT[@N]`` (``N``: its
    first ``N`` images).

    Examples:
        >>> from torchparse.learning.sources import extra_dataset
        >>> extra_dataset("lsp=../shared/data/lsp-train@900"), extra_dataset("lspet=data/lspet")
        (('lsp', '../shared/data/lsp-train', 900), ('lspet', 'data/lspet', None))
    """
    name, _, root = item.partition("=")
    root, at, count = root.rpartition("@") if "@" in root else (root, "", "")
    if name not in DATASETS or not root or (at and not (count.isdigit() and int(count) > 0)):
        raise SettingsError(
            [f"{{extra}} must be DATASET=ROOT or DATASET=ROOT@N with DATASET in {DATASETS}, got {item!r}"]
        )
    return name, root, int(count) if at else None


def mirrors(config: PipelineConfig) -> bool:
    """Whether the training (and validation) images get their mirror images (synthetic figures do not)."""
    return config.data.mirror and config.data.dataset != "synthetic"


def training_data(config: PipelineConfig, features: EdgeFeatures, progress: Callable | None = None) -> Prepared:
    """The training images of the main data set and of every ``data.extra`` one (mirrored if
    asked), those that label no part left out.

    Examples:
        >>> from torchparse.learning import DataConfig, PipelineConfig
        >>> from torchparse.learning.sources import training_data
        >>> config = PipelineConfig(DataConfig(train_images=3, image_size=(48, 40)))
        >>> len(training_data(config, config.features.edge_features()))
        3
    """
    mirror = mirrors(config)
    parts = [load_split(config, "train", mirror=mirror, features=features, progress=progress)]
    for item in config.data.extra:
        name, root, count = extra_dataset(item)
        extra = PipelineConfig.from_dict({**config.to_dict(), "dataset": name, "validation": 0})
        limit = count or config.data.extra_images
        named = f"{{extra}} {name}="
        parts.append(load_split(extra, "train", root, mirror, features, limit, progress, named))
    data = parts[0] if len(parts) == 1 else concat_prepared(parts)
    data = labelled_poses(data, config.data.tree())
    logger.info("%d training images%s", len(data), " (with mirrors)" if mirror else "")
    return data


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
