"""Command-line entry points, one module per command: ``train.py`` / ``python -m torchparse train``
(:mod:`.train`), ``eval.py`` / ``python -m torchparse eval`` (:mod:`.eval`), ``python -m torchparse
parse`` (:mod:`.parse`) and ``python -m torchparse export`` (:mod:`.export`); what several share is
in :mod:`.common`, :mod:`.config`, :mod:`.datasets` and :mod:`.reporting`. Scripts configure
logging and print; the library only logs. Only the ``*_main`` functions end the process
(``SystemExit``); the helpers raise :class:`UsageError`."""

from .common import UsageError, load_any
from .config import DATASETS, RunConfig, part_tree_for
from .datasets import dataset_split, load_split
from .eval import eval_main
from .export import export_main
from .parse import parse_main
from .reporting import metrics_of, print_report, report
from .train import train_main

__all__ = [
    "DATASETS",
    "RunConfig",
    "UsageError",
    "dataset_split",
    "eval_main",
    "export_main",
    "load_any",
    "load_split",
    "metrics_of",
    "parse_main",
    "part_tree_for",
    "print_report",
    "report",
    "train_main",
]
