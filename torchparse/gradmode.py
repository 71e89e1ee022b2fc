"""The one test of whether an operation records an autograd graph.

Speed code takes steps in place, keeps results between calls and picks other kernels when no
graph is recorded; every such choice asks :func:`records_graph`, so that "without gradients"
means the same thing everywhere.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["records_graph"]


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
