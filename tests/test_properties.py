"""Property-based tests: the inference invariants over random trees, grids, strides and potentials."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import brute_force

import torchparse as tp
from torchparse.core.semiring import LogSemiring, MaxSemiring

hypothesis = pytest.importorskip("hypothesis", reason="the property tests need hypothesis (pip install -e .[dev])")
st = hypothesis.strategies
given, settings = hypothesis.given, hypothesis.settings


@st.composite
def problems(draw):
    """A random TreeCRF with random potentials, features and forbidden states."""
    k = draw(st.integers(1, 4))
    parents = [-1] + [draw(st.integers(0, i - 1)) for i in range(1, k)]
    sizes = [(draw(st.integers(1, 5)), draw(st.integers(1, 3))) for _ in range(k)]
    num_t = draw(st.sampled_from([1, 2, 3, 4, 6]))
    angle_bin = draw(st.sampled_from([b for b in (1, 2, 3) if num_t % b == 0]))
    stride = draw(st.integers(1, 3))
    height, width = draw(st.integers(1, 14)), draw(st.integers(1, 14))
    bins = draw(st.sampled_from([1, 3, 5]))
    bin_size = draw(st.integers(1, 3))
    scale = draw(st.sampled_from([0.1, 1.0, 10.0, 300.0]))
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    seed = draw(st.integers(0, 2**16))
    skeleton = tp.Skeleton([f"p{i}" for i in range(k)], parents, sizes)
    crf = tp.TreeCRF(skeleton, 2, num_t, stride, bins, bin_size, angle_bin, unary_method="auto")
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in crf.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * scale)
        for part in crf.parts[1:]:
            part.set_mean_offset((torch.randn(2, generator=g) * 3).tolist())
    crf = crf.to(dtype)
    features = torch.randn(2, 2, height, width, generator=g).to(dtype)
    grid = crf.grid_size(height, width)
    unary = torch.zeros(2, k, num_t, *grid, dtype=dtype)
    unary[torch.rand(unary.shape, generator=g) < draw(st.sampled_from([0.0, 0.3, 0.9]))] = -math.inf
    return crf, features, unary


def _tolerance(dtype: torch.dtype, magnitude: float) -> float:
    return (1e-4 if dtype == torch.float32 else 1e-9) * max(1.0, magnitude)


@settings(max_examples=60, deadline=None)
@given(problems())
def test_marginals_are_distributions_and_nothing_is_nan(problem):
    crf, features, unary = problem
    out = crf(features, unary)
    assert not torch.isnan(out.log_partition).any() and not torch.isnan(out.marginals).any()
    assert not (out.log_partition == math.inf).any()
    sums = out.marginals.sum((2, 3, 4))
    supported = torch.isfinite(out.log_partition)
    tol = 1e-3 if features.dtype == torch.float32 else 1e-9
    torch.testing.assert_close(sums[supported], torch.ones_like(sums[supported]), rtol=0, atol=tol)
    assert bool((sums[~supported] == 0).all())


@settings(max_examples=60, deadline=None)
@given(problems())
def test_map_beats_every_sample_and_probabilities_are_at_most_one(problem):
    crf, features, unary = problem
    log_z = crf.log_partition(features, unary)
    hypothesis.assume(bool(torch.isfinite(log_z).all()))
    best = crf.map(features, unary)
    samples = crf.sample(features, 20, unary, generator=torch.Generator().manual_seed(0))
    best_score = crf.score(features, best, unary)
    tol = _tolerance(features.dtype, float(log_z.detach().abs().max()))
    for s in samples:
        score = crf.score(features, s, unary)
        assert bool(torch.isfinite(score).all()), "a sample landed on a forbidden state"
        assert bool((score <= best_score + tol).all())
        assert bool((crf.log_prob(features, s, unary) <= tol).all())
    assert bool((crf.log_prob(features, best, unary) <= tol).all())


@settings(max_examples=40, deadline=None)
@given(problems())
def test_log_partition_equals_enumeration_on_small_state_spaces(problem):
    crf, features, unary = problem
    phi = crf.unaries(features, unary)
    states = phi.shape[2] * phi.shape[3] * phi.shape[4]
    hypothesis.assume(states**crf.num_parts <= 20000)
    crf64 = crf.double()
    _, scores = brute_force(crf64, features[:1].double(), unary[:1].double())
    want = torch.logsumexp(scores, 0) if bool(torch.isfinite(scores).any()) else torch.tensor(-math.inf)
    got = crf64.log_partition(features[:1].double(), unary[:1].double())[0].detach()
    if math.isinf(float(want)):
        assert float(got) == -math.inf
    else:
        torch.testing.assert_close(got, want.to(got.dtype), rtol=1e-9, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 6),
    st.integers(1, 40),
    st.integers(1, 40),
    st.sampled_from([1.0, 50.0, 500.0]),
    st.sampled_from([0.0, 0.5]),
    st.integers(0, 2**16),
)
def test_fused_log_message_equals_the_stages_one_by_one(num_t, height, width, scale, forbidden, seed):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, num_t, height, width, generator=g, dtype=torch.float64) * scale
    x[torch.rand(x.shape, generator=g) < forbidden] = -math.inf
    stages = [
        (1, torch.randn(num_t, generator=g, dtype=torch.float64), 0),
        (
            2,
            torch.randn(int(torch.randint(1, 12, (1,), generator=g)), generator=g, dtype=torch.float64),
            torch.randint(-12, 4, (num_t,), generator=g),
        ),
        (
            3,
            torch.randn(int(torch.randint(1, 12, (1,), generator=g)), generator=g, dtype=torch.float64),
            torch.randint(-12, 4, (num_t,), generator=g),
        ),
    ]
    want = x
    for dim, kernel, start in stages:
        want = LogSemiring.circulant(want, kernel) if dim == 1 else LogSemiring.correlate(want, kernel, dim, start)
    got = LogSemiring.message(x, stages)
    assert torch.equal(torch.isinf(got), torch.isinf(want)) and not torch.isnan(got).any()
    finite = torch.isfinite(want)
    torch.testing.assert_close(got[finite], want[finite], rtol=1e-10, atol=1e-10 * max(1.0, scale))
    assert not torch.isnan(MaxSemiring.message(x, stages)).any()
