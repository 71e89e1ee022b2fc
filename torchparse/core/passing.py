"""Message passing on a part tree, written once over the semirings.

Three sweeps serve every query of :class:`~torchparse.PoseDistribution`:

- :func:`upward` (leaves first): each part's belief ``a_i = phi_i + sum of its children's
  messages`` (eq. 5) and its message to the parent (eq. 4). In the log semiring the root's
  belief sums to log Z; in the max semiring its maximum is the best score.
- :func:`downward` (root first): what the rest of the tree says about each part (eq. 6); with
  the upward beliefs it gives the marginals (log) or the max-marginals (max).
- :func:`descend` (root first): each part's state chosen given its parent's, by the semiring's
  ``select`` on ``psi + a_i``: the most likely pose (max) or exact samples (log).

The unaries are ``(B, K, T, H', W')``; beliefs, messages and outside terms are per part
``(B, T, H', W')``; the pairwise terms come from a :class:`~torchparse.core.pairwise.BinnedPairwise`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .pairwise import BinnedPairwise
from .semiring import Semiring

__all__ = ["descend", "downward", "upward"]


def upward(phi: Tensor, pairwise: BinnedPairwise, semiring: type[Semiring]) -> tuple[list[Tensor], list[Tensor | None]]:
    """Beliefs ``a_i`` (eq. 5) and messages ``m_i`` to the parent (eq. 4, ``None`` for the root).

    Examples:
        >>> from torchparse.core.semiring import LogSemiring
        >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
        ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])  # 3 bins of 1 cell, T = 4
        >>> beliefs, messages = upward(torch.zeros(1, 2, 4, 5, 5), pw, LogSemiring)
        >>> messages[0], messages[1].shape, torch.allclose(messages[1][0, :, 2, 2], torch.tensor(36.0).log())
        (None, torch.Size([1, 4, 5, 5]), True)
    """
    k = pairwise.num_parts
    beliefs: list[Tensor] = [phi[:, 0]] * k
    messages: list[Tensor | None] = [None] * k
    for i in reversed(pairwise.order):
        belief = phi[:, i]
        for n, child in enumerate(pairwise.children[i]):
            # the first sum is a new tensor: the later ones may go into it in place
            belief = belief + messages[child] if n == 0 else belief.add_(messages[child])
        beliefs[i] = belief
        if pairwise.parents[i] != -1:
            messages[i] = pairwise.message(i, semiring, belief, "up")
    return beliefs, messages


def downward(
    phi: Tensor, messages: list[Tensor | None], pairwise: BinnedPairwise, semiring: type[Semiring]
) -> list[Tensor]:
    """The outside term of every part (eq. 6): the semiring sum over the states of all other parts
    of their potentials, given the part's state (the root's: zeros).

    Examples:
        >>> from torchparse.core.semiring import LogSemiring
        >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
        ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])  # 3 bins of 1 cell, T = 4
        >>> phi = torch.zeros(1, 2, 4, 5, 5)
        >>> outside = downward(phi, upward(phi, pw, LogSemiring)[1], pw, LogSemiring)
        >>> bool((outside[0] == 0).all()), torch.allclose(outside[1][0, :, 2, 2], torch.tensor(36.0).log())
        (True, True)
    """
    outside: list[Tensor] = [torch.zeros_like(phi[:, 0])] * pairwise.num_parts
    for i in pairwise.order[1:]:
        j = pairwise.parents[i]
        # Built from the parent's other inputs, not as belief minus message: no cancellation.
        rest = phi[:, j] + outside[j]
        for sibling in pairwise.children[j]:
            if sibling != i:
                rest.add_(messages[sibling])
        outside[i] = pairwise.message(i, semiring, rest, "down")
    return outside


@torch.no_grad()  # not inference_mode: the poses may index tensors that autograd tracks
def descend(
    beliefs: list[Tensor],
    pairwise: BinnedPairwise,
    semiring: type[Semiring],
    n: int = 1,
    generator: torch.Generator | None = None,
    roots: Tensor | None = None,
) -> Tensor:
    """Poses chosen root first from the upward ``beliefs``: long ``(n, B, K, 3)`` as ``(t, y, x)``.

    The root's state by ``semiring.select`` on its belief, or the given ``roots`` (long
    ``(n, B, 3)`` states), every other part's by ``select`` on ``psi + a_i`` given its parent's
    state (max: backtracking of the most likely pose, or of the best pose with its root at each
    given state; log: ancestral sampling, ``n`` independent draws). Queries of one image whose
    parents are in one state share that part's conditional, computed once
    (:meth:`~torchparse.core.semiring.Semiring.select_rows`): the same poses, from the same
    random numbers, as a conditional computed for each query.

    Examples:
        >>> from torchparse.core.semiring import LogSemiring
        >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
        ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])  # 3 bins of 1 cell, T = 4
        >>> beliefs, _ = upward(torch.zeros(2, 2, 4, 5, 5), pw, LogSemiring)
        >>> descend(beliefs, pw, LogSemiring, n=3, generator=torch.Generator().manual_seed(0)).shape
        torch.Size([3, 2, 2, 3])
    """
    root = beliefs[pairwise.root]
    batch_size = root.shape[0]
    if roots is None:
        flat = semiring.select(root.flatten(1), n, generator).t().reshape(-1)  # (n*B,), sample-major
        root_states = _unravel(flat, root.shape[1:])
    else:
        n = roots.shape[0]
        root_states = roots.reshape(n * batch_size, 3)
    batch = torch.arange(batch_size, device=root.device).repeat(n)
    states: list[Tensor] = [root_states] * pairwise.num_parts
    for i in pairwise.order[1:]:
        parent = states[pairwise.parents[i]]
        if n == 1:  # one query per image: nothing to share
            scores, origin = pairwise.conditional(i, beliefs[i], batch, parent)
            chosen = semiring.select(scores.flatten(1), 1, generator)[:, 0]
        else:
            # queries with one image and one parent state share the conditional: computed once
            # for each distinct pair (samples of a peaked posterior repeat their parents' states)
            first, rows = _distinct(batch, parent, root.shape[1:])
            scores, origin = pairwise.conditional(i, beliefs[i], batch[first], parent[first])
            chosen, origin = semiring.select_rows(scores.flatten(1), rows, generator), origin.index_select(0, rows)
        states[i] = _unravel(chosen, scores.shape[1:]) + torch.cat([torch.zeros_like(origin[:, :1]), origin], 1)
    return torch.stack(states, 1).reshape(n, batch_size, pairwise.num_parts, 3)


def _distinct(batch: Tensor, states: Tensor, shape) -> tuple[Tensor, Tensor]:
    """The distinct ``(image, state)`` pairs of the queries ``batch`` ``(N,)``, ``states`` ``(N, 3)``
    on a ``(T, H, W)`` grid: one query of each pair ``(U,)`` and each query's pair ``(N,)``."""
    num_t, height, width = shape
    key = ((batch * num_t + states[:, 0]) * height + states[:, 1]) * width + states[:, 2]
    _, rows = torch.unique(key, return_inverse=True)
    # any query of a pair stands for it: they hold the same image and state
    first = torch.empty(int(rows.max()) + 1, dtype=torch.long, device=key.device)
    first.scatter_(0, rows, torch.arange(len(key), device=key.device))
    return first, rows


def _unravel(flat: Tensor, shape) -> Tensor:
    """Flat indices ``(N,)`` into a ``(T, H, W)`` grid -> long ``(N, 3)``."""
    _, height, width = shape
    return torch.stack([flat // (height * width), (flat // width) % height, flat % width], -1)
