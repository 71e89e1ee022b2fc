"""``python -m torchparse parse``: parse image files with a pipeline model, and write for each a
Fig. 4-style picture (input, parse map, best pose, samples) and a JSON of its MAP joints and
part poses."""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..data.images import ImageFiles, image_paths
from ..evaluation.viz import parse_figure, save_rgb
from ..parsing.parser import IterativeParser
from ..parsing.pose import part_axes
from ..parsing.pretrained import PRETRAINED, pretrained
from .common import UsageError, load_any, progress_bar, require_non_negative, start

__all__ = ["parse_main"]

logger = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchparse parse",
        description="Parse images: for each, a picture (input, parse map, best pose, samples) and a JSON of the "
        "MAP joints and part poses, named after the image.",
    )
    p.add_argument("images", nargs="+", help="image files or folders of them")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--checkpoint", help="a pipeline model.pt from train.py (default: a pretrained model)")
    p.add_argument(
        "--pretrained",
        default="people",
        choices=PRETRAINED,
        help="the shipped model to parse with: 'people' (a CNN under the tree CRF, the most accurate) or 'parse' "
        "(the paper's edge model) (default: %(default)s)",
    )
    p.add_argument("--iterations", type=int, help="region re-parses (default: the model's)")
    p.add_argument("--samples", type=int, default=4, help="sampled poses drawn in the picture")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--workers", type=int, default=2, help="processes that read the images ahead (0: none)")
    p.add_argument("--verbose", action="store_true")
    return p


def _parse_record(parser: IterativeParser, name: str, results: list) -> dict:
    """The JSON record of one image's ``results`` (one per iteration): the final MAP joints and parts."""
    model = parser.region_model if len(results) > 1 else parser.edge_model
    final = results[-1]
    pose = final.map_poses[0].cpu().numpy()
    axes = part_axes(pose, model.geometry.lengths, model.num_orientations, model.stride)
    step = 2 * math.pi / model.num_orientations
    return {
        "image": name,
        "iterations": len(results) - 1,
        "log_partition": [float(r.log_partition[0]) for r in results],
        "joints": {
            k: None if np.isnan(xy).any() else [float(xy[0]), float(xy[1])]
            for k, xy in zip(model.tree.keypoints, final.map_joints[0], strict=True)
        },
        "parts": [
            {
                "name": part_name,
                "anchor": [float(a[0][0]), float(a[0][1])],
                "end": [float(a[1][0]), float(a[1][1])],
                "angle": float(t * step),
                "state": [int(t), int(y), int(x)],
            }
            for part_name, a, (t, y, x) in zip(model.tree.names, axes, pose, strict=True)
        ],
        "convention": "pixels (x, y), 0-based; angle in radians, 0 = pointing down the image, counter-clockwise",
    }


def parse_main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchparse parse``: a Fig. 4-style picture and a JSON per image.

    Examples:
        A bad option ends the run with its name (exit status 1), before any image is read:

        >>> import tempfile
        >>> from torchparse.cli import parse_main
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     try:
        ...         parse_main([folder, "--out", folder, "--samples", "-1"])
        ...     except SystemExit as stop:
        ...         print(stop)
        --samples must be >= 0, got -1
    """
    args = _parser().parse_args(argv)
    start(args.verbose)
    try:
        return _parse_run(args)
    except UsageError as err:
        raise SystemExit(str(err)) from None


def _parse_run(args: argparse.Namespace) -> int:
    """The run of :func:`parse_main`; 1 when some images were skipped."""
    require_non_negative(args, "samples", "iterations", "workers")
    if args.checkpoint:
        parser, _ = load_any(args.checkpoint, None, args.device)
        if not isinstance(parser, IterativeParser):
            raise UsageError(f"{args.checkpoint} is an edge model only; parse needs a pipeline model.pt")
    else:
        parser = pretrained(args.pretrained, args.device)
    try:
        paths = image_paths(args.images)
    except FileNotFoundError as err:
        raise UsageError(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    generator = torch.Generator(parser.edge_model.device).manual_seed(args.seed)
    # images are read (and bad files found) in worker processes while the models parse
    loader = DataLoader(ImageFiles(paths), batch_size=None, num_workers=args.workers, collate_fn=_as_read)
    skipped = []
    for path, image, error in progress_bar(loader, len(paths), "parsing", always=True):
        try:
            if error is not None:
                raise ValueError(error)
            _parse_and_write(parser, path, image, out, args, generator)
        except ValueError as err:  # unreadable, or unusable (e.g. smaller than the parts)
            logger.error("skipped %s: %s", path, err)
            skipped.append(path)
    done = len(paths) - len(skipped)
    print(f"parsed {done} of {len(paths)} images into {out}" + (f"; skipped {len(skipped)}" if skipped else ""))
    return 1 if skipped else 0


def _as_read(item: tuple) -> tuple:
    return item  # (DataLoader would turn the NumPy image into a tensor)


def _parse_and_write(parser: IterativeParser, path: str, image: np.ndarray, out: Path, args, generator) -> None:
    """Parse one ``(H, W, 3)`` RGB image and write its picture and JSON into ``out``."""
    results = parser([image], args.iterations, num_samples=args.samples, generator=generator)
    model = parser.region_model if len(results) > 1 else parser.edge_model
    final = results[-1]
    lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
    best = part_axes(final.map_poses[0].cpu().numpy(), lengths, t, s)
    samples = None if final.samples is None else part_axes(final.samples[:, 0].cpu().numpy(), lengths, t, s)
    stem = Path(path).stem
    save_rgb(parse_figure(image, final.parse_maps[0], best, samples), out / f"{stem}_parse.png")
    (out / f"{stem}.json").write_text(json.dumps(_parse_record(parser, Path(path).name, results), indent=1))
