"""How well every person of a photo is found: validation canvases of 1, 2, 3 and 4 people made
from the validation images of PARSE (81..100) and LSP (901..1000) (``CrowdCanvases``: each
person resized by 1/3 .. 3 and placed at random on a 600 x 800 canvas), and the detection
recall, precision and average precision and the strict PCP of each person there
(``score_crowds``), per number of people per canvas.

The predictions scored are one of:

- ``--predictor scale-search`` (default): today's single-person ``ScaleSearch`` of a shipped
  model, one detection per canvas: the MAP person, its box from its joints (the canvases' box
  rule), its score log P(MAP pose and scale | canvas). A stand-in for a detector of several people:
  its recall is at most 1 / n on canvases of n people.
- ``--predictor people``: the multi-person search ``ScaleSearch.people`` of a shipped model
  (``--threshold``, ``--overlap``, ``--containment``, ``--max-people``, ``--region-margin``; each
  setting defaults to the library's): every person found, its box and joints from its own
  re-parse, its detection score. ``--threshold`` is also the least score that the recall,
  precision and PCP count (average precision runs over every score kept); ``--sweep`` gives the
  table at other least scores from the same run.
- ``--predictor truth``: the true people themselves (every figure 100: a check of the pipeline).
- ``--predictions FILE``: a JSON file ``{canvas name: {"people": [{"box": [x0, y0, x1, y1],
  "score": s, "joints": [[x, y], ...] or {joint name: [x, y]}}, ...]}}`` (canvases missing from
  it have no detections), e.g. from a detector run on the canvases that ``--write-canvases``
  writes.

    python bench/crowds.py --limit 3                       # 3 canvases per data set and count
    python bench/crowds.py --predictor people --limit 3 --sweep 60,65,70
    python bench/crowds.py --write-canvases /tmp/crowds --predictor truth
    python bench/crowds.py --predictions found.json --json table.json
    python bench/crowds.py --predictor people --test --limit 10   # PARSE test canvases: once, at the end

Every canvas (20 + 10 + 7 + 5 of PARSE, 100 + 50 + 34 + 25 of LSP: each validation image once per
count) takes 5 to 7 s with ``scale-search`` on one thread of a shared two-core machine (a full run
about half an hour); ``--limit 10`` (72 canvases) keeps a run under ten minutes.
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
from decoding import parser_of

import torchparse as tp
from torchparse.data import PARSE_JOINTS, CrowdCanvases, ImageRange, LSPDataset, ParseDataset, joint_boxes
from torchparse.evaluation.metrics import Detections, score_crowds

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
COUNTS = (1, 2, 3, 4)
SIZE = (600, 800)
BOX_MARGIN = 0.1  # the people's boxes: their joints' box widened by a tenth of its longer side
COLUMNS = ("images", "people", "detections", "recall", "precision", "ap", "pcp", "pcp_found")


def validation_canvases(
    data: Path, limit: int | None = None, size=SIZE, seed: int = 0, test: bool = False
) -> list[tuple[str, int, list]]:
    """``(set, n, [(name, crowd), ...])`` for PARSE and LSP and n = 1..4: ``ceil(images / n)``
    canvases of n people each (every validation image once per n), at most ``limit``; with
    ``test``, of the PARSE test images (101..305) alone, made the same way."""
    if test:
        sources = {"PARSE-test": ParseDataset(data / "PARSE", split="test")}
    else:
        sources = {
            "PARSE": ImageRange(ParseDataset(data / "PARSE", split="train"), 80, 100),
            "LSP": ImageRange(LSPDataset(data / "lsp-train", split="train"), 900, 1000),
        }
    out = []
    for s, (name, source) in enumerate(sources.items()):
        for n in COUNTS:
            count = math.ceil(len(source) / n)
            canvases = CrowdCanvases(
                source, count, people=(n,), size=size, box_margin=BOX_MARGIN, seed=seed + 10 * s + n
            )
            shown = range(count if limit is None else min(count, limit))
            out.append((name, n, [(f"{name}-{n}-{i:03d}.png", canvases[i]) for i in shown]))
    return out


def truth_detections(crowd) -> Detections:
    return Detections(crowd.boxes, np.ones(crowd.num_people), crowd.joints)


def scale_search_detections(search, crowd, box_margin: float) -> Detections:
    """The MAP person of ``ScaleSearch`` as the canvas's one detection."""
    found = search(crowd.image)
    joints = np.asarray(found.joints, dtype=np.float64)
    score = float(found.distribution.max_score[0] - found.log_partition[0])
    return Detections(joint_boxes(joints, margin=box_margin, size=crowd.image.shape[:2]), np.array([score]), joints)


def people_detections(search, crowd, settings: dict) -> Detections:
    """Every person ``ScaleSearch.people`` finds on the canvas."""
    found = search.people(crowd.image, **settings)
    joints = np.array([p.joints for p in found]).reshape(-1, len(PARSE_JOINTS), 2)
    boxes = np.array([p.box for p in found]).reshape(-1, 4)
    return Detections(boxes, np.array([p.score for p in found]), joints)


def read_predictions(path: Path) -> dict[str, Detections]:
    """The detections of a predictions file (see the module), by canvas name."""
    out = {}
    for name, entry in json.loads(Path(path).read_text()).items():
        people = entry["people"]
        joints = np.full((len(people), len(PARSE_JOINTS), 2), np.nan)
        for k, person in enumerate(people):
            given = person.get("joints")
            if isinstance(given, dict):
                for joint, xy in given.items():
                    joints[k, PARSE_JOINTS.index(joint)] = xy
            elif given is not None:
                joints[k] = np.asarray(given, dtype=np.float64)
        boxes = np.array([p["box"] for p in people], dtype=np.float64).reshape(-1, 4)
        scores = np.array([p["score"] for p in people], dtype=np.float64)
        out[name] = Detections(boxes, scores, joints)
    return out


def predictions_json(found: dict[str, Detections]) -> dict:
    def person(box, score, joints) -> dict:
        return {"box": [float(v) for v in box], "score": float(score), "joints": np.asarray(joints).tolist()}

    return {
        name: {"people": [person(*p) for p in zip(d.boxes, d.scores, d.joints, strict=True)]}
        for name, d in found.items()
    }


def table(
    sets: list[tuple[str, int, list]], found: dict[str, Detections], threshold: float = -math.inf
) -> dict[str, dict[str, float]]:
    """``{"<set> <n>" | "<set> all": figures}`` for each set and for both pooled, recall,
    precision and PCP of the detections scoring at least ``threshold``."""
    empty = Detections(np.zeros((0, 4)), np.zeros(0), np.zeros((0, len(PARSE_JOINTS), 2)))
    rows = {}
    for label in [*dict.fromkeys(name for name, _, _ in sets), "both"]:
        crowds = [(n, c) for s, _, canvases in sets if label in (s, "both") for n, c in canvases]
        scores = score_crowds(
            [c for _, c in crowds], [found.get(n, empty) for n, _ in crowds], score_threshold=threshold
        )
        rows.update({f"{label} {group}": figures for group, figures in scores.items()})
    return rows


def print_table(rows: dict[str, dict[str, float]], title: str) -> None:
    print(title)
    print(f"{'':<12}" + "".join(f"{c:>11}" for c in COLUMNS))
    for key, figures in rows.items():
        cells = (f"{figures[c]:>11.0f}" if c in COLUMNS[:3] else f"{figures[c]:>11.1f}" for c in COLUMNS)
        print(f"{key:<12}" + "".join(cells))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--predictor", choices=("scale-search", "people", "truth"), default="scale-search")
    p.add_argument("--threshold", type=float, default=None, help="people: the least detection score")
    p.add_argument("--overlap", type=float, default=None, help="people: the suppression's IoU limit")
    p.add_argument("--containment", type=float, default=None, help="people: the suppression's containment limit")
    p.add_argument("--max-people", type=int, default=None, help="people: at most this many per canvas")
    p.add_argument("--region-margin", type=float, default=None, help="people: the widening of each person's region")
    p.add_argument("--predictions", type=Path, default=None, help="score this predictions file instead")
    p.add_argument("--pretrained", default="people", help="shipped model of scale-search (default: %(default)s)")
    p.add_argument("--checkpoint", default=None, help="a train.py checkpoint instead of --pretrained")
    p.add_argument(
        "--mirror-first-pass",
        choices=("on", "off"),
        default=None,
        help="people: the detection pass reads the mirror-averaged responses (default: ScaleSearch's own)",
    )
    p.add_argument("--limit", type=int, default=None, help="canvases per data set and count (default: all)")
    p.add_argument(
        "--test", action="store_true", help="canvases of the PARSE test images instead (report once, at the end)"
    )
    p.add_argument("--seed", type=int, default=0, help="canvases' seed (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default: %(default)s)")
    p.add_argument("--write-canvases", type=Path, default=None, help="write the canvases' images here")
    p.add_argument("--write-predictions", type=Path, default=None, help="write the predictions scored here")
    p.add_argument(
        "--sweep", type=str, default=None, help="also the table at each of these comma-separated least scores"
    )
    p.add_argument("--json", type=Path, default=None, help="write the table here (default: none)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    args = p.parse_args(argv)
    if not (args.data / "PARSE").is_dir() or not (args.data / "lsp-train").is_dir():
        print(f"no PARSE and lsp-train data at {args.data}: pass --data", file=sys.stderr)
        return 1
    if args.limit is not None and args.limit < 1:
        print(f"--limit must be >= 1, got {args.limit}", file=sys.stderr)
        return 1
    logging.basicConfig(level=logging.WARNING)
    sets = validation_canvases(args.data, args.limit, seed=args.seed, test=args.test)
    if args.write_canvases:
        args.write_canvases.mkdir(parents=True, exist_ok=True)
        for _, _, canvases in sets:
            for name, crowd in canvases:
                cv2.imwrite(str(args.write_canvases / name), crowd.image[..., ::-1])
    seconds = []
    if args.predictions:
        found = read_predictions(args.predictions)
        title = f"predictions of {args.predictions}"
    elif args.predictor == "truth":
        found = {name: truth_detections(c) for _, _, canvases in sets for name, c in canvases}
        title = "the true people (a check: every figure 100)"
    else:
        # process-wide settings: only where the model runs (the scoring alone leaves torch as it is)
        torch.set_num_threads(args.threads)
        torch.set_flush_denormal(True)
        options = {} if args.mirror_first_pass is None else {"mirror_first_pass": args.mirror_first_pass == "on"}
        parser = tp.pretrained(args.pretrained) if args.checkpoint is None else parser_of(args.checkpoint)
        search = tp.ScaleSearch(parser, **options)
        settings = {
            key: value
            for key in ("threshold", "overlap", "containment", "max_people", "region_margin")
            if (value := getattr(args, key)) is not None
        }
        found = {}
        # the sets and counts interleaved, so that a run stopped early has seen every one
        order = sorted((i, k) for k, (*_, canvases) in enumerate(sets) for i in range(len(canvases)))
        for i, k in order:
            name, crowd = sets[k][2][i]
            start = time.perf_counter()
            if args.predictor == "people":
                found[name] = people_detections(search, crowd, settings)
            else:
                found[name] = scale_search_detections(search, crowd, BOX_MARGIN)
            seconds.append(time.perf_counter() - start)
            logging.getLogger("crowds").info("%s: %.1f s", name, seconds[-1])
        what = (
            f"ScaleSearch({args.checkpoint or args.pretrained}, mirror_first_pass={search.mirror_first_pass})"
            f".people({settings})"
            if args.predictor == "people"
            else f"ScaleSearch({args.pretrained}), one detection per canvas (its MAP person)"
        )
        title = f"{what}: median {statistics.median(seconds):.2f} s per canvas"
    rows = table(sets, found, -math.inf if args.threshold is None else args.threshold)
    print_table(rows, title + "; recall, precision, AP and strict PCP in %")
    for least in [] if args.sweep is None else [float(v) for v in args.sweep.split(",")]:
        pooled = {k: v for k, v in table(sets, found, least).items() if k.startswith("both")}
        print_table(pooled, f"least score {least:g}")
    if args.write_predictions:
        args.write_predictions.write_text(json.dumps(predictions_json(found)))
    if args.json:
        summary = {"title": title, "limit": args.limit, "seed": args.seed, "rows": rows}
        if seconds:
            summary["median_seconds"] = statistics.median(seconds)
        args.json.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
