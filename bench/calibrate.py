"""Fit and check the calibration of a model's confidences on its validation images, PARSE 81..100
and their mirror images (40) and LSP 901..1000 (100), as bench/decoding.py reads them.

Each image is parsed once; at each temperature of ``--temperatures``, ``--samples`` exact samples
of its final posterior tempered (:meth:`torchparse.PoseDistribution.tempered`) give each stick's
raw probability of being right by strict PCP and the person's of at least 80 % of the sticks
(:func:`torchparse.evaluation.calibration.pcp_confidence`); the true joints say which sticks are.
These records (small: 11 numbers an image and temperature) are written to ``--records`` so that
the maps can be refitted without parsing again (``--refit``).

Reported: 2-fold cross-fitting, the folds PARSE 81..90 (and mirrors) with LSP 901..950 against
PARSE 91..100 (and mirrors) with LSP 951..1000: each fold is scored by maps and a flag threshold
fitted on the other, so every figure printed is on images the maps did not see. The temperature
is the one of least cross-fitted Brier score (sticks and person together); then the maps are
fitted at it on all 140 images and written beside the weights (``--out``; for a shipped model
``torchparse/weights/NAME.calibration.json``, which the parse command applies).

    python bench/calibrate.py                                     # the shipped people model
    python bench/calibrate.py --checkpoint runs/people/model.pt   # writes runs/people/model.calibration.json
    python bench/calibrate.py --refit                             # refit from the records alone
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch

import torchparse as tp
from torchparse.evaluation.calibration import (
    Calibration,
    PCPConfidence,
    PlattMap,
    calibration_path,
    expected_calibration_error,
    file_digest,
    posterior_pcp_confidence,
    sticks_of,
)
from torchparse.evaluation.metrics import strict_pcp
from torchparse.evaluation.viz import reliability_diagram, save_rgb
from torchparse.parsing.pretrained import pretrained_path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decoding import DATA, parser_of, validation_sets

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results"


def fold_of(set_name: str, index: int) -> int:
    """0 or 1: PARSE 81..90 and their mirrors and LSP 901..950 are fold 0, the rest fold 1."""
    if set_name == "PARSE":
        return int(index % 20 >= 10)  # 20 originals, then their 20 mirrors in the same order
    return int(index >= 50)


def collect(
    parser: tp.IterativeParser, data: Path, samples: int, temperatures: list[float], seed: int, limit: int | None
) -> list[dict]:
    """One record per validation image: the raw confidences at each temperature and which sticks
    are right."""
    sticks = sticks_of(parser.edge_model.tree)
    generator = torch.Generator().manual_seed(seed)
    records = []
    for set_name, dataset in validation_sets(data, limit).items():
        start = time.perf_counter()
        for i in range(len(dataset)):
            example = dataset[i]
            final = parser([example.image])[-1]
            raw = {f"{t:g}": posterior_pcp_confidence(final, samples, generator, temperature=t) for t in temperatures}
            correct, valid = strict_pcp(final.joints, example.joints[None], sticks, example.labelled[None])
            records.append(
                {
                    "set": set_name,
                    "name": example.name,
                    "fold": fold_of(set_name, i),
                    "raw": {
                        t: {"parts": [round(float(c), 4) for c in r.parts[0]], "person": round(float(r.person[0]), 4)}
                        for t, r in raw.items()
                    },
                    "correct": correct[0].astype(int).tolist(),
                    "valid": valid[0].astype(int).tolist(),
                }
            )
        print(f"{set_name}: {len(dataset)} images in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return records


def arrays(records: list[dict], temperature: str) -> dict[str, np.ndarray]:
    def field(key):
        return np.array([r[key] for r in records])

    def raw(key):
        return np.array([r["raw"][temperature][key] for r in records])

    correct, valid = field("correct").astype(bool), field("valid").astype(bool)
    share = correct.sum(1) / np.maximum(valid.sum(1), 1)
    return {
        "parts": raw("parts").astype(np.float64),
        "person": raw("person").astype(np.float64),
        "correct": correct,
        "valid": valid,
        # the person's outcome: at least 80 % of the labelled sticks right
        "person_correct": share >= 0.8 - 1e-9,
        "bad": share < 0.5,  # fewer than half the labelled sticks right: what the flag should catch
        "set": field("set"),
        "fold": field("fold"),
    }


def choose_threshold(expected: np.ndarray, bad: np.ndarray, precision: float) -> float:
    """The flag's threshold on the expected share of correct sticks: the highest (most recall)
    at which the flagged images of these have fewer than half their sticks right at least
    ``precision`` of the time (0: none reaches it)."""
    best = 0.0
    for t in np.unique(np.round(expected, 3)):
        flagged = expected < t + 1e-9
        if flagged.sum() >= 3 and (flagged & bad).sum() / flagged.sum() >= precision:
            best = max(best, float(t) + 1e-3)
    return round(best, 3)


def fit(
    a: dict[str, np.ndarray],
    keep: np.ndarray,
    names: list[str],
    prior: float,
    person_prior: float,
    temperature: float,
    flag_precision: float,
) -> Calibration:
    parts = {
        name: PlattMap.fit(a["parts"][keep, s], a["correct"][keep, s], a["valid"][keep, s], prior)
        for s, name in enumerate(names)
    }
    person = PlattMap.fit(a["person"][keep], a["person_correct"][keep], prior=person_prior)
    calibration = Calibration(parts, person)
    calibrated = calibration(PCPConfidence(a["parts"][keep], a["person"][keep]), names)
    threshold = choose_threshold(calibrated.expected, a["bad"][keep], flag_precision)
    return Calibration(parts, person, threshold, temperature)


def cross_fitted(
    a: dict, names: list[str], prior: float, person_prior: float, temperature: float, flag_precision: float
):
    """Each fold's calibrated confidences and flag threshold from the maps fitted on the other."""
    parts, person = np.zeros_like(a["parts"]), np.zeros_like(a["person"])
    thresholds = np.zeros(len(person))
    for fold in (0, 1):
        held = a["fold"] == fold
        cal = fit(a, ~held, names, prior, person_prior, temperature, flag_precision)
        out = cal(PCPConfidence(a["parts"][held], a["person"][held]), names)
        parts[held], person[held], thresholds[held] = out.parts, out.person, cal.flag_threshold
    return PCPConfidence(parts, person), thresholds


def brier(conf: PCPConfidence, a: dict) -> float:
    """The Brier score of the sticks (mean over the labelled ones) plus the person's."""
    sticks = ((conf.parts - a["correct"]) ** 2)[a["valid"]].mean()
    return float(sticks + ((conf.person - a["person_correct"]) ** 2).mean())


def noise_floor(conf: PCPConfidence, valid: np.ndarray, draws: int = 200) -> tuple[float, float]:
    """The mean ECE of sticks and person that a perfectly calibrated predictor with these
    confidences would show on this many items (outcomes drawn from the confidences themselves):
    below it, an ECE measures the sample, not the calibration."""
    rng = np.random.default_rng(0)
    parts = [
        expected_calibration_error(conf.parts, rng.uniform(size=conf.parts.shape) < conf.parts, valid)
        for _ in range(draws)
    ]
    person = [
        expected_calibration_error(conf.person, rng.uniform(size=conf.person.shape) < conf.person) for _ in range(draws)
    ]
    return float(np.mean(parts)), float(np.mean(person))


def figures(conf: PCPConfidence, a: dict, keep: np.ndarray, threshold: float) -> dict:
    valid, correct = a["valid"][keep], a["correct"][keep]
    floor = noise_floor(conf, valid)
    flagged = conf.expected < threshold
    bad = a["bad"][keep]
    hits = int((flagged & bad).sum())
    return {
        "images": int(keep.sum()),
        "sticks": int(valid.sum()),
        "part_ece": expected_calibration_error(conf.parts, correct, valid),
        "per_part_ece": [
            expected_calibration_error(conf.parts[:, s], correct[:, s], valid[:, s]) for s in range(valid.shape[1])
        ],
        "person_ece": expected_calibration_error(conf.person, a["person_correct"][keep]),
        "part_ece_floor": floor[0],
        "person_ece_floor": floor[1],
        "flagged": int(flagged.sum()),
        "bad": int(bad.sum()),
        "flag_precision": hits / flagged.sum() if flagged.sum() else float("nan"),
        "flag_recall": hits / bad.sum() if bad.sum() else float("nan"),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument("--checkpoint", default=None, help="a train.py model.pt instead")
    p.add_argument("--samples", type=int, default=200, help="posterior samples per image (default: %(default)s)")
    p.add_argument(
        "--temperatures",
        type=float,
        nargs="+",
        default=[1.0, 0.9, 0.8, 0.7],
        help="temperatures of the CRF's energy tried (default: %(default)s)",
    )
    p.add_argument(
        "--temperature",
        type=float,
        default=None,
        help="fit at this one of the temperatures (default: the one of least cross-fitted Brier score)",
    )
    p.add_argument("--prior", type=float, default=5.0, help="pull of each part's map toward the identity")
    p.add_argument("--person-prior", type=float, default=5.0, help="pull of the person's map toward the identity")
    p.add_argument(
        "--flag-precision",
        type=float,
        default=0.65,
        help="the flag's threshold is the highest at which this share of the flagged validation parses have fewer "
        "than half their sticks right (default: %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--limit", type=int, default=None, help="first N images of each set (default: all)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    p.add_argument(
        "--records",
        type=Path,
        default=None,
        help="the raw records (default: docs/results/NAME.calibration-records.json)",
    )
    p.add_argument("--refit", action="store_true", help="read --records instead of parsing")
    p.add_argument("--out", type=Path, default=None, help="the calibration JSON (default: beside the weights)")
    p.add_argument("--figure", type=Path, default=None, help="a reliability diagram of the cross-fitted figures")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--dry-run", action="store_true", help="report only; write no calibration")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    weights = Path(args.checkpoint) if args.checkpoint else pretrained_path(args.pretrained)
    stem = weights.stem if args.checkpoint else args.pretrained
    records_path = args.records or RESULTS / f"{stem}.calibration-records.json"
    if args.refit:
        saved = json.loads(records_path.read_text())
        if saved["weights_sha256"] != file_digest(weights):
            print(f"{records_path} holds the parses of other weights than {weights}: parse again", file=sys.stderr)
            return 1
        records, names, samples = saved["records"], saved["sticks"], saved["samples"]
    else:
        parser = tp.pretrained(args.pretrained) if args.checkpoint is None else parser_of(args.checkpoint)
        names = [s.name for s in sticks_of(parser.edge_model.tree)]
        records = collect(parser, args.data, args.samples, args.temperatures, args.seed, args.limit)
        samples = args.samples
        payload = {"weights_sha256": file_digest(weights), "samples": samples, "sticks": names, "records": records}
        records_path.write_text(json.dumps(payload, separators=(",", ":")) + "\n")
        print(f"records of {len(records)} images written to {records_path}", file=sys.stderr)
    scores = {}
    for t in records[0]["raw"]:
        at = arrays(records, t)
        crossed_t, _ = cross_fitted(at, names, args.prior, args.person_prior, float(t), args.flag_precision)
        scores[t] = (brier(PCPConfidence(at["parts"], at["person"]), at), brier(crossed_t, at))
    print("temperature  Brier raw  Brier calibrated (2-fold; sticks + person)")
    for t, (raw_score, cal_score) in scores.items():
        print(f"{t:>11} {raw_score:>10.4f} {cal_score:>10.4f}")
    chosen = min(scores, key=lambda t: scores[t][1])
    if args.temperature is not None:
        if f"{args.temperature:g}" not in scores:
            print(f"--temperature {args.temperature:g} is not among the records' {', '.join(scores)}", file=sys.stderr)
            return 1
        print(f"temperature of least Brier score: {chosen}; fitted at --temperature {args.temperature:g}")
        chosen = f"{args.temperature:g}"
    else:
        print(f"temperature chosen: {chosen}")
    a = arrays(records, chosen)
    own = arrays(records, "1") if "1" in records[0]["raw"] else a  # raw: the model's own posterior
    raw_all = PCPConfidence(own["parts"], own["person"])
    crossed, thresholds = cross_fitted(a, names, args.prior, args.person_prior, float(chosen), args.flag_precision)
    print("flag thresholds fitted on the other fold: " + ", ".join(f"{t:.3f}" for t in sorted(set(thresholds))))
    raw_threshold = choose_threshold(
        raw_all.expected, a["bad"], args.flag_precision
    )  # in-sample: an optimistic reference only
    rows = []
    for set_name in ("LSP", "PARSE", "all"):
        keep = np.ones(len(records), bool) if set_name == "all" else a["set"] == set_name
        for label, conf in (("raw", raw_all), ("calibrated (2-fold)", crossed)):
            sub = PCPConfidence(conf.parts[keep], conf.person[keep])
            threshold = raw_threshold if label == "raw" else thresholds[keep]
            rows.append({"set": set_name, "confidence": label, **figures(sub, a, keep, threshold)})
    print(
        f"{'set':<6} {'confidence':<20} {'images':>6} {'part ECE (floor)':>17} {'person ECE (floor)':>19}   "
        "flag: n  bad  prec  recall"
    )
    for r in rows:
        print(
            f"{r['set']:<6} {r['confidence']:<20} {r['images']:>6} {r['part_ece']:>9.3f} ({r['part_ece_floor']:.3f}) "
            f"{r['person_ece']:>11.3f} ({r['person_ece_floor']:.3f})   "
            f"{r['flagged']:>7} {r['bad']:>4} {r['flag_precision']:>5.2f} {r['flag_recall']:>6.2f}"
        )
    print(
        "per part ECE (LSP, raw -> calibrated): "
        + ", ".join(
            f"{n} {x:.3f}->{y:.3f}"
            for n, x, y in zip(names, rows[0]["per_part_ece"], rows[1]["per_part_ece"], strict=True)
        )
    )
    print(f"(the raw flag's threshold {raw_threshold:.3f} is chosen on the images it is scored on; floor: the mean ECE")
    print(" of a perfectly calibrated predictor with the same confidences on as many items)")
    if args.figure:
        panels = {}
        for set_name in ("LSP", "PARSE"):
            keep = a["set"] == set_name
            panels[f"pooled ({set_name})"] = {
                "raw": (raw_all.parts[keep], a["correct"][keep], a["valid"][keep]),
                "calibrated": (crossed.parts[keep], a["correct"][keep], a["valid"][keep]),
            }
        panels["person (both)"] = {
            "raw": (raw_all.person, a["person_correct"], None),
            "calibrated": (crossed.person, a["person_correct"], None),
        }
        for s, n in enumerate(names):
            panels[f"{n} (both)"] = {
                "raw": (raw_all.parts[:, s], a["correct"][:, s], a["valid"][:, s]),
                "calibrated": (crossed.parts[:, s], a["correct"][:, s], a["valid"][:, s]),
            }
        save_rgb(reliability_diagram(panels), args.figure, "the reliability diagram")
        print(f"reliability diagram written to {args.figure}")
    if args.json:
        summary = {"temperature": chosen, "brier": scores, "rows": rows, "sticks": names}
        args.json.write_text(json.dumps(summary, indent=1) + "\n")
    if args.dry_run:
        return 0
    final = fit(
        a, np.ones(len(records), bool), names, args.prior, args.person_prior, float(chosen), args.flag_precision
    )
    final = Calibration(
        final.parts,
        final.person,
        final.flag_threshold,
        final.temperature,
        num_samples=samples,
        weights_sha256=file_digest(weights),
        fitted_on=f"{len(records)} validation parses, PARSE 81..100 and mirrors and LSP 901..1000 (bench/calibrate.py)",
    )
    out = args.out or calibration_path(weights)
    final.save(out)
    print(f"calibration (flag threshold {final.flag_threshold:.3f}) written to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
