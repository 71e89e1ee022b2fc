"""Makes docs/parse-example.png, the example figure of docs/results.md: the shipped default model's
(``people``) parse of the first three PARSE test images (parse map, MAP pose, samples; the
photographs themselves are left out, as the data set is not ours to copy).

    python docs/figure.py --root ../shared/data/PARSE
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import torchparse as tp
from torchparse.data import ParseDataset
from torchparse.evaluation.viz import parse_figure, save_rgb
from torchparse.parsing.pose import part_axes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default="../shared/data/PARSE")
    p.add_argument("--images", type=int, nargs="+", default=[0, 1, 2], help="indices into the test split")
    p.add_argument("--out", default="docs/parse-example.png")
    p.add_argument("--pretrained", default="people", choices=tp.PRETRAINED, help="the shipped model")
    args = p.parse_args()
    parser = tp.pretrained(args.pretrained)
    data = ParseDataset(args.root, "test")
    rows = []
    for index in args.images:
        image = data[index].image
        final = parser([image], num_samples=6, generator=torch.Generator().manual_seed(0))[-1]
        model = parser.region_model
        lengths, t, s = model.geometry.lengths, model.num_orientations, model.stride
        best = part_axes(final.map_poses[0].numpy(), lengths, t, s)
        samples = part_axes(final.samples[:, 0].numpy(), lengths, t, s)
        blank = np.full_like(image, 255)
        titles = ("(photo left out)", "parse map", "best pose", "samples")
        # the blank photo panel stays: the legend under the panels starts beneath it
        rows.append(parse_figure(blank, final.parse_maps[0], best, samples, titles, names=model.tree.names))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    save_rgb(np.concatenate(rows, 0), args.out, "the README figure")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
