"""Inference without gradients runs its own code paths (steps in place, transposed
max-plus taps, a compiled max-plus kernel, messages scaled near the top of the float range): each
must give what the differentiable path gives, bit for bit except for that scaling."""

from __future__ import annotations

import math

import pytest
import torch
from helpers import make_crf

from torchparse.core import fastpaths
from torchparse.core.semiring import DeferredChecks, LogSemiring, MaxSemiring, Stage


def _stages(g: torch.Generator, num_t: int, dtype: torch.dtype) -> list[Stage]:
    return [
        Stage(1, torch.randn(num_t, generator=g, dtype=dtype)),
        Stage(2, torch.randn(9, generator=g, dtype=dtype), torch.randint(-8, 3, (num_t,), generator=g)),
        Stage(3, torch.randn(13, generator=g, dtype=dtype), torch.randint(-10, 4, (num_t,), generator=g)),
    ]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [3.0, 300.0])  # 300: float32 sums underflow, the wider retries run
def test_log_message_without_gradients_equals_the_differentiable_one(dtype, scale):
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 4, 23, 19, generator=g, dtype=dtype) * scale
    x[1, :, 15:] = float("-inf")
    stages = _stages(g, 4, dtype)
    with torch.no_grad():
        plain = LogSemiring.message(x, stages)
        deferred = DeferredChecks().semiring.message(x, stages)
    differentiable = LogSemiring.message(x.clone().requires_grad_(), stages).detach()
    # the same steps, but without gradients each map's maximum sits near the top of the float
    # range (not at 1): equal up to rounding, and -inf in the same places
    assert torch.equal(torch.isinf(plain), torch.isinf(differentiable))
    finite = torch.isfinite(differentiable)
    info = torch.finfo(dtype)  # the log of a sum near the top of the range is rounded on that scale
    atol = 4 * info.eps * (math.log(info.max) + 10 * scale)
    torch.testing.assert_close(plain[finite], differentiable[finite], rtol=4 * info.eps, atol=atol)
    if scale == 3.0:  # where every fused sum is accurate the deferred result is the same
        assert torch.equal(deferred, plain)


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_max_stage_without_gradients_equals_the_differentiable_one(dim, compiled, monkeypatch):
    """The compiled kernel where it is available, else the torch loops (along x on the
    transposed map)."""
    if not compiled:
        monkeypatch.setattr(fastpaths, "_compiled_fits", lambda x, stage: False)
    g = torch.Generator().manual_seed(dim)
    x = torch.randn(2, 5, 17, 21, generator=g)
    x[0, :, :, 12:] = float("-inf")
    if dim == 1:
        stage = Stage(1, torch.randn(5, generator=g))
    else:
        stage = Stage(dim, torch.randn(7, generator=g), torch.randint(-9, 4, (5,), generator=g))
    with torch.no_grad():
        plain = MaxSemiring.message(x, [stage])
    differentiable = MaxSemiring.message(x.clone().requires_grad_(), [stage]).detach()
    assert torch.equal(plain, differentiable)
    assert plain.is_contiguous()


@pytest.mark.parametrize("method", ["fft", "direct"])
def test_inference_forward_equals_the_differentiable_forward(method):
    """Unaries by FFT (parts of equal size sharing a grid) or directly (parts of equal size in one
    conv2d), each put into place as it comes, beliefs summed in place, marginals normalised in
    place."""
    crf = make_crf("star", T=4, stride=2, C=2, num_bins=3, bin_size=2, dtype=torch.float32, unary_method=method)
    g = torch.Generator().manual_seed(4)
    features = torch.randn(2, 2, 13, 11, generator=g)
    unary = torch.randn(2, 4, 4, 7, 6, generator=g)
    with torch.inference_mode():
        fast = crf(features, unary)
    slow = crf(features.clone().requires_grad_(), unary)
    assert torch.equal(fast.unaries, slow.unaries.detach())
    # the messages differ by rounding alone (see the test above)
    for name in ("log_partition", "marginals", "log_marginals"):
        torch.testing.assert_close(getattr(fast, name), getattr(slow, name).detach(), rtol=1e-5, atol=1e-5)
    # every part's own map, not the last part's copied over all of them
    assert not torch.equal(fast.unaries[:, 1], fast.unaries[:, 3])
