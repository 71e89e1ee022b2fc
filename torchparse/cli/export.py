"""``python -m torchparse export``: a pipeline checkpoint's weights and settings alone, without the
optimiser state: the file :func:`torchparse.parsing.pretrained` ships."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ..learning.learn import zero_subnormal_
from ..parsing.checkpoint import save_checkpoint
from ..parsing.model import RegionModel
from ..parsing.parser import IterativeParser
from .common import HelpFormatter, UsageError, load_model, require_non_negative, run_command

__all__ = ["export_main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchparse export",
        description="Write a pipeline checkpoint's weights and settings alone (no optimiser state; weights "
        "below the smallest normal float written as 0): the file torchparse.parsing.pretrained() ships.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("checkpoint", help="a pipeline model.pt from train.py")
    p.add_argument("out", help="the file to write, e.g. torchparse/weights/parse.pt")
    p.add_argument(
        "--iterations",
        type=int,
        help="the exported parser's default number of region re-parses (default: the one it was trained with)",
    )
    p.add_argument(
        "--repulsion",
        type=float,
        nargs=3,
        metavar=("WEIGHT", "REACH", "EXCLUSION"),
        help="keep the symmetric limbs of the MAP pose apart (torchparse.Repulsion: penalty in nats, reach and "
        "exclusion in part lengths; default: the checkpoint's own, none for a train.py run)",
    )
    p.add_argument("--no-repulsion", action="store_true", help="the plain MAP pose, whatever the checkpoint says")
    p.add_argument(
        "--mirror-test",
        choices=("on", "off"),
        help="average the edge responses with the mirror image's (default: the checkpoint's own, off for a "
        "train.py run)",
    )
    return p


def export_main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchparse export``: a pipeline checkpoint's weights and settings alone.

    Examples:
        A missing checkpoint ends the run with its name (exit status 1); nothing is written:

        >>> import os, tempfile
        >>> from torchparse.cli import export_main
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         export_main([os.path.join(folder, "model.pt"), os.path.join(folder, "out.pt")])
        ...     except SystemExit as stop:
        ...         print(str(stop).replace(folder, "FOLDER"))
        ...     print(os.listdir(folder))
        error: checkpoint not found: FOLDER/model.pt
        []
    """
    return run_command(_export_run, _parser().parse_args(argv))


def _export_run(args: argparse.Namespace) -> int:
    """The run of :func:`export_main`."""
    require_non_negative(args, "iterations")
    model, saved = load_model(args.checkpoint, "cpu")
    if not isinstance(model, RegionModel):
        raise UsageError(f"{args.checkpoint} is an edge model only; export needs a pipeline model.pt")
    parser = IterativeParser.from_checkpoint(saved)
    zero_subnormal_(parser.region_model.parameters())  # they slow every CPU product they enter
    if args.iterations is not None:
        parser.iterations = args.iterations
    if args.repulsion is not None and args.no_repulsion:
        raise UsageError("error: --repulsion and --no-repulsion contradict each other")
    if args.repulsion is not None:
        weight, reach, exclusion = args.repulsion
        try:
            parser.repulsion = parser.edge_model.repulsion(weight, reach, exclusion)
        except ValueError as bad:
            raise UsageError(f"error: --repulsion: {bad}") from None
    if args.no_repulsion:
        parser.repulsion = None
    if args.mirror_test is not None:
        parser.mirror_test = args.mirror_test == "on"
    payload = {**parser.checkpoint(), "run_config": saved.get("run_config", {}), "history": saved.get("history", [])}
    save_checkpoint(args.out, payload)
    print(f"wrote {args.out} ({Path(args.out).stat().st_size / 1024:.0f} KiB)")
    return 0
