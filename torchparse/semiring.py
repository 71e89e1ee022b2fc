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

A message is a sequence of such steps, each a :class:`Stage` (which keeps what the semirings
derive from it); ``message(x, stages)`` runs them in order, the log semiring fused in the
exponential domain with exactness checks (:class:`DeferredChecks` reads those once per pass).
"""

from __future__ import annotations

import contextvars
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from . import native

__all__ = [
    "DeferredChecks",
    "LogSemiring",
    "MaxSemiring",
    "Semiring",
    "Stage",
    "exp_normal",
    "safe_log",
    "safe_logsumexp",
]

# Outputs per block of a log-semiring correlation: the cost is linear in the line's length, and
# each block is shifted by the maximum of its own window (few outputs need the exact fallback).
_BLOCK = 32
# Outputs per banded product of a fused message stage (one shift for the whole map): long enough
# that the product runs near the machine's matmul rate, short enough that the band's zeros
# (``block * (block + L - 1)`` entries for ``block * L`` taps) stay a small overhead.
_LINEAR_BLOCK = 128
# Lines up to this long are multiplied by one dense ``(n, n)`` matrix per orientation instead
# (``n`` multiply-adds per output against ``block + L - 1``, and no aligned copy of the line:
# 3-4x faster on PARSE-size grids).
_DENSE_LINE = 160


class Stage:
    """One step of a message: ``Stage(1, w)`` a circulant over orientations with log-weights ``w``
    ``(T,)``; ``Stage(dim, kernel, start)`` a correlation along ``dim`` 2 (y) or 3 (x) with
    log-kernel ``kernel`` ``(L,)`` from ``start`` (an int, or one per orientation: a sequence or
    a long ``(T,)`` tensor). A tuple ``(dim, kernel, start)`` is accepted wherever a stage is.

    What the semirings derive from a stage (its starts and taps on the host, exponentiated
    weights, band matrices, gather indices) is computed once and kept on the object, so a part
    that keeps its stages while its parameters are unchanged rebuilds none of it, and message
    passing reads no value back from the device.
    """

    def __init__(self, dim: int, kernel: Tensor, start: int | Sequence[int] | Tensor = 0) -> None:
        self.dim = 1 if dim % 4 == 1 else _check_dim(dim)
        self.kernel = kernel
        self._start = start
        self._cache: dict = {}

    @classmethod
    def of(cls, stage: Stage | tuple) -> Stage:
        """``stage`` itself, or the stage of a tuple ``(dim, kernel, start)``."""
        return stage if isinstance(stage, Stage) else cls(*stage)

    def __len__(self) -> int:
        return self.kernel.shape[-1]

    @property
    def batched(self) -> bool:
        """Whether the kernel has one row per image, ``(B, L)`` (the fast paths serve ``(L,)`` only)."""
        return self.kernel.dim() == 2

    def cached(self, key: tuple, make, size: tuple = ()):
        """``make()``, computed once per ``key``; for values that depend on a map's ``size`` only
        the last size's is kept (images of many sizes would otherwise pile them up)."""
        kept = self._cache.get(key)
        if kept is None or kept[0] != size:
            kept = self._cache[key] = (size, make())
        return kept[1]

    def starts(self, num_t: int) -> tuple[int, ...]:
        """The first offset of every orientation's window, host ints."""

        def make() -> tuple[int, ...]:
            start = self._start
            if isinstance(start, Tensor):
                start = start.reshape(-1).tolist()
            elif isinstance(start, int) or not isinstance(start, Sequence):
                start = [int(start)]
            values = tuple(int(v) for v in start)
            if len(values) == 1:
                return values * num_t
            if len(values) != num_t:
                raise ValueError(f"a stage needs one start or one per orientation ({num_t}), got {len(values)}")
            return values

        return self.cached(("starts", num_t), make)

    @property
    def shift(self) -> Tensor:
        """The largest finite log-weight (0 if none): weights are exponentiated relative to it."""
        return self.cached(("shift",), lambda: _finite_shift(self.kernel, 0))

    @property
    def spread(self) -> Tensor:
        """``max - min`` of the finite log-weights."""
        return self.cached(("spread",), lambda: _finite_range(self.kernel, (0,)))

    @property
    def taps(self) -> list[float]:
        """The log-weights on the host (max-plus loops over them)."""
        return self.cached(("taps",), lambda: self.kernel.detach().tolist())

    def weights(self, kind: str, dtype: torch.dtype) -> Tensor:
        """``"exp"``: ``exp(kernel - shift)``; ``"finite"``: 1 where the kernel is finite, else 0."""

        def make() -> Tensor:
            if kind == "exp":
                return exp_normal((self.kernel - self.shift).to(dtype))
            return torch.isfinite(self.kernel).to(dtype)

        return self.cached(("weights", kind, dtype), make)

    def band(self, kind: str, dtype: torch.dtype, rows: int, cols: int) -> Tensor:
        """``band[p, r] = weights[r - p]`` (0 outside the kernel), ``(rows, cols)``."""
        return self.cached(("band", kind, dtype), lambda: _band(self.weights(kind, dtype), rows, cols), (rows, cols))

    def line_matrix(self, kind: str, dtype: torch.dtype, n: int, num_t: int) -> Tensor:
        """The correlation along a line of ``n`` cells as one matrix per orientation, ``(T, n, n)``:
        ``[t, p, r] = weights[r - p - start_t]`` for dim 2 (left-multiplies the line), its
        transpose for dim 3 (right-multiplies); 0 off the kernel."""

        def make() -> Tensor:
            weights = self.weights(kind, dtype)
            starts = torch.tensor(self.starts(num_t), device=weights.device)
            cells = torch.arange(n, device=weights.device)
            q = cells[None, None, :] - cells[None, :, None] - starts[:, None, None]  # (T, p, r)
            inside = (q >= 0) & (q < len(self))
            matrix = torch.where(inside, weights[q.clamp(0, len(self) - 1)], torch.zeros_like(weights[:1]))
            return matrix if self.dim == 2 else matrix.transpose(1, 2).contiguous()

        return self.cached(("line", kind, dtype), make, (n, num_t))

    def circulant_matrix(self, kind: str, dtype: torch.dtype) -> Tensor:
        """``matrix[j, i] = weights[(i - j) mod T]``, ``(T, T)``."""
        weights = self.weights(kind, dtype)
        return self.cached(("circulant", kind, dtype), lambda: weights[_circulant_index(len(self), weights.device)])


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


# Values that the semirings' exponentials flush to 0 are below _FLUSH * tiny; each accuracy
# threshold below counts what that loses (a term, a kernel weight or a stage's sum each lose
# less than that), so it is _FLUSH times larger than for exact arithmetic.
_FLUSH = 16


def exp_normal(z: Tensor) -> Tensor:
    """``exp(z)``, exactly 0 where it would be below ``4 * finfo.tiny`` (subnormal or near it).

    Subnormal arithmetic runs tens of times slower on CPUs (a matrix product with a third of its
    entries subnormal: 34x), and so does ``exp`` of ``-inf`` or of values it underflows on (6-80x
    on this build): the arguments are clamped to a normal result and the clamped ones zeroed.
    The sums built from these values count what they lose in their accuracy thresholds.
    """
    tiny = torch.finfo(z.dtype).tiny
    return F.threshold(torch.exp(z.clamp_min(math.log(4 * tiny))), 4.5 * tiny, 0.0)


def _exp_normal_(z: Tensor) -> Tensor:
    """:func:`exp_normal` in place (no gradient): one buffer, hot in the cache, for all three steps."""
    tiny = torch.finfo(z.dtype).tiny
    return F.threshold_(z.clamp_min_(math.log(4 * tiny)).exp_(), 4.5 * tiny, 0.0)


def _needs_grad(*tensors: Tensor) -> bool:
    """Whether autograd records an operation on ``tensors`` (else it may run in place)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _differentiable(x: Tensor, stages: Sequence[Stage]) -> bool:
    return _needs_grad(x, *(stage.kernel for stage in stages))


def _finite_shift(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    shift = x.detach().amax(dim=dims, keepdim=True)
    return torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))


def safe_logsumexp(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """``logsumexp`` over ``dims`` that returns ``-inf`` (with zero gradient) for all ``-inf`` input."""
    shift = _finite_shift(x, dims)
    total = exp_normal(x - shift).sum(dim=dims)
    return safe_log(total) + shift.reshape(total.shape)


def _finite_range(x: Tensor, dims: tuple[int, ...]) -> Tensor:
    """``max - min`` of the finite values over ``dims`` (0 where there are none)."""
    x = x.detach()
    high = x.amax(dim=dims)
    low = torch.nan_to_num(x, neginf=float("inf")).amin(dim=dims)
    return torch.where(torch.isfinite(high) & torch.isfinite(low), high - low, torch.zeros_like(high))


def _extend(x: Tensor, dim: int, start: int, length: int, fill: float = float("-inf")) -> Tensor:
    """``x`` along ``dim`` at positions ``start .. start + length - 1``, ``fill`` off the grid."""
    n = x.shape[dim]
    left, right = max(0, -start), max(0, start + length - n)
    if left or right:
        pad = [0, 0] * (x.dim() - 1 - dim) + [left, right]
        x = F.pad(x, pad, value=fill)
    return x.narrow(dim, start + left, length)


def _aligned(x: Tensor, stage: Stage, length: int, fill: float = float("-inf"), dim: int | None = None) -> Tensor:
    """Per orientation ``t``: ``x`` along the stage's dim (or ``dim``) from its start for ``t``,
    ``length`` long, ``fill`` off the grid."""
    dim = stage.dim if dim is None else dim
    starts = stage.starts(x.shape[1])
    low, high = min(starts), max(starts)
    if low == high:
        return _extend(x, dim, low, length, fill)
    ext = _extend(x, dim, low, length + high - low, fill)

    def make() -> Tensor:
        shape = [1, -1, 1, 1]
        shape[dim] = length
        offsets = torch.tensor(starts, device=x.device) - low
        return offsets.view(1, -1, 1, 1) + torch.arange(length, device=x.device).view(shape)

    index = stage.cached(("index", x.device, dim), make, (length,))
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

    @classmethod
    def correlate(cls, x: Tensor, kernel: Tensor, dim: int, start: int | Tensor) -> Tensor:
        """A 1-D semiring correlation along ``dim`` (see the module docstring)."""
        return cls.stage(x, Stage(dim, kernel, start))

    @classmethod
    def circulant(cls, x: Tensor, w: Tensor) -> Tensor:
        """A circular semiring correlation over orientations (see the module docstring)."""
        return cls.stage(x, Stage(1, w))

    @staticmethod
    def reduce(x: Tensor) -> Tensor:
        """The semiring sum over the last dim (the plain reference of every operation)."""
        raise NotImplementedError

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` states per row of log-scores ``(N, S)`` as the semiring picks them: long ``(N, n)``."""
        raise NotImplementedError

    @staticmethod
    def stage(x: Tensor, stage: Stage) -> Tensor:
        """One stage, a circulant or a correlation, exact."""
        raise NotImplementedError

    @classmethod
    def message(cls, x: Tensor, stages: Sequence[Stage | tuple]) -> Tensor:
        """The stages in order (:class:`Stage` objects or tuples ``(dim, kernel, start)``)."""
        return _staged(cls, x, [Stage.of(stage) for stage in stages])


def _staged(semiring: type[Semiring], x: Tensor, stages: Sequence[Stage]) -> Tensor:
    for stage in stages:
        x = reference_stage(semiring, x, stage) if stage.batched else semiring.stage(x, stage)
    return x


def reference_stage(semiring: type[Semiring], x: Tensor, stage: Stage) -> Tensor:
    """One stage by its definition (see the module docstring): every window gathered, its terms
    added and reduced by ``semiring.reduce``. Slow and memory-hungry (a ``(B, T, H, W, L)``
    tensor), exact, and the only path for kernels with a batch dimension ``(B, L)``."""
    if stage.dim == 1:
        num_t = x.shape[1]
        windows = torch.cat([x, x[:, : num_t - 1]], 1).unfold(1, num_t, 1)  # [b, j, .., d] = x[b, (j + d) mod T]
    else:
        n, length = x.shape[stage.dim], len(stage)
        windows = _aligned(x, stage, n + length - 1).unfold(stage.dim, length, 1)
    kernel = stage.kernel.to(x.dtype)
    if stage.batched:
        kernel = kernel.view(kernel.shape[0], 1, 1, 1, -1)
    return semiring.reduce(windows + kernel)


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
    def reduce(x: Tensor) -> Tensor:
        """``logsumexp`` over the last dim (``-inf``, with zero gradient, for an all ``-inf`` row)."""
        return _logsumexp_rows(x)

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` states per row drawn with probability ``exp(scores)`` (normalised), by inverting
        the cumulative sum: long ``(N, n)``.

        (``torch.multinomial`` draws one exponential per state and row, far slower for wide rows.)
        States of zero weight are never drawn: the first state whose cumulative weight exceeds
        ``u`` has positive weight.
        """
        weights = torch.exp(scores - scores.amax(1, keepdim=True)).to(torch.float64)
        cdf = weights.cumsum(1)
        u = torch.rand(scores.shape[0], n, generator=generator, dtype=torch.float64, device=scores.device)
        index = torch.searchsorted(cdf, u * cdf[:, -1:], right=True)
        return index.clamp_max(scores.shape[1] - 1)

    @staticmethod
    def stage(x: Tensor, stage: Stage) -> Tensor:
        """One stage, a circulant or a correlation, exact."""
        return _log_circulant(x, stage) if stage.dim == 1 else _log_correlate(x, stage)

    @classmethod
    def message(cls, x: Tensor, stages: Sequence[Stage | tuple]) -> Tensor:
        """All stages in the exponential domain at once, each map's maximum shifted to near the top
        of the float range (:func:`_headroom`): one ``exp`` and one ``log`` for the message.
        Where some output came out too small to be accurate (a window more than about 130 nats
        below the map's maximum in float32), the message is computed again in float64 (about
        1300 nats), and beyond that stage by stage, each stage
        exact; outputs with no finite term at all are exactly ``-inf`` already (found by running
        the stages on the indicator of finite values).

        Inside :class:`DeferredChecks` the fused result is returned as it is and whether it is
        accurate is recorded on the device instead (no value is read back)."""
        stages = [Stage.of(stage) for stage in stages]
        if any(stage.batched for stage in stages):
            return _staged(cls, x, stages)
        checks = _DEFERRED.get()
        if checks is not None:
            total, offset, threshold = _fused_total(x, stages)
            checks.record(_underflowed(x, stages, total, threshold))
            return _logged(total, offset)
        wider = x.dtype != torch.float64
        out = _fused_message(x, stages, zeros_may_be_exact=not wider)
        if out is None and wider:
            wide = _fused_message(x.double(), stages, zeros_may_be_exact=True)
            out = None if wide is None else wide.to(x.dtype)
        return _staged(cls, x, stages) if out is None else out


class DeferredChecks:
    """A context in which :meth:`LogSemiring.message` reads nothing back from the device.

    Each message's accuracy test is kept as a device flag; :meth:`inaccurate` then reads them
    all at once (one synchronisation for a whole pass), and the caller recomputes the pass
    outside the context where some message was not accurate. Message passing on a GPU runs this
    way (see :class:`~torchparse.crf.TreeCRF`)."""

    def __init__(self) -> None:
        self.flags: list[Tensor] = []
        self._token = None

    def __enter__(self) -> DeferredChecks:
        self._token = _DEFERRED.set(self)
        return self

    def __exit__(self, *exc) -> None:
        _DEFERRED.reset(self._token)

    def record(self, inaccurate: Tensor) -> None:
        """Keep one message's flag (a 0-d bool tensor)."""
        self.flags.append(inaccurate)

    def inaccurate(self) -> bool:
        """Whether any message recorded so far was not accurate (reads the flags)."""
        return bool(torch.stack(self.flags).any()) if self.flags else False


_DEFERRED: contextvars.ContextVar[DeferredChecks | None] = contextvars.ContextVar("deferred_checks", default=None)


def _fused_total(x: Tensor, stages: list[Stage]) -> tuple[Tensor, Tensor, float]:
    """The fused message's sums in the exponential domain, their log-offset and their accuracy
    threshold: the message is ``_logged(total, offset)``; a sum at or above the threshold is
    accurate, one below it only if it has no finite term at all (then it is 0, the message
    exactly ``-inf``)."""
    peak = x.detach().amax((1, 2, 3), keepdim=True)
    shift = torch.where(torch.isfinite(peak), peak - _headroom(x, stages), torch.zeros_like(peak))
    info = torch.finfo(x.dtype)
    threshold = _FLUSH * math.prod(len(stage) for stage in stages) * info.tiny / info.eps
    offset = shift
    for stage in stages:
        offset = offset + stage.shift.to(x.dtype)
    if not _differentiable(x, stages):  # the same steps in place: fewer passes over memory
        total = _exp_normal_(x - shift)
        for stage in stages:
            total = F.threshold_(_linear_stage(total, stage, "exp"), info.tiny, 0.0)
        return total, offset, threshold
    total = exp_normal(x - shift)
    for stage in stages:
        # subnormal sums are flushed too: each loses less than `tiny`, counted in the threshold
        total = F.threshold(_linear_stage(total, stage, "exp"), info.tiny, 0.0)
    return total, offset, threshold


def _headroom(x: Tensor, stages: list[Stage]) -> float:
    """How far above 1 (in nats) the fused message puts each map's maximum: without gradients as
    far as the largest float allows for a sum of all the terms of a window (each at most that
    maximum), so that the sums of values far below it underflow as late as possible (about 130
    nats below the maximum in float32 instead of 58). With gradients 0: the backward pass divides
    by these sums, and scaled up they made its intermediate gradients subnormal (a training step
    ran 4x slower)."""
    if _differentiable(x, stages):
        return 0.0
    terms = math.prod(len(stage) for stage in stages)
    return max(0.0, math.log(torch.finfo(x.dtype).max) - math.log(terms) - 2.0)


def _logged(total: Tensor, offset: Tensor) -> Tensor:
    """``log(total) + offset``; without gradients in place (``total`` is then used up)."""
    if _needs_grad(total):
        return safe_log(total) + offset
    return total.log_().add_(offset)


def _underflowed(x: Tensor, stages: list[Stage], total: Tensor, threshold: float) -> Tensor:
    """Whether some sum of the fused message is too small to be accurate although it has a
    finite term (0-d bool; the terms are counted exactly by running the stages on the indicator
    of finite values)."""
    count = torch.isfinite(x).to(x.dtype)
    for stage in stages:
        count = _linear_stage(count, stage, "finite")
    return ((total.detach() < threshold) & (count > 0)).any()


def _fused_message(x: Tensor, stages: list[Stage], zeros_may_be_exact: bool) -> Tensor | None:
    """:meth:`LogSemiring.message` in one pass, or ``None`` where some output is not accurate
    (any output too small, unless ``zeros_may_be_exact`` and those outputs have no finite term)."""
    total, offset, threshold = _fused_total(x, stages)
    return _logged(total, offset) if _accurate(x, stages, total, threshold, zeros_may_be_exact) else None


def _accurate(x: Tensor, stages: list[Stage], total: Tensor, threshold: float, zeros_may_be_exact: bool) -> bool:
    """Whether every sum ``total`` of the fused message is accurate (see :func:`_fused_message`)."""
    if bool(total.detach().amin() >= threshold):  # the usual case: every sum accurate
        return True
    # Every term is at least exp(headroom - spread): if that is above the threshold nothing
    # underflowed, a zero sum has no finite term (exactly -inf) and every other sum is accurate.
    spread = _finite_range(x, (1, 2, 3)).amax() + sum(stage.spread for stage in stages)
    if bool(spread <= _headroom(x, stages) + math.log(1 / threshold)):
        return True
    return zeros_may_be_exact and not bool(_underflowed(x, stages, total, threshold))


def _log_correlate(x: Tensor, stage: Stage) -> Tensor:
    dim, kernel = stage.dim, stage.kernel
    n, length = x.shape[dim], len(stage)
    ext, pieces = _block_windows(x, stage, float("-inf"))
    block, window = min(n, _BLOCK), pieces.shape[-1]
    # Each block of outputs is computed from its own window, shifted by that window's maximum.
    peak = pieces.detach().amax(-1, keepdim=True)
    supported = torch.isfinite(peak)
    shift = torch.where(supported, peak, torch.zeros_like(peak))
    band = stage.band("exp", x.dtype, block, window)
    total = exp_normal(pieces - shift) @ band.t()  # (..., block) per block
    out = _join_blocks(safe_log(total) + shift + stage.shift, dim).narrow(dim, 0, n)
    info = torch.finfo(x.dtype)
    threshold = _FLUSH * length * info.tiny / info.eps
    if bool(total.detach().amin() >= threshold):  # the usual case: every output accurate
        return out
    inaccurate = _join_blocks((total.detach() < threshold) & supported, dim).narrow(dim, 0, n)
    # windows holding only -inf (off the grid, over a batch's padding) are exactly -inf already
    inaccurate &= _supported_windows(ext, dim, n, length)
    if bool(inaccurate.any()):
        out = _exact_correlate(out, inaccurate, ext, kernel, dim)
    return out


def _log_circulant(x: Tensor, stage: Stage) -> Tensor:
    num_t, w = x.shape[1], stage.kernel
    peak = x.detach().amax(1, keepdim=True)
    supported = torch.isfinite(peak)  # a pixel with no finite orientation gives exactly -inf
    shift = torch.where(supported, peak, torch.zeros_like(peak))
    total = _linear_stage(exp_normal(x - shift), stage, "exp")
    out = safe_log(total) + shift + stage.shift
    info = torch.finfo(x.dtype)
    threshold = _FLUSH * num_t * info.tiny / info.eps
    if bool(total.detach().amin() >= threshold):  # the usual case: every output accurate
        return out
    inaccurate = (total.detach() < threshold) & supported
    if bool(inaccurate.any()):
        b, j, y, xx = inaccurate.nonzero().unbind(1)
        windows = x[b[:, None], torch.arange(num_t, device=x.device), y[:, None], xx[:, None]]
        exact = _logsumexp_rows(windows + w[_circulant_index(num_t, x.device)][j])
        out = out.index_put((b, j, y, xx), exact)
    return out


def _linear_stage(e: Tensor, stage: Stage, kind: str) -> Tensor:
    """One stage on non-negative values ``e`` ``(B, T, H, W)`` (zero off the grid) with the
    stage's ``kind`` of weights (see :meth:`Stage.weights`)."""
    if stage.dim == 1:
        return (stage.circulant_matrix(kind, e.dtype) @ e.flatten(2)).view(e.shape)
    dim, n, length = stage.dim, e.shape[stage.dim], len(stage)
    if n <= _DENSE_LINE:  # one matrix per orientation, the shift inside it: no padding, no gather
        matrix = stage.line_matrix(kind, e.dtype, n, e.shape[1])
        return matrix @ e if dim == 2 else e @ matrix
    count = -(-n // _LINEAR_BLOCK)
    block = -(-n // count)  # equal blocks, the last one possibly overhanging the line
    window = block + length - 1
    ext = _aligned(e, stage, (count - 1) * block + window, 0.0)
    band = stage.band(kind, e.dtype, block, window)
    # products on views of ext (each window's rows are contiguous): no copy of overlapping windows
    pieces = [ext.narrow(dim, j * block, window) for j in range(count)]
    out = [piece @ band.t() if dim == 3 else band @ piece for piece in pieces]
    return (out[0] if count == 1 else torch.cat(out, dim)).narrow(dim, 0, n)


def _block_windows(x: Tensor, stage: Stage, fill: float) -> tuple[Tensor, Tensor]:
    """The line along the stage's dim aligned per orientation (``fill`` off the grid) and its
    windows for blocks of ``_BLOCK`` outputs: ``(ext, pieces)``, ``pieces`` with the blocks at
    the dim and each window (``block + L - 1`` long) along the last dim."""
    dim, n = stage.dim, x.shape[stage.dim]
    block = min(n, _BLOCK)
    window = block + len(stage) - 1
    ext = _aligned(x, stage, (-(-n // block) - 1) * block + window, fill)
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
    def reduce(x: Tensor) -> Tensor:
        """The maximum over the last dim."""
        return x.amax(-1)

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """The best state of every row (the first of ties), ``n`` times: long ``(N, n)``."""
        return scores.argmax(1, keepdim=True).expand(-1, n)

    @staticmethod
    def stage(x: Tensor, stage: Stage) -> Tensor:
        """One stage, a circulant or a correlation."""
        return _max_circulant(x, stage) if stage.dim == 1 else _max_correlate(x, stage)


def _max_correlate(x: Tensor, stage: Stage) -> Tensor:
    dim, kernel = stage.dim, stage.kernel
    n, length = x.shape[dim], len(stage)
    if _needs_grad(x, kernel):
        ext = _aligned(x, stage, n + length - 1)
        out = ext.narrow(dim, 0, n) + kernel[0]
        for q in range(1, length):
            out = torch.maximum(out, ext.narrow(dim, q, n) + kernel[q])
        return out
    if _compiled_fits(x, stage):
        return _compiled_correlate(x, stage)
    if dim == 2:
        return _window_max(_aligned(x, stage, n + length - 1), stage.taps, 2, n)
    # Along x each tap would be a row-by-row operation on short, misaligned rows (2x slower per
    # tap than along y, where a shifted map is one contiguous run): the taps run on the
    # transposed map, and the result is transposed back.
    ext = _aligned(x.transpose(2, 3), stage, n + length - 1, dim=2)
    return _window_max(ext, stage.taps, 2, n).transpose(2, 3).contiguous()


def _max_circulant(x: Tensor, stage: Stage) -> Tensor:
    num_t, w = x.shape[1], stage.kernel
    # ext[:, j + d] = x[:, (j + d) mod T]: the orientations wrapped once
    ext = torch.cat([x, x[:, : num_t - 1]], 1)
    if _needs_grad(x, w):
        windows = ext.unfold(1, num_t, 1)  # (B, T, H, W, T): windows[b, j, ..., d] = ext[b, j + d]
        return (windows + w).amax(-1)
    if _compiled_fits(x, stage):
        batch, _, height, width = x.shape
        lines = ext.view(batch, 1, 2 * num_t - 1, height * width)
        return native.window_max(lines, stage.kernel, num_t, [0]).view(x.shape)
    return _window_max(ext, stage.taps, 1, num_t)


def _compiled_fits(x: Tensor, stage: Stage) -> bool:
    """Whether the compiled kernel (:mod:`torchparse.native`) serves this stage: a CPU map of
    float32/float64 and neither it nor the taps holding NaN or ``+inf`` (which the torch loop
    propagates as the kernel does not)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or not native.available():
        return False
    if not stage.cached(("taps ordinary",), lambda: all(v < math.inf for v in stage.taps)):  # False for NaN
        return False
    return float(x.amax()) < math.inf


def _compiled_correlate(x: Tensor, stage: Stage) -> Tensor:
    """The max-plus correlation by the compiled kernel: ``x`` padded (not gathered) to hold every
    orientation's window, each orientation read from its own offset."""
    batch, num_t, height, width = x.shape
    dim, n, length = stage.dim, x.shape[stage.dim], len(stage)
    starts = stage.starts(num_t)
    low = min(starts)
    ext = _extend(x, dim, low, n + length - 1 + max(starts) - low).contiguous()
    if dim == 2:
        lines = ext.view(batch * num_t, 1, ext.shape[2], width)
    else:
        lines = ext.view(batch * num_t, height, ext.shape[3], 1)
    return native.window_max(lines, stage.kernel, n, [s - low for s in starts]).view(x.shape)


def _window_max(ext: Tensor, taps: list[float], dim: int, n: int) -> Tensor:
    """``out[.., p, ..] = max_q taps[q] + ext[.., p + q, ..]`` along ``dim`` for ``p < n``: a loop
    over the taps, each a whole-map operation in place (no gradient)."""
    out = ext.narrow(dim, 0, n) + taps[0]
    tap = torch.empty_like(out)
    for q in range(1, len(taps)):
        torch.add(ext.narrow(dim, q, n), taps[q], out=tap)
        torch.maximum(out, tap, out=out)
    return out
