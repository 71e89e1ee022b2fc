"""The examples of a run's data set split, features computed: what training and evaluation read."""

from __future__ import annotations

import logging
from pathlib import Path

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
from ..data.prepared import Prepared, prepare
from ..unary.features import EdgeFeatures
from .common import UsageError, progress_bar
from .config import DATASETS, RunConfig, featurizer, part_tree_for

__all__ = ["dataset_split", "load_split"]

logger = logging.getLogger(__name__)


def dataset_split(config: RunConfig, split: str, root: str | None = None, option: str = "--root") -> JointDataset:
    """The examples of one split (``train`` or ``test``) of the configured data set, read from
    ``root`` (default: ``config.root``); a folder that is not the data set's is a
    :class:`UsageError` naming ``option``, the option that gave it.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError, dataset_split
        >>> len(dataset_split(RunConfig(train_images=3, test_images=2), "test"))
        2
        >>> try:
        ...     dataset_split(RunConfig(dataset="parse"), "train")
        ... except UsageError as err:
        ...     print(err)
        --dataset parse needs --root PATH (the data set's folder)
        >>> try:
        ...     dataset_split(RunConfig(dataset="parse", root="no/such/PARSE"), "train")
        ... except UsageError as err:
        ...     print(err)
        error: --root no/such/PARSE: PARSE folder not found: no/such/PARSE
    """
    root = root or config.root
    named = f"{option}{root}" if option.endswith("=") else f"{option} {root}"
    if config.dataset == "synthetic":
        if root is not None:
            raise UsageError(f"error: {named}: --dataset synthetic draws its images and reads no folder")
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
        raise UsageError(f"--dataset {config.dataset} needs --root PATH (the data set's folder)")
    if config.dataset == "lspet" and split != "train":
        raise ValueError("LSP-extended is a training set: it has no test split (use it with --extra)")
    try:
        return _read_split(config, split, root)
    except FileNotFoundError as err:
        raise UsageError(f"error: {named}: {err}") from None
    except ValueError as err:
        if split != "train":  # e.g. a copy of LSP without its test half: the caller decides
            raise
        raise UsageError(f"error: {named} is not a {config.dataset} folder: {err}") from None


def _read_split(config: RunConfig, split: str, root: str) -> JointDataset:
    if config.dataset == "parse":
        return ParseDataset(root, split)
    if config.dataset == "lsp":
        return LSPDataset(root, split)
    if config.dataset == "lspet":
        return LSPExtendedDataset(root)
    if config.dataset == "coco":
        name = config.train_json if split == "train" else config.test_json
        return CocoKeypoints(Path(root) / "images", Path(root) / name)
    raise UsageError(f"unknown dataset {config.dataset!r}; choose from {DATASETS}")


def _check_keypoints(data: JointDataset, tree: PartTree) -> None:
    """The part tree's keypoints must be the data set's joints, in its order (joints are read by index)."""
    names = list(getattr(data, "joint_names", ()))
    if names and names != list(tree.keypoints):
        missing = [k for k in tree.keypoints if k not in names]
        detail = f"the data set has no {missing}" if missing else "they are in another order"
        raise UsageError(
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
    option: str = "--root",
) -> Prepared:
    """One split's examples with features computed (and images kept); unreadable images are left
    out with the reason in ``skipped``. With ``config.validation = N`` the ``train`` split loses its
    last ``N`` images to the ``validation`` split.

    Raises:
        UsageError: naming the option, for a data set or part tree the run cannot use, or when
            none of the split's images can be read.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError, load_split
        >>> config = RunConfig(train_images=3, image_size=(48, 40))
        >>> data = load_split(config, "train")
        >>> len(data), data.skipped
        (3, [])
        >>> try:
        ...     load_split(RunConfig(train_images=3, validation=5), "validation")
        ... except UsageError as err:
        ...     print(err)
        --validation 5: the training split has 3 images
    """
    data = dataset_split(config, "train" if split == "validation" else split, root, option)
    _check_keypoints(data, part_tree_for(config))
    if config.validation and split in ("train", "validation"):
        if not 0 < config.validation < len(data):
            raise UsageError(f"--validation {config.validation}: the training split has {len(data)} images")
        cut = len(data) - config.validation
        data = ImageRange(data, 0, cut) if split == "train" else ImageRange(data, cut, len(data))
    if config.crop_margin is not None and split == "train":
        data = CroppedToJoints(data, config.crop_margin)
    if config.longest_side:
        data = Resized(data, config.longest_side)
    if limit is not None:
        data = FirstImages(data, limit)
    if mirror:
        data = MirroredDataset(data)
    examples, skipped = [], []
    for i in progress_bar(range(len(data)), len(data), f"features ({split})"):
        try:
            examples.append(data[i])
        except (OSError, ImageReadError) as err:  # one bad file is reported and left out, not fatal
            logger.error("skipped example %d of the %s split: %s", i, split, err)
            skipped.append(str(err))
    if not examples:
        raise UsageError(f"none of the {len(data)} images of the {split} split could be read")
    prepared = prepare(examples, features or featurizer(config), keep_images=True)
    prepared.skipped = skipped
    return prepared
