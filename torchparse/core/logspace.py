"""Arithmetic on log-values that the semirings' plain reference, their fast paths and the
distribution share: logs and log-sum-exps that stay finite and differentiable where nothing is
supported, exponentials that never produce a subnormal, and the shifts that keep them in range.

Nothing here knows about messages or poses: the modules that do build on these.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "exp_normal",
    "exp_normal_",
    "finite_range",
    "finite_shift",
    "log_norm",
    "logsumexp_rows",
    "safe_log",
    "safe_logsumexp",
]


class _SafeLog(torch.autograd.Function):
    """``log(s)`` for ``s >= 0`` whose gradient at ``s == 0`` is 0 rather than ``nan``.

    A zero there is a state of zero probability: nothing downstream can depend on it.
    """

    @staticmethod
    def forward(ctx, s: Tensor) -> Tensor:  # type: ignore[override]
        ctx.save_for_backward(s)
        return torch.log(s)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (s,) = ctx.saved_tensors
        positive = s > 0
        return torch.where(positive, grad / torch.where(positive, s, torch.ones_like(s)), torch.zeros_like(s))


def safe_log(s: Tensor) -> Tensor:
    """Elementwise ``log`` of a non-negative tensor; zeros give ``-inf`` with zero gradient.

    Examples:
        >>> s = torch.tensor([0.0, 1.0], requires_grad=True)
        >>> y = safe_log(s)
        >>> y.sum().backward()
        >>> y.tolist(), s.grad.tolist()
        ([-inf, 0.0], [0.0, 1.0])
    """
    return _SafeLog.apply(s)


def exp_normal(z: Tensor) -> Tensor:
    """``exp(z)``, exactly 0 where it would be at or below about ``4.5 * finfo.tiny`` (subnormal or near it).

    Subnormal arithmetic runs tens of times slower on CPUs (a matrix product with a third of its
    entries subnormal: 34x), and so does ``exp`` of ``-inf`` or of values it underflows on (6-80x
    on this build): the arguments are clamped to a normal result and the clamped ones zeroed.
    The sums built from these values count what they lose in their accuracy thresholds.

    Examples:
        >>> z = torch.tensor([0.0, -100.0, -math.inf])
        >>> bool(torch.exp(z[1]) > 0), exp_normal(z).tolist()  # exp(-100) is subnormal in float32
        (True, [1.0, 0.0, 0.0])
    """
    tiny = torch.finfo(z.dtype).tiny
    return F.threshold(torch.exp(z.clamp_min(math.log(4 * tiny))), 4.5 * tiny, 0.0)


def exp_normal_(z: Tensor) -> Tensor:
    """:func:`exp_normal` in place (no gradient): one buffer, hot in the cache, for all three steps.

    Examples:
        >>> z = torch.tensor([0.0, -100.0, -math.inf])
        >>> exp_normal_(z) is z, z.tolist()
        (True, [1.0, 0.0, 0.0])
    """
    tiny = torch.finfo(z.dtype).tiny
    return F.threshold_(z.clamp_min_(math.log(4 * tiny)).exp_(), 4.5 * tiny, 0.0)


def finite_shift(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """The maximum of ``x`` over ``dims`` (kept as size-1 dims, no gradient), 0 where it is not
    finite: subtracted before an exponential, it keeps the largest term at 1.

    Examples:
        >>> finite_shift(torch.tensor([[1.0, 3.0], [-math.inf, -math.inf]]), 1).flatten().tolist()
        [3.0, 0.0]
    """
    shift = x.detach().amax(dim=dims, keepdim=True)
    return torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))


def safe_logsumexp(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """``logsumexp`` over ``dims`` that returns ``-inf`` (with zero gradient) for all ``-inf`` input.

    Examples:
        >>> out = safe_logsumexp(torch.tensor([[0.0, 0.0], [-math.inf, -math.inf]]), 1)
        >>> torch.allclose(out[0], torch.tensor(2.0).log()), out[1].item()
        (True, -inf)
    """
    shift = finite_shift(x, dims)
    total = exp_normal(x - shift).sum(dim=dims)
    return safe_log(total) + shift.reshape(total.shape)


def finite_range(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """``max - min`` of the finite values over ``dims`` (0 where there are none).

    Examples:
        >>> finite_range(torch.tensor([[1.0, -math.inf, 4.0], [-math.inf, -math.inf, -math.inf]]), (1,)).tolist()
        [3.0, 0.0]
    """
    x = x.detach()
    high = x.amax(dim=dims)
    low = torch.nan_to_num(x, neginf=float("inf")).amin(dim=dims)
    return torch.where(torch.isfinite(high) & torch.isfinite(low), high - low, torch.zeros_like(high))


def logsumexp_rows(rows: Tensor) -> Tensor:
    """``logsumexp`` over the last dim, ``-inf`` with zero gradient for rows that are all ``-inf``.

    Examples:
        >>> out = logsumexp_rows(torch.tensor([[0.0, 0.0], [-math.inf, -math.inf]]))
        >>> torch.allclose(out[0], torch.tensor(2.0).log()), out[1].item()
        (True, -inf)
    """
    best = rows.detach().amax(-1)
    supported = torch.isfinite(best)
    rows = torch.where(supported.unsqueeze(-1), rows, torch.zeros_like(rows))
    return torch.where(supported, torch.logsumexp(rows, -1), torch.full_like(best, float("-inf")))


def log_norm(total: Tensor, shift: Tensor) -> Tensor:
    """``log(total) + shift``, 0 where nothing is supported (so that log-marginals stay -inf, not NaN).

    Examples:
        >>> log_norm(torch.tensor([1.0, 0.0]), torch.tensor([2.0, 0.0])).tolist()
        [2.0, 0.0]
    """
    norm = safe_log(total) + shift
    return torch.where(torch.isfinite(norm), norm, torch.zeros_like(norm))
