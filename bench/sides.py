"""Which side is which: how many of a model's wrong sticks lie on the other side's true stick, and
what the parses would score with their left and right labels chosen by the person's true facing
(an oracle), on the validation images of ``bench/decoding.py`` (PARSE 81..100 + mirrors, LSP
901..1000), and the share of each data set's labelled people that face away.

    python bench/sides.py                      # the shipped people model
    python bench/sides.py --pretrained parse

A person faces away when the labelled left shoulder and hip lie on the image's left of the torso
axis (hips to shoulders, pointing up); "clearly" when the cross product exceeds 0.2 of the axis
length squared.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch
from decoding import DATA, validation_sets
from facing import signed_facing

import torchparse as tp
from torchparse.core.skeleton import PARSE_MIRROR
from torchparse.data import LSPDataset, ParseDataset
from torchparse.evaluation.metrics import PARSE_STICKS, strict_pcp


def facing(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sign, strength)`` per pose ``(N, 14, 2)``: +1 facing the camera, -1 away."""
    signed = signed_facing(joints)
    return np.sign(signed), np.abs(signed)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument("--data", type=Path, default=DATA, help="the shared data folder (default: %(default)s)")
    args = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    torch.set_num_threads(1)
    for name, data in (
        ("PARSE 1..100", ParseDataset(args.data / "PARSE")),
        ("LSP 1..1000", LSPDataset(args.data / "lsp-train")),
    ):
        truth = np.stack([data[i].joints for i in range(len(data))])
        sign, strength = facing(truth)
        clear = np.isfinite(sign) & (strength > 0.2)
        print(f"{name}: {100 * (sign[clear] < 0).mean():.0f} % of {clear.sum()} clearly scored people face away")
    parser = tp.pretrained(args.pretrained)
    mirror = list(PARSE_MIRROR)
    for name, dataset in validation_sets(args.data, None).items():
        examples = [dataset[i] for i in range(len(dataset))]
        pred = np.stack([parser([e.image])[-1].map_joints[0] for e in examples])
        truth = np.stack([e.joints for e in examples])
        labelled = np.stack([e.labelled for e in examples])
        right, valid = strict_pcp(pred, truth, PARSE_STICKS, labelled)
        on_partner, _ = strict_pcp(pred, truth[:, mirror], PARSE_STICKS, labelled[:, mirror])
        exchanged, _ = strict_pcp(pred[:, mirror], truth, PARSE_STICKS, labelled)
        wrong = valid & ~right
        by_facing = np.where((facing(truth)[0] != facing(pred)[0])[:, None], exchanged, right)
        better = np.where((exchanged.sum(1) > right.sum(1))[:, None], exchanged, right)
        pcp = {
            key: 100 * c.sum() / valid.sum() for key, c in (("map", right), ("facing", by_facing), ("better", better))
        }
        print(
            f"{name} validation: strict PCP {pcp['map']:.1f} %; {100 * (on_partner & wrong).sum() / wrong.sum():.0f} % "
            f"of the wrong sticks lie on the other side's true stick; sides by the true facing {pcp['facing']:.1f} %; "
            f"the better of each parse and its mirror-labelled copy {pcp['better']:.1f} %"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
