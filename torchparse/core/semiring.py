"""The two semirings of tree message passing, over ``(B, T, H, W)`` maps of log-values.

Both provide ``sum`` (the semiring sum over dimensions), ``correlate`` (a 1-D semiring
correlation along ``y`` or ``x``) and ``circulant`` (a circular one along the orientations).
Message passing in :mod:`torchparse.core.passing` is written once and runs in either: ``LogSemiring``
(log-sum-exp: partition function and marginals) or ``MaxSemiring`` (max: the most likely pose).

``correlate(x, kernel, dim, start)`` for ``dim`` 2 (y) or 3 (x) returns
``out[b, t, ..p..] = (+)_q kernel[q] (x) x[b, t, ..p + start[t] + q..]`` for ``q = 0..L-1``,
positions off the grid holding the semiring zero ``-inf``; ``start`` is an int or a long ``(T,)``
tensor (a per-orientation offset). ``circulant(x, w)`` returns
``out[b, j] = (+)_d w[d] (x) x[b, (j + d) mod T]``.

A message is a sequence of such steps, each a :class:`Stage`; ``message(x, stages)`` runs them
in order. Every operation is defined here plainly (:func:`reference_stage`); the paths that run
by default (fused, blocked, in place, compiled) live behind one dispatch point,
:func:`torchparse.core.fastpaths.message`, and are tested against the reference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "CheckedLogSemiring",
    "DeferredChecks",
    "LogSemiring",
    "MaxSemiring",
    "Semiring",
    "Stage",
    "exp_normal",
    "reference_message",
    "reference_stage",
    "safe_log",
    "safe_logsumexp",
]


class Stage:
    """One step of a message: ``Stage(1, w)`` a circulant over orientations with log-weights ``w``
    ``(T,)``; ``Stage(dim, kernel, start)`` a correlation along ``dim`` 2 (y) or 3 (x) with
    log-kernel ``kernel`` ``(L,)`` from ``start`` (an int, or one per orientation: a sequence or
    a long ``(T,)`` tensor). A tuple ``(dim, kernel, start)`` is accepted wherever a stage is.

    What the semirings' paths derive from a stage (its starts and taps on the host,
    exponentiated weights, band matrices, gather indices) is computed once and kept on the
    object (:meth:`cached`, a value per key, the last map size's only), so pairwise terms that
    keep their stages rebuild none of it, and message passing reads no value back from the
    device.

    Examples:
        >>> s = Stage(2, torch.zeros(3), start=-1)  # along y over the window -1 .. 1
        >>> s.dim, len(s), s.batched, s.starts(4)
        (2, 3, False, (-1, -1, -1, -1))
    """

    def __init__(self, dim: int, kernel: Tensor, start: int | Sequence[int] | Tensor = 0) -> None:
        self.dim = 1 if dim % 4 == 1 else _check_dim(dim)
        self.kernel = kernel
        self._start = start
        self._cache: dict = {}

    @classmethod
    def of(cls, stage: Stage | tuple) -> Stage:
        """``stage`` itself, or the stage of a tuple ``(dim, kernel, start)``.

        Examples:
            >>> s = Stage(1, torch.zeros(4))
            >>> Stage.of(s) is s, Stage.of((3, torch.zeros(2), 0)).dim
            (True, 3)
        """
        return stage if isinstance(stage, Stage) else cls(*stage)

    def __len__(self) -> int:
        return self.kernel.shape[-1]

    @property
    def batched(self) -> bool:
        """Whether the kernel has one row per image, ``(B, L)`` (the fast paths serve ``(L,)`` only).

        Examples:
            >>> Stage(2, torch.zeros(3)).batched, Stage(2, torch.zeros(5, 3)).batched
            (False, True)
        """
        return self.kernel.dim() == 2

    def cached(self, key: tuple, make, size: tuple = ()):
        """``make()``, computed once per ``key``; for values that depend on a map's ``size`` only
        the last size's is kept (images of many sizes would otherwise pile them up).

        Examples:
            >>> s = Stage(1, torch.zeros(4))
            >>> s.cached(("answer",), lambda: 42), s.cached(("answer",), lambda: 0)
            (42, 42)
            >>> s.cached(("grid",), lambda: 1, (4, 4)), s.cached(("grid",), lambda: 2, (8, 8))
            (1, 2)
        """
        kept = self._cache.get(key)
        if kept is None or kept[0] != size:
            kept = self._cache[key] = (size, make())
        return kept[1]

    def starts(self, num_t: int) -> tuple[int, ...]:
        """The first offset of every orientation's window, host ints.

        Examples:
            >>> Stage(2, torch.zeros(3), -1).starts(3), Stage(3, torch.zeros(3), torch.tensor([0, 2])).starts(2)
            ((-1, -1, -1), (0, 2))
        """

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


def _exp_normal_(z: Tensor) -> Tensor:
    """:func:`exp_normal` in place (no gradient): one buffer, hot in the cache, for all three steps."""
    tiny = torch.finfo(z.dtype).tiny
    return F.threshold_(z.clamp_min_(math.log(4 * tiny)).exp_(), 4.5 * tiny, 0.0)


def _needs_grad(*tensors: Tensor) -> bool:
    """Whether autograd records an operation on ``tensors`` (else it may run in place)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _finite_shift(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    shift = x.detach().amax(dim=dims, keepdim=True)
    return torch.where(torch.isfinite(shift), shift, torch.zeros_like(shift))


def safe_logsumexp(x: Tensor, dims: int | tuple[int, ...]) -> Tensor:
    """``logsumexp`` over ``dims`` that returns ``-inf`` (with zero gradient) for all ``-inf`` input.

    Examples:
        >>> out = safe_logsumexp(torch.tensor([[0.0, 0.0], [-math.inf, -math.inf]]), 1)
        >>> torch.allclose(out[0], torch.tensor(2.0).log()), out[1].item()
        (True, -inf)
    """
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
    """Interface of the semirings used by message passing (see the module docstring).

    Examples:
        >>> [(s.name, issubclass(s, Semiring)) for s in (LogSemiring, MaxSemiring)]
        [('log', True), ('max', True)]
    """

    name = "semiring"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``.

        Examples:
            >>> x = torch.zeros(1, 2, 3)
            >>> MaxSemiring.sum(x, (1, 2)).tolist(), torch.allclose(LogSemiring.sum(x, (1, 2)), torch.tensor(6.0).log())
            ([0.0], True)
        """
        raise NotImplementedError

    @classmethod
    def correlate(cls, x: Tensor, kernel: Tensor, dim: int, start: int | Tensor) -> Tensor:
        """A 1-D semiring correlation along ``dim`` (see the module docstring).

        Examples:
            >>> x = torch.arange(5.0).view(1, 1, 1, 5)
            >>> MaxSemiring.correlate(x, torch.zeros(2), 3, 0).flatten().tolist()  # max of x[p], x[p + 1]
            [1.0, 2.0, 3.0, 4.0, 4.0]
        """
        return cls.stage(x, Stage(dim, kernel, start))

    @classmethod
    def circulant(cls, x: Tensor, w: Tensor) -> Tensor:
        """A circular semiring correlation over orientations (see the module docstring).

        Examples:
            >>> w = torch.tensor([-math.inf, 0.0, -math.inf, -math.inf])  # only d = 1: out[j] = x[(j + 1) mod T]
            >>> MaxSemiring.circulant(torch.arange(4.0).view(1, 4, 1, 1), w).flatten().tolist()
            [1.0, 2.0, 3.0, 0.0]
        """
        return cls.stage(x, Stage(1, w))

    @staticmethod
    def reduce(x: Tensor) -> Tensor:
        """The semiring sum over the last dim (the plain reference of every operation).

        Examples:
            >>> x = torch.tensor([[1.0, 3.0, 2.0]])
            >>> MaxSemiring.reduce(x).tolist(), torch.allclose(LogSemiring.reduce(x), x.logsumexp(-1))
            ([3.0], True)
        """
        raise NotImplementedError

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` states per row of log-scores ``(N, S)`` as the semiring picks them: long ``(N, n)``.

        Examples:
            >>> scores = torch.tensor([[0.0, 2.0, -math.inf], [1.0, 0.0, 1.0]])
            >>> MaxSemiring.select(scores, 2).tolist(), LogSemiring.select(scores, 4).shape
            ([[1, 1], [0, 0]], torch.Size([2, 4]))
        """
        raise NotImplementedError

    @classmethod
    def stage(cls, x: Tensor, stage: Stage) -> Tensor:
        """One stage, a circulant or a correlation, exact.

        Examples:
            >>> x, s = torch.linspace(-3.0, 3.0, 40).view(1, 2, 4, 5), Stage(2, torch.zeros(3), -1)
            >>> torch.allclose(LogSemiring.stage(x, s), reference_stage(LogSemiring, x, s), atol=1e-5)
            True
        """
        return fastpaths.stage(cls, x, stage)

    @classmethod
    def message(cls, x: Tensor, stages: Sequence[Stage | tuple]) -> Tensor:
        """The stages in order (:class:`Stage` objects or tuples ``(dim, kernel, start)``).

        Examples:
            >>> x = torch.arange(9.0).view(1, 1, 3, 3)
            >>> MaxSemiring.message(x, [(2, torch.zeros(3), -1), (3, torch.zeros(3), -1)])  # 3 x 3 maxima
            tensor([[[[4., 5., 5.],
                      [7., 8., 8.],
                      [7., 8., 8.]]]])
        """
        return fastpaths.message(cls, x, [Stage.of(stage) for stage in stages])


def reference_message(semiring: type[Semiring], x: Tensor, stages: Sequence[Stage]) -> Tensor:
    """The stages in order, each by :func:`reference_stage`.

    Examples:
        >>> x = torch.linspace(-3.0, 3.0, 40).view(1, 2, 4, 5)
        >>> stages = [Stage(1, torch.zeros(2)), Stage(2, torch.zeros(3), -1), Stage(3, torch.zeros(3), -1)]
        >>> torch.allclose(reference_message(LogSemiring, x, stages), LogSemiring.message(x, stages), atol=1e-5)
        True
    """
    for stage in stages:
        x = reference_stage(semiring, x, stage)
    return x


def reference_stage(semiring: type[Semiring], x: Tensor, stage: Stage) -> Tensor:
    """One stage by its definition (see the module docstring): every window gathered, its terms
    added and reduced by ``semiring.reduce``. Slow and memory-hungry (a ``(B, T, H, W, L)``
    tensor), exact, and the only path for kernels with a batch dimension ``(B, L)``.

    Examples:
        >>> x = torch.arange(5.0).view(1, 1, 1, 5)
        >>> reference_stage(MaxSemiring, x, Stage(3, torch.zeros(2))).flatten().tolist()  # -inf past the end
        [1.0, 2.0, 3.0, 4.0, 4.0]
        >>> x, kernel = torch.arange(10.0).view(2, 1, 1, 5), torch.tensor([[0.0, 0.0], [0.0, -9.0]])
        >>> reference_stage(MaxSemiring, x, Stage(3, kernel)).flatten(1).tolist()  # one kernel row per image
        [[1.0, 2.0, 3.0, 4.0, 4.0], [5.0, 6.0, 7.0, 8.0, 9.0]]
    """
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

    Examples:
        >>> x = torch.tensor([0.0, -1000.0]).view(1, 1, 1, 2)
        >>> LogSemiring.correlate(x, torch.zeros(2), 3, 0).flatten().tolist()  # exp(-1000) underflows, not the sum
        [0.0, -1000.0]
    """

    name = "log"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``.

        Examples:
            >>> x = torch.tensor([[[0.0, 0.0], [0.0, 0.0]], [[-math.inf, -math.inf], [-math.inf, -math.inf]]])
            >>> out = LogSemiring.sum(x, (1, 2))
            >>> torch.allclose(out[0], torch.tensor(4.0).log()), out[1].item()
            (True, -inf)
        """
        return safe_logsumexp(x, dims)

    @staticmethod
    def reduce(x: Tensor) -> Tensor:
        """``logsumexp`` over the last dim (``-inf``, with zero gradient, for an all ``-inf`` row).

        Examples:
            >>> out = LogSemiring.reduce(torch.tensor([[0.0, 0.0], [-math.inf, -math.inf]]))
            >>> torch.allclose(out[0], torch.tensor(2.0).log()), out[1].item()
            (True, -inf)
        """
        return _logsumexp_rows(x)

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` states per row drawn with probability ``exp(scores)`` (normalised), by inverting
        the cumulative sum: long ``(N, n)``.

        (``torch.multinomial`` draws one exponential per state and row, far slower for wide rows.)
        States of zero weight are never drawn: the first state whose cumulative weight exceeds
        ``u`` has positive weight.

        Examples:
            >>> scores = torch.tensor([[0.0, -math.inf, 0.0]])
            >>> drawn = LogSemiring.select(scores, 100, generator=torch.Generator().manual_seed(0))
            >>> drawn.shape, set(drawn.flatten().tolist())
            (torch.Size([1, 100]), {0, 2})
        """
        weights = torch.exp(scores - scores.amax(1, keepdim=True)).to(torch.float64)
        cdf = weights.cumsum(1)
        u = torch.rand(scores.shape[0], n, generator=generator, dtype=torch.float64, device=scores.device)
        index = torch.searchsorted(cdf, u * cdf[:, -1:], right=True)
        return index.clamp_max(scores.shape[1] - 1)


def _check_dim(dim: int) -> int:
    dim = dim % 4
    if dim not in (2, 3):
        raise ValueError(f"correlate runs along y (2) or x (3) of a (B, T, H, W) map, got dim {dim}")
    return dim


def _logsumexp_rows(rows: Tensor) -> Tensor:
    """``logsumexp`` over the last dim, ``-inf`` with zero gradient for rows that are all ``-inf``."""
    best = rows.detach().amax(-1)
    supported = torch.isfinite(best)
    rows = torch.where(supported.unsqueeze(-1), rows, torch.zeros_like(rows))
    return torch.where(supported, torch.logsumexp(rows, -1), torch.full_like(best, float("-inf")))


class DeferredChecks:
    """The accuracy tests of a pass's fused log-semiring messages, kept on the device.

    Message passing run with :attr:`semiring` (instead of :class:`LogSemiring`) reads nothing
    back from the device: each message's test is kept as a flag, :meth:`inaccurate` reads them
    all at once (one synchronisation for a whole pass), and the caller recomputes the pass with
    :class:`LogSemiring` where some message was not accurate. Passes on a GPU run this way (see
    :class:`~torchparse.PoseDistribution`).

    Examples:
        >>> checks, x = DeferredChecks(), torch.zeros(1, 4, 5, 5)
        >>> stages = [(1, torch.zeros(4)), (2, torch.zeros(3), -1), (3, torch.zeros(3), -1)]
        >>> out = checks.semiring.message(x, stages)
        >>> len(checks.flags), checks.inaccurate(), torch.allclose(out, LogSemiring.message(x, stages))
        (1, False, True)
    """

    def __init__(self) -> None:
        self.flags: list[Tensor] = []
        self.semiring = CheckedLogSemiring(self)

    def record(self, inaccurate: Tensor) -> None:
        """Keep one message's flag (a 0-d bool tensor).

        Examples:
            >>> checks = DeferredChecks()
            >>> checks.record(torch.tensor(False))
            >>> checks.record(torch.tensor(True))
            >>> len(checks.flags), checks.inaccurate()
            (2, True)
        """
        self.flags.append(inaccurate)

    def inaccurate(self) -> bool:
        """Whether any message recorded so far was not accurate (reads the flags).

        Examples:
            >>> checks = DeferredChecks()
            >>> before = checks.inaccurate()  # nothing recorded
            >>> checks.record(torch.tensor(False))
            >>> before, checks.inaccurate()
            (False, False)
        """
        return bool(torch.stack(self.flags).any()) if self.flags else False


class CheckedLogSemiring(LogSemiring):
    """The log semiring whose fused messages record their accuracy in ``checks`` instead of
    testing it (an instance, made by :class:`DeferredChecks`).

    Examples:
        >>> checks = DeferredChecks()
        >>> isinstance(checks.semiring, CheckedLogSemiring), checks.semiring.checks is checks
        (True, True)
    """

    def __init__(self, checks: DeferredChecks) -> None:
        self.checks = checks

    def message(self, x: Tensor, stages: Sequence[Stage | tuple]) -> Tensor:  # type: ignore[override]
        """The stages in order, fused, their accuracy recorded (see :class:`DeferredChecks`).

        Examples:
            >>> checks, x = DeferredChecks(), torch.linspace(-3.0, 3.0, 40).view(1, 2, 4, 5)
            >>> stages = [(2, torch.zeros(3), -1), (3, torch.zeros(3), -1)]
            >>> out = checks.semiring.message(x, stages)
            >>> ref = reference_message(LogSemiring, x, [Stage.of(s) for s in stages])
            >>> torch.allclose(out, ref, atol=1e-5), len(checks.flags)  # equal to float32 rounding
            (True, 1)
        """
        return fastpaths.message(LogSemiring, x, [Stage.of(stage) for stage in stages], self.checks)


class MaxSemiring(Semiring):
    """Max-plus semiring (values only; backtracking is done by the caller).

    Examples:
        >>> x = torch.tensor([0.0, 5.0, 1.0, 4.0]).view(1, 1, 1, 4)
        >>> MaxSemiring.correlate(x, torch.tensor([0.0, -1.0]), 3, 0).flatten().tolist()  # max(x[p], x[p + 1] - 1)
        [4.0, 5.0, 3.0, 4.0]
    """

    name = "max"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``.

        Examples:
            >>> MaxSemiring.sum(torch.tensor([[[1.0, 5.0], [3.0, 2.0]]]), (1, 2)).tolist()
            [5.0]
        """
        return x.amax(dim=dims)

    @staticmethod
    def reduce(x: Tensor) -> Tensor:
        """The maximum over the last dim.

        Examples:
            >>> MaxSemiring.reduce(torch.tensor([[1.0, 3.0, 2.0], [-math.inf, -math.inf, 0.0]])).tolist()
            [3.0, 0.0]
        """
        return x.amax(-1)

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """The best state of every row (the first of ties), ``n`` times: long ``(N, n)``.

        Examples:
            >>> MaxSemiring.select(torch.tensor([[0.0, 2.0, 2.0], [3.0, 1.0, 0.0]]), 3).tolist()
            [[1, 1, 1], [0, 0, 0]]
        """
        return scores.argmax(1, keepdim=True).expand(-1, n)


# the fast paths import the definitions above; imported last, so that they find them
from . import fastpaths  # noqa: E402
