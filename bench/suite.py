"""Benchmarks: ``python bench/run.py [--device cuda] [--json FILE]`` (from a checkout).

Prints one table (and writes the same figures as JSON) of the time and memory of every stage of
parsing and training at the default settings (10-part human, ``T`` = 24, stride 2, PARSE-size
images), how the cost grows with image area, orientations and parts (with the fitted exponent),
and the machine's own matmul and convolution speed as a yardstick. Every time is the median of
``--repeat`` runs after a warm-up. A script: it configures logging and prints.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from torchparse import (
    EdgeFeatures,
    IterativeParser,
    ParseResult,
    PoseModel,
    RegionModel,
    Skeleton,
    TreeCRF,
    keep_freed_memory,
)
from torchparse.core import native
from torchparse.data import MirroredDataset, ParseDataset, SyntheticFigures
from torchparse.learning import Prepared, TrainConfig, pad_batch, prepare, subset, train, unreachable_poses
from torchparse.parsing.pretrained import PRETRAINED, pretrained, pretrained_checkpoint

DEFAULT_PARSE = "../shared/data/PARSE"


# -- timing ----------------------------------------------------------------------------------------


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], object], device: torch.device, repeat: int = 5, warmup: int = 1) -> dict:
    """Median and spread of ``repeat`` timed calls of ``fn`` after ``warmup`` untimed ones (seconds)."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return _stats(times)


def _stats(times: list[float]) -> dict:
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": len(times)}


def fitted_exponent(sizes: list[float], seconds: list[float]) -> float:
    """Slope of log(time) against log(size): 1 for linear growth."""
    slope, _ = np.polyfit(np.log(sizes), np.log(seconds), 1)
    return float(slope)


# -- the models and images benchmarked -------------------------------------------------------------


def human_parser(num_orientations: int = 24, device: str | torch.device = "cpu") -> IterativeParser:
    """The shipped PARSE pipeline at ``num_orientations``: its filters and spatial weights as they
    are, the angular weights resampled to the new number of orientations."""
    checkpoint = pretrained_checkpoint("parse")
    config = json.loads(json.dumps(checkpoint["model_config"]))
    trained_t = config["edge"]["num_orientations"]
    config["edge"]["num_orientations"] = num_orientations
    region = RegionModel.from_config(config)
    state = {}
    for name, value in checkpoint["state_dict"].items():
        if name.endswith(("alpha_theta", "orientation_prior")):
            # circular linear interpolation of the angular weights (last axis) onto the new orientations
            where = torch.arange(num_orientations, dtype=torch.float64) * trained_t / num_orientations
            low = where.floor().long()
            frac = (where - low).to(value.dtype)
            value = value[..., low % trained_t] * (1 - frac) + value[..., (low + 1) % trained_t] * frac
        state[name] = value
    region.load_state_dict(state)
    parser = IterativeParser(region.edge_model, region, 2, EdgeFeatures(**checkpoint["parser"]["features"]))
    return parser.requires_grad_(False).to(device).eval()


def bench_images(root: str | None, count: int, size: tuple[int, int] = (200, 170)) -> tuple[list[np.ndarray], str]:
    """``count`` PARSE test images resized to ``size`` = ``(H, W)`` (synthetic figures of that size when
    the folder is absent): one size, so that a batch measures batching and not padding."""
    height, width = size
    if root and Path(root).is_dir():
        data = ParseDataset(root, "test")
        images = [cv2.resize(data[i].image, (width, height), interpolation=cv2.INTER_AREA) for i in range(count)]
        return images, f"PARSE test images resized to {height} x {width} (from {root})"
    data = SyntheticFigures(count, image_size=size, seed=0)
    return [data[i].image for i in range(count)], f"synthetic figures, {height} x {width} (PARSE folder not found)"


def _resized(image: np.ndarray, side: int) -> np.ndarray:
    return cv2.resize(image, (side, side), interpolation=cv2.INTER_AREA)


def random_tree_crf(
    num_parts: int,
    num_orientations: int,
    device: torch.device,
    seed: int = 0,
    channels: int = 1,
    lengths: tuple[int, int] = (16, 30),
    widths: tuple[int, int] = (6, 14),
    own: bool = False,
) -> TreeCRF:
    """A random tree of parts (each part's parent drawn among the earlier ones) over ``channels``
    feature channels (with ``own``, part ``i`` reads channel ``i`` alone), their lengths and widths
    drawn from the half-open ranges given (by default human-sized)."""
    rng = np.random.default_rng(seed)
    parents = [-1] + [int(rng.integers(0, i)) for i in range(1, num_parts)]
    sizes = [(int(rng.integers(*lengths)), int(rng.integers(*widths))) for _ in range(num_parts)]
    skeleton = Skeleton([f"p{i}" for i in range(num_parts)], parents, sizes)
    part_channels = [[i] for i in range(num_parts)] if own else None
    crf = TreeCRF(skeleton, channels, num_orientations, stride=2, num_bins=7, bin_size=2, part_channels=part_channels)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for part, filt in zip(crf.parts, crf.filter_bank.filters, strict=True):
            filt.copy_(torch.randn(filt.shape, generator=gen) * 0.3)
            part.set_mean_offset([float(v) for v in rng.uniform(-12, 12, 2)])
            for name in ("alpha_y", "alpha_x", "alpha_theta"):
                if hasattr(part, name):
                    getattr(part, name).copy_(torch.randn(getattr(part, name).shape, generator=gen))
    return crf.to(device)


def _unaries_by(crf: TreeCRF, method: str, features: torch.Tensor) -> torch.Tensor:
    """``crf.unaries(features)`` with ``unary_method`` set to ``method`` for the call."""
    kept = crf.unary_method
    crf.unary_method = method
    try:
        return crf.unaries(features)
    finally:
        crf.unary_method = kept


def per_part_unaries(
    crf: TreeCRF, features: torch.Tensor, banks: list[torch.Tensor], memory_format: torch.memory_format | None = None
) -> torch.Tensor:
    """The unaries ``(B, K, T, H', W')`` by one conv2d per part with its rotated bank (optionally
    on tensors in ``memory_format``)."""
    maps = []
    for i, bank in enumerate(banks):
        own = crf.filter_bank.own_channels(i, features)
        if memory_format is not None:
            own, bank = own.contiguous(memory_format=memory_format), bank.contiguous(memory_format=memory_format)
        maps.append(_conv(crf, i, own, bank))
    return torch.stack(maps, 1)


def _conv(crf: TreeCRF, i: int, features: torch.Tensor, bank: torch.Tensor, groups: int = 1) -> torch.Tensor:
    """``features`` correlated with ``bank`` on part ``i``'s canvas and anchor, as ``groups`` groups."""
    rot = crf.filter_bank.rotators[i]
    (hc, wc), (ay, ax) = rot.canvas_size, rot.anchor
    padded = F.pad(features, (ax, wc - 1 - ax, ay, hc - 1 - ay))
    return F.conv2d(padded, bank, stride=crf.stride, groups=groups)


def grouped_unaries(crf: TreeCRF, features: torch.Tensor, banks: list[torch.Tensor]) -> torch.Tensor:
    """The unaries by one grouped conv2d per canvas and anchor, each part sharing them a group
    reading its own channels (what the library does not do: it gained nothing here)."""
    together: dict[tuple, list[int]] = {}
    for i, rot in enumerate(crf.filter_bank.rotators):
        key = (rot.canvas_size, rot.anchor, len(crf.part_channels[i]))
        together.setdefault(key, []).append(i)
    maps: list[torch.Tensor] = [features] * crf.num_parts
    for members in together.values():
        own = torch.cat([crf.filter_bank.own_channels(i, features) for i in members], 1)
        bank = torch.cat([banks[i] for i in members])
        out = _conv(crf, members[0], own, bank, groups=len(members))
        for i, response in zip(members, out.split(crf.num_orientations, 1), strict=True):
            maps[i] = response
    return torch.stack(maps, 1)


# -- the measurements ------------------------------------------------------------------------------


class Bench:
    """Runs the measurements, collecting rows ``(section, what, batch, median seconds, note)``."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.device = torch.device(args.device)
        self.rows: list[dict] = []
        self.extra: dict = {}

    def add(self, section: str, what: str, batch: int, stats: dict | None, note: str = "", **more) -> None:
        """Record one row and print it (times in ms, total and per image)."""
        row = {"section": section, "what": what, "batch": batch, **(stats or {}), "note": note, **more}
        self.rows.append(row)
        seconds, fastest = row.get("median_s"), row.get("min_s")
        shown = "" if seconds is None else f"{seconds * 1e3:10.1f} ms  {seconds / max(batch, 1) * 1e3:9.1f} ms"
        if fastest is not None and row.get("runs", 1) > 1:
            shown += f"  {fastest / max(batch, 1) * 1e3:9.1f} ms"
        print(f"{section:<10} {what:<44} {batch:>5}  {shown:<36} {note}", flush=True)

    def time(self, fn: Callable[[], object], repeat: int | None = None) -> dict:
        """Median timing of ``fn`` on this bench's device (see :func:`timed`)."""
        return timed(fn, self.device, repeat or self.args.repeat)

    def yardstick(self) -> None:
        """The machine's own float32 matmul and conv2d rates, GFLOP/s."""
        n = 2048
        a = torch.randn(n, n, device=self.device)
        stats = self.time(lambda: a @ a)
        gflops = 2 * n**3 / stats["median_s"] / 1e9
        self.extra["matmul_gflops"] = gflops
        self.add("machine", f"float32 matmul {n} x {n}", 1, stats, f"{gflops:.1f} GFLOP/s")
        x = torch.randn(8, 64, 128, 128, device=self.device)
        w = torch.randn(64, 64, 3, 3, device=self.device)
        stats = self.time(lambda: torch.nn.functional.conv2d(x, w, padding=1))
        gflops = 2 * 8 * 64 * 64 * 9 * 128 * 128 / stats["median_s"] / 1e9
        self.extra["conv_gflops"] = gflops
        self.add("machine", "float32 conv2d 8x64x128x128, 64 3x3", 1, stats, f"{gflops:.1f} GFLOP/s")

    def per_image(self, parser: IterativeParser, images: list[np.ndarray]) -> None:
        """Stage-by-stage parse timings at every batch size in ``--batches``."""
        for batch in self.args.batches:
            self._per_batch(parser, (images * (-(-batch // len(images))))[:batch], batch == self.args.batches[0])

    @torch.inference_mode()
    def _per_batch(self, parser: IterativeParser, chunk: list[np.ndarray], count_flops: bool) -> None:
        edge, crf, batch = parser.edge_model, parser.edge_model.crf, len(chunk)
        self.add("parse", "edge features (Canny, OpenCV)", batch, self.time(lambda: parser.prepare(chunk)))
        feats, rgb, sizes = parser.prepare(chunk)
        feats, rgb = feats.to(self.device), rgb.to(self.device)
        self.add("parse", "unary filter responses (10 parts)", batch, self.time(lambda: edge.unaries(feats, sizes)))
        phi = edge.unaries(feats, sizes)
        self.add("parse", "sum-product (upward + downward)", batch, self.time(lambda: crf.distribution(phi).marginals))
        self.add("parse", "MAP (max-product + backtracking)", batch, self.time(lambda: crf.distribution(phi).argmax))
        self.add(
            "parse", "100 samples (upward + ancestral)", batch, self.time(lambda: crf.distribution(phi).sample(100))
        )
        # Each variant is timed on its own: timed in turns (one call of each per round) every one
        # of them ran 3-20 % slower, the buffers and caches of one no longer those of the next.
        full = self.time(lambda: final_parse(parser.parse_features(feats, rgb, sizes)))
        self.add("parse", "full iterative parse (edge + 2 region)", batch, full, "from features, final pose + maps")
        pose = self.time(lambda: final_pose(parser.parse_features(feats, rgb, sizes)))
        self.add("parse", "  final pose alone (no final parse maps)", batch, pose, "from features")
        every = self.time(lambda: every_parse(parser.parse_features(feats, rgb, sizes)))
        self.add("parse", "  with every iteration's pose and maps", batch, every, "from features, as eval.py")
        whole = self.time(lambda: final_parse(parser(chunk)))
        self.add("parse", "full iterative parse from RGB", batch, whole, f"{batch / whole['median_s']:.1f} images/s")
        if not count_flops:
            return
        with FlopCounterMode(display=False) as counter:
            final_parse(parser.parse_features(feats, rgb, sizes))
        flops = counter.get_total_flops() / batch
        rate = flops / (full["median_s"] / batch) / 1e9
        self.extra["parse_counted_gflop_per_image"] = flops / 1e9
        peak = self.extra.get("matmul_gflops")
        share = f", {100 * rate / peak:.1f} % of matmul peak" if peak else ""
        note = f"{flops / 1e9:.2f} GFLOP, {rate:.1f} GFLOP/s{share}"
        self.add("parse", "counted FLOPs per image (matmul/conv only)", batch, None, note)

    @torch.inference_mode()
    def people(self, images: list[np.ndarray]) -> None:
        """The shipped ``people`` model (a CNN under the tree CRF): its full parse from RGB, as
        ``python -m torchparse parse`` runs it, at every batch size in ``--batches``."""
        if "people" not in PRETRAINED:
            self.add("people", "no pretrained 'people' model in this checkout", 0, None)
            return
        parser = pretrained("people", self.device)
        label = f"full parse from RGB ({parser.iterations} re-parses)"
        for batch in self.args.batches:
            chunk = (images * (-(-batch // len(images))))[:batch]
            whole = self.time(lambda chunk=chunk: final_parse(parser(chunk)))
            self.add("people", label, batch, whole, f"{batch / whole['median_s']:.1f} images/s")
            feats = parser.prepare(chunk)[0].to(self.device)
            self.add("people", "  CNN features", batch, self.time(lambda x=feats: parser.edge_model.feature_maps(x)))

    def command(self) -> None:
        """``python -m torchparse parse`` as a user runs it, every run a fresh process: on one
        photo and on ``--command-images`` photos (PARSE test images at their own sizes, or
        synthetic figures written to files), timed in turns. Its per-image cost is the
        difference of the two over the extra photos, its start-up (interpreter, imports, the
        model, the first parse's warm-up) the one-photo run less one per-image cost."""
        count = max(2, self.args.command_images)
        with tempfile.TemporaryDirectory() as folder:
            paths = _photo_files(self.args.parse_root, count, Path(folder))
            out = Path(folder) / "out"

            def run(files: list[str]) -> float:
                command = [sys.executable, "-m", "torchparse", "parse", *files, "--out", str(out)]
                start = time.perf_counter()
                subprocess.run([*command, "--device", self.args.device], check=True, capture_output=True)
                return time.perf_counter() - start

            one, many = [], []
            for _ in range(self.args.command_repeat):
                one.append(run(paths[:1]))
                many.append(run(paths))
        whole, single = _stats(many), _stats(one)
        per_image = (whole["median_s"] - single["median_s"]) / (count - 1)
        self.extra["command_per_image_s"] = per_image
        self.extra["command_startup_s"] = single["median_s"] - per_image
        self.add("command", f"python -m torchparse parse, {count} photos", count, whole, "a fresh process, all in")
        self.add("command", "  the same, 1 photo", 1, single)
        runs = {"runs": len(one)}
        self.add("command", "  per photo (the difference)", 1, {"median_s": per_image, **runs}, "picture + JSON in")
        startup = {"median_s": single["median_s"] - per_image, **runs}
        self.add("command", "  start-up (imports, model, warm-up)", 1, startup)

    @torch.inference_mode()
    def profile(self, parser: IterativeParser, images: list[np.ndarray]) -> None:
        """The full parse under torch.profiler, by stage (the parser's ``torchparse.*`` ranges)."""
        final_parse(parser(images))
        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if self.device.type == "cuda" else [])
        with profile(activities=activities) as prof:
            final_parse(parser(images))
        stages = [e for e in prof.key_averages() if e.key.startswith("torchparse.")]
        total = sum(e.cpu_time_total for e in stages)
        self.extra["profile_ms"] = {e.key: e.cpu_time_total / 1e3 for e in stages}
        for e in sorted(stages, key=lambda e: -e.cpu_time_total):
            stats = {"median_s": e.cpu_time_total / 1e6, "runs": 1}
            share = f"{100 * e.cpu_time_total / total:.0f} % of the parse, {e.count} calls (under the profiler)"
            self.add("profile", e.key, len(images), stats, share)

    def unary_methods(self, parser: IterativeParser, images: list[np.ndarray]) -> None:
        """The filter responses of one image by every exact method: the polyphase FFT, the
        library's direct path (one conv2d per group of parts sharing a support box size and
        their channels, each rotation cropped to its box), a conv2d per part on its whole
        canvas, the same on channels-last tensors, and a grouped conv2d per canvas; on the
        shipped human and on random trees of human-sized and of small parts (support boxes below
        the FFT crossover) over 1 or 6 channels, or one channel of their own. Each note gives the
        largest difference from the FFT's responses and, on the FFT's row, which method "auto"
        picks."""
        feats, _, _ = parser.prepare(images[:1])
        cases = [("human", parser.edge_model.crf, feats.to(self.device))]
        # built outside inference_mode: parameters made under it keep no version counter, and the
        # FFT's filter spectra would be recomputed on every call
        for label, lengths, widths in (("16-30 px", (16, 30), (6, 14)), ("6-12 px", (6, 12), (3, 6))):
            for channels, own in ((1, False), (6, False), (10, True)):
                crf = random_tree_crf(
                    10, self.args.orientations, self.device, channels=channels, lengths=lengths, widths=widths, own=own
                )
                x = torch.rand(1, channels, 200, 170, device=self.device)
                cases.append((f"{label}, {'own channel' if own else f'C = {channels}'}", crf, x))
        with torch.inference_mode():
            for name, crf, x in cases:
                self._unary_methods(name, crf, x)

    def _unary_methods(self, name: str, crf: TreeCRF, x: torch.Tensor) -> None:
        banks = [crf.filter_bank.bank(i) for i in range(crf.num_parts)]
        reference = _unaries_by(crf, "fft", x)
        methods = {
            "FFT": lambda: _unaries_by(crf, "fft", x),
            "direct (library)": lambda: _unaries_by(crf, "direct", x),
            "conv2d per part": lambda: per_part_unaries(crf, x, banks),
            "  channels-last": lambda: per_part_unaries(crf, x, banks, torch.channels_last),
        }
        if len(set(crf.part_channels)) > 1:  # parts reading different channels: as the groups of one conv2d
            methods["grouped conv2d"] = lambda: grouped_unaries(crf, x, banks)
        picked = sorted({"FFT" if crf.filter_bank.uses_fft(i) else "direct" for i in range(crf.num_parts)})
        for what, method in methods.items():
            difference = float((method() - reference).abs().amax())
            note = f"max |diff| {difference:.1e}" + (f"; 'auto' picks {' and '.join(picked)}" if what == "FFT" else "")
            self.add("unary", f"{name}: {what}", 1, self.time(method), note, max_abs_diff=difference)

    def training(self, parser: IterativeParser, data: Prepared) -> None:
        """One training step (forward + backward, batch 8) and, unless ``--no-epoch``, one epoch."""
        edge = parser.edge_model
        model = PoseModel.from_config(edge.config()).to(self.device)
        model.load_state_dict(edge.state_dict())
        # the shipped geometry was fitted at its own T: leave out the few poses it cannot hold at this T
        data = subset(data, sorted(set(range(len(data))) - set(unreachable_poses(model, data))))
        step = training_step(model, data, 8)
        self.add("train", "forward + backward, edge model", min(8, len(data)), self.time(step))
        if self.args.epoch:
            start = time.perf_counter()
            train(model, data, TrainConfig(epochs=1, batch_size=8))
            _sync(self.device)
            seconds = time.perf_counter() - start
            stats = {"median_s": seconds, "min_s": seconds, "max_s": seconds, "runs": 1}
            self.add("train", f"one epoch, {len(data)} images (Adam, batch 8)", len(data), stats, "one run")

    def scaling(self, images: list[np.ndarray]) -> None:
        """Full-parse time against image area and orientations, sum-product against parts."""
        side_parser = human_parser(self.args.orientations, self.device)
        sides = [100, 200, 300, 400]
        seconds = []
        for side in sides:
            image = [_resized(images[0], side)]
            stats = self.time(lambda image=image: final_parse(side_parser(image)), self.args.scale_repeat)
            seconds.append(stats["median_s"])
            self.add("area", f"full parse, {side} x {side}", 1, stats)
        self.extra["area_exponent"] = fitted_exponent([s * s for s in sides], seconds)
        self.add("area", "fitted exponent of time vs area", 1, None, f"{self.extra['area_exponent']:.2f}")
        counts, seconds = [12, 24, 48], []
        for t in counts:
            t_parser = human_parser(t, self.device)
            stats = self.time(lambda t_parser=t_parser: final_parse(t_parser(images[:1])), self.args.scale_repeat)
            seconds.append(stats["median_s"])
            self.add("orient", f"full parse, T = {t}", 1, stats)
        self.extra["orientation_exponent"] = fitted_exponent(counts, seconds)
        self.add("orient", "fitted exponent of time vs T", 1, None, f"{self.extra['orientation_exponent']:.2f}")
        counts, seconds = [5, 10, 15, 20], []
        feats = torch.rand(1, 1, 186, 181, device=self.device)
        for k in counts:
            crf = random_tree_crf(k, self.args.orientations, self.device)
            with torch.inference_mode():
                stats = self.time(lambda crf=crf: crf(feats), self.args.scale_repeat)
            seconds.append(stats["median_s"])
            self.add("parts", f"unaries + sum-product, {k} parts", 1, stats)
        self.extra["parts_exponent"] = fitted_exponent(counts, seconds)
        self.add("parts", "fitted exponent of time vs parts", 1, None, f"{self.extra['parts_exponent']:.2f}")

    def memory(self) -> None:
        """Peak memory of loading, inference (batch 1) and a training step (batch 8), each in a fresh process."""
        for what in ("idle", "inference", "train"):
            command = [sys.executable, __file__, "--memory-probe", what, "--device", self.args.device]
            command += ["--orientations", str(self.args.orientations), "--parse-root", str(self.args.parse_root)]
            command += ["--default-malloc"] if self.args.default_malloc else []
            result = subprocess.run(command, capture_output=True, text=True, check=False)
            if result.returncode != 0:
                self.add("memory", what, 1, None, f"probe failed: {result.stderr.strip()[-200:]}")
                continue
            probe = json.loads(result.stdout.strip().splitlines()[-1])
            self.extra[f"memory_{what}"] = probe
            note = f"peak RSS {probe['rss_mib']:.0f} MiB"
            if probe.get("cuda_mib") is not None:
                note += f", CUDA max allocated {probe['cuda_mib']:.0f} MiB"
            label = {"idle": "process after loading", "inference": "inference, batch 1", "train": "training batch of 8"}
            self.add("memory", label[what], 1 if what != "train" else 8, None, note)


def final_parse(results: list[ParseResult]) -> ParseResult:
    """What a parse delivers: the last iteration's most likely pose and parse maps (the earlier
    iterations' are computed only when read)."""
    final = results[-1]
    _ = final.map_joints, final.parse_maps  # read, so that both are computed
    return final


def final_pose(results: list[ParseResult]) -> ParseResult:
    """The last iteration's most likely pose alone (its parse maps left unread, so not computed)."""
    _ = results[-1].map_joints
    return results[-1]


def every_parse(results: list[ParseResult]) -> list[ParseResult]:
    """Every iteration's pose and parse maps, as ``eval.py`` reads them."""
    for result in results:
        final_parse([result])
    return results


def _photo_files(root: str | None, count: int, folder: Path) -> list[str]:
    """``count`` image files: the first PARSE test photos as they are, or synthetic figures
    written as PNG into ``folder`` when the PARSE folder is absent."""
    if root and Path(root).is_dir():
        data = ParseDataset(root, "test")
        return [str(Path(root) / f"im{i + 1:04d}.jpg") for i in data.indices[:count]]
    files = []
    for i, example in enumerate(SyntheticFigures(count, image_size=(200, 170), seed=0)):
        path = folder / f"figure{i}.png"
        cv2.imwrite(str(path), cv2.cvtColor(example.image, cv2.COLOR_RGB2BGR))
        files.append(str(path))
    return files


def training_step(model: PoseModel, data: Prepared, batch: int) -> Callable[[], None]:
    """One forward + backward of the training loss on the first ``batch`` examples, as a call."""
    index = list(range(min(batch, len(data))))
    device = model.device
    feats = pad_batch([data.features[i] for i in index]).to(device)
    sizes = [data.sizes[i] for i in index]
    poses, known = model.encode(data.joints[index], data.labelled[index], sizes)

    def step() -> None:
        model.zero_grad(set_to_none=True)
        model.nll(feats, poses, sizes, known=known).mean().backward()

    return step


def memory_probe(what: str, args: argparse.Namespace) -> dict:
    """Peak memory of one parse (batch 1) or one training step (batch 8) in this fresh process."""
    device = torch.device(args.device)
    parser = human_parser(args.orientations, device)
    images, _ = bench_images(args.parse_root, 8)
    if what == "inference":
        every_parse(parser(images[:1]))
    elif what == "train":
        data = prepare(_examples(args.parse_root, 8), parser.features)
        training_step(parser.edge_model.requires_grad_(True), data, 8)()
    _sync(device)
    rss = _peak_rss_mib()
    cuda = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return {"rss_mib": rss, "cuda_mib": cuda}


def _peak_rss_mib() -> float:
    """This process's peak resident set (``VmHWM``; ``ru_maxrss`` would include the parent's peak
    from before ``exec``)."""
    status = Path("/proc/self/status")
    if status.exists():
        for line in status.read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB elsewhere but macOS


def _examples(root: str | None, count: int | None = None) -> list:
    if root and Path(root).is_dir():
        data = MirroredDataset(ParseDataset(root, "train"))
    else:
        data = MirroredDataset(SyntheticFigures(100, image_size=(186, 181), seed=0))
    count = len(data) if count is None else count
    return [data[i] for i in range(count)]


def _header(args: argparse.Namespace, source: str) -> dict:
    device = torch.device(args.device)
    info = {
        "machine": platform.node(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "orientations": args.orientations,
        "images": source,
        "repeat": args.repeat,
        "malloc": args.malloc,
        # the CPU MAP stages: the compiled operator or, without a C++ compiler, the torch loop
        "max-plus": "compiled operator" if native.available() else "torch loop (no C++ compiler, or native off)",
    }
    return info


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python bench/run.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--parse-root", default=DEFAULT_PARSE, help="the PARSE folder (synthetic images if absent)")
    p.add_argument("--orientations", type=int, default=24, help="T of the default setting")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 16], help="batch sizes of the per-image rows")
    p.add_argument("--repeat", type=int, default=7, help="timed runs per figure (the median is shown)")
    p.add_argument("--scale-repeat", type=int, default=3, help="timed runs per figure of the scaling rows")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    p.add_argument("--no-epoch", dest="epoch", action="store_false", help="skip the full training epoch")
    p.add_argument("--no-parse", dest="parse", action="store_false", help="skip the per-image parse rows")
    p.add_argument("--no-train", dest="train", action="store_false", help="skip the training rows")
    p.add_argument("--no-scaling", dest="scaling", action="store_false", help="skip the scaling rows")
    p.add_argument("--no-methods", dest="methods", action="store_false", help="skip the unary methods' rows")
    p.add_argument("--no-people", dest="people", action="store_false", help="skip the people model's rows")
    p.add_argument("--no-memory", dest="memory", action="store_false", help="skip the memory probes")
    p.add_argument("--no-command", dest="command", action="store_false", help="skip the parse command's rows")
    p.add_argument("--command-images", type=int, default=10, help="photos of the parse command's whole run")
    p.add_argument("--command-repeat", type=int, default=5, help="timed runs of each parse command row")
    p.add_argument("--json", default="bench-results.json", help="where to write the figures")
    p.add_argument("--profile", action="store_true", help="also show where the full parse spends its time")
    p.add_argument(
        "--default-malloc",
        action="store_true",
        help="leave glibc's malloc settings as they are (what a program that does not call "
        "torchparse.allocator.keep_freed_memory gets)",
    )
    p.add_argument("--memory-probe", choices=["idle", "inference", "train"], help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark (see the module docstring); returns the exit status."""
    args = _parser().parse_args(argv)
    args.malloc = "glibc defaults" if args.default_malloc else ("tuned" if keep_freed_memory() else "unchanged")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device is available")
    if args.memory_probe:
        print(json.dumps(memory_probe(args.memory_probe, args)))
        return 0
    images, source = bench_images(args.parse_root, 16)
    header = _header(args, source)
    for key, value in header.items():
        print(f"# {key}: {value}")
    print(f"{'section':<10} {'what':<44} {'batch':>5}  {'median':>13} {'per image':>12} {'fastest':>11}  note")
    bench = Bench(args)
    figures = Path(args.json)

    def save() -> None:  # after every section, so that an interrupted run keeps what it measured
        figures.write_text(json.dumps({"header": header, "rows": bench.rows, **bench.extra}, indent=1))

    bench.yardstick()
    parser = human_parser(args.orientations, bench.device)
    if args.parse:
        bench.per_image(parser, images)
        save()
    if args.people:
        bench.people(images)
        save()
    if args.methods:
        bench.unary_methods(parser, images)
        save()
    if args.command:
        bench.command()
        save()
    if args.profile:
        bench.profile(parser, images[:1])
        save()
    if args.train:
        bench.training(parser, prepare(_examples(args.parse_root), parser.features))
        save()
    if args.scaling:
        bench.scaling(images)
        save()
    if args.memory:
        bench.memory()
    save()
    print(f"# figures written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
