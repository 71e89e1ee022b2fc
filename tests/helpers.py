"""Shared helpers for the tests: tiny random models and brute-force enumeration."""

from __future__ import annotations

import itertools

import torch

import torchparse as tp

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

# (name, parents, part sizes)
TREES = {
    "chain": ([-1, 0, 1], [(2, 1), (2, 2), (1, 1)]),
    "star": ([-1, 0, 0, 0], [(2, 2), (1, 1), (2, 1), (1, 2)]),
    "branch": ([-1, 0, 1, 0], [(3, 1), (2, 1), (1, 2), (2, 2)]),
}


def make_crf(
    tree: str,
    T: int,
    stride: int = 1,
    C: int = 2,
    num_bins=3,
    bin_size=1,
    angle_bin_size=1,
    seed: int = 0,
    mu_scale: float = 1.0,
    dtype=torch.float64,
    device="cpu",
    **kwargs,
) -> tp.TreeCRF:
    """A TreeCRF with random filters, alphas and (non-zero) mean offsets."""
    parents, sizes = TREES[tree]
    sk = tp.Skeleton([f"p{i}" for i in range(len(parents))], parents, sizes)
    crf = tp.TreeCRF(
        sk,
        in_channels=C,
        num_orientations=T,
        stride=stride,
        num_bins=num_bins,
        bin_size=bin_size,
        angle_bin_size=angle_bin_size,
        **kwargs,
    )
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in crf.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.8)
        for part in crf.parts[1:]:
            part.set_mean_offset((torch.randn(2, generator=g) * mu_scale * stride).tolist())
    return crf.to(device=device, dtype=dtype)


def enumerate_poses(K: int, T: int, H: int, W: int) -> torch.Tensor:
    states = [(t, y, x) for t in range(T) for y in range(H) for x in range(W)]
    return torch.tensor(list(itertools.product(states, repeat=K)), dtype=torch.long)


def brute_force(crf: tp.TreeCRF, features: torch.Tensor, unary: torch.Tensor | None = None):
    """Score every pose of one image independently. Returns (poses, scores) on the CPU."""
    assert features.shape[0] == 1
    with torch.no_grad():
        return _brute_force(crf, features, unary)


def _brute_force(crf, features, unary):
    phi = crf.unaries(features, unary)
    _, K, T, H, W = phi.shape
    poses = enumerate_poses(K, T, H, W).to(phi.device)
    scores = torch.cat(
        [crf.distribution(phi.expand(len(chunk), -1, -1, -1, -1)).score(chunk) for chunk in poses.split(4096)]
    )
    return poses, scores


def brute_marginals(poses: torch.Tensor, scores: torch.Tensor, shape) -> torch.Tensor:
    """Marginals (K, T, H, W) from enumerated poses and their scores."""
    K, T, H, W = shape
    prob = (scores - torch.logsumexp(scores, 0)).exp()
    out = torch.zeros(K, T, H, W, dtype=scores.dtype, device=scores.device)
    for k in range(K):
        out[k].index_put_((poses[:, k, 0], poses[:, k, 1], poses[:, k, 2]), prob, accumulate=True)
    return out
