"""``python -m torchparse parse``: parse image files with a pipeline model, and write for each a
Fig. 4-style picture (input, parse map, best pose, samples, a legend) and a JSON of its MAP joints
and part poses, with the model's own uncertainty: each part's confidence and the entropy.

By default every person of a photo is found and parsed in its own region at its own scale
(:meth:`~torchparse.ScaleSearch.people`); ``--max-people 1`` parses the photo's single best
figure (the whole photo's posterior). The JSON's ``people`` lists the persons found, best first;
with ``--max-people 1`` the record also keeps the single figure's fields at its top level
(``joints``, ``parts``, ``entropy``, ``log_partition``, the scales), which a photo of several
people has no one value of."""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from ..data.crowds import joint_boxes
from ..data.images import ImageFiles, image_paths
from ..evaluation.viz import figure_scale, parse_figure, save_rgb
from ..parsing.parser import IterativeParser, ParseResult, shown_parse_maps
from ..parsing.pose import angle_of, part_axes
from ..parsing.pretrained import PRETRAINED, pretrained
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

__all__ = ["parse_main"]

logger = logging.getLogger(__name__)

# The window of a part's confidence (see part_confidence): its anchor within this many pixels of
# the MAP pose's (rounded to grid cells), its orientation within this many degrees.
CONFIDENCE_PIXELS = 8.0
CONFIDENCE_DEGREES = 30.0
# Below this mean part confidence a parse is flagged. With the people model, PARSE 101..130 parse
# at 0.14-0.73 (median 0.45; 2 of 30 below it), Animal-Pose horses ho101..110 at 0.05-0.42
# (median 0.10; 8 of 10 below it).
LOW_CONFIDENCE = 0.2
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
    p.add_argument(
        "--max-people",
        type=int,
        help="at most this many people per photo, best first (default: every one whose detection score passes "
        "the threshold chosen on validation canvases); 1: the photo's single best figure",
    )
    p.add_argument(
        "--min-score",
        type=float,
        default=PEOPLE_THRESHOLD,
        help="the least detection score of a person (nats; the default was chosen on validation canvases; "
        "--max-people 1 takes the photo's best figure whatever its score)",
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


def _pose_record(tree, joints: np.ndarray, axes: np.ndarray, angles, confidence: np.ndarray) -> dict:
    """The ``joints`` (by keypoint name) and ``parts`` (axis, angle, confidence) of a JSON record."""
    return {
        "mean_confidence": float(confidence.mean()),
        "low_confidence": bool(confidence.mean() < LOW_CONFIDENCE),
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
            for part_name, a, angle, c in zip(tree.names, axes, angles, confidence, strict=True)
        ],
    }


def _confidence_note(path: str, note: str, confidence: np.ndarray) -> str:
    """``note`` with the mean part confidence, flagged (and a warning logged) when it is low."""
    mean = float(confidence.mean())
    note += f"; mean part confidence {100 * mean:.0f}%"
    if mean < LOW_CONFIDENCE:
        logger.warning("%s: low confidence (mean part confidence %.0f %%): the pose may be wrong", path, 100 * mean)
        note += " - LOW: the model may not fit this image"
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
    confidence: np.ndarray
    entropy: float


def _person_record(tree, person) -> dict:
    """One person of a record's ``people``: its box, detection score, height, entropy, each
    part's confidence by name, and its joints and parts (:func:`_pose_record`)."""
    axes, confidence = person.axes, np.asarray(person.confidence)
    return {
        "box": [float(v) for v in person.box],
        "score": float(person.score),
        "person_height": float(person.person_height),
        "entropy": None if person.entropy is None else float(person.entropy),
        "confidence": {part: float(c) for part, c in zip(tree.names, confidence, strict=True)},
        **_pose_record(tree, person.joints, axes, angle_of(axes[:, 1] - axes[:, 0]), confidence),
    }


def _record(
    tree,
    name: str,
    found: ParseResult | None,
    confidence: np.ndarray | None,
    results: list | None = None,
    people: Sequence = (),
) -> dict:
    """The JSON record of one image: ``people``, the persons found (each a
    :class:`~torchparse.PersonParse` or a :class:`_Figure`), best first; with the single-person
    parse ``found`` (the final iteration's, or a photo's :class:`~torchparse.ScaleParse`) also
    its MAP joints and parts, each part's ``confidence`` ``(K,)``, the entropy, and for a parse
    at the image's own scale its iterations ``results`` (each one's log Z) and each part's state,
    for a scale search the scales (all in the photo's pixels)."""
    listed = [_person_record(tree, person) for person in people]
    if found is None:
        return {
            "image": name,
            "people": listed,
            "convention": "pixels (x, y) of the photo, 0-based; box (x0, y0, x1, y1); angle in radians, 0 = "
            "pointing down the image, counter-clockwise",
            "uncertainty": "score: a person's detection score, the best figure's log-potential with its root there "
            "plus its scale's log weight per photo pixel (nats); entropy: of the person's P(L | region), in nats; a "
            f"part's confidence: its probability of lying within {CONFIDENCE_PIXELS:g} pixels of the resized "
            f"region and {CONFIDENCE_DEGREES:g} degrees of its MAP state",
        }
    searched = isinstance(found, ScaleParse)
    axes = found.axes[0]
    if searched:
        angles = angle_of(axes[:, 1] - axes[:, 0])
    else:
        pose = found.argmax[0].cpu().numpy()
        angles = pose[:, 0] * (2 * math.pi / found.model.num_orientations)
    pose_record = _pose_record(tree, found.joints[0], axes, angles, confidence)
    if not searched:
        for part, (t, y, x) in zip(pose_record["parts"], pose, strict=True):
            part["state"] = [int(t), int(y), int(x)]
        model = found.model
        cells, steps = _window(model)
        return {
            "image": name,
            "people": listed,
            "iterations": len(results) - 1,
            "log_partition": [float(r.log_partition[0]) for r in results],
            "entropy": float(found.entropy[0]),
            **pose_record,
            "convention": "pixels (x, y), 0-based; angle in radians, 0 = pointing down the image, counter-clockwise",
            "uncertainty": (
                "entropy: of the final P(L | I), in nats; a part's confidence: its marginal probability of lying "
                f"within {cells} grid cells ({cells * model.stride} pixels) in x and y and {steps} orientation "
                f"steps ({steps * 360 / model.num_orientations:g} degrees) of its MAP state"
            ),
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
        "a part's confidence: its posterior probability of lying at the MAP scale and within "
        f"{CONFIDENCE_PIXELS:g} pixels of the resized image and {CONFIDENCE_DEGREES:g} degrees of its MAP state",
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
    if args.max_people is not None and args.max_people < 1:
        raise UsageError(f"--max-people must be >= 1, got {args.max_people}")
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
            if args.max_people != 1:
                _people_and_write(search, path, image, out, args, generator)
            elif _searches(args, image, search):
                _search_and_write(search, path, image, out, args, generator)
            else:
                _parse_and_write(search, path, image, out, args, generator)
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


def _search_and_write(search: ScaleSearch, path: str, image: np.ndarray, out: Path, args, generator) -> None:
    """Parse one photo over scales and write its picture and JSON (all in the photo's pixels)."""
    tree = search.parser.edge_model.tree  # the region model's too
    found = search(image, args.person_height, args.iterations, args.samples, generator, entropy=True)
    confidence = found.confidence[0].numpy()
    maps = found.parse_maps[0]
    # the picture at the parse maps' resolution (a large photo at a readable size)
    shown = maps.shape[-2] / image.shape[0]
    small = cv2.resize(image, maps.shape[:0:-1], interpolation=cv2.INTER_AREA) if shown < 1 else image
    samples = None if found.sample_axes is None else (found.sample_axes[:, 0] + 0.5) * shown - 0.5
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
    )
    scale = figure_scale(small.shape[0]) if args.scale is None else args.scale
    figure = parse_figure(
        small,
        maps,
        (found.axes[0] + 0.5) * shown - 0.5,
        samples,
        names=tree.names,
        confidence=confidence,
        scale=scale,
        note=note,
    )
    stem = Path(path).stem
    save_rgb(figure, out / f"{stem}_parse.png")
    size = image.shape[:2]
    figure = _Figure(
        joint_boxes(found.joints, margin=BOX_MARGIN, size=size)[0],
        ScaleSearch.figure_score(found, size),
        float(found.person_heights[map_scale]),
        found.joints[0],
        found.axes[0],
        confidence,
        float(found.entropy[0]),
    )
    record = _record(tree, Path(path).name, found, confidence, people=[figure])
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def _as_read(item: tuple) -> tuple:
    return item  # (DataLoader would turn the NumPy image into a tensor)


def _parse_and_write(search: ScaleSearch, path: str, image: np.ndarray, out: Path, args, generator) -> None:
    """Parse one ``(H, W, 3)`` RGB image at its own scale with ``search``'s parser and write its
    picture and JSON into ``out``."""
    parser = search.parser
    results = parser([image], args.iterations)
    final = results[-1]
    model = final.model
    samples = None
    if args.samples:
        # drawn from the final posterior alone, from the upward beliefs its marginals computed
        drawn = final.distribution.sample(args.samples, generator)
        lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
        samples = part_axes(drawn[:, 0].cpu().numpy(), lengths, t, s)
    confidence = final.confidence_within(*_window(model))[0].cpu().numpy()
    entropy = float(final.entropy[0])
    stem = Path(path).stem
    scale = figure_scale(image.shape[0]) if args.scale is None else args.scale
    note = _confidence_note(path, f"entropy {entropy:.1f} nats", confidence)
    figure = parse_figure(
        image,
        shown_parse_maps(parser, final, image.shape[:2])[0],
        final.axes[0],
        samples,
        names=model.tree.names,
        confidence=confidence,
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
        entropy,
    )
    record = _record(model.tree, Path(path).name, final, confidence, results, people=[person])
    (out / f"{stem}.json").write_text(json.dumps(record, indent=1))


def _people_and_write(search: ScaleSearch, path: str, image: np.ndarray, out: Path, args, generator) -> None:
    """Find and parse every person of one photo, and write its picture (every person drawn and
    numbered) and JSON (all in the photo's pixels)."""
    tree = search.parser.edge_model.tree
    height = args.person_height if _searches(args, image, search) else search.reference_height
    people = search.people(
        image,
        args.max_people,
        threshold=args.min_score,
        person_height=height,
        iterations=args.iterations,
        num_samples=args.samples,
        generator=generator,
        entropy=True,
    )
    # the picture at most maps_side pixels on its longest side, as a search's parse maps
    shown = min(1.0, search.maps_side / max(image.shape[:2]))
    small = cv2.resize(image, None, fx=shown, fy=shown, interpolation=cv2.INTER_AREA) if shown < 1 else image
    factor = np.array([small.shape[1] / image.shape[1], small.shape[0] / image.shape[0]])

    def placed(points: np.ndarray) -> np.ndarray:
        return (points + 0.5) * factor - 0.5

    samples = [placed(p.sample_axes) for p in people if p.sample_axes is not None]
    summary = "; ".join(
        f"{k + 1}: {p.person_height:.0f} px, score {p.score:.0f}, confidence {100 * p.confidence.mean():.0f}%"
        for k, p in enumerate(people)
    )
    scale = figure_scale(small.shape[0]) if args.scale is None else args.scale
    figure = parse_figure(
        small,
        _people_maps(people, len(tree.names), small.shape[:2], factor),
        np.array([placed(p.axes) for p in people]).reshape(-1, len(tree.names), 2, 2),
        np.concatenate(samples) if samples else None,
        names=tree.names,
        confidence=np.array([p.confidence for p in people]) if people else None,
        scale=scale,
        note=f"{len(people)} {'person' if len(people) == 1 else 'people'}" + (f" ({summary})" if people else ""),
        boxes=np.array([placed(p.box.reshape(2, 2)).reshape(4) for p in people]).reshape(-1, 4),
    )
    stem = Path(path).stem
    save_rgb(figure, out / f"{stem}_parse.png")
    (out / f"{stem}.json").write_text(json.dumps(_record(tree, Path(path).name, None, None, people=people), indent=1))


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
