"""How well ``ScaleSearch`` finds people of unknown size: validation images of PARSE (81..100) and
LSP (901..1000) set into canvases 1, 2 and 3 times their size (the photo's edges replicated, the
image at a random place), each parsed over the pyramid; strict PCP of the MAP pose in the
canvas's pixels and the seconds per canvas. This is how ``ScaleSearch``'s defaults
(``scale_bias``, ``reparse_scales``) are chosen: on validation images only.

    python bench/scale_canvases.py                           # the defaults, every canvas
    python bench/scale_canvases.py --scale-bias -4 --reparse-scales 0 --limit 10

Prints a table (strict PCP %, one row per canvas and data set) and, with ``--json``, writes it.
"""

from __future__ import annotations

import argparse
import json
import logging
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=1, help="region re-parses (default: %(default)s)")
    p.add_argument("--canvases", type=int, nargs="+", default=[1, 2, 3], help="canvas sizes (default: 1 2 3)")
    p.add_argument("--scale-bias", type=float, default=None, help="ScaleSearch scale_bias (default: its own)")
    p.add_argument("--reparse-scales", type=int, default=None, help="ScaleSearch reparse_scales (default: its own)")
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
