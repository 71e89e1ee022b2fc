"""What every command does: start-up (logging, the allocator), progress bars, checks of options,
reading models, and :class:`UsageError`, which a command turns into its exit message."""

from __future__ import annotations

import argparse
import inspect
import logging
import os
import sys
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import torch

from ..allocator import keep_freed_memory
from ..parsing.checkpoint import load_checkpoint
from ..parsing.model import PoseModel, RegionModel
from ..parsing.parser import IterativeParser
from ..parsing.pretrained import pretrained, pretrained_checkpoint
from ..parsing.scales import ScaleSearch

__all__ = [
    "HelpFormatter",
    "UsageError",
    "add_scale_search_options",
    "flush_subnormals",
    "given_options",
    "load_any",
    "load_model",
    "progress_bar",
    "require_non_negative",
    "run_command",
    "start",
]


# The convolution kernels oneDNN keeps (by input shape): a parse over scales runs about 60 shapes.
ONEDNN_KERNELS = 128


class UsageError(Exception):
    """A command cannot run as asked (a bad option, a missing or unreadable file); the message
    says why. Each command's ``*_main`` ends with it as its exit message (status 1).

    Not a ``ValueError``: the commands go on without what a library ``ValueError`` refuses
    (e.g. a test split this copy of a data set lacks), and a usage error must end the run.

    Examples:
        >>> from torchparse.cli import UsageError
        >>> issubclass(UsageError, Exception), issubclass(UsageError, ValueError)
        (True, False)
        >>> str(UsageError("--stride must be >= 1, got 0"))
        '--stride must be >= 1, got 0'
    """


def progress_bar(iterable: Iterable, total: int, desc: str, show: bool | None = None, leave: bool = False) -> Iterable:
    """``iterable`` with a tqdm bar on stderr: with ``show=None`` only when stderr is a terminal
    (a bar redrawn into a log file or a pipe is noise, and log lines land in its middle), with
    ``True`` or ``False`` as asked (``--progress`` / ``--no-progress``). ``leave``: the finished
    bar stays on the screen.

    Examples:
        >>> from torchparse.cli.common import progress_bar
        >>> list(progress_bar(range(3), 3, "counting"))
        [0, 1, 2]
    """
    shown = sys.stderr.isatty() if show is None else show
    if not shown:
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but a bare progress bar is not worth a crash
        return iterable
    return tqdm(iterable, total=total, desc=desc, leave=leave, dynamic_ncols=True)


class HelpFormatter(argparse.HelpFormatter):
    """The commands' help: every option's default is shown, unless its help already says what
    the default is (or it has none to show: a flag, an empty list).

    Examples:
        >>> import argparse
        >>> from torchparse.cli.common import HelpFormatter
        >>> p = argparse.ArgumentParser(prog="demo", formatter_class=HelpFormatter)
        >>> _ = p.add_argument("--epochs", type=int, default=9, help="passes over the data")
        >>> _ = p.add_argument("--out", help="output folder (default: runs/DATASET)")
        >>> print(p.format_help())  # doctest: +NORMALIZE_WHITESPACE
        usage: demo [-h] [--epochs EPOCHS] [--out OUT]
        <BLANKLINE>
        options:
          -h, --help       show this help message and exit
          --epochs EPOCHS  passes over the data (default: 9)
          --out OUT        output folder (default: runs/DATASET)
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        shown = not (
            default is None or isinstance(default, bool) or default == argparse.SUPPRESS or default in ([], ())
        )
        if text and action.option_strings and shown and "default" not in text:
            text += " (default: %(default)s)"
        return text


def add_scale_search_options(parser: argparse.ArgumentParser) -> None:
    """``--heights LOW HIGH``, the person heights a scale search covers, and ``--reparse-scales K``,
    its cascade (``eval.py``, ``parse``; see :class:`~torchparse.ScaleSearch`).

    Examples:
        >>> import argparse
        >>> from torchparse.cli.common import add_scale_search_options
        >>> p = argparse.ArgumentParser()
        >>> add_scale_search_options(p)
        >>> p.parse_args([]).heights, p.parse_args(["--heights", "0.2", "0.9"]).heights
        ((0.1, 1.0), [0.2, 0.9])
        >>> p.parse_args([]).reparse_scales, p.parse_args(["--reparse-scales", "0"]).reparse_scales
        (1, 0)
    """
    parser.add_argument(
        "--heights",
        type=float,
        nargs=2,
        default=(0.1, 1.0),
        metavar=("LOW", "HIGH"),
        help="with the scale search: the person heights searched, as fractions of the image's height",
    )
    parser.add_argument(
        "--reparse-scales",
        type=int,
        default=inspect.signature(ScaleSearch).parameters["reparse_scales"].default,
        metavar="K",
        help="with the scale search: the colour re-parses run at the K scales the edge model finds most "
        "probable (0: at every scale)",
    )


def given_options(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> set[str]:
    """The destinations of the options that ``argv`` sets itself (not left at their defaults).

    Examples:
        >>> import argparse
        >>> from torchparse.cli.common import given_options
        >>> p = argparse.ArgumentParser()
        >>> _ = p.add_argument("--epochs", type=int, default=9)
        >>> _ = p.add_argument("--lr", type=float, default=0.1)
        >>> sorted(given_options(p, ["--epochs", "9"])), sorted(given_options(p, []))
        (['epochs'], [])
    """
    # argparse keeps a value already in the namespace where an option is not given: a fresh empty
    # list per option (an ``append`` option copies and extends it) tells the two apart by identity
    markers = {name: [] for name in vars(parser.parse_args(argv))}
    parsed = vars(parser.parse_args(argv, argparse.Namespace(**markers)))
    return {name for name, value in parsed.items() if value is not markers[name]}


class _ProgressBarHandler(logging.StreamHandler):
    """Log lines written above the progress bars (through tqdm), each message only once (the
    same note about a data set comes from every split and iteration that reads it)."""

    # the messages remembered, the latest; a run over many photos logs one or two per photo, and
    # remembering each of them would grow with the run
    REMEMBERED = 512

    def __init__(self) -> None:
        super().__init__(sys.stderr)
        self._said: OrderedDict[tuple[int, str], None] = OrderedDict()

    def emit(self, record: logging.LogRecord) -> None:
        said = (record.levelno, record.getMessage())
        if said in self._said:
            self._said.move_to_end(said)
            return
        self._said[said] = None
        if len(self._said) > self.REMEMBERED:
            self._said.popitem(last=False)
        try:
            from tqdm import tqdm
        except ImportError:
            super().emit(record)
            return
        try:
            tqdm.write(self.format(record), file=self.stream)
        except Exception:  # as logging.StreamHandler does: a broken stream must not end the run
            self.handleError(record)


def start(verbose: bool) -> None:
    """What every command does first: logging (through the progress bars, each message once), the
    allocator kept from page-faulting on every new map (see :mod:`torchparse.allocator`), and
    oneDNN's cache of convolution kernels held to ``ONEDNN_KERNELS`` shapes (unless
    ``ONEDNN_PRIMITIVE_CACHE_CAPACITY`` is set).

    Examples:
        >>> from torchparse.cli.common import start
        >>> start(verbose=False)  # returns nothing; logging is set up only if nothing set it up before
    """
    handler = _ProgressBarHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, handlers=[handler])
    keep_freed_memory()
    # oneDNN keeps the convolution kernels it builds for each input shape, 1024 by default: over
    # photos of many sizes that grows with the photos (read when its first kernel is built)
    os.environ.setdefault("ONEDNN_PRIMITIVE_CACHE_CAPACITY", str(ONEDNN_KERNELS))


def run_command(run: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run a command's ``run(args)`` as the commands end: a :class:`UsageError` is the exit
    message (status 1), Ctrl-C one line (status 130), never a traceback.

    Examples:
        >>> import argparse
        >>> from torchparse.cli.common import UsageError, run_command
        >>> def refuse(args):
        ...     raise UsageError("--samples must be >= 0, got -1")
        >>> try:
        ...     run_command(refuse, argparse.Namespace())
        ... except SystemExit as stop:
        ...     print(stop)
        --samples must be >= 0, got -1
        >>> def interrupted(args):
        ...     raise KeyboardInterrupt
        >>> run_command(interrupted, argparse.Namespace())
        130
    """
    try:
        return run(args)
    except UsageError as err:
        raise SystemExit(str(err)) from None
    except KeyboardInterrupt:
        print("interrupted (Ctrl-C)", file=sys.stderr)
        return 130


def flush_subnormals() -> None:
    """What the command-line entry points (``train.py``, ``eval.py``, ``python -m torchparse``) do
    for their process: subnormal floats are flushed to zero on the CPU. Weight decay leaves a
    CNN's dead filters at subnormal values, and arithmetic on those ran a training step several
    times slower. Process-wide, so it is not done by the ``*_main`` functions a program may call.
    """
    torch.set_flush_denormal(True)


def require_non_negative(args: argparse.Namespace, *names: str) -> None:
    """Refuse (:class:`UsageError`, naming each) any of these options that is negative (``None``: not given).

    Examples:
        >>> import argparse
        >>> from torchparse.cli.common import require_non_negative
        >>> require_non_negative(argparse.Namespace(samples=4, iterations=None), "samples", "iterations")
        >>> require_non_negative(argparse.Namespace(samples=-1, workers=-2), "samples", "workers")
        Traceback (most recent call last):
        ...
        torchparse.cli.common.UsageError: --samples must be >= 0, got -1; --workers must be >= 0, got -2
    """
    bad = [f"--{n} must be >= 0, got {getattr(args, n)}" for n in names if (getattr(args, n) or 0) < 0]
    if bad:
        raise UsageError("; ".join(bad))


def load_model(path: str | Path, device: str) -> tuple[PoseModel, dict]:
    """:func:`~torchparse.parsing.checkpoint.load_checkpoint` for a command: a bad file is a
    :class:`UsageError` with its reason, not a traceback.

    Examples:
        >>> import os, tempfile
        >>> from torchparse.cli.common import UsageError, load_model
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         load_model(os.path.join(folder, "model.pt"), "cpu")
        ...     except UsageError as err:
        ...         print(str(err).replace(folder, "FOLDER"))
        error: checkpoint not found: FOLDER/model.pt
    """
    try:
        return load_checkpoint(path, device)
    except (FileNotFoundError, ValueError) as err:
        raise UsageError(f"error: {err}") from None


def load_any(
    checkpoint: str | None, pretrained_name: str | None, device: str
) -> tuple[PoseModel | IterativeParser, dict]:
    """A parser (pipeline checkpoint or a shipped model) or an edge model, with its checkpoint dict.

    Examples:
        >>> import os, tempfile
        >>> from torchparse.cli import UsageError, load_any
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         load_any(os.path.join(folder, "model.pt"), None, "cpu")
        ...     except UsageError as err:
        ...         print(str(err).replace(folder, "FOLDER"))
        error: checkpoint not found: FOLDER/model.pt
    """
    if pretrained_name is not None:
        return pretrained(pretrained_name, device), pretrained_checkpoint(pretrained_name)
    model, saved = load_model(checkpoint, device)
    if isinstance(model, RegionModel):
        return IterativeParser.from_checkpoint(saved).to(device), saved
    return model, saved
