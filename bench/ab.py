"""Compare two checkouts of torchparse in one process, their runs interleaved.

On a shared, noisy machine the same parse can take 234 or 322 ms a minute apart; timing two
versions in separate runs then measures the machine. Here both are imported side by side (the
other checkout under the name ``torchparse_base``) and timed in turns, and the median ratio of the
paired runs is printed.

    git worktree add /tmp/base HEAD~3
    python bench/ab.py /tmp/base --what parse,sum-product,map --rounds 21
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parents[1]


def load(name: str, root: Path):
    """The package in ``root/torchparse`` imported as ``name`` (with its bench and region modules)."""
    path = root / "torchparse"
    spec = importlib.util.spec_from_file_location(name, path / "__init__.py", submodule_search_locations=[str(path)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    try:  # an older checkout kept its benchmark inside the package
        importlib.import_module(f"{name}.bench")
    except ModuleNotFoundError:
        sys.modules[f"{name}.bench"] = _suite_of(name, root)
    for sub in ("parsing.region", "region"):  # the layout of today's package, or a flat older one
        try:
            importlib.import_module(f"{name}.{sub}")
            break
        except ModuleNotFoundError:
            continue
    return module


def _suite_of(name: str, root: Path):
    """``root/bench/suite.py`` run against the package imported as ``name``: while it runs,
    ``torchparse`` (and every submodule it imports) names that package, then the names go back."""
    saved = {k: v for k, v in sys.modules.items() if k == "torchparse" or k.startswith("torchparse.")}
    for key in saved:
        del sys.modules[key]
    for key, value in [(k, v) for k, v in sys.modules.items() if k == name or k.startswith(name + ".")]:
        sys.modules["torchparse" + key[len(name) :]] = value
    try:
        spec = importlib.util.spec_from_file_location(f"{name}_suite", root / "bench" / "suite.py")
        suite = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(suite)
    finally:
        for key in [k for k in sys.modules if k == "torchparse" or k.startswith("torchparse.")]:
            module = sys.modules.pop(key)
            sys.modules.setdefault(name + key[len("torchparse") :], module)
        sys.modules.update(saved)
    return suite


def workloads(name: str, parse_root: str) -> dict:
    """What to time, built from one package: the shipped human on one PARSE test image."""
    bench = sys.modules[f"{name}.bench"]
    region = sys.modules.get(f"{name}.parsing.region") or sys.modules[f"{name}.region"]
    parser = bench.human_parser()
    images, _ = bench.bench_images(parse_root, 1)
    feats, rgb, sizes = parser.prepare(images[:1])
    edge = parser.edge_model
    crf = edge.crf
    if hasattr(crf, "distribution"):
        marginals_of, map_of = (lambda phi: crf.distribution(phi).marginals), (lambda phi: crf.distribution(phi).argmax)
        samples_of = lambda phi: crf.distribution(phi).sample(100)  # noqa: E731
    else:  # a checkout from before PoseDistribution
        marginals_of, map_of = (lambda phi: crf.forward_unaries(phi).marginals), crf.map_unaries
        samples_of = lambda phi: crf.sample_unaries(phi, 100)  # noqa: E731
    with torch.inference_mode():
        phi = edge.with_support(crf.unaries(feats), sizes, tuple(feats.shape[-2:]))
        marginals = marginals_of(phi)
    return {
        "parse": lambda: bench.final_parse(parser.parse_features(feats, rgb, sizes)),
        "sum-product": lambda: marginals_of(phi),
        "map": lambda: map_of(phi),
        "unaries": lambda: crf.unaries(feats),
        "samples": lambda: samples_of(phi),
        "parse-maps": lambda: region.parse_maps(marginals, crf, tuple(feats.shape[-2:])),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("base", type=Path, help="the other checkout (a folder holding torchparse/)")
    p.add_argument("--what", default="parse,sum-product,map", help="comma-separated: " + "parse,sum-product,map,...")
    p.add_argument("--rounds", type=int, default=15, help="timed runs of each version")
    p.add_argument("--parse-root", default=str(HERE.parent / "shared" / "data" / "PARSE"))
    args = p.parse_args(argv)
    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE / "bench"))
    new = importlib.import_module("torchparse")  # this checkout's (already imported, if it is)
    importlib.import_module("torchparse.parsing.region")
    sys.modules["torchparse.bench"] = importlib.import_module("suite")
    load("torchparse_base", args.base.resolve())
    new.keep_freed_memory()
    base_work, new_work = workloads("torchparse_base", args.parse_root), workloads("torchparse", args.parse_root)
    print(f"base: {args.base}   new: {Path(new.__file__).parents[1]}   {args.rounds} interleaved rounds, medians in ms")
    with torch.inference_mode():
        for what in args.what.split(","):
            pair = (base_work[what], new_work[what])
            for fn in pair * 2:  # warm-up
                fn()
            times: tuple[list[float], list[float]] = ([], [])
            for _ in range(args.rounds):
                for fn, kept in zip(pair, times, strict=True):
                    start = time.perf_counter()
                    fn()
                    kept.append(time.perf_counter() - start)
            ratio = statistics.median(b / a for a, b in zip(*times, strict=True))
            old, now = (1e3 * statistics.median(t) for t in times)
            print(f"{what:12s} base {old:8.1f}   new {now:8.1f}   new/base {ratio:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
