"""What a large photo costs: ``ScaleSearch`` over a PARSE test image scaled up to a given size
(12 megapixels by default), each run in a fresh process, time and peak memory (resident set).

    python bench/photo.py                  # 12 MP, the people model, 3 runs of each cascade setting
    python bench/photo.py --megapixels 6 --runs 5 --pretrained parse --reparse-scales 1
    python bench/photo.py --canvas 4       # the photo in a canvas 4 times its size: a smaller person
    python bench/photo.py --people 4 --reparse-scales 1   # four PARSE test photos in a 2 x 2 grid, every person

Prints a table of medians (seconds and GiB) over the runs; run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

PARSE = Path(__file__).resolve().parents[2] / "shared" / "data" / "PARSE"

CHILD = r"""
import json, resource, sys, time
import cv2, numpy as np, torch
import torchparse as tp
torch.set_flush_denormal(True)
megapixels, name, image_paths, iterations = float(sys.argv[1]), sys.argv[2], sys.argv[3].split(","), int(sys.argv[4])
reparse, canvas, people, threads = int(sys.argv[5]) or None, int(sys.argv[6]), int(sys.argv[7]), int(sys.argv[8])
torch.set_num_threads(threads)
iterations = None if iterations < 0 else iterations
photos = [tp.data.read_rgb(path) for path in image_paths]
height = photos[0].shape[0]  # the photos side by side at one height, in rows of ceil(sqrt(n))
photos = [cv2.resize(p, (round(p.shape[1] * height / p.shape[0]), height)) for p in photos]
columns = int(np.ceil(np.sqrt(len(photos))))
rows = [photos[i:i + columns] for i in range(0, len(photos), columns)]
width = max(sum(p.shape[1] for p in row) for row in rows)
photo = np.concatenate([cv2.copyMakeBorder(np.concatenate(row, 1), 0, 0, 0, width - sum(p.shape[1] for p in row),
                                           cv2.BORDER_REPLICATE) for row in rows], 0)
h, w = photo.shape[:2]  # the person canvas times smaller beside the photo's height, edges replicated
photo = cv2.copyMakeBorder(photo, (canvas - 1) * h // 2, (canvas - 1) * h - (canvas - 1) * h // 2,
                           (canvas - 1) * w // 2, (canvas - 1) * w - (canvas - 1) * w // 2, cv2.BORDER_REPLICATE)
factor = (megapixels * 1e6 / (photo.shape[0] * photo.shape[1])) ** 0.5
size = (round(photo.shape[1] * factor), round(photo.shape[0] * factor))
photo = cv2.resize(photo, size, interpolation=cv2.INTER_LINEAR)
search = tp.ScaleSearch(tp.pretrained(name), reparse_scales=reparse)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
start = time.perf_counter()
if people:
    found = search.people(photo, people, iterations=iterations)
    summary = {"people": len(found), "scales": len(search.person_heights(photo.shape[:2])), "reparsed": "each person"}
else:
    found = search(photo, iterations=iterations)
    summary = {"scales": len(found.factors), "map_scale": int(found.map_scale[0]), "reparsed": found.reparsed.tolist()}
seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"seconds": seconds, "peak_gib": peak / 2**20, "before_gib": base / 2**20,
                  "size": list(photo.shape[:2]), **summary}))
"""


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--megapixels", type=float, default=12.0, help="photo size (default: %(default)s)")
    p.add_argument("--pretrained", default="people", help="shipped model (default: %(default)s)")
    p.add_argument("--iterations", type=int, default=None, help="region re-parses (default: the model's own)")
    p.add_argument("--runs", type=int, default=3, help="fresh processes (default: %(default)s)")
    p.add_argument(
        "--reparse-scales",
        type=int,
        nargs="+",
        default=[1, 0],
        help="ScaleSearch's cascade, each in turn (0: the re-parse at every scale) (default: 1 0)",
    )
    p.add_argument("--image", default=str(PARSE / "im0102.jpg"), help="the photo to scale up (default: %(default)s)")
    p.add_argument(
        "--canvas",
        type=int,
        default=1,
        help="set the photo in the middle of a canvas this many times its size first (edges replicated): its "
        "person N times smaller beside the photo's height (default: %(default)s)",
    )
    p.add_argument(
        "--people",
        type=int,
        default=0,
        help="N > 0: N PARSE test photos from --image on (im0102, im0103, ...) side by side in rows of ceil(sqrt(N)), "
        "every person found (ScaleSearch.people, at most N) (default: one photo, its single best figure)",
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    args = p.parse_args()
    if not Path(args.image).is_file():
        print(f"no photo at {args.image}: pass --image", file=sys.stderr)
        return 1
    images = [args.image]
    if args.people:
        first = int(Path(args.image).stem[2:])
        images = [str(Path(args.image).with_name(f"im{first + i:04d}.jpg")) for i in range(args.people)]
    rows: dict[int, list[dict]] = {k: [] for k in args.reparse_scales}
    for _ in range(args.runs):  # the settings in turn, so that a slow phase of the machine hits each
        for k in args.reparse_scales:
            command = [sys.executable, "-c", CHILD, str(args.megapixels), args.pretrained, ",".join(images)]
            iterations = -1 if args.iterations is None else args.iterations
            settings = [str(iterations), str(k), str(args.canvas), str(args.people), str(args.threads)]
            done = subprocess.run([*command, *settings], capture_output=True, text=True, check=True)
            rows[k].append(json.loads(done.stdout.strip().splitlines()[-1]))
    first = rows[args.reparse_scales[0]][0]
    what = f"{args.people} photos, every person ({first['people']} found)" if args.people else "one photo"
    print(
        f"ScaleSearch, {args.pretrained} model, {args.iterations} re-parse(s), {what}: {first['size'][1]} x "
        f"{first['size'][0]} ({args.megapixels:g} MP, canvas {args.canvas}x), {first['scales']} "
        f"scales, {args.threads} threads, {args.runs} fresh processes each"
    )
    print(f"{'':<44}{'median':>10}{'min':>10}{'max':>10}")
    for k, runs in rows.items():
        print("re-parse at every scale" if k == 0 else f"reparse_scales={k} (re-parsed: scales {runs[0]['reparsed']})")
        for key, label in (
            ("seconds", "  parse over scales (s)"),
            ("peak_gib", "  peak resident memory (GiB)"),
            ("before_gib", "    of which before the parse (GiB)"),
        ):
            values = [r[key] for r in runs]
            print(f"{label:<44}{statistics.median(values):>10.2f}{min(values):>10.2f}{max(values):>10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
