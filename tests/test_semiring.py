"""The semiring primitives against a direct reference, including long (blocked) lines."""

from __future__ import annotations

import math

import pytest
import torch

from torchparse.core.semiring import LogSemiring, MaxSemiring, Stage, exp_normal, reference_message, safe_logsumexp


def _reference_correlate(x, kernel, dim, starts, reduce):
    """out[b, t, p] = reduce_q kernel[q] + x[b, t, p + starts[t] + q] along dim, by explicit gathering."""
    xm = x.movedim(dim, -1)
    n, length = xm.shape[-1], kernel.shape[0]
    pos = torch.arange(n)[:, None] + torch.arange(length)[None, :]  # (n, L)
    pos = pos[None] + starts.view(-1, 1, 1)  # (T, n, L)
    inside = (pos >= 0) & (pos < n)
    out = torch.empty_like(xm)
    for ti in range(x.shape[1]):
        w = xm[:, ti][..., pos[ti].clamp(0, n - 1)]  # (B, other, n, L)
        w = torch.where(inside[ti], w + kernel, torch.tensor(float("-inf"), dtype=x.dtype))
        out[:, ti] = reduce(w)
    return out.movedim(-1, dim)


def _lse(w):
    m = w.amax(-1, keepdim=True)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    return (w - m).exp().sum(-1).log() + m.squeeze(-1)


SHAPES = [((2, 3, 300, 4), 2), ((2, 3, 5, 290), 3), ((1, 2, 7, 9), 2), ((1, 2, 7, 9), 3)]
# lines just past one and two blocks of 32 outputs
SHAPES += [((1, 3, 33, 2), 2), ((1, 3, 2, 65), 3)]


@pytest.mark.parametrize("shape,dim", SHAPES)
@pytest.mark.parametrize("scale", [1.0, 400.0])
@pytest.mark.parametrize("length", [11, 45])
def test_correlate_matches_reference(shape, dim, scale, length):
    g = torch.Generator().manual_seed(shape[dim] + length)
    x = torch.randn(shape, generator=g, dtype=torch.float64) * scale
    x[torch.rand(shape, generator=g) < 0.2] = float("-inf")
    kernel = torch.randn(length, generator=g, dtype=torch.float64)
    kernel[3] = float("-inf")
    starts = torch.tensor([-5, 0, 37][: shape[1]])
    got = LogSemiring.correlate(x, kernel, dim, starts)
    want = _reference_correlate(x, kernel, dim, starts, _lse)
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    torch.testing.assert_close(got[torch.isfinite(want)], want[torch.isfinite(want)], rtol=1e-12, atol=1e-9)
    got_max = MaxSemiring.correlate(x, kernel, dim, starts)
    assert torch.equal(got_max, _reference_correlate(x, kernel, dim, starts, lambda w: w.amax(-1)))


@pytest.mark.parametrize("dim", [2, 3])
def test_correlate_float32_over_a_wide_range_matches_float64(dim):
    """Windows spanning hundreds of nats underflow in float32 unless recomputed exactly."""
    g = torch.Generator().manual_seed(dim)
    x = torch.randn(2, 3, 70, 70, generator=g, dtype=torch.float64) * 300
    kernel = torch.randn(15, generator=g, dtype=torch.float64)
    starts = torch.tensor([-20, 3, 60])
    want = _reference_correlate(x, kernel, dim, starts, _lse)
    got = LogSemiring.correlate(x.float(), kernel.float(), dim, starts).double()
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    finite = torch.isfinite(want)
    torch.testing.assert_close(got[finite], want[finite], rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("scale", [1.0, 2000.0])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_circulant_matches_reference(scale, dtype):
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 6, 4, 5, generator=g, dtype=torch.float64) * scale
    x[torch.rand(x.shape, generator=g) < 0.3] = float("-inf")
    x[:, :, 0, :2] = float("-inf")  # pixels with no supported orientation, like a batch's padding
    w = torch.randn(6, generator=g, dtype=torch.float64)
    t = torch.arange(6)
    rolled = torch.stack([x[:, (j + t) % 6] + w.view(1, -1, 1, 1) for j in range(6)], 1)  # (B, j, d, H, W)
    want = safe_logsumexp(rolled, 2)
    got = LogSemiring.circulant(x.to(dtype), w.to(dtype)).double()
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    tol = 1e-12 if dtype == torch.float64 else 1e-6
    finite = torch.isfinite(want)
    torch.testing.assert_close(got[finite], want[finite], rtol=tol, atol=tol * scale)
    assert torch.equal(MaxSemiring.circulant(x, w), rolled.amax(2))


def test_correlate_gradient_has_no_nan_on_empty_windows():
    x = torch.full((1, 2, 6, 3), float("-inf"), dtype=torch.float64)
    x[0, 0, 0, 0] = 0.0
    x.requires_grad_(True)
    kernel = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    out = LogSemiring.correlate(x, kernel, 2, 0)
    safe_logsumexp(out, (1, 2, 3)).sum().backward()
    assert not x.grad.isnan().any() and not kernel.grad.isnan().any()
    assert x.grad[0, 0, 0, 0] == 1.0


def _stages(g, num_t):
    return [
        (1, torch.randn(num_t, generator=g, dtype=torch.float64), 0),
        (2, torch.randn(9, generator=g, dtype=torch.float64), torch.randint(-8, 3, (num_t,), generator=g)),
        (3, torch.randn(13, generator=g, dtype=torch.float64), torch.randint(-10, 4, (num_t,), generator=g)),
    ]


@pytest.mark.parametrize("case", ["ordinary", "padded", "wide float32", "empty image", "long lines"])
def test_fused_log_message_equals_the_stages_one_by_one(case):
    """LogSemiring.message fuses its stages in the exponential domain; the staged reference is
    checked against brute force above. Long lines take several banded products per stage."""
    g = torch.Generator().manual_seed(5)
    shape = (1, 4, 300, 261) if case == "long lines" else (3, 4, 40, 37)
    x = torch.randn(shape, generator=g, dtype=torch.float64) * 3
    if case == "padded":  # a batch's padding and a forbidden patch
        x[0, :, 30:] = float("-inf")
        x[1, :, :, 20:] = float("-inf")
        x[2, 1, 5:9, 5:9] = float("-inf")
    if case == "wide float32":
        x = x * 100
    if case == "empty image":
        x[1] = float("-inf")
    stages = _stages(g, 4)
    staged = [(d, k, s) for d, k, s in stages]
    want = LogSemiring.circulant(x, stages[0][1])
    want = LogSemiring.correlate(want, stages[1][1], 2, stages[1][2])
    want = LogSemiring.correlate(want, stages[2][1], 3, stages[2][2])
    dtype = torch.float32 if case == "wide float32" else torch.float64
    got = LogSemiring.message(x.to(dtype), [(d, k.to(dtype), s) for d, k, s in staged]).double()
    assert torch.equal(torch.isinf(got), torch.isinf(want))
    finite = torch.isfinite(want)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(got[finite], want[finite], rtol=tol, atol=tol * float(want[finite].abs().max()))
    assert torch.equal(MaxSemiring.message(x, staged), _max_staged(x, stages))


def test_stages_take_one_start_or_one_per_orientation():
    x = torch.randn(1, 3, 6, 5, dtype=torch.float64)
    kernel = torch.randn(4, dtype=torch.float64)
    per_t = LogSemiring.message(x, [Stage(2, kernel, [1, 1, 1])])
    torch.testing.assert_close(per_t, LogSemiring.correlate(x, kernel, 2, 1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(per_t, LogSemiring.correlate(x, kernel, 2, torch.tensor([1, 1, 1])))
    with pytest.raises(ValueError, match="one start or one per orientation"):
        LogSemiring.message(x, [(2, kernel, [0, 1])])
    with pytest.raises(ValueError, match="y \\(2\\) or x \\(3\\)"):
        Stage(0, kernel)


def _max_staged(x, stages):
    out = MaxSemiring.circulant(x, stages[0][1])
    out = MaxSemiring.correlate(out, stages[1][1], 2, stages[1][2])
    return MaxSemiring.correlate(out, stages[2][1], 3, stages[2][2])


def test_fused_log_message_gradient_has_no_nan_over_padding():
    g = torch.Generator().manual_seed(6)
    x = torch.randn(2, 4, 20, 18, generator=g, dtype=torch.float64)
    x[0, :, 12:] = float("-inf")
    x.requires_grad_(True)
    out = LogSemiring.message(x, _stages(g, 4))
    safe_logsumexp(out, (1, 2, 3)).sum().backward()
    assert not x.grad.isnan().any()
    assert float(x.grad[0, :, 12:].abs().sum()) == 0.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_exp_normal_is_exp_except_below_the_normal_range(dtype):
    info = torch.finfo(dtype)
    floor = math.log(info.tiny)
    z = torch.tensor([0.0, -1.0, -50.0, floor + 3.0, floor + 0.5, floor - 5.0, -1e4, float("-inf")], dtype=dtype)
    got = exp_normal(z)
    torch.testing.assert_close(got[:4], torch.exp(z[:4]), rtol=4 * info.eps, atol=0)
    assert torch.equal(got[4:], torch.zeros(4, dtype=dtype))  # subnormal or near it: exactly 0
    assert bool((got[got > 0] >= info.tiny).all())


def test_fused_float32_message_stays_accurate_far_below_the_maximum():
    """Each map's maximum is put e^headroom above 1: sums 100 nats below it are still normal
    floats (without that they underflowed at about 58 nats and were recomputed in float64)."""
    from torchparse.core.fastpaths import _fused_message, _headroom

    g = torch.Generator().manual_seed(11)
    x = torch.randn(1, 4, 30, 28, generator=g, dtype=torch.float64)
    x[:, :, :, 14:] -= 100.0  # half the map 100 nats down
    stages = [Stage(*s) for s in _stages(g, 4)]
    single = [Stage(s.dim, s.kernel.float(), s._start) for s in stages]
    assert _fused_message(x.float(), single, 0.0, False) is None  # unscaled, the far sums underflow
    fused = _fused_message(x.float(), single, _headroom(torch.float32, single), False)
    assert fused is not None
    want = x
    for stage in stages:
        want = LogSemiring.stage(want, stage)
    torch.testing.assert_close(fused.double(), want, rtol=1e-5, atol=1e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_message_does_not_overflow_where_every_term_is_the_maximum(dtype):
    """The largest possible sum: every term of every window at the map's maximum, weights all 1."""
    num_t, length = 8, 60
    x = torch.full((1, num_t, 70, 70), 5.0, dtype=dtype)
    flat = torch.zeros(length, dtype=dtype)
    stages = [Stage(1, torch.zeros(num_t, dtype=dtype)), Stage(2, flat, -30), Stage(3, flat, -30)]
    got = LogSemiring.message(x, stages)
    assert torch.isfinite(got).all()
    inside = got[0, 0, 30:40, 30:40]  # windows wholly on the grid
    torch.testing.assert_close(inside, torch.full_like(inside, 5.0 + math.log(num_t * length * length)))


def test_a_subclass_takes_the_reference_unless_it_names_a_fast_path():
    """A subclass may redefine the operations the fast paths build in: it is served by the
    reference (its own ``reduce``) unless its body names a fast path."""

    class Doubled(MaxSemiring):
        @staticmethod
        def reduce(x):
            return 2 * x.amax(-1)

    class Named(Doubled):
        fast_path = "max"

    x = torch.arange(10.0).view(1, 2, 1, 5)
    stages = [Stage(1, torch.zeros(2)), Stage(3, torch.zeros(2))]
    assert torch.equal(Doubled.message(x, stages), reference_message(Doubled, x, stages))
    assert torch.equal(Doubled.correlate(x, torch.zeros(2), 3, 0), 2 * MaxSemiring.correlate(x, torch.zeros(2), 3, 0))
    assert torch.equal(Named.message(x, stages), MaxSemiring.message(x, stages))
