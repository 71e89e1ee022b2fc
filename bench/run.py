"""Benchmarks of the tree-CRF core: prints a table and writes the same figures as JSON.

Each figure is the median of several timed runs after a warm-up.

    python bench/run.py [--repeats 5] [--size 200 200] [--orientations 24] [--json bench.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable

import torch

import torchparse as tp


def median_seconds(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def human_model(orientations: int, stride: int, device: torch.device) -> tp.TreeCRF:
    """The 10-part human with random filters and alphas and plausible mean offsets."""
    crf = tp.TreeCRF(tp.Skeleton.human10(), in_channels=1, num_orientations=orientations, stride=stride)
    g = torch.Generator().manual_seed(0)
    offsets = {1: (0, 0), 2: (0, -12), 3: (28, 0), 4: (0, 12), 5: (28, 0), 6: (50, -8), 7: (36, 0),
               8: (50, 8), 9: (36, 0)}
    with torch.no_grad():
        for p in crf.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.1)
        for i, mu in offsets.items():
            crf.parts[i].set_mean_offset(mu)
    return crf.to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--size", type=int, nargs=2, default=(200, 200), metavar=("H", "W"))
    parser.add_argument("--orientations", type=int, default=24)
    parser.add_argument("--strides", type=int, nargs="+", default=(1, 2))
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args()
    device = torch.device(args.device)
    header = {
        "machine": f"{platform.node()} {platform.processor() or platform.machine()} ({os.cpu_count()} cores)",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": str(device) + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "image": f"{args.batch} x 1 x {args.size[0]} x {args.size[1]}, T={args.orientations}, 10-part human",
        "repeats": args.repeats,
    }
    for key, value in header.items():
        print(f"# {key}: {value}")
    g = torch.Generator().manual_seed(1)
    features = (torch.rand(args.batch, 1, *args.size, generator=g) > 0.9).float().to(device)
    rows = []
    for stride in args.strides:
        crf = human_model(args.orientations, stride, device)

        cases = {
            "unary filter responses": lambda crf=crf: crf.unaries(features),
            "log Z (upward pass)": lambda crf=crf: crf.log_partition(features),
            "sum-product (upward + downward)": lambda crf=crf: crf(features),
            "MAP (max-product)": lambda crf=crf: crf.map(features),
            "100 samples": lambda crf=crf: crf.sample(features, 100),
        }
        for name, fn in cases.items():
            with torch.no_grad():
                seconds = median_seconds(fn, args.repeats, device)
            rows.append({"stride": stride, "what": name, "seconds": seconds})
        seconds = median_seconds(lambda crf=crf: crf.log_partition(features).sum().backward(), args.repeats, device)
        rows.append({"stride": stride, "what": "log Z forward + backward", "seconds": seconds})
    print(f"{'stride':>6}  {'what':<34}{'median s':>10}{'s / image':>11}")
    for row in rows:
        print(f"{row['stride']:>6}  {row['what']:<34}{row['seconds']:>10.3f}{row['seconds'] / args.batch:>11.3f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"header": header, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
