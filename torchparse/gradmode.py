"""The grad-mode policy: one test of whether an operation records an autograd graph, and the
same forward numbers whether it does or not.

Speed code takes steps in place, keeps results between calls and picks other kernels when no
graph is recorded; every such choice asks :func:`records_graph`, so that "without gradients"
means the same thing everywhere. Such choices change the time and the memory a call takes,
never the values it computes: where the fastest way to differentiate a step is not the way
its values are computed without gradients, :func:`values_with_gradient_of` computes the values
the one way and the gradient the other, so that the forward values are bit for bit the same
under ``torch.no_grad``, ``torch.inference_mode`` and with gradients recorded
(``tests/test_gradmode.py``).
"""

from __future__ import annotations

from collections.abc import Callable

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


def values_with_gradient_of(values: Callable[..., Tensor], graph: Callable[..., Tensor], *inputs: Tensor) -> Tensor:
    """``values(*inputs)``, computed without a graph (as under ``torch.no_grad``), whose gradient
    is that of ``graph(*inputs)``, a differentiable computation of the same function (to
    rounding) that is rerun in the backward pass. With gradients recorded the forward values are
    then those of the no-gradient path, and the backward pass uses the method that suits it
    (another kernel, another scaling); it is itself differentiable when a gradient of the
    gradient is asked for (``create_graph=True``). Without a graph recorded it is plainly
    ``values(*inputs)``.

    Args:
        values: the forward computation, run with gradients disabled.
        graph: the computation the gradient is taken of, run again in the backward pass.
        inputs: the tensors both read (those that require a gradient get one).

    Examples:
        >>> import torch
        >>> x = torch.tensor([1.0, 2.0], requires_grad=True)
        >>> y = values_with_gradient_of(lambda t: t.exp().log1p(), lambda t: torch.nn.functional.softplus(t), x)
        >>> y.requires_grad, torch.equal(y.detach(), x.detach().exp().log1p())
        (True, True)
        >>> y.sum().backward()
        >>> torch.allclose(x.grad, torch.sigmoid(x.detach()))
        True
    """
    if not records_graph(*inputs):
        return values(*inputs)
    return _ValuesWithGradientOf.apply(values, graph, *inputs)


class _ValuesWithGradientOf(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, graph, *inputs):  # type: ignore[override]
        ctx.graph = graph
        # an inference tensor (made under inference_mode, so needing no gradient) cannot be
        # saved for backward; it is held as it is and copied for the rerun graph
        ctx.inference = {n: t for n, t in enumerate(inputs) if t.is_inference()}
        ctx.save_for_backward(*(None if n in ctx.inference else t for n, t in enumerate(inputs)))
        return values(*inputs)

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        inputs = [ctx.inference[n].clone() if n in ctx.inference else t for n, t in enumerate(ctx.saved_tensors)]
        wanted = ctx.needs_input_grad[2:]
        # a gradient of the gradient needs the rerun graph to reach the inputs themselves;
        # otherwise it runs on detached copies, and the caller's graph is left as it is
        create = torch.is_grad_enabled()
        with torch.enable_grad():
            leaves = [t if create else t.detach().requires_grad_(need) for t, need in zip(inputs, wanted, strict=True)]
            out = ctx.graph(*leaves)
            asked = [t for t, need in zip(leaves, wanted, strict=True) if need]
            found = iter(torch.autograd.grad(out, asked, grad, create_graph=create, allow_unused=True))
        return (None, None, *(next(found) if need else None for need in wanted))
