"""``python -m torchparse parse``: parse image files with a pipeline model, and write for each a
Fig. 4-style picture (input, parse map, best pose, samples, a legend) and a JSON of its MAP joints
and part poses, with the model's own uncertainty: each part's confidence and the entropy.

By default the photo's single best figure is parsed (the whole photo's posterior);
``--max-people N`` (or ``all``) finds up to N people, each parsed in its own region at its own
scale (:meth:`~torchparse.ScaleSearch.people`); ``--no-picture`` (``--json-only``) writes the
JSON alone, the same JSON, for pipelines. The JSON's ``people`` lists the persons found,
best first; with one person the record also keeps the single figure's fields at its top level
(``joints``, ``parts``, ``entropy``, ``log_partition``, the scales), which a photo of several
people has no one value of. The single figure stays the default while the people found one by
one parse less accurately than the single figure on validation canvases (docs/usage.md)."""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from ..allocator import FreedMemoryLimit
from ..core import native
from ..core.distribution import CONFIDENCE_WINDOW
from ..data.crowds import joint_boxes
from ..data.images import ImageFiles, image_paths
from ..evaluation.calibration import (
    Calibration,
    PCPConfidence,
    load_calibration,
    sticks_of,
)
from ..evaluation.viz import figure_scale, parse_figure, save_rgb
from ..parsing.parser import IterativeParser, ParseResult, shown_parse_maps
from ..parsing.pose import angle_of, part_axes
from ..parsing.pretrained import PRETRAINED, pretrained, pretrained_path
from ..parsing.scales import BOX_MARGIN, PEOPLE_THRESHOLD, PersonParse, ScaleParse, ScaleSearch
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

__all__ = ["output_stems", "parse_main"]

logger = logging.getLogger(__name__)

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
    p.add_argument(
        "--out",
        required=True,
        help="output folder: NAME.json and NAME_parse.png per image, NAME its file name without the suffix, with "
        "its folders in front where images share a name (a/x.png, b/x.jpg: a_x, b_x)",
    )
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
        "--no-picture",
        "--json-only",
        dest="picture",
        action="store_false",
        help="write the JSON alone, no picture: for pipelines (the picture's parse maps, samples and PNG are not "
        "computed; the JSON is the same)",
    )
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
    p.add_argument(
        "--max-people",
        type=_people_count,
        default=1,
        help="at most this many people per photo, best first, each with a detection score over --min-score; "
        "'all': every one over it (default: 1, the photo's single best figure, whatever its score)",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=PEOPLE_THRESHOLD,
        help="the least detection score of a person (nats; the default was chosen on validation canvases; "
        "--max-people 1 takes the photo's best figure whatever its score)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the JSON's samples (the picture's: seed + 1)")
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
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        help="a progress bar on stderr (default: only when stderr is a terminal, so never in a log file)",
    )
    p.add_argument("--verbose", action="store_true", help="debug messages too")
    return p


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
    calibrated = calibration.confidence(found, generator, tempered, tree)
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


@dataclass(frozen=True)
class _Figure:
    """A single-person parse as a person of the record (the attributes a
    :class:`~torchparse.PersonParse` has)."""

    box: np.ndarray
    score: float
    person_height: float
    joints: np.ndarray
    axes: np.ndarray
    confidence: PCPConfidence
    low: bool
    entropy: float


def _person_record(tree, person, confidence: PCPConfidence, low: bool) -> dict:
    """One person of a record's ``people``: its box, detection score, height, entropy, each
    part's calibrated ``confidence`` by name and the flag ``low``, and its joints and parts
    (:func:`_pose_record`)."""
    axes = person.axes
    return {
        "box": [float(v) for v in person.box],
        "score": float(person.score),
        "person_height": float(person.person_height),
        "entropy": None if person.entropy is None else float(person.entropy),
        "confidence": {part: float(c) for part, c in zip(tree.names, confidence.parts[0], strict=True)},
        **_pose_record(tree, person.joints, axes, angle_of(axes[:, 1] - axes[:, 0]), confidence, low),
    }


def _record(
    tree,
    name: str,
    found: ParseResult | None,
    confidence: PCPConfidence | None,
    low: bool,
    uncertainty: str,
    results: list | None = None,
    people: Sequence[tuple] = (),
) -> dict:
    """The JSON record of one image: ``people``, the persons found, best first, each
    ``(person, confidence, low)`` (a :class:`~torchparse.PersonParse` or a :class:`_Figure`, its
    calibrated :class:`~torchparse.evaluation.calibration.PCPConfidence` and its flag); with the
    single-person parse ``found`` (the final iteration's, or a photo's
    :class:`~torchparse.ScaleParse`) also its MAP joints and parts, each part's and the person's
    calibrated ``confidence``, the flag ``low``, the entropy, and for a parse
    at the image's own scale its iterations ``results`` (each one's log Z) and each part's state,
    for a scale search the scales (all in the photo's pixels)."""
    listed = [_person_record(tree, *entry) for entry in people]
    if found is None:
        return {
            "image": name,
            "people": listed,
            "convention": "pixels (x, y) of the photo, 0-based; box (x0, y0, x1, y1); angle in radians, 0 = "
            "pointing down the image, counter-clockwise",
            "uncertainty": "score: a person's detection score, the best figure's log-potential with its root there "
            "plus its scale's log weight per photo pixel (nats); entropy: of the person's P(L | region), in nats; "
            f"{uncertainty} (each person's, from the samples of its own parse)",
        }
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
            "people": listed,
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
        "people": listed,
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


def _people_count(text: str) -> int | None:
    """``--max-people``: a whole number ``>= 1``, or ``all`` (``None``: no limit)."""
    if text.strip().lower() == "all":
        return None
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 or 'all', got {text!r}") from None
    if count < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 or 'all', got {count}")
    return count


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
            confidence_window=CONFIDENCE_WINDOW,
            reparse_scales=args.reparse_scales or None,
        )
        if args.person_height is not None:
            search.person_heights((1, 1), args.person_height)
    except ValueError as err:
        raise UsageError(f"--heights / --person-height / --reparse-scales: {err}") from None
    generator = torch.Generator(parser.edge_model.device).manual_seed(args.seed)
    # the picture's own samples from a stream of their own: the JSON's numbers are the same without it
    picture_generator = torch.Generator(parser.edge_model.device).manual_seed(args.seed + 1)
    # with workers, images are read (and bad files found) in other processes while the models parse
    loader = DataLoader(ImageFiles(paths), batch_size=None, num_workers=args.workers, collate_fn=_as_read)
    stems = output_stems(paths)
    if parser.edge_model.device.type == "cpu":
        native.available()  # a first run compiles the MAP's operator here, with a message, before the bar
    skipped, written = [], 0
    bar = progress_bar(loader, len(paths), "parsing", show=args.progress, leave=True)
    memory = FreedMemoryLimit()  # a folder of any length in about the memory of its largest photo
    run = _Run(search, out, args, generator, calibration, picture_generator)
    for index, (path, image, error) in enumerate(bar):
        try:
            if error is not None:
                raise ValueError(error)
            with memory.photo(image.shape[0] * image.shape[1]):
                if args.max_people != 1:
                    _people_and_write(run, path, image, stems[index])
                elif _searches(args, image, search):
                    _search_and_write(run, path, image, stems[index])
                else:
                    parser.check_size(image.shape[:2], f"image {index + 1} of {len(paths)}")
                    _parse_and_write(run, path, image, stems[index])
            written += 1
        except ValueError as err:  # unreadable, or unusable (e.g. smaller than the parts)
            logger.error("skipped %s: %s", path, err)
            skipped.append(path)
    outputs = "JSON and picture pairs" if args.picture else "JSON files"
    print(
        f"parsed {written} of {len(paths)} images into {out} ({written} {outputs})"
        + (f"; skipped {len(skipped)}" if skipped else "")
    )
    return 1 if skipped else 0


class _Run(NamedTuple):
    """What every photo of one ``parse`` run is parsed and written with."""

    search: ScaleSearch
    out: Path
    args: argparse.Namespace
    generator: torch.Generator
    calibration: Calibration
    picture_generator: torch.Generator


def _searches(args: argparse.Namespace, image: np.ndarray, search: ScaleSearch) -> bool:
    """Whether ``image`` is parsed over scales (``--scale-search``, ``--person-height``)."""
    if args.person_height is not None or args.scale_search == "on":
        return True
    return args.scale_search == "auto" and image.shape[0] > AUTO_SEARCH * search.reference_height


def _search_and_write(run: _Run, path: str, image: np.ndarray, stem: str) -> None:
    """Parse one photo over scales and write its JSON and (unless ``--no-picture``) its picture,
    named ``stem`` (all in the photo's pixels)."""
    search, out, args, generator, calibration, _ = run
    tree = search.parser.edge_model.tree  # the region model's too
    # the picture shows the first args.samples (drawn with or without it: the same JSON)
    drawn = max(args.samples, calibration.num_samples)
    found = search(image, args.person_height, args.iterations, drawn, generator, entropy=True)
    # a mixture over scales has no tempered form: its own samples, the maps alone
    confidence, low = _confidences(found, tree, calibration, generator, tempered=False)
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
    if args.picture:
        maps = found.parse_maps[0]
        # the picture at the parse maps' resolution (a large photo at a readable size)
        shown = maps.shape[-2] / image.shape[0]
        small = cv2.resize(image, maps.shape[:0:-1], interpolation=cv2.INTER_AREA) if shown < 1 else image
        samples = None if not args.samples else (found.sample_axes[: args.samples, 0] + 0.5) * shown - 0.5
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
        save_rgb(figure, out / f"{stem}_parse.png")
    _warn_outside(path, tree, found.joints[0], image.shape[:2], None)
    size = image.shape[:2]
    figure = _Figure(
        joint_boxes(found.joints, margin=BOX_MARGIN, size=size)[0],
        ScaleSearch.figure_score(found, size),
        float(found.person_heights[map_scale]),
        found.joints[0],
        found.axes[0],
        confidence,
        low,
        float(found.entropy[0]),
    )
    uncertainty = _uncertainty(calibration, tempered=False)
    record = _record(tree, path, found, confidence, low, uncertainty, people=[(figure, confidence, low)])
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def output_stems(paths: Sequence[str | Path]) -> list[str]:
    """The names of the images' outputs (``NAME.json``, ``NAME_parse.png``), one per path and no
    two alike: each image's file name without its suffix; where several images share it (not
    minding case), the folders above each are put in front, as many as it takes to tell them
    apart (``a/x.png``, ``b/x.jpg``: ``a_x``, ``b_x``); where even the folders do not (two
    suffixes in one folder, a file given twice), a count follows (``x``, ``x-2``).

    Examples:
        >>> from torchparse.cli.parse import output_stems
        >>> output_stems(["a/x.png", "b/x.jpg", "c/im1500.jpg", "d/im1500.jpg", "e/y.png"])
        ['a_x', 'b_x', 'c_im1500', 'd_im1500', 'y']
        >>> output_stems(["p/a/x.png", "q/a/x.png", "x.JPG", "x.png"])
        ['p_a_x', 'q_a_x', 'x', 'x-2']
    """
    paths = [Path(p) for p in paths]
    stems = [p.stem for p in paths]
    for depth in range(1, 1 + max((len(p.parent.parts) for p in paths), default=0)):
        counts = Counter(stem.casefold() for stem in stems)
        clashing = [i for i, stem in enumerate(stems) if counts[stem.casefold()] > 1]
        if not clashing:
            break
        for i in clashing:
            folders = [part.strip("/\\") or "root" for part in paths[i].parent.parts[-depth:]]
            stems[i] = "_".join([*folders, paths[i].stem])
    counts, seen = Counter(stem.casefold() for stem in stems), Counter()
    for i, stem in enumerate(stems):
        if counts[stem.casefold()] > 1:
            seen[stem.casefold()] += 1
            stems[i] = stem if seen[stem.casefold()] == 1 else f"{stem}-{seen[stem.casefold()]}"
    return stems


def _warn_outside(path: str, tree, joints: np.ndarray, size: tuple[int, int], figure: float | None) -> None:
    """Log a warning naming the MAP joints ``(J, 2)`` that lie outside an image of ``size``
    (``figure``: the person height the model parses at, in the image's pixels, for a parse at the
    image's own scale; ``None`` after a scale search). The joints are kept as the model placed
    them, not clamped to the border: the parts of a person cut by the picture's edge, or of a
    picture too small for the model, do reach outside it, and a clamped joint would be a place
    the model did not choose."""
    height, width = size
    outside = [
        name
        for name, (x, y) in zip(tree.keypoints, joints, strict=True)
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5)
    ]
    if outside:
        advice = "" if figure is None else f"; the model parses people about {figure:.0f} pixels tall best"
        logger.warning(
            "%s: %d of %d joints lie outside the %d x %d picture (%s), kept in the JSON where the model put them%s",
            path,
            len(outside),
            len(joints),
            height,
            width,
            ", ".join(outside),
            advice,
        )


def _as_read(item: tuple) -> tuple:
    return item  # (DataLoader would turn the NumPy image into a tensor)


def _parse_and_write(run: _Run, path: str, image: np.ndarray, stem: str) -> None:
    """Parse one ``(H, W, 3)`` RGB image at its own scale with ``search``'s parser and write its
    JSON and (unless ``--no-picture``) its picture into ``out``, named ``stem``."""
    search, out, args, generator, calibration, _ = run
    parser = search.parser
    results = parser([image], args.iterations)
    final = results[-1]
    model = final.model
    confidence, low = _confidences(final, model.tree, calibration, generator, tempered=True)
    entropy = float(final.entropy[0])
    _warn_outside(path, model.tree, final.joints[0], image.shape[:2], parser.figure_height)
    note = _confidence_note(path, f"entropy {entropy:.1f} nats", confidence, low)
    if args.picture:
        maps = shown_parse_maps(parser, final, image.shape[:2])[0]
        samples = None
        if args.samples:
            # drawn from the final posterior alone, from the upward beliefs its marginals computed
            drawn = final.distribution.sample(args.samples, run.picture_generator)
            lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
            samples = part_axes(drawn[:, 0].cpu().numpy(), lengths, t, s)
        scale = figure_scale(image.shape[0]) if args.scale is None else args.scale
        figure = parse_figure(
            image,
            maps,
            final.axes[0],
            samples,
            names=model.tree.names,
            confidence=confidence.parts[0],
            scale=scale,
            note=note,
        )
        save_rgb(figure, out / f"{stem}_parse.png")
    size = image.shape[:2]
    score = search.detection_score(float(final.distribution.score(final.argmax).detach()[0]), model, size, size)
    person = _Figure(
        joint_boxes(final.joints, margin=BOX_MARGIN, size=size)[0],
        score,
        search.reference_height,
        final.joints[0],
        final.axes[0],
        confidence,
        low,
        entropy,
    )
    uncertainty = _uncertainty(calibration, tempered=True)
    record = _record(model.tree, path, final, confidence, low, uncertainty, results, people=[(person, confidence, low)])
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def _people_and_write(run: _Run, path: str, image: np.ndarray, stem: str) -> None:
    """Find and parse every person of one photo, and write its JSON and (unless ``--no-picture``)
    its picture, every person drawn and numbered, named ``stem`` (all in the photo's pixels)."""
    search, out, args, generator, calibration, _ = run
    tree = search.parser.edge_model.tree
    height = args.person_height if _searches(args, image, search) else search.reference_height
    people = search.people(
        image,
        args.max_people,
        threshold=args.min_score,
        person_height=height,
        iterations=args.iterations,
        # the picture shows the first args.samples (drawn with or without it: the same JSON)
        num_samples=max(args.samples, calibration.num_samples),
        generator=generator,
        entropy=True,
    )
    # each person's confidences from its own parse's samples over scales (no tempered form)
    found = [(p, *_confidences(p.parse, tree, calibration, generator, tempered=False)) for p in people]
    if args.picture:
        _people_picture(args, out / f"{stem}_parse.png", image, search, people, found)
    uncertainty = _uncertainty(calibration, tempered=False)
    record = _record(tree, path, None, None, False, uncertainty, people=found)
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def _people_picture(
    args: argparse.Namespace, path: Path, image: np.ndarray, search: ScaleSearch, people: list, found: list
) -> None:
    """Write the picture of the people of one photo, every person drawn and numbered, ``found``
    their ``(person, confidence, low)``."""
    tree = search.parser.edge_model.tree
    # the picture at most maps_side pixels on its longest side, as a search's parse maps
    shown = min(1.0, search.maps_side / max(image.shape[:2]))
    small = cv2.resize(image, None, fx=shown, fy=shown, interpolation=cv2.INTER_AREA) if shown < 1 else image
    factor = np.array([small.shape[1] / image.shape[1], small.shape[0] / image.shape[0]])

    def placed(points: np.ndarray) -> np.ndarray:
        return (points + 0.5) * factor - 0.5

    samples = [placed(p.sample_axes[: args.samples]) for p in people if args.samples and p.sample_axes is not None]
    summary = "; ".join(
        f"{k + 1}: {p.person_height:.0f} px, score {p.score:.0f}, sticks right {100 * c.expected[0]:.0f}%"
        + (" (LOW)" if low else "")
        for k, (p, c, low) in enumerate(found)
    )
    scale = figure_scale(small.shape[0]) if args.scale is None else args.scale
    figure = parse_figure(
        small,
        _people_maps(people, len(tree.names), small.shape[:2], factor),
        np.array([placed(p.axes) for p in people]).reshape(-1, len(tree.names), 2, 2),
        np.concatenate(samples) if samples else None,
        names=tree.names,
        confidence=np.array([c.parts[0] for _, c, _ in found]) if people else None,
        scale=scale,
        note=f"{len(people)} {'person' if len(people) == 1 else 'people'}" + (f" ({summary})" if people else ""),
        boxes=np.array([placed(p.box.reshape(2, 2)).reshape(4) for p in people]).reshape(-1, 4),
    )
    save_rgb(figure, path)


def _people_maps(people: Sequence[PersonParse], parts: int, size: tuple[int, int], factor: np.ndarray) -> np.ndarray:
    """The parse maps ``(K, h, w)`` of a picture of ``size`` ``(h, w)`` (the photo resized by
    ``factor`` ``(x, y)``): each person's maps in its region, the most probable person at each
    pixel."""
    maps = np.zeros((parts, *size), np.float32)
    for person in people:
        x0, y0, x1, y1 = person.region
        left, top = round(x0 * factor[0]), round(y0 * factor[1])
        right, bottom = max(left + 1, round(x1 * factor[0])), max(top + 1, round(y1 * factor[1]))
        own = person.parse.parse_maps[0].numpy().transpose(1, 2, 0)
        own = cv2.resize(own, (right - left, bottom - top), interpolation=cv2.INTER_LINEAR).reshape(
            bottom - top, right - left, parts
        )
        window = maps[:, top:bottom, left:right]
        np.maximum(window, own.transpose(2, 0, 1)[:, : window.shape[1], : window.shape[2]], out=window)
    return maps
