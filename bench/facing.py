"""Can the person's facing be seen, and what does it buy? A small CNN is trained on upright crops
of the head and shoulders to tell a person facing the camera from one facing away, on LSP 1..900
and the LSP-extended images whose shoulders, hips, neck and head are labelled with a clear facing;
then each parse of the validation images of ``bench/decoding.py`` (PARSE 81..100 + mirrors, LSP
901..1000) has its arms and its legs relabelled left for right where the classifier's facing and
the parse's own (its shoulders, its hips) disagree. Prints the classifier's accuracy on crops from
the true joints and from the parse's, and strict PCP with and without the relabelling.

    python bench/facing.py                          # the shipped people model, 12 epochs
    python bench/facing.py --epochs 4 --limit 2000  # a quicker look
    python bench/facing.py --checkpoint runs/x/model.pt --repulsion 2 0.2 0.75 --mirror-test --save facing.pt

``--jitter`` moves the neck and head top of each training crop by up to that share of the head
length, so that the classifier learns from crops as imprecise as a parse's own.

Facing as in ``bench/sides.py``: +1 when the labelled left shoulder and hip lie on the image's
right of the torso axis (hips to shoulders), "clear" when the cross product exceeds
``--clear`` of the axis length squared. The crop is a square of 3 head lengths (neck to head top)
centred a quarter head length above the neck, turned so that the head points up, 64 x 64 pixels;
with ``--crop upper``, a square of 1.5 times the hips-to-head-top length about its midpoint (head,
arms and torso), 80 x 80 pixels.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from decoding import DATA, parser_of, validation_sets
from torch import nn

import torchparse as tp
from torchparse.core.skeleton import PARSE_MIRROR
from torchparse.data import ImageRange, LSPDataset, LSPExtendedDataset
from torchparse.evaluation.metrics import PARSE_STICKS, strict_pcp

CROP = 64
UPPER = 80
FACING_JOINTS = [2, 3, 8, 9, 12, 13]  # hips, shoulders, neck, head top
CROP_JOINTS = [2, 3, 12, 13]  # the joints that place a crop
ARMS, LEGS = list(range(6, 12)), list(range(6))


def upright_crop(image: np.ndarray, centre: np.ndarray, up: np.ndarray, side: float, size: int) -> np.ndarray:
    """The ``(size, size, 3)`` square of ``side`` pixels about ``centre``, turned so that ``up`` points up."""
    up = up / max(float(np.linalg.norm(up)), 1e-6)
    right = np.array([-up[1], up[0]])
    step = side / size
    columns = np.stack([right * step, -up * step], 1)  # crop pixel -> image offset
    origin = centre - columns @ np.array([size / 2, size / 2])
    warp = np.concatenate([columns, origin[:, None]], 1)
    flags = cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR
    return cv2.warpAffine(image, warp, (size, size), flags=flags, borderMode=cv2.BORDER_REPLICATE)


def head_crop(image: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """The upright ``(CROP, CROP, 3)`` crop of the head and shoulders of a pose ``(14, 2)``."""
    neck, top = joints[12].astype(np.float64), joints[13].astype(np.float64)
    length = max(float(np.linalg.norm(top - neck)), 4.0)
    centre = neck + 0.25 * length * (top - neck) / max(float(np.linalg.norm(top - neck)), 1e-6)
    return upright_crop(image, centre, top - neck, 3.0 * length, CROP)


def upper_crop(image: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """The upright ``(UPPER, UPPER, 3)`` crop of the head, arms and torso of a pose ``(14, 2)``: a
    square of 1.5 times the hips-to-head-top length about its midpoint."""
    hips, top = joints[2:4].astype(np.float64).mean(0), joints[13].astype(np.float64)
    length = max(float(np.linalg.norm(top - hips)), 8.0)
    return upright_crop(image, (hips + top) / 2, top - hips, 1.5 * length, UPPER)


def signed_facing(joints: np.ndarray, which: str = "both") -> np.ndarray:
    """Signed facing strength per pose ``(N, 14, 2)`` from the shoulders, the hips or both."""
    shoulders, hips = joints[:, 9] - joints[:, 8], joints[:, 3] - joints[:, 2]
    side = {"both": shoulders + hips, "shoulders": shoulders, "hips": hips}[which]
    axis = (joints[:, 8] + joints[:, 9]) / 2 - (joints[:, 2] + joints[:, 3]) / 2
    cross = axis[:, 0] * side[:, 1] - axis[:, 1] * side[:, 0]
    return cross / (np.linalg.norm(axis, axis=1) ** 2 + 1e-9)


def training_crops(
    limit: int | None, clear: float, jitter: float = 0.0, copies: int = 1, crop=head_crop
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``crop`` of each person with a clear, labelled facing and their labels; with ``jitter``,
    ``copies`` crops of each, their hips, neck and head top moved by up to ``jitter`` head lengths."""
    rng = np.random.default_rng(0)
    crops, labels = [], []
    lsp = ImageRange(LSPDataset(DATA / "lsp-train"), 0, 900)
    for dataset in (lsp, LSPExtendedDataset(DATA / "lspet", limit=limit)):
        for i in range(len(dataset)):
            example = dataset[i]
            strength = signed_facing(example.joints[None])[0]
            if not (np.asarray(example.labelled)[FACING_JOINTS].all() and abs(strength) > clear):
                continue
            if jitter <= 0:
                crops.append(crop(example.image, example.joints))
                labels.append(float(strength > 0))
                continue
            head = float(np.linalg.norm(example.joints[13] - example.joints[12]))
            for _ in range(copies):
                joints = example.joints.copy()
                joints[CROP_JOINTS] += rng.uniform(-jitter, jitter, (4, 2)) * max(head, 4.0)
                crops.append(crop(example.image, joints))
                labels.append(float(strength > 0))
    return as_input(np.stack(crops)), torch.tensor(labels)


def as_input(crops: np.ndarray) -> torch.Tensor:
    return torch.tensor(crops).permute(0, 3, 1, 2).float() / 255.0 - 0.5


def classifier(width: int) -> nn.Sequential:
    def block(cin: int, cout: int, stride: int) -> list[nn.Module]:
        return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]

    w = width
    layers = [*block(3, w, 1), *block(w, w, 2), *block(w, 2 * w, 2), *block(2 * w, 2 * w, 1)]
    layers += [*block(2 * w, 4 * w, 2), *block(4 * w, 4 * w, 2)]
    return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Dropout(0.3), nn.Linear(4 * w, 1))


def train(net: nn.Module, crops: torch.Tensor, labels: torch.Tensor, epochs: int, batch: int = 64) -> None:
    optimiser = torch.optim.AdamW(net.parameters(), 3e-3, weight_decay=5e-4)
    steps = epochs * (len(crops) // batch)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, 3e-3, total_steps=steps)
    for epoch in range(epochs):
        net.train()
        order = torch.randperm(len(crops))
        for start in range(0, len(order) - batch + 1, batch):
            index = order[start : start + batch]
            x = crops[index]
            # a mirror image faces the same way; colour and position jitter
            flip = torch.rand(len(index)) < 0.5
            x = torch.where(flip[:, None, None, None], x.flip(-1), x)
            x = x * (1 + 0.3 * (torch.rand(len(index), 3, 1, 1) - 0.5)) + 0.2 * (torch.rand(len(index), 1, 1, 1) - 0.5)
            shift = torch.randint(-4, 5, (2,))
            x = torch.roll(x, (int(shift[0]), int(shift[1])), (2, 3))
            loss = F.binary_cross_entropy_with_logits(net(x)[:, 0], labels[index])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
        logging.info("epoch %d: loss %.3f", epoch + 1, loss.item())


def logits(net: nn.Module, crops: torch.Tensor) -> np.ndarray:
    net.eval()
    with torch.no_grad():
        return ((net(crops)[:, 0] + net(crops.flip(-1))[:, 0]) / 2).numpy()


def relabelled(poses: np.ndarray, front: np.ndarray, sure: np.ndarray, geometry: float) -> np.ndarray:
    """Each pose's arms (legs) swapped left for right where its shoulders' (hips') facing, clearer
    than ``geometry``, disagrees with ``front`` on the images where the classifier is ``sure``."""
    out = poses.copy()
    for joints, which in ((ARMS, "shoulders"), (LEGS, "hips")):
        strength = signed_facing(poses, which)
        swap = sure & (np.sign(strength) != np.where(front, 1, -1)) & (np.abs(strength) > geometry)
        for j in joints:
            out[swap, j] = poses[swap, PARSE_MIRROR[j]]
    return out


def pcp(poses, truth, labelled) -> float:
    correct, valid = strict_pcp(poses, truth, PARSE_STICKS, labelled)
    return 100.0 * correct.sum() / valid.sum()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pretrained", default="people")
    p.add_argument("--epochs", type=int, default=12)
    p.add_argument("--width", type=int, default=32)
    p.add_argument("--limit", type=int, default=None, help="LSP-extended images read (default: all)")
    p.add_argument("--clear", type=float, default=0.15, help="the facing strength a training label needs")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--checkpoint", default=None, help="a train.py checkpoint instead of --pretrained")
    p.add_argument("--repulsion", type=float, nargs=3, default=None, metavar=("W", "R", "E"))
    p.add_argument("--mirror-test", action="store_true", help="the test-time mirror on (default: the model's own)")
    p.add_argument("--iterations", type=int, default=None)
    p.add_argument("--jitter", type=float, default=0.0, help="neck/head-top jitter, head lengths")
    p.add_argument("--copies", type=int, default=2, help="jittered copies of each crop")
    p.add_argument("--crop", choices=("head", "upper"), default="head", help="what the classifier sees")
    p.add_argument("--save", default=None, help="write the classifier's weights here")
    p.add_argument("--load", default=None, help="read the classifier's weights instead of training")
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    start = time.perf_counter()
    crop = {"head": head_crop, "upper": upper_crop}[args.crop]
    net = classifier(args.width)
    if args.load:
        net.load_state_dict(torch.load(args.load))
    else:
        crops, labels = training_crops(args.limit, args.clear, args.jitter, args.copies, crop)
        train(net, crops, labels, args.epochs)
        minutes = (time.perf_counter() - start) / 60
        print(f"classifier: {len(crops)} crops ({100 * labels.mean():.0f} % facing the camera), {minutes:.0f} min")
        if args.save:
            torch.save(net.state_dict(), args.save)
    parser = tp.pretrained(args.pretrained) if args.checkpoint is None else parser_of(args.checkpoint)
    parser.eval()
    if args.mirror_test:  # otherwise the model's own setting
        parser.mirror_test = True
    if args.repulsion is not None:
        weight, reach, exclusion = args.repulsion
        parser.repulsion = parser.edge_model.repulsion(weight=weight, reach=reach, exclusion=exclusion)
    for name, dataset in validation_sets(DATA, None).items():
        examples = [dataset[i] for i in range(len(dataset))]
        truth = np.stack([e.joints for e in examples])
        labelled = np.stack([e.labelled for e in examples])
        poses = np.stack([parser([e.image], iterations=args.iterations)[-1].map_joints[0] for e in examples])
        true_front = signed_facing(truth) > 0
        from_truth = logits(net, as_input(np.stack([crop(e.image, e.joints) for e in examples])))
        from_parse = logits(net, as_input(np.stack([crop(e.image, q) for e, q in zip(examples, poses, strict=True)])))
        print(
            f"{name}: facing accuracy {100 * np.mean((from_truth > 0) == true_front):.0f} % from the true joints' "
            f"crops, {100 * np.mean((from_parse > 0) == true_front):.0f} % from the parse's "
            f"(base rate {100 * max(true_front.mean(), 1 - true_front.mean()):.0f} %); "
            f"strict PCP {pcp(poses, truth, labelled):.1f} %"
        )
        for sure in (0.0, 1.0, 2.0):
            for geometry in (0.0, 0.1, 0.2):
                chosen = relabelled(poses, from_parse > 0, np.abs(from_parse) > sure, geometry)
                score = pcp(chosen, truth, labelled)
                print(f"  relabelled where |logit| > {sure}, facing strength > {geometry}: {score:.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
