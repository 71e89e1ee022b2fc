"""The fast paths of the semiring operations, behind one dispatch point: :func:`message`.

:mod:`torchparse.core.reference` defines every operation plainly (:func:`~torchparse.core.reference.reference_stage`:
each window gathered, its terms added and reduced); what runs by default is chosen here, for the
semirings of :mod:`torchparse.core.semiring`, whose operations call this module:

- the log semiring's message fused in the exponential domain, the stages as banded matrix
  products (blocks of outputs, or one dense matrix per orientation for short lines), with
  exactness checks that fall back to float64 and then to exact stage-by-stage sums;
- without gradients the same steps in place (fewer passes over memory), with the same numbers:
  with gradients the fused message's forward values come from the path without gradients too
  (:func:`~torchparse.gradmode.values_with_gradient_of`), and its backward pass is written
  for it, from the maps that pass kept, unscaled (:func:`_fused_gradient`);
- the max semiring's correlations as loops of whole-map operations, or, on the CPU, the compiled
  ``torchparse::window_max`` operator (:mod:`torchparse.core.native`);
- kernels with a batch dimension ``(B, L)``, and any other semiring, take the reference (a
  semiring class names the path that serves it in its own body: ``fast_path``, ``"log"`` or
  ``"max"``).

Each path is tested against the reference (``tests/test_semiring.py``,
``tests/test_distribution.py``). What a path derives from a stage (its shift, exponentiated
weights, band and line matrices, host taps) is kept on the stage (:meth:`Stage.cached`).
"""

from __future__ import annotations

import math
from typing import Protocol

import torch
import torch.nn.functional as F
from torch import Tensor

from ..gradmode import records_graph, values_with_gradient_of
from ..unary.filters import stacked  # the filter bank's stacking of per-part maps, kept beside it
from . import native
from .logspace import (
    exp_normal,
    exp_normal_,
    finite_range,
    finite_shift,
    log_norm,
    logsumexp_rows,
    safe_log,
)
from .reference import Stage, aligned, extend, marginals_of, reference_message, reference_stage

__all__ = ["marginals", "message", "plus_product", "stacked", "stage"]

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
# Values that the semirings' exponentials flush to 0 are below _FLUSH * tiny; each accuracy
# threshold below counts what that loses (a term, a kernel weight or a stage's sum each lose
# less than that), so it is _FLUSH times larger than for exact arithmetic.
_FLUSH = 16


class Checks(Protocol):
    """Where fused log-semiring messages record their accuracy instead of testing it
    (:class:`~torchparse.core.semiring.DeferredChecks`)."""

    def record(self, inaccurate: Tensor) -> None: ...


def message(semiring: type, x: Tensor, stages: list[Stage], checks: Checks | None = None) -> Tensor:
    """The dispatch point: ``stages`` in order on ``x`` ``(B, T, H, W)`` in ``semiring`` (a class
    of :mod:`torchparse.core.semiring`), by the fastest path that serves them (see the module
    docstring); ``checks`` defers the log semiring's accuracy tests (see
    :class:`~torchparse.core.semiring.DeferredChecks`).

    Examples:
        >>> from torchparse.core.semiring import LogSemiring
        >>> x = torch.linspace(-3.0, 3.0, 120).view(1, 4, 6, 5)
        >>> stages = [Stage(1, torch.zeros(4)), Stage(2, torch.zeros(3), -1), Stage(3, torch.zeros(3), -1)]
        >>> fused = message(LogSemiring, x, stages)
        >>> fused.shape, torch.allclose(fused, reference_message(LogSemiring, x, stages), atol=1e-5)
        (torch.Size([1, 4, 6, 5]), True)
    """
    path = _path(semiring)
    if any(s.batched for s in stages) or path is None:
        return reference_message(semiring, x, stages)
    if path == "log":
        return _log_message(semiring, x, stages, checks)
    return _exact_stages(semiring, x, stages)


def stage(semiring: type, x: Tensor, one: Stage) -> Tensor:
    """One stage, exact, by the fastest path that serves it.

    Examples:
        >>> from torchparse.core.semiring import MaxSemiring
        >>> x, one = torch.linspace(-3.0, 3.0, 120).view(1, 4, 6, 5), Stage(3, torch.tensor([0.0, -1.0, -2.0]), -1)
        >>> torch.equal(stage(MaxSemiring, x, one), reference_stage(MaxSemiring, x, one))  # max-plus: bit for bit
        True
    """
    path = _path(semiring)
    if one.batched or path is None:
        return reference_stage(semiring, x, one)
    if path == "log":
        return _log_circulant(x, one) if one.dim == 1 else _log_correlate(x, one)
    return _max_circulant(x, one) if one.dim == 1 else _max_correlate(x, one)


def marginals(beliefs: list[Tensor], outside: list[Tensor]) -> tuple[Tensor, Tensor]:
    """:func:`~torchparse.core.reference.marginals_of`, without gradients in place: the sums
    go into one buffer (no stacked copy), which becomes the log-marginals, and the exponential,
    its flush and the division reuse one more (a fresh buffer is cold in the cache).

    Examples:
        >>> beliefs, outside = [torch.zeros(1, 2, 1, 1)], [torch.log(torch.tensor([1.0, 3.0])).view(1, 2, 1, 1)]
        >>> [round(p, 4) for p in marginals(beliefs, outside)[0].flatten().tolist()]
        [0.25, 0.75]
    """
    if records_graph(*beliefs, *outside):
        return marginals_of(beliefs, outside)
    full = beliefs[0].new_empty(beliefs[0].shape[0], len(beliefs), *beliefs[0].shape[1:])
    for k, (b, o) in enumerate(zip(beliefs, outside, strict=True)):
        torch.add(b, o, out=full[:, k])
    shift = finite_shift(full, (2, 3, 4))
    weights = exp_normal_(full - shift)
    total = weights.sum((2, 3, 4), keepdim=True)
    norm = log_norm(total, shift)
    return weights.div_(torch.where(total > 0, total, torch.ones_like(total))), full.sub_(norm)


def plus_product(x: Tensor, weight: Tensor, y: Tensor) -> Tensor:
    """``x + weight * y`` (broadcast); without gradients into ``x`` in place, no product map
    written and read back (``x`` must then be a tensor of its own, e.g. freshly computed).

    Examples:
        >>> plus_product(torch.ones(2), torch.tensor(2.0), torch.tensor([1.0, 3.0])).tolist()
        [3.0, 7.0]
    """
    if records_graph(x, weight, y):
        return torch.addcmul(x, weight, y)  # the kernel of the in-place step: the same numbers
    return x.addcmul_(weight, y)


def _path(semiring) -> str | None:
    """``"log"`` or ``"max"``: the fast path that a semiring class names in its own body
    (``fast_path``); ``None`` (the reference) for a class that names none, a subclass
    inheriting its parent's included, and for anything that is not a class."""
    path = vars(semiring).get("fast_path") if isinstance(semiring, type) else None
    return path if path in ("log", "max") else None


def _exact_stages(semiring: type, x: Tensor, stages: list[Stage]) -> Tensor:
    for one in stages:
        x = stage(semiring, x, one)
    return x


# -- what the fast paths derive from a stage ---------------------------------------------------------


def _shift(stage: Stage) -> Tensor:
    """The largest finite log-weight (0 if none): weights are exponentiated relative to it."""
    return stage.cached(("shift",), lambda: finite_shift(stage.kernel, 0))


def _spread(stage: Stage) -> Tensor:
    """``max - min`` of the finite log-weights."""
    return stage.cached(("spread",), lambda: finite_range(stage.kernel, (0,)))


def _taps(stage: Stage) -> list[float]:
    """The log-weights on the host (max-plus loops over them)."""
    return stage.cached(("taps",), lambda: stage.kernel.detach().tolist())


def _weights(stage: Stage, kind: str, dtype: torch.dtype) -> Tensor:
    """``"exp"``: ``exp(kernel - shift)``; ``"finite"``: 1 where the kernel is finite, else 0."""

    def make() -> Tensor:
        if kind == "exp":
            return exp_normal((stage.kernel - _shift(stage)).to(dtype))
        return torch.isfinite(stage.kernel).to(dtype)

    return stage.cached(("weights", kind, dtype), make)


def _stage_band(stage: Stage, kind: str, dtype: torch.dtype, rows: int, cols: int) -> Tensor:
    """``band[p, r] = weights[r - p]`` (0 outside the kernel), ``(rows, cols)``."""
    return stage.cached(("band", kind, dtype), lambda: _band(_weights(stage, kind, dtype), rows, cols), (rows, cols))


def _banded_gradient(
    stage: Stage, e: Tensor | None, back: Tensor, further: bool, weights: bool
) -> tuple[Tensor | None, Tensor | None]:
    """:func:`_stage_gradient` for a line longer than ``_DENSE_LINE``: ``out`` is, block by
    block, the band matrix times a window of the aligned line (see :func:`_linear_stage`)."""
    dim, n, length = stage.dim, back.shape[stage.dim], len(stage)
    count = -(-n // _LINEAR_BLOCK)
    block = -(-n // count)
    window = block + length - 1
    extent = (count - 1) * block + window
    band = _stage_band(stage, "exp", back.dtype, block, window)
    pad = [0, 0] * (3 - dim) + [0, count * block - n]
    blocks = F.pad(back, pad).split(block, dim)  # the gradient of each block of outputs
    earlier = None
    if further:
        spread = [band.t() @ a if dim == 2 else a @ band for a in blocks]  # each block's window
        ext_back = back.new_zeros(*back.shape[:dim], extent, *back.shape[dim + 1 :])
        for j, piece in enumerate(spread):
            ext_back.narrow(dim, j * block, window).add_(piece)
        with torch.enable_grad():  # the alignment is a gather: its transpose by autograd, on no values
            line = torch.zeros_like(back).requires_grad_()
            (earlier,) = torch.autograd.grad(aligned(line, stage, extent, 0.0), line, ext_back)
    if not weights:
        return earlier, None
    ext = aligned(e, stage, extent, 0.0)
    per_entry = back.new_zeros(block, window)
    for j, a in enumerate(blocks):
        piece = ext.narrow(dim, j * block, window)
        per_entry += (a @ piece.transpose(2, 3) if dim == 2 else a.transpose(2, 3) @ piece).sum((0, 1))
    make = lambda: _band_taps(block, window, length, back.device)  # noqa: E731
    entries, taps = stage.cached(("band taps", back.device), make, (block, window))
    return earlier, per_entry.new_zeros(length).index_add_(0, taps, per_entry.flatten()[entries])


def _band_taps(rows: int, cols: int, length: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """Where the weights sit in :func:`_band`'s ``(rows, cols)`` matrix, flattened: the entries
    that hold one and the tap each holds."""
    q = (torch.arange(cols, device=device)[None, :] - torch.arange(rows, device=device)[:, None]).flatten()
    entries = ((q >= 0) & (q < length)).nonzero().squeeze(1)
    return entries, q[entries]


def _line_matrix(stage: Stage, kind: str, dtype: torch.dtype, n: int, num_t: int) -> Tensor:
    """The correlation along a line of ``n`` cells as one matrix per orientation, ``(T, n, n)``:
    ``[t, p, r] = weights[r - p - start_t]`` for dim 2 (left-multiplies the line), its
    transpose for dim 3 (right-multiplies); 0 off the kernel (see :func:`_line_taps`)."""

    def make() -> Tensor:
        weights = _weights(stage, kind, dtype)
        entries, taps = _line_taps(stage, n, num_t, weights.device)
        matrix = weights.new_zeros(num_t * n * n)
        return matrix.index_put_((entries,), weights[taps]).view(num_t, n, n)

    return stage.cached(("line", kind, dtype), make, (n, num_t))


def _line_taps(stage: Stage, n: int, num_t: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """Where the weights sit in :func:`_line_matrix`'s matrix, flattened: the entries that hold
    one and the tap each holds (only ``n * L`` of the ``n * n`` entries per orientation)."""

    def make() -> tuple[Tensor, Tensor]:
        starts = torch.tensor(stage.starts(num_t), device=device)
        cells = torch.arange(n, device=device)
        q = cells[None, None, :] - cells[None, :, None] - starts[:, None, None]  # (T, p, r)
        q = (q if stage.dim == 2 else q.transpose(1, 2)).flatten()
        entries = ((q >= 0) & (q < len(stage))).nonzero().squeeze(1)
        return entries, q[entries]

    return stage.cached(("line taps", device), make, (n, num_t))


def _circulant_matrix(stage: Stage, kind: str, dtype: torch.dtype) -> Tensor:
    """``matrix[j, i] = weights[(i - j) mod T]``, ``(T, T)``."""
    weights = _weights(stage, kind, dtype)
    return stage.cached(("circulant", kind, dtype), lambda: weights[_circulant_index(len(stage), weights.device)])


# -- the log semiring ---------------------------------------------------------------------------------


def _log_message(semiring: type, x: Tensor, stages: list[Stage], checks: Checks | None) -> Tensor:
    """The fused message: its values by :func:`_log_message_values` in every grad mode, its
    gradient (where one is recorded) by :func:`_fused_gradient` from the sums the values kept,
    or, where that does not serve (see there) and for a gradient of the gradient, by
    differentiating :func:`_log_message_graph`, which leaves the sums unscaled for the backward
    pass (see :func:`_headroom`)."""
    num_t = x.shape[1]
    kernels = [s.kernel for s in stages]
    if not records_graph(x, *kernels):
        return _log_message_values(semiring, x, stages, checks)

    def graph(x: Tensor, *kernels: Tensor) -> Tensor:
        # fresh stages around the kernels the gradient is taken for: nothing derived from them
        # (exponentiated weights, matrices) is shared with another backward pass
        fresh = [Stage(s.dim, k, s.starts(num_t) if s.dim != 1 else 0) for s, k in zip(stages, kernels, strict=True)]
        return _log_message_graph(semiring, x, fresh)

    def values(*_: Tensor) -> tuple[Tensor, list[Tensor]]:
        kept: list[Tensor] = []
        return _log_message_values(semiring, x, stages, checks, kept), kept

    def gradient(kept: tuple[Tensor, ...], grad: Tensor, wanted: tuple[bool, ...]) -> list[Tensor | None] | None:
        return _fused_gradient(x.dtype, stages, kept, grad, wanted)

    return values_with_gradient_of(values, graph, x, *kernels, gradient=gradient)


def _log_message_values(
    semiring: type, x: Tensor, stages: list[Stage], checks: Checks | None, kept: list[Tensor] | None = None
) -> Tensor:
    """All stages in the exponential domain at once, each map's maximum shifted to near the top
    of the float range (:func:`_headroom`): one ``exp`` and one ``log`` for the message.
    Where some output came out too small to be accurate (a window more than about 130 nats
    below the map's maximum in float32), the message is computed again in float64 (about
    1300 nats), and beyond that stage by stage, each stage
    exact; outputs with no finite term at all are exactly ``-inf`` already (found by running
    the stages on the indicator of finite values).

    Inside :class:`~torchparse.core.semiring.DeferredChecks` the fused result is returned as it is and whether it is
    accurate is recorded on the device instead (no value is read back).

    ``kept``, where given, receives the fused pass's sums (see :func:`_fused_total`) where its
    values are the fused pass's in the map's dtype, and stays empty otherwise."""
    if checks is not None:
        total, offset, threshold = _fused_total(x, stages, _headroom(x.dtype, stages), kept)
        checks.record(_underflowed(x, stages, total, threshold))
        return _logged(total, offset, kept is not None)
    return _checked_message(semiring, x, stages, scaled=True, kept=kept)


def _log_message_graph(semiring: type, x: Tensor, stages: list[Stage]) -> Tensor:
    """The fused message as the backward pass differentiates it: the sums unscaled (headroom
    0), so that the gradients, which divide by them, stay in the float's normal range (scaled
    up, they made intermediate gradients subnormal, and a training step ran 4x slower); each
    fused attempt's accuracy is tested, whether or not the forward values deferred theirs."""
    return _checked_message(semiring, x, stages, scaled=False)


def _fused_gradient(
    dtype: torch.dtype, stages: list[Stage], kept: tuple[Tensor, ...], grad: Tensor, wanted: tuple[bool, ...]
) -> list[Tensor | None] | None:
    """The gradient of the fused message for ``x`` and the stages' kernels (``wanted`` says
    which), from what its values kept (:func:`_fused_total`): the maps ``e_0 = exp(x - shift)``,
    ``e_k = stage_k(e_{k-1})`` and the sums ``total = e_n``, of the message
    ``m = log(total) + offset``. The gradient ``grad`` of ``m`` is ``grad / total`` for the sums;
    each stage, a linear map with matrix entries ``w[q] = exp(kernel[q] - shift_k)``, passes it
    back by its transposed matrix, and its kernel's gradient is ``w[q]`` times the sum of the
    products of that gradient and the stage's input over the matrix entries that hold ``w[q]``;
    ``x``'s is ``e_0`` times the gradient of ``e_0``.

    The values are scaled by ``e^headroom`` (:func:`_headroom`), which cancels between the
    maps and the sums' reciprocals; the gradient works unscaled, every map multiplied by
    ``e^-headroom`` and flushed to 0 below ``finfo.tiny`` there (as :func:`_log_message_graph`
    computes them), so that no factor is subnormal (subnormal gradients made a training step
    4x slower) and none overflows. ``None`` where this does not serve: nothing was kept (the
    values came from float64 or stage by stage), or a sum that is not 0 is too small for the
    unscaled threshold (there the differentiated graph takes float64)."""
    if not kept or not any(wanted):
        return None
    *inputs, total = kept
    info = torch.finfo(dtype)
    scale = math.exp(-_headroom(dtype, stages))
    threshold = _FLUSH * math.prod(len(stage) for stage in stages) * info.tiny / info.eps
    if bool(((total > 0) & (total < threshold / scale)).any()):
        return None

    def unscaled(e: Tensor) -> Tensor:
        return F.threshold(e, info.tiny / scale, 0.0).mul_(scale)

    # a sum of 0 has no finite term (the values checked that): its message is -inf, its gradient 0
    back = (grad / (total * scale)).masked_fill_(total == 0, 0.0)
    want_x, want_kernels = wanted[0], wanted[1:]
    found: list[Tensor | None] = [None] * (1 + len(stages))
    first = None
    for k in range(len(stages) - 1, -1, -1):
        further = want_x or any(want_kernels[:k])  # whether an earlier step needs this one's gradient
        if not (further or want_kernels[k]):
            break
        e = unscaled(inputs[k]) if want_kernels[k] or (k == 0 and want_x) else None
        stage = stages[k]
        back, weights = _stage_gradient(stage, e, back, further, want_kernels[k])
        if weights is not None:
            found[1 + k] = (weights * _weights(stage, "exp", dtype)).to(stage.kernel.dtype)
        first = e
    if want_x:
        found[0] = first * back
    return found


def _stage_gradient(
    stage: Stage, e: Tensor | None, back: Tensor, further: bool, weights: bool
) -> tuple[Tensor | None, Tensor | None]:
    """For ``out = _linear_stage(e, stage, "exp")`` and ``back`` the gradient of ``out``: the
    gradient of ``e`` (where ``further``) and that of the stage's exponentiated weights (where
    ``weights``; it reads ``e``)."""
    dtype, num_t = back.dtype, back.shape[1]
    if stage.dim == 1:  # out = C @ e per pixel, C[j, i] = w[(i - j) mod T]
        matrix = _circulant_matrix(stage, "exp", dtype)
        earlier = (matrix.t() @ back.flatten(2)).view(back.shape) if further else None
        if not weights:
            return earlier, None
        per_entry = (back.flatten(2) @ e.flatten(2).transpose(1, 2)).sum(0)
        taps = _circulant_index(num_t, back.device).flatten()
        return earlier, per_entry.new_zeros(len(stage)).index_add_(0, taps, per_entry.flatten())
    n = back.shape[stage.dim]
    if n > _DENSE_LINE:
        return _banded_gradient(stage, e, back, further, weights)
    matrix = _line_matrix(stage, "exp", dtype, n, num_t)
    if stage.dim == 2:  # out = M @ e
        earlier = matrix.transpose(1, 2) @ back if further else None
        per_entry = (back @ e.transpose(2, 3)).sum(0) if weights else None
    else:  # out = e @ M
        earlier = back @ matrix.transpose(1, 2) if further else None
        per_entry = (e.transpose(2, 3) @ back).sum(0) if weights else None
    if per_entry is None:
        return earlier, None
    entries, taps = _line_taps(stage, n, num_t, back.device)
    return earlier, per_entry.new_zeros(len(stage)).index_add_(0, taps, per_entry.flatten()[entries])


def _checked_message(
    semiring: type, x: Tensor, stages: list[Stage], scaled: bool, kept: list[Tensor] | None = None
) -> Tensor:
    """The fused message in the map's dtype, where it is inaccurate in float64, and stage by
    stage where that is inaccurate too; ``scaled``: with :func:`_headroom`, else unscaled.
    ``kept`` receives the sums of the first (see :func:`_log_message_values`)."""
    wider = x.dtype != torch.float64
    headroom = _headroom(x.dtype, stages) if scaled else 0.0
    out = _fused_message(x, stages, headroom, zeros_may_be_exact=not wider, kept=kept)
    if out is None and kept is not None:
        kept.clear()
    if out is None and wider:
        headroom = _headroom(torch.float64, stages) if scaled else 0.0
        wide = _fused_message(x.double(), stages, headroom, zeros_may_be_exact=True)
        out = None if wide is None else wide.to(x.dtype)
    return _exact_stages(semiring, x, stages) if out is None else out


def _differentiable(x: Tensor, stages: list[Stage]) -> bool:
    return records_graph(x, *(stage.kernel for stage in stages))


def _fused_total(
    x: Tensor, stages: list[Stage], headroom: float, kept: list[Tensor] | None = None
) -> tuple[Tensor, Tensor, float]:
    """The fused message's sums in the exponential domain, their log-offset and their accuracy
    threshold: the message is ``_logged(total, offset)``; a sum at or above the threshold is
    accurate, one below it only if it has no finite term at all (then it is 0, the message
    exactly ``-inf``). ``kept`` (without gradients only) receives every stage's input and the
    sums, ``1 + len(stages)`` maps, none of them changed afterwards (``_logged`` with ``keep``)."""
    peak = x.detach().amax((1, 2, 3), keepdim=True)
    shift = torch.where(torch.isfinite(peak), peak - headroom, torch.zeros_like(peak))
    info = torch.finfo(x.dtype)
    threshold = _FLUSH * math.prod(len(stage) for stage in stages) * info.tiny / info.eps
    offset = shift
    for stage in stages:
        offset = offset + _shift(stage).to(x.dtype)
    if not _differentiable(x, stages):  # the same steps in place: fewer passes over memory
        total = exp_normal_(x - shift)
        for stage in stages:
            if kept is not None:
                kept.append(total)
            total = F.threshold_(_linear_stage(total, stage, "exp"), info.tiny, 0.0)
        if kept is not None:
            kept.append(total)
        return total, offset, threshold
    total = exp_normal(x - shift)
    for stage in stages:
        # subnormal sums are flushed too: each loses less than `tiny`, counted in the threshold
        total = F.threshold(_linear_stage(total, stage, "exp"), info.tiny, 0.0)
    return total, offset, threshold


def _headroom(dtype: torch.dtype, stages: list[Stage]) -> float:
    """How far above 1 (in nats) the fused message's values put each map's maximum: as far as
    the largest float allows for a sum of all the terms of a window (each at most that
    maximum), so that the sums of values far below it underflow as late as possible (about 130
    nats below the maximum in float32 instead of 58). The same in every grad mode; only the
    backward pass works unscaled (:func:`_log_message_graph`)."""
    terms = math.prod(len(stage) for stage in stages)
    return max(0.0, math.log(torch.finfo(dtype).max) - math.log(terms) - 2.0)


def _logged(total: Tensor, offset: Tensor, keep: bool = False) -> Tensor:
    """``log(total) + offset``; without gradients in place (``total`` is then used up, unless
    ``keep``: the same kernels, the same numbers, into a new tensor)."""
    if records_graph(total):
        return safe_log(total) + offset
    return (torch.log(total) if keep else total.log_()).add_(offset)


def _underflowed(x: Tensor, stages: list[Stage], total: Tensor, threshold: float) -> Tensor:
    """Whether some sum of the fused message is too small to be accurate although it has a
    finite term (0-d bool; the terms are counted exactly by running the stages on the indicator
    of finite values)."""
    count = torch.isfinite(x).to(x.dtype)
    for stage in stages:
        count = _linear_stage(count, stage, "finite")
    return ((total.detach() < threshold) & (count > 0)).any()


def _fused_message(
    x: Tensor, stages: list[Stage], headroom: float, zeros_may_be_exact: bool, kept: list[Tensor] | None = None
) -> Tensor | None:
    """:meth:`~torchparse.core.semiring.LogSemiring.message` in one pass, or ``None`` where some output is not accurate
    (any output too small, unless ``zeros_may_be_exact`` and those outputs have no finite term);
    ``kept``: see :func:`_fused_total`."""
    total, offset, threshold = _fused_total(x, stages, headroom, kept)
    if not _accurate(x, stages, total, threshold, headroom, zeros_may_be_exact):
        return None
    return _logged(total, offset, kept is not None)


def _accurate(
    x: Tensor, stages: list[Stage], total: Tensor, threshold: float, headroom: float, zeros_may_be_exact: bool
) -> bool:
    """Whether every sum ``total`` of the fused message is accurate (see :func:`_fused_message`)."""
    if bool(total.detach().amin() >= threshold):  # the usual case: every sum accurate
        return True
    # Every term is at least exp(headroom - spread): if that is above the threshold nothing
    # underflowed, a zero sum has no finite term (exactly -inf) and every other sum is accurate.
    spread = finite_range(x, (1, 2, 3)).amax() + sum(_spread(stage) for stage in stages)
    if bool(spread <= headroom + math.log(1 / threshold)):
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
    band = _stage_band(stage, "exp", x.dtype, block, window)
    total = exp_normal(pieces - shift) @ band.t()  # (..., block) per block
    out = _join_blocks(safe_log(total) + shift + _shift(stage), dim).narrow(dim, 0, n)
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
    out = safe_log(total) + shift + _shift(stage)
    info = torch.finfo(x.dtype)
    threshold = _FLUSH * num_t * info.tiny / info.eps
    if bool(total.detach().amin() >= threshold):  # the usual case: every output accurate
        return out
    inaccurate = (total.detach() < threshold) & supported
    if bool(inaccurate.any()):
        b, j, y, xx = inaccurate.nonzero().unbind(1)
        windows = x[b[:, None], torch.arange(num_t, device=x.device), y[:, None], xx[:, None]]
        exact = logsumexp_rows(windows + w[_circulant_index(num_t, x.device)][j])
        out = out.index_put((b, j, y, xx), exact)
    return out


def _linear_stage(e: Tensor, stage: Stage, kind: str) -> Tensor:
    """One stage on non-negative values ``e`` ``(B, T, H, W)`` (zero off the grid) with the
    stage's ``kind`` of weights (see :func:`_weights`)."""
    if stage.dim == 1:
        return (_circulant_matrix(stage, kind, e.dtype) @ e.flatten(2)).view(e.shape)
    dim, n, length = stage.dim, e.shape[stage.dim], len(stage)
    if n <= _DENSE_LINE:  # one matrix per orientation, the shift inside it: no padding, no gather
        matrix = _line_matrix(stage, kind, e.dtype, n, e.shape[1])
        return matrix @ e if dim == 2 else e @ matrix
    count = -(-n // _LINEAR_BLOCK)
    block = -(-n // count)  # equal blocks, the last one possibly overhanging the line
    window = block + length - 1
    ext = aligned(e, stage, (count - 1) * block + window, 0.0)
    band = _stage_band(stage, kind, e.dtype, block, window)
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
    ext = aligned(x, stage, (-(-n // block) - 1) * block + window, fill)
    return ext, ext.unfold(dim, window, block)


def _circulant_index(num_t: int, device: torch.device) -> Tensor:
    t = torch.arange(num_t, device=device)
    return (t[None, :] - t[:, None]) % num_t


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


def _exact_correlate(out: Tensor, mask: Tensor, ext: Tensor, kernel: Tensor, dim: int) -> Tensor:
    """Replace the masked outputs of a correlation by an exact log-sum-exp over their windows."""
    b, t, y, x = mask.nonzero().unbind(1)
    q = torch.arange(kernel.shape[0], device=ext.device)
    if dim == 2:
        windows = ext[b[:, None], t[:, None], y[:, None] + q, x[:, None]]
    else:
        windows = ext[b[:, None], t[:, None], y[:, None], x[:, None] + q]
    return out.index_put((b, t, y, x), logsumexp_rows(windows + kernel))


# -- the max semiring ---------------------------------------------------------------------------------


def _max_correlate(x: Tensor, stage: Stage) -> Tensor:
    dim, kernel = stage.dim, stage.kernel
    n, length = x.shape[dim], len(stage)
    if records_graph(x, kernel):
        ext = aligned(x, stage, n + length - 1)
        out = ext.narrow(dim, 0, n) + kernel[0]
        for q in range(1, length):
            out = torch.maximum(out, ext.narrow(dim, q, n) + kernel[q])
        return out
    if _compiled_fits(x, stage):
        return _compiled_correlate(x, stage)
    if dim == 2:
        return _window_max(aligned(x, stage, n + length - 1), _taps(stage), 2, n)
    # Along x each tap would be a row-by-row operation on short, misaligned rows (2x slower per
    # tap than along y, where a shifted map is one contiguous run): the taps run on the
    # transposed map, and the result is transposed back.
    ext = aligned(x.transpose(2, 3), stage, n + length - 1, dim=2)
    return _window_max(ext, _taps(stage), 2, n).transpose(2, 3).contiguous()


def _max_circulant(x: Tensor, stage: Stage) -> Tensor:
    num_t, w = x.shape[1], stage.kernel
    # ext[:, j + d] = x[:, (j + d) mod T]: the orientations wrapped once
    ext = torch.cat([x, x[:, : num_t - 1]], 1)
    if records_graph(x, w):
        windows = ext.unfold(1, num_t, 1)  # (B, T, H, W, T): windows[b, j, ..., d] = ext[b, j + d]
        return (windows + w).amax(-1)
    if _compiled_fits(x, stage):
        batch, _, height, width = x.shape
        lines = ext.view(batch, 1, 2 * num_t - 1, height * width)
        return native.window_max(lines, stage.kernel, num_t, [0]).view(x.shape)
    return _window_max(ext, _taps(stage), 1, num_t)


def _compiled_fits(x: Tensor, stage: Stage) -> bool:
    """Whether the compiled kernel (:mod:`torchparse.core.native`) serves this stage: a CPU map of
    float32/float64 and neither it nor the taps holding NaN or ``+inf`` (which the torch loop
    propagates as the kernel does not)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or not native.available():
        return False
    if not stage.cached(("taps ordinary",), lambda: all(v < math.inf for v in _taps(stage))):  # False for NaN
        return False
    return float(x.amax()) < math.inf


def _compiled_correlate(x: Tensor, stage: Stage) -> Tensor:
    """The max-plus correlation by the compiled kernel: ``x`` padded (not gathered) to hold every
    orientation's window, each orientation read from its own offset."""
    batch, num_t, height, width = x.shape
    dim, n, length = stage.dim, x.shape[stage.dim], len(stage)
    starts = stage.starts(num_t)
    low = min(starts)
    ext = extend(x, dim, low, n + length - 1 + max(starts) - low).contiguous()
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
