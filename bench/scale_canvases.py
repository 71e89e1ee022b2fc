"""How well ``ScaleSearch`` finds people of unknown size: validation images of PARSE (81..100) and
LSP (901..1000) set into canvases 1, 2 and 3 times their size (the photo's edges replicated, the
image at a random place), each parsed over the pyramid; strict PCP of the MAP pose in the
canvas's pixels and the seconds per canvas. This is how ``ScaleSearch``'s defaults
(``scale_bias``, ``reparse_scales``) are chosen: on validation images only.

    python bench/scale_canvases.py                           # the defaults, every canvas
    python bench/scale_canvases.py --scale-bias -4 --reparse-scales 0 --limit 10
    python bench/scale_canvases.py --iterations 0 --sweep -10 -8 -6 -4 -2 0

Prints a table (strict PCP %, one row per canvas and data set) and, with ``--json``, writes it.

``--sweep BETA ...`` (Iter 0) runs the cascade's first pass (the edge model's log Z without the
test-time mirror) once per canvas at every height of a pyramid of twice the default resolution,
scores every ``scale_bias`` of the list for each way of choosing the scale from it (``RULES``: the
best of the pyramid, the pyramid refined half a step either side of its best as
``ScaleSearch(refine=True)``, the best of the finer pyramid) and parses each height picked whole,
beside the search given the true height.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

import torchparse as tp
from torchparse.data import LSPDataset, ParseDataset
from torchparse.evaluation.metrics import strict_pcp

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def canvas(image: np.ndarray, joints: np.ndarray, times: int, rng: np.random.Generator):
    """``image`` inside a canvas ``times`` its height and width, edges replicated, at a random
    place; its joints moved with it."""
    height, width = image.shape[:2]
    top = int(rng.integers(0, (times - 1) * height + 1))
    left = int(rng.integers(0, (times - 1) * width + 1))
    bottom, right = (times - 1) * height - top, (times - 1) * width - left
    placed = cv2.copyMakeBorder(image, top, bottom, left, right, cv2.BORDER_REPLICATE)
    return placed, joints + np.array([left, top], dtype=np.float64)


def examples(data: Path, limit: int | None):
    parse = ParseDataset(data / "PARSE", split="train")
    lsp = LSPDataset(data / "lsp-train", split="train")
    picks = [("PARSE", parse, range(80, 100)), ("LSP", lsp, range(900, 1000))]
    for name, data, indices in picks:
        for i in list(indices)[:limit]:
            yield name, i, data[i]


def first_pass_scores(search: tp.ScaleSearch, image: np.ndarray, heights: list[float]) -> dict:
    """The cascade's first pass at each of ``heights``: ``{height: (log Z_s + log w_s without the
    scale bias, log f_s)}``, the edge model's plain log Z (the photo's own responses, as
    ``mirror_first_pass=False``) with the location normalisation, and the resize factor's log."""
    edge = search.parser.edge_model
    scores = {}
    for height in heights:
        resized, features, _, sizes = search._inputs(image, height)
        support = edge.with_support(edge.responses(features), sizes, tuple(features.shape[-2:]))
        log_partition = float(edge.crf.distribution(support).log_partition[0])
        log_weight = search._log_weight(1, edge, image.shape[:2], sizes[0])
        scores[height] = (log_partition + log_weight, math.log(resized.shape[0] / image.shape[0]))
    return scores


def chosen_heights(pyramid: list[float], fine: list[float], scores: dict, beta: float, step: float) -> dict[str, float]:
    """The height each rule of :data:`RULES` picks under ``scale_bias`` ``beta`` (``step``: the
    pyramid's spacing in octaves)."""

    def value(h: float) -> float:
        return scores[h][0] + beta * scores[h][1]

    best = max(pyramid, key=value)
    near = [h for h in fine if abs(math.log2(h / best)) <= step / 2 + 1e-9] if len(pyramid) > 1 else [best]
    return {"pyramid": best, "refined": max(near, key=value), "twice the resolution": max(fine, key=value)}


# how the scale is chosen, each by the cascade's first pass (log Z without the test-time mirror):
# the best scale of the pyramid; the best of it and the scales half a step either side of it
# (ScaleSearch(refine=True)); the best of a pyramid of twice the resolution
RULES = ("pyramid", "refined", "twice the resolution")


def sweep(args: argparse.Namespace) -> int:
    """Score every ``scale_bias`` of ``args.sweep`` and every rule of :data:`RULES` from one first
    pass of each canvas at every height of a pyramid of twice the resolution, each picked height
    then parsed whole (Iter 0, as the search parses the scale it keeps)."""
    parser = tp.pretrained(args.pretrained)
    search = tp.ScaleSearch(parser, scale_bias=0.0)
    fine_search = tp.ScaleSearch(parser, scales_per_octave=2 * search.scales_per_octave)
    correct: dict[tuple[str, int, str], list] = {}
    for name, index, example in examples(args.data, args.limit):
        rng = np.random.default_rng(index)
        for times in args.canvases:
            image, joints = canvas(example.image, example.joints, times, rng)
            pyramid = search.person_heights(image.shape[:2])
            fine = sorted({*pyramid, *fine_search.person_heights(image.shape[:2])}, reverse=True)
            scores = first_pass_scores(search, image, fine)
            picks = {
                f"{rule}, {beta:g}": height
                for beta in args.sweep
                for rule, height in chosen_heights(pyramid, fine, scores, beta, 1 / search.scales_per_octave).items()
            }
            picks["true height"] = float(np.ptp(joints[:, 1])) / 0.9  # labelled joints span about 0.9 of the figure
            poses = {h: search(image, person_height=h, iterations=0).joints[0] for h in set(picks.values())}
            for key, height in picks.items():
                right, valid = strict_pcp(poses[height][None], joints[None], labelled=example.labelled[None])
                correct.setdefault((name, times, key), []).append((int(right.sum()), int(valid.sum())))
        print(f"{name} {index + 1}", file=sys.stderr, flush=True)

    def pcp(counts: list) -> float:
        return 100.0 * sum(r for r, _ in counts) / max(1, sum(n for _, n in counts))

    keys = [*(f"{rule}, {beta:g}" for rule in RULES for beta in args.sweep), "true height"]
    names = [*sorted({name for name, _, _ in correct}), "both"]
    header = "".join(f"{f'{n} {t}x':>10}" for n in names for t in args.canvases)
    print(f"rule, scale_bias; {args.pretrained}, Iter 0: strict PCP % of each canvas size\n{'':<32}{header}{'mean':>8}")
    table = {}
    for key in keys:
        row = {}
        for n in names:
            for t in args.canvases:
                counts = [
                    c for (nm, tt, k), v in correct.items() if k == key and tt == t and n in (nm, "both") for c in v
                ]
                row[f"{n} {t}x"] = pcp(counts)
        row["mean"] = statistics.mean(row[f"both {t}x"] for t in args.canvases)
        table[key] = row
        print(f"{key:<32}" + "".join(f"{value:>10.1f}" for value in list(row.values())[:-1]) + f"{row['mean']:>8.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"model": args.pretrained, "iterations": 0, "pcp": table}, indent=1))
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=1, help="region re-parses (default: %(default)s)")
    p.add_argument("--canvases", type=int, nargs="+", default=[1, 2, 3], help="canvas sizes (default: 1 2 3)")
    p.add_argument("--scale-bias", type=float, default=None, help="ScaleSearch scale_bias (default: its own)")
    p.add_argument("--reparse-scales", type=int, default=None, help="ScaleSearch reparse_scales (default: its own)")
    p.add_argument("--sweep", type=float, nargs="+", default=None, metavar="BETA", help="scale_bias values to score")
    p.add_argument("--limit", type=int, default=None, help="images per data set (default: all)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--json", default=None, help="write the table here (default: none)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    args = p.parse_args()
    if not (args.data / "PARSE").is_dir():
        print(f"no data at {args.data}: pass --data", file=sys.stderr)
        return 1
    logging.basicConfig(level=logging.WARNING)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    options = {}
    if args.scale_bias is not None:
        options["scale_bias"] = args.scale_bias
    if args.reparse_scales is not None:
        options["reparse_scales"] = args.reparse_scales or None
    if args.sweep is not None:
        return sweep(args)
    search = tp.ScaleSearch(tp.pretrained(args.pretrained), **options)
    correct: dict[tuple[str, int], list] = {}
    seconds = []
    for name, index, example in examples(args.data, args.limit):
        rng = np.random.default_rng(index)
        for times in args.canvases:
            image, joints = canvas(example.image, example.joints, times, rng)
            start = time.perf_counter()
            found = search(image, iterations=args.iterations)
            seconds.append(time.perf_counter() - start)
            right, valid = strict_pcp(found.joints, joints[None], labelled=example.labelled[None])
            correct.setdefault((name, times), []).append((int(right.sum()), int(valid.sum())))

    def pcp(counts: list) -> float:
        return 100.0 * sum(r for r, _ in counts) / max(1, sum(n for _, n in counts))

    rows = {f"{name} {times}x": pcp(v) for (name, times), v in correct.items()}
    pooled = {
        f"both {t}x": pcp([c for (_, times), v in correct.items() if times == t for c in v]) for t in args.canvases
    }
    rows.update(pooled)
    print(
        f"ScaleSearch(scale_bias={search.scale_bias}, reparse_scales={search.reparse_scales}), "
        f"{args.pretrained}, {args.iterations} re-parse(s): strict PCP %"
    )
    for key, value in rows.items():
        print(f"{key:<12}{value:>8.1f}")
    mean = statistics.mean(pooled.values())
    print(f"{'mean (both)':<12}{mean:>8.1f}\nseconds per canvas: median {statistics.median(seconds):.2f}")
    if args.json:
        summary = {
            "scale_bias": search.scale_bias,
            "reparse_scales": search.reparse_scales,
            "pcp": rows,
            "mean": mean,
            "median_seconds": statistics.median(seconds),
        }
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
