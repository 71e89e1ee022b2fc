"""gradcheck in float64 of log Z and the marginals w.r.t. filters, alphas, features and unaries."""

from __future__ import annotations

import pytest
import torch
from helpers import make_crf
from torch.autograd import gradcheck

CASES = [("chain", 3, 1, "direct"), ("branch", 4, 2, "direct"), ("star", 1, 1, "fft")]


def _inputs(case, seed=0):
    tree, T, stride, method = case
    crf = make_crf(tree, T, stride, num_bins=3, bin_size=1, seed=seed, mu_scale=0.6, unary_method=method)
    g = torch.Generator().manual_seed(seed)
    feats = torch.randn(2, 2, 3 * stride, 3 * stride, generator=g, dtype=torch.float64)
    weights = torch.randn(2, crf.num_parts, T, 3, 3, generator=g, dtype=torch.float64)
    return crf, feats, weights


def _functional(crf, names):
    """f(*params) -> (log Z, weighted marginals) with the named parameters substituted."""

    def run(feats, weights, *values):
        params = dict(zip(names, values, strict=True))
        out = torch.func.functional_call(crf, params, (feats,))
        return out.log_partition, (out.marginals * weights).sum((1, 2, 3, 4))

    return run


@pytest.mark.parametrize("case", CASES, ids=[f"{c[0]}-T{c[1]}-s{c[2]}-{c[3]}" for c in CASES])
@pytest.mark.parametrize("which", ["filter", "alpha", "features"])
def test_gradcheck(case, which):
    crf, feats, weights = _inputs(case)
    names = [n for n, _ in crf.named_parameters() if (which == "filter") == n.startswith("filter_bank.")]
    if which == "features":
        names = []
        feats.requires_grad_(True)
    values = [dict(crf.named_parameters())[n].detach().clone().requires_grad_(True) for n in names]
    assert gradcheck(_functional(crf, names), (feats, weights, *values), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_gradcheck_additive_unary_with_forbidden_states():
    crf, feats, weights = _inputs(CASES[0], seed=3)
    g = torch.Generator().manual_seed(3)
    unary = torch.randn(2, crf.num_parts, 3, 3, 3, generator=g, dtype=torch.float64)
    forbidden = unary < -1.0

    def run(u):
        u = u.masked_fill(forbidden, float("-inf"))
        out = crf(feats, u)
        return out.log_partition, (out.marginals * weights).sum((1, 2, 3, 4))

    assert gradcheck(run, (unary.requires_grad_(True),), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_alpha_gradient_is_expected_bin_count():
    """d log Z / d alpha_y[k] = P(child's y deviation falls in bin k), by brute force."""
    from helpers import brute_force

    crf, feats, _ = _inputs(CASES[0], seed=5)
    feats = feats[:1]
    part = crf.parts[2]
    (grad,) = torch.autograd.grad(crf.log_partition(feats).sum(), part.alpha_y)
    poses, scores = brute_force(crf, feats)
    prob = (scores - torch.logsumexp(scores, 0)).exp()
    (_ky, sy), _ = crf.pairwise().spatial_kernels(2)
    oy = part.offsets()[poses[:, 1, 0], 0]
    q = poses[:, 2, 1] - poses[:, 1, 1] - oy - sy
    ok = torch.isfinite(scores)
    expected = torch.zeros_like(grad).index_add(0, q[ok] // part.bin_size[0], prob[ok])
    torch.testing.assert_close(grad, expected, rtol=1e-9, atol=1e-12)
