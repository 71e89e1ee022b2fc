"""The root's max-marginal (``PoseDistribution.root_max_scores``) and the best pose at given root
states (``best_poses``) against enumeration on tiny trees: the scores of part-based detections."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import DEVICES, TREES, brute_force, make_crf

import torchparse as tp


def _root_index(poses: torch.Tensor, shape) -> torch.Tensor:
    _, height, width = shape
    root = poses[:, 0]
    return (root[:, 0] * height + root[:, 1]) * width + root[:, 2]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("tree", sorted(TREES))
def test_root_max_scores_and_best_poses_match_enumeration(tree, dtype, device):
    crf = make_crf(tree, T=2, seed=3, dtype=dtype, device=device)
    features = torch.randn(1, 2, 3, 3, generator=torch.Generator().manual_seed(1), dtype=dtype).to(device)
    d = crf(features)
    poses, scores = brute_force(crf, features)
    shape = d.unaries.shape[2:]
    index = _root_index(poses, shape)
    # the best score of any pose with the root at each state
    want = torch.full((math.prod(shape),), -math.inf, dtype=scores.dtype, device=scores.device)
    want = want.scatter_reduce(0, index, scores, "amax")
    got = d.root_max_scores[0].flatten()
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    assert torch.allclose(got, want.to(got.dtype), atol=tol, rtol=0)
    # backtracking from every root state gives a pose there that reaches that score
    t, y, x = torch.meshgrid(*(torch.arange(n, device=device) for n in shape), indexing="ij")
    roots = torch.stack([t, y, x], -1).reshape(-1, 1, 3)
    best = d.best_poses(roots)
    assert torch.equal(best[:, 0, 0], roots[:, 0])
    found = tp.PoseDistribution(d.unaries.expand(len(roots), -1, -1, -1, -1), d.pairwise).score(best[:, 0])
    assert torch.allclose(found, want.to(found.dtype), atol=tol, rtol=0)


def test_the_best_root_is_the_map_poses_root():
    crf = make_crf("star", T=2, seed=5)
    d = crf(torch.randn(2, 2, 4, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64))
    flat = d.root_max_scores.flatten(1).argmax(1)
    _, height, width = d.unaries.shape[2:]
    root = torch.stack([flat // (height * width), (flat // width) % height, flat % width], -1)
    assert torch.equal(root, d.argmax[:, 0])
    assert torch.allclose(d.root_max_scores.flatten(1).amax(1), d.max_score)
    assert torch.equal(d.best_poses(root[None])[0], d.argmax)


def test_best_poses_refuses_bad_roots():
    d = make_crf("chain", T=2)(torch.randn(1, 2, 3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"roots must be a long tensor \(n, B=1, 3\)"):
        d.best_poses(torch.zeros(1, 3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"roots have y outside 0\.\.2"):
        d.best_poses(torch.tensor([[[0, 3, 0]]]))
