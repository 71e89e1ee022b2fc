"""The examples of a run's data set split, features computed: what training and evaluation read
(:mod:`torchparse.learning.sources`, its problems as :class:`UsageError` naming the options)."""

from __future__ import annotations

from ..data.base import JointDataset
from ..data.prepared import Prepared
from ..learning import sources
from ..learning.config import PipelineConfig
from ..unary.features import EdgeFeatures
from .common import progress_bar
from .config import usage_errors

__all__ = ["dataset_split", "load_split"]


def dataset_split(config: PipelineConfig, split: str, root: str | None = None) -> JointDataset:
    """The examples of one split (``train`` or ``test``) of the configured data set, read from
    ``root`` (default: ``--root``); see :func:`torchparse.learning.sources.dataset_split`.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError, dataset_split
        >>> len(dataset_split(RunConfig(train_images=3, test_images=2), "test"))
        2
        >>> try:
        ...     dataset_split(RunConfig(dataset="parse"), "train")
        ... except UsageError as err:
        ...     print(err)
        error: --dataset parse needs --root PATH (the data set's folder)
        >>> try:
        ...     dataset_split(RunConfig(dataset="parse", root="no/such/PARSE"), "train")
        ... except UsageError as err:
        ...     print(err)
        error: --root no/such/PARSE: PARSE folder not found: no/such/PARSE
    """
    with usage_errors():
        return sources.dataset_split(config, split, root)


def load_split(
    config: PipelineConfig,
    split: str,
    root: str | None = None,
    mirror: bool = False,
    features: EdgeFeatures | None = None,
    limit: int | None = None,
) -> Prepared:
    """One split's examples with features computed (and images kept), a progress bar on a
    terminal; see :func:`torchparse.learning.sources.load_split`.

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
        error: --validation 5: the training split has 3 images
    """
    with usage_errors():
        return sources.load_split(config, split, root, mirror, features, limit, progress_bar)
