"""A run's settings on the command line: the options of ``train.py`` are the flat form of
:class:`~torchparse.learning.config.PipelineConfig` (:meth:`~torchparse.learning.config.PipelineConfig.to_dict`,
saved in every checkpoint so that ``eval.py`` can rebuild the data), and the library's
:class:`~torchparse.learning.config.SettingsError` is a :class:`UsageError` naming the options.

:data:`DATASETS` names the data sets a run can use (``--dataset``).

Examples:
    >>> from torchparse.cli import DATASETS
    >>> DATASETS
    ('synthetic', 'parse', 'lsp', 'lspet', 'coco')
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager

from ..core.part_tree import PartTree
from ..learning.config import DATASETS, MODULE_FEATURES, PipelineConfig, SettingsError
from .common import UsageError

__all__ = ["DATASETS", "MODULE_FEATURES", "RunConfig", "config_from", "option_name", "part_tree_for", "usage_errors"]


def option_name(name: str) -> str:
    """The ``train.py`` option of the setting of flat name ``name``.

    Examples:
        >>> from torchparse.cli.config import option_name
        >>> option_name("region_epochs"), option_name("overwrite")
        ('--region-epochs', '--force')
    """
    return "--" + {"overwrite": "force"}.get(name, name).replace("_", "-")


@contextmanager
def usage_errors() -> Iterator[None]:
    """A :class:`~torchparse.learning.config.SettingsError` raised inside is a :class:`UsageError`
    whose message names the options.

    Examples:
        >>> from torchparse.cli import UsageError
        >>> from torchparse.cli.config import usage_errors
        >>> from torchparse.learning import SettingsError
        >>> try:
        ...     with usage_errors():
        ...         raise SettingsError(["{stride} must be >= 1, got 0"])
        ... except UsageError as err:
        ...     print(err)
        error: --stride must be >= 1, got 0
    """
    try:
        yield
    except SettingsError as err:
        raise UsageError("error: " + err.render(option_name)) from None


def RunConfig(**settings) -> PipelineConfig:  # noqa: N802 (the settings' earlier class name, kept as an alias)
    """The :class:`~torchparse.learning.config.PipelineConfig` of settings given by their flat
    names, as ``train.py``'s options name them (an alias kept for the class the command line once
    declared: the settings now live in ``PipelineConfig``'s sections).

    Raises:
        UsageError: for settings out of range; TypeError for a name that is no setting.

    Examples:
        >>> from torchparse.cli import RunConfig
        >>> config = RunConfig(dataset="lsp", epochs=3)
        >>> config.data.dataset, config.training.epochs, config.region.epochs
        ('lsp', 3, 6)
    """
    with usage_errors():
        return PipelineConfig.from_dict(settings, strict=True)


def config_from(saved: Mapping, **overrides) -> PipelineConfig:
    """The settings of plain data ``saved`` (e.g. a checkpoint's ``run_config``) with
    ``overrides``; names that are not settings are ignored.

    Examples:
        >>> from torchparse.cli.config import config_from
        >>> config = config_from({"epochs": 3, "image_size": [64, 48], "resume": True}, seed=7)
        >>> config.training.epochs, config.data.image_size, config.seed
        (3, (64, 48), 7)
    """
    with usage_errors():
        return PipelineConfig.from_dict({**saved, **overrides})


def part_tree_for(config: PipelineConfig) -> PartTree:
    """The part tree of a run: ``--part-tree FILE.json`` or the 10-part human.

    Examples:
        >>> from torchparse.cli import RunConfig, UsageError, part_tree_for
        >>> part_tree_for(RunConfig()).names[:3]
        ('torso', 'head', 'left_upper_arm')
        >>> try:
        ...     part_tree_for(RunConfig(dataset="coco"))
        ... except UsageError as err:
        ...     print(err)
        error: --dataset coco needs --part-tree FILE.json (parts over the data set's keypoint names)
    """
    with usage_errors():
        return config.data.tree()
