"""What the compiled max-plus operator (torchparse/core/native.py) buys in a full parse, timed interleaved.

Each round parses the same batch with the operator and with it switched off (the torch loop
runs instead), in alternating order; the median time of each arm is printed with the median of
its paired ratios to the run with the operator.

    python bench/native_share.py --parse-root ../shared/data/PARSE --rounds 15 --batch 4
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from suite import bench_images, final_parse, human_parser

from torchparse.allocator import keep_freed_memory
from torchparse.core import fastpaths


def _timed(run) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


_FITS = fastpaths._compiled_fits


def _switch(on: bool) -> None:
    """The operator on, or off (the torch loop runs instead)."""
    fastpaths._compiled_fits = _FITS if on else (lambda *args: False)


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--parse-root", default="../shared/data/PARSE")
    args.add_argument("--rounds", type=int, default=15)
    args.add_argument("--batch", type=int, default=4)
    args.add_argument("--orientations", type=int, default=12)
    opts = args.parse_args()
    keep_freed_memory()
    parser = human_parser(opts.orientations)
    images, what = bench_images(opts.parse_root, opts.batch)
    feats, rgb, sizes = parser.prepare(images)
    work = {
        "full parse": lambda: final_parse(parser.parse_features(feats, rgb, sizes)),
        "MAP of the edge model": lambda: parser.edge_model.posterior(feats, sizes).argmax,
    }
    print(f"{what}; batch {opts.batch}, T = {opts.orientations}, {torch.get_num_threads()} threads")
    arms = {"operator": True, "torch loop": False}
    for name, run in work.items():
        times: dict[str, list[float]] = {arm: [] for arm in arms}
        with torch.inference_mode():
            for on in arms.values():  # warm every arm
                _switch(on)
                run()
            for r in range(opts.rounds):
                order = list(arms) if r % 2 == 0 else list(reversed(arms))
                for arm in order:
                    _switch(arms[arm])
                    times[arm].append(_timed(run))
        _switch(True)
        for arm in arms:
            ratio = statistics.median(a / b for a, b in zip(times[arm], times["operator"], strict=True))
            print(f"{name:22s} {arm:14s} {statistics.median(times[arm]) * 1e3:8.1f} ms   / operator {ratio:.3f}")


if __name__ == "__main__":
    main()
