"""How the pose is read off the posterior: the plain MAP against the MAP with symmetric limbs kept
apart (:class:`torchparse.Repulsion`), on the validation images of the people model, PARSE
81..100 and their mirror images (40) and LSP 901..1000 (100). Each image is parsed once; every
decoder then reads the same final distribution. Prints strict PCP, PCK@0.1 and double counting
(the share of images whose left and right knee, ankle, elbow or wrist lie within a fifth of their
true distance) and the decoder's milliseconds per image (one thread, medians). This is where the
repulsion's settings are chosen: on validation images only.

    python bench/decoding.py                                   # the shipped settings and the plain MAP
    python bench/decoding.py --weights 2 8 --reach 0.35 0.5 --exclusion 0.5 0.75
    python bench/decoding.py --mirror-test                     # responses averaged with the mirror image's

With ``--json FILE`` the table is also written as JSON.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import torchparse as tp
from torchparse.data import ImageRange, LSPDataset, MirroredDataset, ParseDataset
from torchparse.evaluation.metrics import (
    PARSE_STICKS,
    double_counting,
    limb_end_pairs,
    pck,
    strict_pcp,
    summarize_double_counting,
)
from torchparse.parsing.checkpoint import load_checkpoint

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def validation_sets(data: Path, limit: int | None) -> dict[str, tp.data.JointDataset]:
    parse = MirroredDataset(ImageRange(ParseDataset(data / "PARSE"), 80, 100))
    lsp = ImageRange(LSPDataset(data / "lsp-train"), 900, 1000)
    sets = {"PARSE": parse, "LSP": lsp}
    return {name: ImageRange(ds, 0, limit) if limit else ds for name, ds in sets.items()}


def parser_of(path: str) -> tp.IterativeParser:
    """The parser of a pipeline checkpoint, or an edge checkpoint's model as a parser of no re-parse."""
    model, saved = load_checkpoint(path)
    if isinstance(model, tp.RegionModel):
        return tp.IterativeParser.from_checkpoint(saved).eval()
    features = tp.EdgeFeatures(**saved.get("parser", {}).get("features", {}))
    return tp.IterativeParser(model, tp.RegionModel(model), 0, features).eval()


def parsed(parser: tp.IterativeParser, dataset, iterations: int) -> list[tuple]:
    """(final distribution, its model, ground truth joints, labelled) of every image."""
    out = []
    for i in range(len(dataset)):
        example = dataset[i]
        final = parser([example.image], iterations=iterations)[-1]
        model = parser.region_model if final.iteration else parser.edge_model
        out.append((final.distribution, model, example.joints, example.labelled))
    return out


def scores(poses: list[np.ndarray], items: list[tuple]) -> dict:
    joints = np.stack(poses)
    truth = np.stack([item[2] for item in items])
    labelled = np.stack([item[3] for item in items])
    correct, valid = strict_pcp(joints, truth, PARSE_STICKS, labelled)
    hit, known = pck(joints, truth, labelled)
    pairs = limb_end_pairs(tp.PartTree.human10())
    counted, scored = double_counting(joints, truth, pairs, labelled)
    return {
        "pcp": 100.0 * correct.sum() / valid.sum(),
        "pck": 100.0 * hit.sum() / known.sum(),
        "double_counting": summarize_double_counting(counted, scored, list(pairs)),
    }


def decode(items: list[tuple], repulsion: tp.Repulsion | None) -> tuple[list[np.ndarray], float]:
    joints, times = [], []
    for distribution, model, _, _ in items:
        start = time.perf_counter()
        with torch.inference_mode():
            pose = distribution.argmax if repulsion is None else tp.repelled_argmax(distribution, repulsion)
        times.append(time.perf_counter() - start)
        joints.append(model.decode(pose)[0])
    return joints, 1000 * statistics.median(times)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument(
        "--checkpoint", default=None, help="a train.py checkpoint instead (model.pt, or edge.pt: its edge parse alone)"
    )
    p.add_argument("--iterations", type=int, default=None, help="region re-parses (default: the parser's)")
    p.add_argument("--weights", type=float, nargs="+", default=[8.0], help="repulsion weights, nats")
    p.add_argument("--reach", type=float, nargs="+", default=[0.5], help="repulsion reach, part lengths")
    p.add_argument("--exclusion", type=float, nargs="+", default=[0.5], help="exclusion radius, part lengths")
    p.add_argument("--mirror-test", action="store_true", help="average the responses with the mirror image's")
    p.add_argument("--limit", type=int, default=None, help="first N images of each set (default: all)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    p.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    parser = tp.pretrained(args.pretrained) if args.checkpoint is None else parser_of(args.checkpoint)
    parser.mirror_test = args.mirror_test
    iterations = parser.iterations if args.iterations is None else args.iterations
    settings = [None, *itertools.product(args.weights, args.reach, args.exclusion)]
    rows = []
    for name, dataset in validation_sets(args.data, args.limit).items():
        items = parsed(parser, dataset, iterations)
        for setting in settings:
            repulsion = None
            if setting is not None:
                weight, reach, exclusion = setting
                repulsion = parser.edge_model.repulsion(weight=weight, reach=reach, exclusion=exclusion)
            joints, ms = decode(items, repulsion)
            row = {"set": name, "images": len(items), "decoder": "MAP" if setting is None else setting, "ms": ms}
            rows.append(row | scores(joints, items))
    print(f"{'set':<6} {'decoder (weight, reach, exclusion)':<36} {'PCP':>6} {'PCK':>6}   double counted % (", end="")
    mirror = ", mirror test" if args.mirror_test else ""
    print(", ".join(rows[0]["double_counting"]) + f")   ms/image (Iter {iterations}{mirror})")
    for row in rows:
        counted = " ".join(f"{v:5.1f}" for v in row["double_counting"].values())
        scored = f"{row['pcp']:6.1f} {row['pck']:6.1f}"
        print(f"{row['set']:<6} {row['decoder']!s:<36} {scored}   {counted}   {row['ms']:7.1f}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
