"""``python -m torchparse parse``: parse image files with a pipeline model, and write for each a
Fig. 4-style picture (input, parse map, best pose, samples, a legend) and a JSON of its MAP joints
and part poses, with the model's own uncertainty: each part's confidence and the entropy."""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from ..data.images import ImageFiles, image_paths
from ..evaluation.calibration import (
    Calibration,
    PCPConfidence,
    load_calibration,
    posterior_pcp_confidence,
    sticks_of,
)
from ..evaluation.viz import figure_scale, parse_figure, save_rgb
from ..parsing.parser import IterativeParser, ParseResult, shown_parse_maps
from ..parsing.pose import angle_of, part_axes
from ..parsing.pretrained import PRETRAINED, pretrained, pretrained_path
from ..parsing.scales import ScaleParse, ScaleSearch
from .common import (
    HelpFormatter,
    UsageError,
    add_scale_search_options,
    load_any,
    progress_bar,
    require_non_negative,
    run_command,
    start,
)

__all__ = ["parse_main"]

logger = logging.getLogger(__name__)

# The window of ScaleParse.confidence (see part_confidence): its anchor within this many pixels
# of the MAP pose's (rounded to grid cells), its orientation within this many degrees.
CONFIDENCE_PIXELS = 8.0
CONFIDENCE_DEGREES = 30.0
# A model without a calibration file (see load_calibration) reports its own probabilities and
# flags a parse whose expected share of right sticks is below this.
LOW_CONFIDENCE = 0.3
# --scale-search auto searches photos taller than this many times the model's figure height.
AUTO_SEARCH = 2.5


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m torchparse parse",
        description="Parse images: for each, a picture (input, parse map, best pose, samples) and a JSON of the "
        "MAP joints and part poses, named after the image.",
        formatter_class=HelpFormatter,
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
    p.add_argument("--samples", type=int, default=3, help="sampled poses drawn (thin, translucent) in the picture")
    p.add_argument(
        "--scale",
        type=float,
        help="enlargement of the photo in the picture (default: a photo under 400 pixels tall is enlarged to 400, "
        "a taller one kept at its own size)",
    )
    p.add_argument(
        "--scale-search",
        choices=("auto", "on", "off"),
        default="auto",
        help="search the person's height over a pyramid of scales (a latent variable of the pose): 'auto' does "
        f"for photos taller than {AUTO_SEARCH:g} times the model's own figure height (a person filling such a photo "
        "is larger than any the model was trained on), 'off' parses at the photo's own scale",
    )
    add_scale_search_options(p)
    p.add_argument(
        "--person-height",
        type=float,
        help="the person's height in the photo in pixels, when known: one scale, no search (default: searched)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the samples")
    p.add_argument("--device", default="cpu", help="torch device of the models, e.g. cuda")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads (0: torch's choice). One photo gains little from more (about 15 %% from 2 on a quiet "
        "machine), and on cores that other work keeps busy more threads wait for each other, many times slower",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="processes that read the images ahead (0: none; reading a photo costs about 1 %% of its parse)",
    )
    p.add_argument("--verbose", action="store_true", help="debug messages too")
    return p


def _window(model) -> tuple[int, int | None]:
    """The confidence window of ``model``: a radius in grid cells and one in orientation steps."""
    cells = round(CONFIDENCE_PIXELS / model.stride)
    steps = math.floor(CONFIDENCE_DEGREES / (360.0 / model.num_orientations) + 1e-9)
    return cells, steps


def _model_calibration(args: argparse.Namespace, parser: IterativeParser) -> Calibration:
    """The calibration stored beside the model's weights, else its own probabilities."""
    weights = Path(args.checkpoint) if args.checkpoint else pretrained_path(args.pretrained)
    found = load_calibration(weights)
    if found is None:
        names = [s.name for s in sticks_of(parser.edge_model.tree)]
        return Calibration.identity(names, flag_threshold=LOW_CONFIDENCE, fitted_on="")
    return found


def _confidences(
    found: ParseResult, tree, calibration: Calibration, generator, tempered: bool
) -> tuple[PCPConfidence, bool]:
    """The calibrated probabilities that each stick of ``tree`` and the person are right, and the flag."""
    temperature = calibration.temperature if tempered else 1.0
    sticks = sticks_of(tree)
    raw = posterior_pcp_confidence(found, calibration.num_samples, generator, sticks=sticks, temperature=temperature)
    calibrated = calibration(raw, [s.name for s in sticks])
    return calibrated, bool(calibration.flag(calibrated)[0])


def _uncertainty(calibration: Calibration, tempered: bool) -> str:
    """What the JSON's confidences promise."""
    temperature = calibration.temperature if tempered else 1.0
    source = f"calibrated on {calibration.fitted_on}" if calibration.fitted_on else "not calibrated"
    return (
        "a part's confidence: the probability that its stick is right by strict PCP (both ends within half "
        f"the stick's length of the true ends), from {calibration.num_samples} exact samples of P(L | I) at "
        f"temperature {temperature:g}, {source}; mean_confidence: the expected share of right sticks; "
        f"person_confidence: the probability that at least {100 * calibration.fraction:.0f} % of the sticks "
        f"are right; low_confidence: mean_confidence below {calibration.flag_threshold:g}"
    )


def _pose_record(tree, joints: np.ndarray, axes: np.ndarray, angles, confidence: PCPConfidence, low: bool) -> dict:
    """The ``joints`` (by keypoint name) and ``parts`` (axis, angle, confidence) of a JSON record."""
    return {
        "mean_confidence": float(confidence.expected[0]),
        "person_confidence": float(confidence.person[0]),
        "low_confidence": low,
        "joints": {
            k: None if np.isnan(xy).any() else [float(xy[0]), float(xy[1])]
            for k, xy in zip(tree.keypoints, joints, strict=True)
        },
        "parts": [
            {
                "name": part_name,
                "anchor": [float(a[0][0]), float(a[0][1])],
                "end": [float(a[1][0]), float(a[1][1])],
                "angle": float(angle),
                "confidence": float(c),
            }
            for part_name, a, angle, c in zip(tree.names, axes, angles, confidence.parts[0], strict=True)
        ],
    }


def _confidence_note(path: str, note: str, confidence: PCPConfidence, low: bool) -> str:
    """``note`` with the expected share of right sticks, flagged (and a warning logged) when low."""
    mean, person = float(confidence.expected[0]), float(confidence.person[0])
    note += (
        f"; sticks right: {100 * mean:.0f}% expected, P(>= {100 * confidence.fraction:.0f}% right) {100 * person:.0f}%"
    )
    if low:
        logger.warning(
            "%s: low confidence (%.0f %% of the sticks right expected): the pose may be wrong", path, 100 * mean
        )
        note += " - LOW: probably wrong"
    return note


def _record(
    tree,
    name: str,
    found: ParseResult,
    confidence: PCPConfidence,
    low: bool,
    uncertainty: str,
    results: list | None = None,
) -> dict:
    """The JSON record of one image's parse ``found`` (the final iteration's, or a photo's
    :class:`~torchparse.ScaleParse`): its MAP joints and parts, each part's and the person's
    calibrated ``confidence``, the flag ``low``, the entropy, and for a parse at the image's own
    scale its iterations ``results`` (each one's log Z) and each part's state, for a scale search
    the scales (all in the photo's pixels)."""
    searched = isinstance(found, ScaleParse)
    axes = found.axes[0]
    if searched:
        angles = angle_of(axes[:, 1] - axes[:, 0])
    else:
        pose = found.argmax[0].cpu().numpy()
        angles = pose[:, 0] * (2 * math.pi / found.model.num_orientations)
    pose_record = _pose_record(tree, found.joints[0], axes, angles, confidence, low)
    if not searched:
        for part, (t, y, x) in zip(pose_record["parts"], pose, strict=True):
            part["state"] = [int(t), int(y), int(x)]
        return {
            "image": name,
            "iterations": len(results) - 1,
            "log_partition": [float(r.log_partition[0]) for r in results],
            "entropy": float(found.entropy[0]),
            **pose_record,
            "convention": "pixels (x, y), 0-based; angle in radians, 0 = pointing down the image, counter-clockwise",
            "uncertainty": f"entropy: of the final P(L | I), in nats; {uncertainty}",
        }
    reparsed = found.reparsed.tolist()
    edge = found.edge_scale_posterior
    return {
        "image": name,
        "log_partition": float(found.log_partition[0]),
        "entropy": float(found.entropy[0]),
        "person_height": float(found.person_heights[found.map_scale[0]]),
        "scales": [
            {
                "person_height": float(h),
                "posterior": float(p),
                "reparsed": s in reparsed,
                **({} if edge is None else {"edge_posterior": float(edge[0, s])}),
            }
            for s, (h, p) in enumerate(zip(found.person_heights, found.scale_posterior[0], strict=True))
        ],
        **pose_record,
        "convention": "pixels (x, y) of the photo, 0-based; angle in radians, 0 = pointing down the image, "
        "counter-clockwise",
        "uncertainty": "scales: P(person height | I) over the heights searched; entropy: of P(L, s | I), in nats; "
        f"{uncertainty} (the samples over scales, P(L, s | I))",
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
    return run_command(_parse_run, args)


def _parse_run(args: argparse.Namespace) -> int:
    """The run of :func:`parse_main`; 1 when some images were skipped."""
    require_non_negative(args, "samples", "iterations", "workers", "threads")
    if args.scale is not None and not (math.isfinite(args.scale) and args.scale > 0):
        raise UsageError(f"--scale must be a positive number, got {args.scale}")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.checkpoint:
        parser, _ = load_any(args.checkpoint, None, args.device)
        if not isinstance(parser, IterativeParser):
            raise UsageError(f"{args.checkpoint} is an edge model only; parse needs a pipeline model.pt")
    else:
        parser = pretrained(args.pretrained, args.device)
    calibration = _model_calibration(args, parser)
    try:
        paths = image_paths(args.images)
    except FileNotFoundError as err:
        raise UsageError(str(err)) from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        search = ScaleSearch(
            parser,
            tuple(args.heights),
            confidence_window=_window(parser.edge_model),
            reparse_scales=args.reparse_scales or None,
        )
        if args.person_height is not None:
            search.person_heights((1, 1), args.person_height)
    except ValueError as err:
        raise UsageError(f"--heights / --person-height / --reparse-scales: {err}") from None
    generator = torch.Generator(parser.edge_model.device).manual_seed(args.seed)
    # with workers, images are read (and bad files found) in other processes while the models parse
    loader = DataLoader(ImageFiles(paths), batch_size=None, num_workers=args.workers, collate_fn=_as_read)
    skipped = []
    for path, image, error in progress_bar(loader, len(paths), "parsing", always=True):
        try:
            if error is not None:
                raise ValueError(error)
            if _searches(args, image, search):
                _search_and_write(search, path, image, out, args, generator, calibration)
            else:
                _parse_and_write(parser, path, image, out, args, generator, calibration)
        except ValueError as err:  # unreadable, or unusable (e.g. smaller than the parts)
            logger.error("skipped %s: %s", path, err)
            skipped.append(path)
    done = len(paths) - len(skipped)
    print(f"parsed {done} of {len(paths)} images into {out}" + (f"; skipped {len(skipped)}" if skipped else ""))
    return 1 if skipped else 0


def _searches(args: argparse.Namespace, image: np.ndarray, search: ScaleSearch) -> bool:
    """Whether ``image`` is parsed over scales (``--scale-search``, ``--person-height``)."""
    if args.person_height is not None or args.scale_search == "on":
        return True
    return args.scale_search == "auto" and image.shape[0] > AUTO_SEARCH * search.reference_height


def _search_and_write(
    search: ScaleSearch, path: str, image: np.ndarray, out: Path, args, generator, calibration: Calibration
) -> None:
    """Parse one photo over scales and write its picture and JSON (all in the photo's pixels)."""
    tree = search.parser.edge_model.tree  # the region model's too
    drawn = max(args.samples, calibration.num_samples)  # the picture shows the first args.samples
    found = search(image, args.person_height, args.iterations, drawn, generator, entropy=True)
    # a mixture over scales has no tempered form: its own samples, the maps alone
    confidence, low = _confidences(found, tree, calibration, generator, tempered=False)
    maps = found.parse_maps[0]
    # the picture at the parse maps' resolution (a large photo at a readable size)
    shown = maps.shape[-2] / image.shape[0]
    small = cv2.resize(image, maps.shape[:0:-1], interpolation=cv2.INTER_AREA) if shown < 1 else image
    samples = None if not args.samples else (found.sample_axes[: args.samples, 0] + 0.5) * shown - 0.5
    map_scale = int(found.map_scale[0])
    edge = found.edge_scale_posterior  # with the cascade, the posterior that chose the scales re-parsed
    chance = (
        f"{float(found.scale_posterior[0, map_scale]):.2f}"
        if edge is None
        else f"{float(edge[0, map_scale]):.2f} under the edge model"
    )
    note = _confidence_note(
        path,
        f"person {float(found.person_heights[map_scale]):.0f} px tall (P = {chance} over "
        f"{len(found.factors)} scales); entropy {float(found.entropy[0]):.1f} nats",
        confidence,
        low,
    )
    scale = figure_scale(small.shape[0]) if args.scale is None else args.scale
    figure = parse_figure(
        small,
        maps,
        (found.axes[0] + 0.5) * shown - 0.5,
        samples,
        names=tree.names,
        confidence=confidence.parts[0],
        scale=scale,
        note=note,
    )
    stem = Path(path).stem
    save_rgb(figure, out / f"{stem}_parse.png")
    record = _record(tree, Path(path).name, found, confidence, low, _uncertainty(calibration, tempered=False))
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def _as_read(item: tuple) -> tuple:
    return item  # (DataLoader would turn the NumPy image into a tensor)


def _parse_and_write(
    parser: IterativeParser, path: str, image: np.ndarray, out: Path, args, generator, calibration: Calibration
) -> None:
    """Parse one ``(H, W, 3)`` RGB image and write its picture and JSON into ``out``."""
    results = parser([image], args.iterations)
    final = results[-1]
    model = final.model
    samples = None
    if args.samples:
        # drawn from the final posterior alone, from the upward beliefs its marginals computed
        drawn = final.distribution.sample(args.samples, generator)
        lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
        samples = part_axes(drawn[:, 0].cpu().numpy(), lengths, t, s)
    confidence, low = _confidences(final, model.tree, calibration, generator, tempered=True)
    entropy = float(final.entropy[0])
    stem = Path(path).stem
    scale = figure_scale(image.shape[0]) if args.scale is None else args.scale
    note = _confidence_note(path, f"entropy {entropy:.1f} nats", confidence, low)
    figure = parse_figure(
        image,
        shown_parse_maps(parser, final, image.shape[:2])[0],
        final.axes[0],
        samples,
        names=model.tree.names,
        confidence=confidence.parts[0],
        scale=scale,
        note=note,
    )
    save_rgb(figure, out / f"{stem}_parse.png")
    uncertainty = _uncertainty(calibration, tempered=True)
    record = _record(model.tree, Path(path).name, final, confidence, low, uncertainty, results)
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))
