"""The two semirings of tree message passing, over ``(B, T, H, W)`` maps of log-values.

Both provide ``sum`` (the semiring sum over dimensions), ``correlate`` (a 1-D semiring
correlation along ``y`` or ``x``) and ``circulant`` (a circular one along the orientations).
Message passing in :mod:`torchparse.crf` is written once and runs in either: ``LogSemiring``
(log-sum-exp: partition function and marginals) or ``MaxSemiring`` (max: the most likely pose).

``correlate(x, kernel, dim, start)`` for ``dim`` 2 (y) or 3 (x) returns
``out[b, t, ..p..] = (+)_q kernel[q] (x) x[b, t, ..p + start[t] + q..]`` for ``q = 0..L-1``,
positions off the grid holding the semiring zero ``-inf``; ``start`` is an int or a long ``(T,)``
tensor (a per-orientation offset). ``circulant(x, w)`` returns
``out[b, j] = (+)_d w[d] (x) x[b, (j + d) mod T]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["LogSemiring", "MaxSemiring", "Semiring", "Stage", "safe_log", "safe_logsumexp"]

Stage = tuple[int, Tensor, "int | Tensor"]
"""One step of a message: ``(1, w, 0)`` circulant over orientations, ``(dim, kernel, start)`` correlation."""

# Outputs per block of a log-semiring correlation: the cost is linear in the line's length, and
# each block is shifted by the maximum of its own window (few outputs need the exact fallback).
_BLOCK = 32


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


def _finite_range(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """``max - min`` of the finite values over ``dims`` (0 where there are none)."""
    x = x.detach()
    high = x.amax(dim=dims)
    low = torch.nan_to_num(x, neginf=float("inf")).amin(dim=dims)
    return torch.where(torch.isfinite(high) & torch.isfinite(low), high - low, torch.zeros_like(high))


def _starts(start: int | Tensor, num_t: int, device: torch.device) -> Tensor:
    if isinstance(start, Tensor):
        return start.reshape(-1).to(device=device, dtype=torch.long).expand(num_t)
    return torch.full((num_t,), int(start), dtype=torch.long, device=device)


def _extend(x: Tensor, dim: int, start: int, length: int, fill: float = float("-inf")) -> Tensor:
    """``x`` along ``dim`` at positions ``start .. start + length - 1``, ``fill`` off the grid."""
    n = x.shape[dim]
    left, right = max(0, -start), max(0, start + length - n)
    if left or right:
        pad = [0, 0] * (x.dim() - 1 - dim) + [left, right]
        x = F.pad(x, pad, value=fill)
    return x.narrow(dim, start + left, length)


def _aligned(x: Tensor, dim: int, starts: Tensor, length: int, fill: float = float("-inf")) -> Tensor:
    """Per orientation ``t``: ``x`` along ``dim`` from ``starts[t]``, ``length`` long, ``fill`` off the grid."""
    low, high = int(starts.min()), int(starts.max())
    if low == high:
        return _extend(x, dim, low, length, fill)
    ext = _extend(x, dim, low, length + high - low, fill)
    shape = [1, -1, 1, 1]
    shape[dim] = length
    index = (starts - low).view(1, -1, 1, 1) + torch.arange(length, device=x.device).view(shape)
    sizes = list(ext.shape)
    sizes[dim] = length
    return ext.gather(dim, index.expand(sizes))


class Semiring:
    """Interface of the semirings used by message passing (see the module docstring)."""

    name = "semiring"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``."""
        raise NotImplementedError

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor) -> Tensor:
        """A 1-D semiring correlation along ``dim`` (see the module docstring)."""
        raise NotImplementedError

    @staticmethod
    def circulant(x: Tensor, w: Tensor) -> Tensor:
        """A circular semiring correlation over orientations (see the module docstring)."""
        raise NotImplementedError

    @classmethod
    def message(cls, x: Tensor, stages: Sequence[Stage]) -> Tensor:
        """The stages in order: ``(1, w, _)`` a circulant over orientations, ``(dim, kernel, start)``
        a correlation along ``dim`` 2 (y) or 3 (x)."""
        return _staged(cls, x, stages)


def _staged(semiring: type[Semiring], x: Tensor, stages: Sequence[Stage]) -> Tensor:
    for dim, kernel, start in stages:
        x = semiring.circulant(x, kernel) if dim == 1 else semiring.correlate(x, kernel, dim, start)
    return x


class LogSemiring(Semiring):
    """Log-sum-exp semiring, exact in floating point whatever the range of the inputs.

    Correlations run in the exponential domain, as banded matrix products over blocks of 32
    outputs, each block's window shifted by its own maximum (the circulant: each pixel's
    orientations by theirs). Outputs whose sum came out too small to be accurate (possible only
    where a window spans more than about 60 nats in float32, 700 in float64, or holds no finite
    value) are recomputed exactly by a log-sum-exp over their window (``-inf`` for an empty one).
    """

    name = "log"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``."""
        return safe_logsumexp(x, dims)

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor) -> Tensor:
        """A 1-D semiring correlation along ``dim`` (see the module docstring)."""
        dim = _check_dim(dim)
        n, length = x.shape[dim], kernel.shape[0]
        ext, pieces = _block_windows(x, dim, start, length, float("-inf"))
        block, window = min(n, _BLOCK), pieces.shape[-1]
        # Each block of outputs is computed from its own window, shifted by that window's maximum.
        peak = pieces.detach().amax(-1, keepdim=True)
        supported = torch.isfinite(peak)
        shift = torch.where(supported, peak, torch.zeros_like(peak))
        kmax = _finite_shift(kernel, 0)
        band = _band(torch.exp(kernel - kmax).to(x.dtype), block, window)  # (block, window)
        total = torch.exp(pieces - shift) @ band.t()  # (..., block) per block
        out = _join_blocks(safe_log(total) + shift + kmax, dim).narrow(dim, 0, n)
        info = torch.finfo(x.dtype)
        threshold = length * info.tiny / info.eps
        if bool(total.detach().amin() >= threshold):  # the usual case: every output accurate
            return out
        inaccurate = _join_blocks((total.detach() < threshold) & supported, dim).narrow(dim, 0, n)
        # windows holding only -inf (off the grid, over a batch's padding) are exactly -inf already
        inaccurate &= _supported_windows(ext, dim, n, length)
        if bool(inaccurate.any()):
            out = _exact_correlate(out, inaccurate, ext, kernel, dim)
        return out

    @classmethod
    def message(cls, x: Tensor, stages: Sequence[Stage]) -> Tensor:
        """All stages in the exponential domain at once, shifted by each map's maximum: one ``exp``
        and one ``log`` for the message. Where some output came out too small to be accurate (a
        map spanning more than about 60 nats in float32), the message is recomputed stage by
        stage, each stage exact; outputs with no finite term at all are exactly ``-inf`` already
        (found by running the stages on the indicator of finite values)."""
        peak = x.detach().amax((1, 2, 3), keepdim=True)
        shift = torch.where(torch.isfinite(peak), peak, torch.zeros_like(peak))
        total, offset, terms = torch.exp(x - shift), shift, 1
        spread = _finite_range(x, (1, 2, 3)).amax()
        for dim, kernel, start in stages:
            kmax = _finite_shift(kernel, 0)
            total = _linear_stage(total, torch.exp(kernel - kmax).to(x.dtype), dim, start)
            offset, terms = offset + kmax, terms * kernel.shape[0]
            spread = spread + _finite_range(kernel, (0,))
        out = safe_log(total) + offset
        info = torch.finfo(x.dtype)
        threshold = terms * info.tiny / info.eps
        # Every term is at least exp(-spread): if that is above the threshold nothing underflowed,
        # a zero sum has no finite term (exactly -inf) and every other sum is accurate.
        if bool(spread <= math.log(1 / threshold)) or bool(total.detach().amin() >= threshold):
            return out
        count = torch.isfinite(x).to(x.dtype)
        for dim, kernel, start in stages:
            count = _linear_stage(count, torch.isfinite(kernel).to(x.dtype), dim, start)
        if bool(((total.detach() < threshold) & (count > 0)).any()):
            return _staged(cls, x, stages)
        return out

    @staticmethod
    def circulant(x: Tensor, w: Tensor) -> Tensor:
        """A circular semiring correlation over orientations (see the module docstring)."""
        num_t = x.shape[1]
        peak = x.detach().amax(1, keepdim=True)
        supported = torch.isfinite(peak)  # a pixel with no finite orientation gives exactly -inf
        shift = torch.where(supported, peak, torch.zeros_like(peak))
        wmax = _finite_shift(w, 0)
        total = _linear_stage(torch.exp(x - shift), torch.exp(w - wmax).to(x.dtype), 1, 0)
        out = safe_log(total) + shift + wmax
        info = torch.finfo(x.dtype)
        threshold = num_t * info.tiny / info.eps
        if bool(total.detach().amin() >= threshold):  # the usual case: every output accurate
            return out
        inaccurate = (total.detach() < threshold) & supported
        if bool(inaccurate.any()):
            b, j, y, xx = inaccurate.nonzero().unbind(1)
            windows = x[b[:, None], torch.arange(num_t, device=x.device), y[:, None], xx[:, None]]
            exact = _logsumexp_rows(windows + w[_circulant_index(num_t, x.device)][j])
            out = out.index_put((b, j, y, xx), exact)
        return out


def _linear_stage(e: Tensor, weights: Tensor, dim: int, start: int | Tensor) -> Tensor:
    """One stage of a message on non-negative values ``e`` ``(B, T, H, W)`` (zero off the grid)."""
    if dim == 1:
        matrix = weights[_circulant_index(e.shape[1], e.device)]  # [j, i] = w[(i - j) mod T]
        return (matrix @ e.flatten(2)).view(e.shape)
    n = e.shape[dim]
    _, pieces = _block_windows(e, dim, start, weights.shape[0], 0.0)
    block, window = min(n, _BLOCK), pieces.shape[-1]
    # one 2-D product: matmul on the strided view itself would loop over its leading dims
    product = pieces.reshape(-1, window) @ _band(weights, block, window).t()
    return _join_blocks(product.view(*pieces.shape[:-1], block), dim).narrow(dim, 0, n)


def _block_windows(x: Tensor, dim: int, start: int | Tensor, length: int, fill: float) -> tuple[Tensor, Tensor]:
    """The line along ``dim`` aligned per orientation (``fill`` off the grid) and its windows for
    blocks of ``_BLOCK`` outputs: ``(ext, pieces)``, ``pieces`` with the blocks at ``dim`` and
    each window (``block + length - 1`` long) along the last dim."""
    n = x.shape[dim]
    block = min(n, _BLOCK)
    window = block + length - 1
    ext = _aligned(x, dim, _starts(start, x.shape[1], x.device), (-(-n // block) - 1) * block + window, fill)
    return ext, ext.unfold(dim, window, block)


def _circulant_index(num_t: int, device: torch.device) -> Tensor:
    t = torch.arange(num_t, device=device)
    return (t[None, :] - t[:, None]) % num_t


def _check_dim(dim: int) -> int:
    dim = dim % 4
    if dim not in (2, 3):
        raise ValueError(f"correlate runs along y (2) or x (3) of a (B, T, H, W) map, got dim {dim}")
    return dim


def _band(kernel: Tensor, rows: int, cols: int) -> Tensor:
    """``band[p, r] = kernel[r - p]`` (0 outside the kernel), ``(rows, cols)``."""
    q = torch.arange(cols, device=kernel.device)[None, :] - torch.arange(rows, device=kernel.device)[:, None]
    inside = (q >= 0) & (q < kernel.shape[0])
    return torch.where(inside, kernel[q.clamp(0, kernel.shape[0] - 1)], torch.zeros_like(kernel[:1]))


def _join_blocks(blocked: Tensor, dim: int) -> Tensor:
    """Per-block outputs back into lines: ``(B, T, H, n_b, b)`` -> ``(B, T, H, n_b*b)`` for ``dim``
    3, ``(B, T, n_b, W, b)`` -> ``(B, T, n_b*b, W)`` for ``dim`` 2."""
    b, t = blocked.shape[:2]
    if dim == 3:
        return blocked.reshape(b, t, blocked.shape[2], -1)
    return blocked.transpose(3, 4).reshape(b, t, -1, blocked.shape[3])


def _supported_windows(ext: Tensor, dim: int, n: int, length: int) -> Tensor:
    """Whether each output's window holds a finite value (integer window counts, exact)."""
    finite = torch.isfinite(ext.narrow(dim, 0, n + length - 1)).to(torch.int32).cumsum(dim)
    finite = F.pad(finite, [0, 0, 1, 0] if dim == 2 else [1, 0])
    return (finite.narrow(dim, length, n) - finite.narrow(dim, 0, n)) > 0


def _logsumexp_rows(rows: Tensor) -> Tensor:
    """``logsumexp`` over the last dim, ``-inf`` with zero gradient for rows that are all ``-inf``."""
    best = rows.detach().amax(-1)
    supported = torch.isfinite(best)
    rows = torch.where(supported.unsqueeze(-1), rows, torch.zeros_like(rows))
    return torch.where(supported, torch.logsumexp(rows, -1), torch.full_like(best, float("-inf")))


def _exact_correlate(out: Tensor, mask: Tensor, ext: Tensor, kernel: Tensor, dim: int) -> Tensor:
    """Replace the masked outputs of a correlation by an exact log-sum-exp over their windows."""
    b, t, y, x = mask.nonzero().unbind(1)
    q = torch.arange(kernel.shape[0], device=ext.device)
    if dim == 2:
        windows = ext[b[:, None], t[:, None], y[:, None] + q, x[:, None]]
    else:
        windows = ext[b[:, None], t[:, None], y[:, None], x[:, None] + q]
    return out.index_put((b, t, y, x), _logsumexp_rows(windows + kernel))


class MaxSemiring(Semiring):
    """Max-plus semiring (values only; backtracking is done by the caller)."""

    name = "max"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``."""
        return x.amax(dim=dims)

    @staticmethod
    def correlate(x: Tensor, kernel: Tensor, dim: int, start: int | Tensor) -> Tensor:
        """A 1-D semiring correlation along ``dim`` (see the module docstring)."""
        dim = _check_dim(dim)
        n, length = x.shape[dim], kernel.shape[0]
        ext = _aligned(x, dim, _starts(start, x.shape[1], x.device), n + length - 1)
        out = ext.narrow(dim, 0, n) + kernel[0]
        if out.requires_grad:
            for q in range(1, length):
                out = torch.maximum(out, ext.narrow(dim, q, n) + kernel[q])
            return out
        tap = torch.empty_like(out)
        for q in range(1, length):  # a loop over kernel taps, each a whole-map operation in place
            torch.add(ext.narrow(dim, q, n), kernel[q], out=tap)
            torch.maximum(out, tap, out=out)
        return out

    @staticmethod
    def circulant(x: Tensor, w: Tensor) -> Tensor:
        """A circular semiring correlation over orientations (see the module docstring)."""
        num_t = x.shape[1]
        # windows[b, j, y, x, d] = x[b, (j + d) mod T, y, x], a view of the orientations wrapped once
        windows = torch.cat([x, x[:, : num_t - 1]], 1).unfold(1, num_t, 1)
        return (windows + w).amax(-1)
