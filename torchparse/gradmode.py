"""The grad-mode policy: one test of whether an operation records an autograd graph, and the
same forward numbers whether it does or not.

Speed code takes steps in place, keeps results between calls and picks other kernels when no
graph is recorded; every such choice asks :func:`records_graph`, so that "without gradients"
means the same thing everywhere. Such choices change the time and the memory a call takes,
never the values it computes: where the fastest way to differentiate a step is not the way
its values are computed without gradients, :func:`values_with_gradient_of` computes the values
the one way and the gradient the other (by a graph rerun in the backward pass, or by a backward
pass written for the computation), so that the forward values are bit for bit the same
under ``torch.no_grad``, ``torch.inference_mode`` and with gradients recorded
(``tests/test_gradmode.py``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

__all__ = ["records_graph", "values_with_gradient_of"]


def records_graph(*tensors: Tensor) -> bool:
    """Whether autograd records an operation on ``tensors`` now: gradients are enabled and one of
    them requires a gradient (else the operation may run in place or be kept).

    Examples:
        >>> import torch
        >>> from torchparse.gradmode import records_graph
        >>> w = torch.zeros(2, requires_grad=True)
        >>> records_graph(torch.zeros(2), w), records_graph(torch.zeros(2))
        (True, False)
        >>> with torch.no_grad():
        ...     records_graph(w)
        False
    """
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def values_with_gradient_of(
    values: Callable[..., Any],
    graph: Callable[..., Tensor],
    *inputs: Tensor,
    gradient: Callable[[tuple[Tensor, ...], Tensor, tuple[bool, ...]], Sequence[Tensor | None] | None] | None = None,
) -> Tensor:
    """``values(*inputs)``, computed without a graph (as under ``torch.no_grad``), whose gradient
    is that of ``graph(*inputs)``, a differentiable computation of the same function (to
    rounding) that is rerun in the backward pass. With gradients recorded the forward values are
    then those of the no-gradient path, and the backward pass uses the method that suits it
    (another kernel, another scaling); it is itself differentiable when a gradient of the
    gradient is asked for (``create_graph=True``). Without a graph recorded it is plainly
    ``values(*inputs)`` (its first element where ``gradient`` is given).

    Args:
        values: the forward computation, run with gradients disabled.
        graph: the computation the gradient is taken of, run again in the backward pass.
        inputs: the tensors both read (those that require a gradient get one).
        gradient: a backward pass that reruns nothing, written for the computation: ``values``
            then returns ``(values, kept)``, ``kept`` a sequence of tensors it computed on the
            way, and ``gradient(kept, grad, wanted)`` returns one gradient per input (``None``
            where ``wanted`` is ``False``) from them, or ``None`` where it cannot serve that
            call; ``graph`` is rerun then, and for a gradient of the gradient (``gradient`` is
            called with gradients disabled only).

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 2.0], requires_grad=True)
        >>> y = values_with_gradient_of(lambda t: t.exp().log1p(), lambda t: torch.nn.functional.softplus(t), x)
        >>> y.requires_grad, torch.equal(y.detach(), x.detach().exp().log1p())
        (True, True)
        >>> y.sum().backward()
        >>> torch.allclose(x.grad, torch.sigmoid(x.detach()))
        True
        >>> def exp_kept(t):  # exp, the gradient from the kept value itself
        ...     e = t.exp()
        ...     return e, [e]
        >>> z = torch.zeros(2, requires_grad=True)
        >>> y = values_with_gradient_of(exp_kept, torch.exp, z, gradient=lambda kept, grad, wanted: [grad * kept[0]])
        >>> torch.autograd.grad(y.sum(), z)[0].tolist()
        [1.0, 1.0]
    """
    if not records_graph(*inputs):
        return values(*inputs) if gradient is None else values(*inputs)[0]
    return _ValuesWithGradientOf.apply(values, graph, gradient, *inputs)


class _ValuesWithGradientOf(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, graph, gradient, *inputs):  # type: ignore[override]
        ctx.graph, ctx.gradient, ctx.num_inputs = graph, gradient, len(inputs)
        out, kept = (values(*inputs), ()) if gradient is None else values(*inputs)
        # an inference tensor (made under inference_mode, so needing no gradient) cannot be
        # saved for backward; it is held as it is and copied for the rerun graph
        ctx.inference = {n: t for n, t in enumerate(inputs) if t.is_inference()}
        ctx.save_for_backward(*(None if n in ctx.inference else t for n, t in enumerate(inputs)), *kept)
        return out

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        saved = ctx.saved_tensors
        inputs = [ctx.inference[n].clone() if n in ctx.inference else t for n, t in enumerate(saved[: ctx.num_inputs])]
        wanted = ctx.needs_input_grad[3:]
        # a gradient of the gradient needs the rerun graph to reach the inputs themselves;
        # otherwise it runs on detached copies, and the caller's graph is left as it is
        create = torch.is_grad_enabled()
        if ctx.gradient is not None and not create:
            found = ctx.gradient(saved[ctx.num_inputs :], grad, wanted)
            if found is not None:
                return (None, None, None, *found)
        with torch.enable_grad():
            leaves = [t if create else t.detach().requires_grad_(need) for t, need in zip(inputs, wanted, strict=True)]
            out = ctx.graph(*leaves)
            asked = [t for t, need in zip(leaves, wanted, strict=True) if need]
            found = iter(torch.autograd.grad(out, asked, grad, create_graph=create, allow_unused=True))
        return (None, None, None, *(next(found) if need else None for need in wanted))
