"""The plain definitions beside the fast paths: the steps of a message (:class:`Stage`), each
step by its definition (:func:`reference_stage`), and the marginals of the two passes
(:func:`marginals_of`).

:mod:`torchparse.core.fastpaths` computes the same faster and falls back to these where no fast
path serves; it is tested against them. What a stage computes is set out in
:mod:`torchparse.core.semiring`, which re-exports :class:`Stage`, :func:`reference_stage` and
:func:`reference_message`, as :mod:`torchparse.core.distribution` re-exports :func:`marginals_of`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..caching import Cache
from ..gradmode import records_graph
from .logspace import exp_normal, finite_shift, log_norm

__all__ = ["Stage", "aligned", "extend", "marginals_of", "reference_message", "reference_stage"]


class Stage:
    """One step of a message: ``Stage(1, w)`` a circulant over orientations with log-weights ``w``
    ``(T,)``; ``Stage(dim, kernel, start)`` a correlation along ``dim`` 2 (y) or 3 (x) with
    log-kernel ``kernel`` ``(L,)`` from ``start`` (an int, or one per orientation: a sequence or
    a long ``(T,)`` tensor). A tuple ``(dim, kernel, start)`` is accepted wherever a stage is.

    What the semirings' paths derive from a stage (its starts and taps on the host,
    exponentiated weights, band matrices, gather indices) is computed once and kept on the
    object (:meth:`cached`, a value per key, the last map size's only), so pairwise terms that
    keep their stages rebuild none of it, and message passing reads no value back from the
    device. The kernel is taken as fixed: a stage is built anew for new weights.

    Examples:
        >>> s = Stage(2, torch.zeros(3), start=-1)  # along y over the window -1 .. 1
        >>> s.dim, len(s), s.batched, s.starts(4)
        (2, 3, False, (-1, -1, -1, -1))
    """

    def __init__(self, dim: int, kernel: Tensor, start: int | Sequence[int] | Tensor = 0) -> None:
        self.dim = 1 if dim % 4 == 1 else _check_dim(dim)
        self.kernel = kernel
        self._start = start
        self.cache = Cache()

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
        the last size's is kept (images of many sizes would otherwise pile them up). Values
        made while autograd records a graph for the kernel are kept apart from those made
        without (a value without a graph would lose the kernel's gradient); the stage, built
        for one forward pass, holds its graph no longer than the pass does.

        Examples:
            >>> s = Stage(1, torch.zeros(4))
            >>> s.cached(("answer",), lambda: 42), s.cached(("answer",), lambda: 0)
            (42, 42)
            >>> s.cached(("grid",), lambda: 1, (4, 4)), s.cached(("grid",), lambda: 2, (8, 8))
            (1, 2)
        """
        # the kernel is fixed (see the class): it is not watched for in-place changes
        return self.cache.get((key, records_graph(self.kernel)), make, key=size)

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


def _check_dim(dim: int) -> int:
    dim = dim % 4
    if dim not in (2, 3):
        raise ValueError(f"correlate runs along y (2) or x (3) of a (B, T, H, W) map, got dim {dim}")
    return dim


def extend(x: Tensor, dim: int, start: int, length: int, fill: float = float("-inf")) -> Tensor:
    """``x`` along ``dim`` at positions ``start .. start + length - 1``, ``fill`` off the grid.

    Examples:
        >>> extend(torch.arange(3.0), 0, -1, 5).tolist()
        [-inf, 0.0, 1.0, 2.0, -inf]
    """
    n = x.shape[dim]
    left, right = max(0, -start), max(0, start + length - n)
    if left or right:
        pad = [0, 0] * (x.dim() - 1 - dim) + [left, right]
        x = F.pad(x, pad, value=fill)
    return x.narrow(dim, start + left, length)


def aligned(x: Tensor, stage: Stage, length: int, fill: float = float("-inf"), dim: int | None = None) -> Tensor:
    """Per orientation ``t``: ``x`` along the stage's dim (or ``dim``) from its start for ``t``,
    ``length`` long, ``fill`` off the grid.

    Examples:
        >>> x = torch.arange(6.0).view(1, 2, 1, 3)
        >>> aligned(x, Stage(3, torch.zeros(1), torch.tensor([0, 1])), 3, fill=0.0)[0, :, 0].tolist()
        [[0.0, 1.0, 2.0], [4.0, 5.0, 0.0]]
    """
    dim = stage.dim if dim is None else dim
    starts = stage.starts(x.shape[1])
    low, high = min(starts), max(starts)
    if low == high:
        return extend(x, dim, low, length, fill)
    ext = extend(x, dim, low, length + high - low, fill)

    def make() -> Tensor:
        shape = [1, -1, 1, 1]
        shape[dim] = length
        offsets = torch.tensor(starts, device=x.device) - low
        return offsets.view(1, -1, 1, 1) + torch.arange(length, device=x.device).view(shape)

    index = stage.cached(("index", x.device, dim), make, (length,))
    sizes = list(ext.shape)
    sizes[dim] = length
    return ext.gather(dim, index.expand(sizes))


def reference_message(semiring: type, x: Tensor, stages: Sequence[Stage]) -> Tensor:
    """The stages in order, each by :func:`reference_stage`.

    Examples:
        >>> from torchparse.core.semiring import LogSemiring
        >>> x = torch.linspace(-3.0, 3.0, 40).view(1, 2, 4, 5)
        >>> stages = [Stage(1, torch.zeros(2)), Stage(2, torch.zeros(3), -1), Stage(3, torch.zeros(3), -1)]
        >>> torch.allclose(reference_message(LogSemiring, x, stages), LogSemiring.message(x, stages), atol=1e-5)
        True
    """
    for stage in stages:
        x = reference_stage(semiring, x, stage)
    return x


def reference_stage(semiring: type, x: Tensor, stage: Stage) -> Tensor:
    """One stage by its definition (see :mod:`torchparse.core.semiring`): every window gathered, its terms
    added and reduced by ``semiring.reduce``. Slow and memory-hungry (a ``(B, T, H, W, L)``
    tensor), exact, and the only path for kernels with a batch dimension ``(B, L)``. ``semiring``
    is a class with ``reduce`` (see :class:`~torchparse.core.semiring.Semiring`).

    Examples:
        >>> from torchparse.core.semiring import MaxSemiring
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
        windows = aligned(x, stage, n + length - 1).unfold(stage.dim, length, 1)
    kernel = stage.kernel.to(x.dtype)
    if stage.batched:
        kernel = kernel.view(kernel.shape[0], 1, 1, 1, -1)
    return semiring.reduce(windows + kernel)


def marginals_of(beliefs: list[Tensor], outside: list[Tensor]) -> tuple[Tensor, Tensor]:
    """Every part's normalised inside-plus-outside log-beliefs: ``(marginals, log_marginals)``,
    each ``(B, K, T, H', W')`` (the plain, differentiable definition; without gradients
    :func:`torchparse.core.fastpaths.marginals` computes the same in place).

    One exponential serves both; probabilities below the float's normal range are 0
    (subnormals would slow every later use). An image without any supported pose (log Z =
    -inf) gets all-zero marginals, not NaN.

    Examples:
        >>> beliefs, outside = [torch.zeros(1, 2, 1, 1)], [torch.log(torch.tensor([1.0, 3.0])).view(1, 2, 1, 1)]
        >>> [round(p, 4) for p in marginals_of(beliefs, outside)[0].flatten().tolist()]
        [0.25, 0.75]
    """
    full = torch.stack([b + o for b, o in zip(beliefs, outside, strict=True)], 1)
    shift = finite_shift(full, (2, 3, 4))
    weights = exp_normal(full - shift)
    total = weights.sum((2, 3, 4), keepdim=True)
    norm = log_norm(total, shift)
    return weights / torch.where(total > 0, total, torch.ones_like(total)), full - norm
