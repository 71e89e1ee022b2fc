"""The two semirings of tree message passing, over tensors of log-values.

Both provide ``sum`` (the semiring sum over dimensions) and ``correlate`` (a 1-D semiring
correlation along one dimension). Message passing in :mod:`torchparse.crf` is written once and
runs in either: ``LogSemiring`` (log-sum-exp: partition function and marginals) or
``MaxSemiring`` (max: the most likely pose).

``correlate(x, kernel, dim, start, circular)`` returns ``out`` with
``out[..., p, ...] = (+)_q kernel[q] (x) x[..., p + start + q, ...]`` for ``q = 0..L-1``, where
positions outside ``0..N-1`` hold the semiring zero (``-inf``), or wrap around when ``circular``.
``start`` is an int, or a long tensor broadcastable to the shape of ``x`` without ``dim`` (one
start per line: this is how a per-orientation offset is applied).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LogSemiring", "MaxSemiring", "Semiring", "safe_log", "safe_logsumexp"]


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
    """Elementwise ``log`` of a non-negative tensor; zeros give ``-inf`` with zero gradient."""
    return _SafeLog.apply(s)


def _finite_shift(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    shift = x.detach().amax(dim=dims, keepdim=True)
    return torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))


def safe_logsumexp(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """``logsumexp`` over ``dims`` that returns ``-inf`` (with zero gradient) for all ``-inf`` input."""
    shift = _finite_shift(x, dims)
    total = torch.exp(x - shift).sum(dim=dims)
    return safe_log(total) + shift.reshape(total.shape)


def _extend(x: Tensor, start: int | Tensor, length: int, circular: bool) -> Tensor:
    """``x`` along its last dim at positions ``start .. start + length - 1`` (``-inf`` or wrapped outside).

    ``start`` is an int or a long tensor broadcastable to ``x.shape[:-1]``, one start per line.
    """
    n = x.shape[-1]
    if isinstance(start, Tensor):
        index = start.unsqueeze(-1) + torch.arange(length, device=x.device)
        if circular:
            index = index % n
        index = index.expand(*x.shape[:-1], length)
        taken = x.gather(-1, index.clamp(0, n - 1))
        if circular:
            return taken
        inside = (index >= 0) & (index < n)
        return torch.where(inside, taken, torch.full_like(taken, float("-inf")))
    if circular:
        return x.index_select(-1, (torch.arange(length, device=x.device) + start) % n)
    left, right = max(0, -start), max(0, start + length - n)
    padded = F.pad(x, (left, right), value=float("-inf")) if left or right else x
    return padded[..., start + left : start + left + length]


class Semiring:
    """Interface of the semirings used by message passing (see the module docstring)."""

    name = "semiring"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        raise NotImplementedError

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor, circular: bool = False) -> Tensor:
        raise NotImplementedError


class LogSemiring(Semiring):
    """Log-sum-exp semiring, exact in floating point whatever the range of the inputs.

    The correlation runs in the exponential domain (one ``conv1d``) after subtracting the maximum
    of each line; outputs whose sum came out too small to be accurate, which happens only when a
    line spans more than about 60 nats (float32) or 700 nats (float64), are recomputed exactly by
    a log-sum-exp over their window.
    """

    name = "log"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        return safe_logsumexp(x, dims)

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor, circular: bool = False) -> Tensor:
        x = x.movedim(dim, -1)
        n, length = x.shape[-1], kernel.shape[0]
        ext = _extend(x, start, n + length - 1, circular)
        shift = _finite_shift(ext, -1)
        kmax = _finite_shift(kernel, 0)
        lines = torch.exp(ext - shift).reshape(-1, 1, n + length - 1)
        weight = torch.exp(kernel - kmax).to(lines.dtype).view(1, 1, length)
        total = F.conv1d(lines, weight).reshape(x.shape)
        out = safe_log(total) + shift + kmax
        info = torch.finfo(x.dtype)
        inaccurate = total.detach() < length * info.tiny / info.eps
        if bool(inaccurate.any()):
            out = out.masked_scatter(inaccurate, _exact_windows(ext, kernel, inaccurate, n))
        return out.movedim(-1, dim)


def _exact_windows(ext: Tensor, kernel: Tensor, mask: Tensor, n: int) -> Tensor:
    """Log-sum-exp of ``kernel + window`` at the masked output positions, in mask order."""
    windows = ext.unfold(-1, kernel.shape[0], 1)[mask] + kernel
    best = windows.detach().amax(-1)
    supported = torch.isfinite(best)
    windows = torch.where(supported.unsqueeze(-1), windows, torch.zeros_like(windows))
    return torch.where(supported, torch.logsumexp(windows, -1), torch.full_like(best, float("-inf")))


class MaxSemiring(Semiring):
    """Max-plus semiring (values only; backtracking is done by the caller)."""

    name = "max"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        return x.amax(dim=dims)

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor, circular: bool = False) -> Tensor:
        x = x.movedim(dim, -1)
        n, length = x.shape[-1], kernel.shape[0]
        ext = _extend(x, start, n + length - 1, circular)
        out = ext[..., 0:n] + kernel[0]
        for q in range(1, length):  # a loop over kernel taps, each a whole-tensor op
            out = torch.maximum(out, ext[..., q : q + n] + kernel[q])
        return out.movedim(-1, dim)
