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
in order. Every operation is defined plainly in :mod:`torchparse.core.reference`
(:func:`reference_stage`, re-exported here with :class:`Stage`); the paths that run by default
(fused, blocked, in place, compiled) live behind one dispatch point,
:func:`torchparse.core.fastpaths.message`, and are tested against the reference. A semiring
class names the fast path that serves it (``fast_path``); a subclass, which may redefine the
operations, takes the reference unless it names one in its own body.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from . import fastpaths
from .logspace import exp_normal, logsumexp_rows, safe_log, safe_logsumexp
from .reference import Stage, reference_message, reference_stage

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


class Semiring:
    """Interface of the semirings used by message passing (see the module docstring).

    Examples:
        >>> [(s.name, issubclass(s, Semiring)) for s in (LogSemiring, MaxSemiring)]
        [('log', True), ('max', True)]
    """

    name = "semiring"
    fast_path: str | None = None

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
            >>> w = torch.tensor([-torch.inf, 0.0, -torch.inf, -torch.inf])  # only d = 1: out[j] = x[(j + 1) mod T]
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
            >>> scores = torch.tensor([[0.0, 2.0, -torch.inf], [1.0, 0.0, 1.0]])
            >>> MaxSemiring.select(scores, 2).tolist(), LogSemiring.select(scores, 4).shape
            ([[1, 1], [0, 0]], torch.Size([2, 4]))
        """
        raise NotImplementedError

    @classmethod
    def select_rows(cls, scores: Tensor, rows: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One state per query, query ``q`` picked from row ``rows[q]`` of the log-scores ``(U, S)``:
        long ``(N,)`` for ``rows`` long ``(N,)``. By definition ``select(scores[rows], 1)``, the
        same random numbers in the same order; a semiring may compute what a row's queries share
        once per row (the rows of :func:`~torchparse.core.passing.descend` are the distinct
        parent states of its samples, many queries each).

        Examples:
            >>> scores = torch.tensor([[0.0, 2.0, 2.0], [3.0, 1.0, 0.0]])
            >>> MaxSemiring.select_rows(scores, torch.tensor([1, 0, 1])).tolist()
            [0, 1, 0]
        """
        return cls.select(scores.index_select(0, rows), 1, generator)[:, 0]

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
    fast_path = "log"

    @staticmethod
    def sum(x: Tensor, dims: tuple[int, ...]) -> Tensor:
        """The semiring sum of ``x`` over ``dims``.

        Examples:
            >>> x = torch.tensor([[[0.0, 0.0], [0.0, 0.0]], [[-torch.inf, -torch.inf], [-torch.inf, -torch.inf]]])
            >>> out = LogSemiring.sum(x, (1, 2))
            >>> torch.allclose(out[0], torch.tensor(4.0).log()), out[1].item()
            (True, -inf)
        """
        return safe_logsumexp(x, dims)

    @staticmethod
    def reduce(x: Tensor) -> Tensor:
        """``logsumexp`` over the last dim (``-inf``, with zero gradient, for an all ``-inf`` row).

        Examples:
            >>> out = LogSemiring.reduce(torch.tensor([[0.0, 0.0], [-torch.inf, -torch.inf]]))
            >>> torch.allclose(out[0], torch.tensor(2.0).log()), out[1].item()
            (True, -inf)
        """
        return logsumexp_rows(x)

    @staticmethod
    def select(scores: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` states per row drawn with probability ``exp(scores)`` (normalised), by inverting
        the cumulative sum: long ``(N, n)``.

        (``torch.multinomial`` draws one exponential per state and row, far slower for wide rows.)
        States of zero weight are never drawn: the first state whose cumulative weight exceeds
        ``u`` has positive weight.

        Examples:
            >>> scores = torch.tensor([[0.0, -torch.inf, 0.0]])
            >>> drawn = LogSemiring.select(scores, 100, generator=torch.Generator().manual_seed(0))
            >>> drawn.shape, set(drawn.flatten().tolist())
            (torch.Size([1, 100]), {0, 2})
        """
        weights = torch.exp(scores - scores.amax(1, keepdim=True)).to(torch.float64)
        cdf = weights.cumsum(1)
        u = torch.rand(scores.shape[0], n, generator=generator, dtype=torch.float64, device=scores.device)
        index = torch.searchsorted(cdf, u * cdf[:, -1:], right=True)
        return index.clamp_max(scores.shape[1] - 1)

    @staticmethod
    def select_rows(scores: Tensor, rows: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """:meth:`Semiring.select_rows`: each row's cumulative weights computed once, shared by
        its queries; the same states as ``select(scores[rows], 1)`` from the same generator (the
        same numbers, bit for bit).

        Examples:
            >>> scores = torch.tensor([[0.0, -torch.inf, 0.0], [-torch.inf, 1.0, -torch.inf]])
            >>> rows = torch.tensor([0, 1, 0, 0])
            >>> shared = LogSemiring.select_rows(scores, rows, torch.Generator().manual_seed(0))
            >>> plain = LogSemiring.select(scores[rows], 1, torch.Generator().manual_seed(0))[:, 0]
            >>> torch.equal(shared, plain), shared[1].item()
            (True, 1)
        """
        weights = torch.exp(scores - scores.amax(1, keepdim=True)).to(torch.float64)
        cdf = weights.cumsum(1)
        u = torch.rand(rows.shape[0], generator=generator, dtype=torch.float64, device=scores.device)
        # each row's queries searched in its own cdf: their targets laid out (U, most queries of a
        # row), not each query's copy of its row (a copy of N wide rows cost more than the rest)
        count = torch.bincount(rows, minlength=cdf.shape[0])
        order = torch.argsort(rows, stable=True)
        rank = torch.empty_like(rows)
        rank[order] = torch.arange(len(rows), device=rows.device) - (count.cumsum(0) - count)[rows[order]]
        targets = cdf.new_zeros(cdf.shape[0], int(count.max()))
        targets[rows, rank] = u * cdf[rows, -1]
        index = torch.searchsorted(cdf, targets, right=True)[rows, rank]
        return index.clamp_max(scores.shape[1] - 1)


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
    fast_path = "max"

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
            >>> MaxSemiring.reduce(torch.tensor([[1.0, 3.0, 2.0], [-torch.inf, -torch.inf, 0.0]])).tolist()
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

    @staticmethod
    def select_rows(scores: Tensor, rows: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """:meth:`Semiring.select_rows`: each row's best state, found once.

        Examples:
            >>> MaxSemiring.select_rows(torch.tensor([[0.0, 2.0], [3.0, 1.0]]), torch.tensor([1, 1, 0])).tolist()
            [0, 0, 1]
        """
        return scores.argmax(1).index_select(0, rows)
