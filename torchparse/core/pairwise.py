"""The pairwise terms of a part tree as data: binned offset and angle weights per part.

``psi_i(l_i, l_j)`` between part ``i`` at ``(t, y, x)`` and its parent ``j`` at ``(t', y', x')``
(the paper's eq. 2, a separable binned histogram) is
``alpha_theta[bin_theta((t - t') mod T)] + alpha_y[bin_y(dy)] + alpha_x[bin_x(dx)]`` with
``(dy, dx) = (y - y' - oy[t'], x - x' - ox[t'])`` the deviation from the expected anchor, and
``-inf`` outside the bin grid. :class:`BinnedPairwise` holds those weights as tensors, each
with an optional leading batch dimension, so that they may come from a network as well as from
:class:`~torchparse.TreeCRF`'s parameters; message passing reads its messages from here.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..caching import Cache
from .semiring import Semiring, Stage

__all__ = ["BinnedPairwise"]


class BinnedPairwise:
    """Binned offset weights of every part relative to its parent.

    Args:
        parents: ``K`` parent indices, ``-1`` for the root (exactly one).
        alpha_y: per part the weights of its ``n_y`` vertical spatial bins (an odd count),
            ``(n_y,)`` or ``(B, n_y)``; ``None`` for the root.
        alpha_x: the same for its ``n_x`` horizontal bins.
        alpha_theta: per part the weights of its ``T / b_theta`` angular bins, ``(T / b_theta,)``
            or ``(B, T / b_theta)``; ``None`` for the root.
        offsets: per part the expected anchor offset from the parent for each parent orientation,
            long ``(T, 2)`` as ``(oy, ox)`` in grid cells; ``None`` for the root.
        bin_size: per part the cells per spatial bin ``(b_y, b_x)`` (an int for both); ``None``
            for the root.
        angle_bin_size: orientation steps per angular bin ``b_theta`` (divides ``T``).

    Convention:
        Spatial bins: ``n`` bins of ``b`` cells; bin ``k`` in ``-(n//2) .. n//2`` holds the
        deviations ``k*b - b//2 .. k*b - b//2 + b - 1`` and has weight ``alpha[k + n//2]``.
        Angular bin ``k`` holds the relative orientations ``d`` with
        ``((d + b_theta//2) mod T) // b_theta == k``. States are ``(t, y, x)`` on the grid.

    Examples:
        >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)],
        ...                     [None, torch.zeros(4)], [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
        >>> pw.score(1, torch.tensor([[0, 1, 0]]), torch.tensor([[0, 0, 0]]))
        tensor([0.])
    """

    def __init__(
        self,
        parents: Sequence[int],
        alpha_y: Sequence[Tensor | None],
        alpha_x: Sequence[Tensor | None],
        alpha_theta: Sequence[Tensor | None],
        offsets: Sequence[Tensor | None],
        bin_size: Sequence[int | tuple[int, int] | None],
        angle_bin_size: int = 1,
    ) -> None:
        self.parents = [int(p) for p in parents]
        k = len(self.parents)
        for name, values in (("alpha_y", alpha_y), ("alpha_x", alpha_x), ("alpha_theta", alpha_theta)):
            if len(values) != k:
                raise ValueError(f"{name} needs one entry per part ({k}), got {len(values)}")
        if len(offsets) != k or len(bin_size) != k:
            raise ValueError(f"offsets and bin_size need one entry per part ({k})")
        if [p for p in self.parents if p == -1] != [-1]:
            raise ValueError(f"parents must name exactly one root (-1), got {self.parents}")
        self.alpha_y, self.alpha_x, self.alpha_theta = list(alpha_y), list(alpha_x), list(alpha_theta)
        self.offsets = list(offsets)
        self.bin_size = [None if b is None else _pair(b) for b in bin_size]
        self.angle_bin_size = int(angle_bin_size)
        self.root = self.parents.index(-1)
        self.children = [[c for c in range(k) if self.parents[c] == i] for i in range(k)]
        self.order = _root_first(self.root, self.children, k)
        self.batch_size = self._check()
        # the message stages, kept (what the semirings derive is kept on them); the weights are
        # taken as fixed, as a stage takes its kernel (with_weights makes new terms)
        self.cache = Cache()

    @property
    def num_parts(self) -> int:
        """``K``.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> pw.num_parts, pw.root, pw.children
            (2, 0, [[1], []])
        """
        return len(self.parents)

    @property
    def num_orientations(self) -> int:
        """``T`` (0 for a one-part tree, which has no pairwise term to tell it).

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> pw.num_orientations
            4
        """
        return self.offsets[self.order[1]].shape[0] if self.num_parts > 1 else 0

    def _check(self) -> int | None:
        batch: set[int] = set()
        for i, parent in enumerate(self.parents):
            terms = (self.alpha_y[i], self.alpha_x[i], self.alpha_theta[i], self.offsets[i], self.bin_size[i])
            if parent == -1:
                if any(t is not None for t in terms):
                    raise ValueError(f"part {i} is the root: its pairwise entries must be None")
                continue
            if any(t is None for t in terms):
                raise ValueError(
                    f"part {i} has a parent: alpha_y, alpha_x, alpha_theta, offsets and bin_size are needed"
                )
            offsets = self.offsets[i]
            if offsets.dtype != torch.long or offsets.dim() != 2 or offsets.shape[1] != 2:
                raise ValueError(f"offsets of part {i} must be long (T, 2), got {offsets.dtype} {tuple(offsets.shape)}")
            num_t = offsets.shape[0]
            if num_t % self.angle_bin_size:
                raise ValueError(f"angle_bin_size ({self.angle_bin_size}) must divide T ({num_t})")
            for name, alpha, want in (
                ("alpha_y", self.alpha_y[i], None),
                ("alpha_x", self.alpha_x[i], None),
                ("alpha_theta", self.alpha_theta[i], num_t // self.angle_bin_size),
            ):
                if not isinstance(alpha, Tensor) or alpha.dim() not in (1, 2) or not alpha.is_floating_point():
                    raise ValueError(f"{name} of part {i} must be a floating (n,) or (B, n) tensor")
                n = alpha.shape[-1]
                if (want is None and n % 2 == 0) or (want is not None and n != want):
                    expected = "an odd number of bins" if want is None else f"{want} bins (T / angle_bin_size)"
                    raise ValueError(f"{name} of part {i} has {n} bins, expected {expected}")
                if alpha.dim() == 2:
                    batch.add(alpha.shape[0])
        if len(batch) > 1:
            raise ValueError(f"batched pairwise weights disagree on the batch size: {sorted(batch)}")
        return batch.pop() if batch else None

    # -- kernels -----------------------------------------------------------------------------------

    def spatial_kernels(self, i: int) -> tuple[tuple[Tensor, int], tuple[Tensor, int]]:
        """Per-cell log-kernels along y and x with their first deviation: ``((k_y, start_y), (k_x,
        start_x))``, each kernel ``(L,)`` or ``(B, L)``.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.tensor([-1.0, 0.0, -2.0])], [None, torch.zeros(3)],
            ...                     [None, torch.zeros(4)], [None, torch.zeros(4, 2, dtype=torch.long)], [None, 2])
            >>> (ky, start_y), _ = pw.spatial_kernels(1)
            >>> ky.tolist(), start_y  # deviations -3 .. 2, two cells per bin
            ([-1.0, -1.0, 0.0, 0.0, -2.0, -2.0], -3)
        """
        out = []
        for alpha, b in ((self.alpha_y[i], self.bin_size[i][0]), (self.alpha_x[i], self.bin_size[i][1])):
            n = alpha.shape[-1]
            out.append((alpha.repeat_interleave(b, dim=-1), -(n // 2) * b - b // 2))
        return out[0], out[1]

    def angle_kernel(self, i: int) -> Tensor:
        """``w[d]`` for the relative orientation ``d = (t - t') mod T``: ``(T,)`` or ``(B, T)``.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)],
            ...                     [None, torch.tensor([0.0, -1.0])], [None, torch.zeros(4, 2, dtype=torch.long)],
            ...                     [None, 1], angle_bin_size=2)
            >>> pw.angle_kernel(1).tolist()  # bin 0 holds d = 3 and 0, bin 1 holds d = 1 and 2
            [0.0, -1.0, -1.0, 0.0]
        """
        num_t, b = self.offsets[i].shape[0], self.angle_bin_size
        alpha = self.alpha_theta[i]
        bins = ((torch.arange(num_t, device=alpha.device) + b // 2) % num_t) // b
        return alpha[..., bins]

    def stages(self, i: int, direction: str) -> list[Stage]:
        """The stages of part ``i``'s message ``"up"`` to its parent or ``"down"`` from it (kept).

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> [s.dim for s in pw.stages(1, "up")], [s.dim for s in pw.stages(1, "down")]
            ([1, 2, 3], [3, 2, 1])
            >>> pw.stages(1, "up") is pw.stages(1, "up")
            True
        """
        if direction not in ("up", "down"):
            raise ValueError(f"direction must be 'up' or 'down', got {direction!r}")
        return self.cache.get(("stages", i, direction), lambda: self._build_stages(i, direction))

    def _build_stages(self, i: int, direction: str) -> list[Stage]:
        (ky, sy), (kx, sx) = self.spatial_kernels(i)
        offsets = self.offsets[i].tolist()
        oy, ox = [o[0] for o in offsets], [o[1] for o in offsets]
        if direction == "up":
            return [
                Stage(1, self.angle_kernel(i)),
                Stage(2, ky, [sy + o for o in oy]),
                Stage(3, kx, [sx + o for o in ox]),
            ]
        return [
            Stage(3, kx.flip(-1), [-(sx + kx.shape[-1] - 1) - o for o in ox]),
            Stage(2, ky.flip(-1), [-(sy + ky.shape[-1] - 1) - o for o in oy]),
            Stage(1, torch.roll(self.angle_kernel(i).flip(-1), 1, -1)),
        ]

    def message(self, i: int, semiring: type[Semiring], x: Tensor, direction: str) -> Tensor:
        """Part ``i``'s message ``"up"`` (eq. 4: ``(B, T, H', W')`` over its own states -> over its
        parent's) or ``"down"`` (over the parent's states -> over its own).

        Examples:
            >>> from torchparse.core.semiring import LogSemiring
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> m = pw.message(1, LogSemiring, torch.zeros(1, 4, 5, 5), "up")
            >>> m.shape, torch.allclose(m[0, :, 2, 2], torch.tensor(36.0).log())  # 4 * 3 * 3 child states, weight 0
            (torch.Size([1, 4, 5, 5]), True)
        """
        return semiring.message(x, self.stages(i, direction))

    # -- states ------------------------------------------------------------------------------------

    def score(self, i: int, states: Tensor, parent_states: Tensor, batch: Tensor | None = None) -> Tensor:
        """``psi_i`` for long ``(N, 3)`` own and parent states: ``(N,)``, ``-inf`` off the bins.

        ``batch``: long ``(N,)`` the image of each query, needed when the weights are batched.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> pw.score(1, torch.tensor([[0, 1, 0], [0, 3, 0]]), torch.zeros(2, 3, dtype=torch.long)).tolist()
            [0.0, -inf]
        """
        (ky, sy), (kx, sx) = self.spatial_kernels(i)
        batch = self._batch_of(batch, states.shape[0], states.device)
        offset = self.offsets[i].to(states.device)[parent_states[:, 0]]
        qy = states[:, 1] - parent_states[:, 1] - offset[:, 0] - sy
        qx = states[:, 2] - parent_states[:, 2] - offset[:, 1] - sx
        d = (states[:, 0] - parent_states[:, 0]) % self.offsets[i].shape[0]
        return _at(self.angle_kernel(i), batch, d) + _at(ky, batch, qy) + _at(kx, batch, qx)

    def conditional(self, i: int, belief: Tensor, batch: Tensor, parent_states: Tensor) -> tuple[Tensor, Tensor]:
        """Scores of part ``i``'s states given its parent's, over the box the pairwise term allows.

        Args:
            belief: ``(B, T, H', W')`` upward belief ``a_i`` (eq. 5).
            batch: long ``(N,)`` image index of each query.
            parent_states: long ``(N, 3)``.

        Returns:
            ``scores`` ``(N, T, Ly, Lx)`` = ``psi + a`` (``-inf`` where unsupported) and the box
            origin, long ``(N, 2)`` as ``(y, x)``: score ``[n, t, i, j]`` is state
            ``(t, origin_y + i, origin_x + j)``.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> parent = torch.tensor([[0, 2, 2]])  # one query, image 0
            >>> scores, origin = pw.conditional(1, torch.zeros(1, 4, 5, 5), torch.tensor([0]), parent)
            >>> scores.shape, origin.tolist()  # the 3 x 3 cells around the parent, every orientation
            (torch.Size([1, 4, 3, 3]), [[1, 1]])
        """
        _, num_t, height, width = belief.shape
        (ky, sy), (kx, sx) = self.spatial_kernels(i)
        offset = self.offsets[i].to(belief.device)[parent_states[:, 0]]
        lo_y = parent_states[:, 1] + offset[:, 0] + sy
        lo_x = parent_states[:, 2] + offset[:, 1] + sx
        box_y, box_x = min(ky.shape[-1], height), min(kx.shape[-1], width)
        # The valid rows form an interval no longer than the box: clamping the box into the grid keeps it.
        origin_y = lo_y.clamp(0, height - box_y)
        origin_x = lo_x.clamp(0, width - box_x)
        qy = origin_y[:, None] + torch.arange(box_y, device=belief.device) - lo_y[:, None]  # (N, Ly)
        qx = origin_x[:, None] + torch.arange(box_x, device=belief.device) - lo_x[:, None]
        t = torch.arange(num_t, device=belief.device)
        wt = _at(self.angle_kernel(i), batch, (t[None, :] - parent_states[:, :1]) % num_t)  # (N, T)
        # every box is a view of the belief: gathering N boxes by their origins is 5x faster than
        # indexing each of the N * T * Ly * Lx states
        boxes = belief.unfold(2, box_y, 1).unfold(3, box_x, 1)  # (B, T, H' - Ly + 1, W' - Lx + 1, Ly, Lx)
        scores = boxes[batch, :, origin_y, origin_x]  # a new tensor: the sums may go into it
        scores.add_(wt[:, :, None, None]).add_(_at(ky, batch, qy)[:, None, :, None])
        scores.add_(_at(kx, batch, qx)[:, None, None, :])
        return scores, torch.stack([origin_y, origin_x], -1)

    def _batch_of(self, batch: Tensor | None, n: int, device: torch.device) -> Tensor:
        if batch is not None:
            return batch
        if self.batch_size is not None and self.batch_size != n:
            raise ValueError(
                f"batched pairwise weights (B = {self.batch_size}) need the image of each of the {n} queries"
            )
        return torch.arange(n, device=device)

    def with_weights(self, alpha_y, alpha_x, alpha_theta) -> BinnedPairwise:
        """The same geometry with other weights (per part, ``None`` for the root).

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> ones = pw.with_weights([None, torch.ones(3)], [None, torch.ones(3)], [None, torch.ones(4)])
            >>> ones.score(1, torch.tensor([[0, 1, 0]]), torch.tensor([[0, 0, 0]])).tolist()
            [3.0]
        """
        return BinnedPairwise(
            self.parents, alpha_y, alpha_x, alpha_theta, self.offsets, self.bin_size, self.angle_bin_size
        )

    def weights(self) -> list[Tensor]:
        """Every weight tensor, part by part (``alpha_y``, ``alpha_x``, ``alpha_theta``), the root's left out.

        Examples:
            >>> pw = BinnedPairwise([-1, 0], [None, torch.zeros(3)], [None, torch.zeros(3)], [None, torch.zeros(4)],
            ...                     [None, torch.zeros(4, 2, dtype=torch.long)], [None, 1])
            >>> [w.shape for w in pw.weights()]
            [torch.Size([3]), torch.Size([3]), torch.Size([4])]
        """
        return [a for i in self.order[1:] for a in (self.alpha_y[i], self.alpha_x[i], self.alpha_theta[i])]


def _at(kernel: Tensor, batch: Tensor, q: Tensor) -> Tensor:
    """``kernel[q]`` (``(L,)``) or ``kernel[batch, q]`` (``(B, L)``) for long ``q`` ``(N, ...)``;
    ``-inf`` where ``q`` is outside ``0..L-1``."""
    length = kernel.shape[-1]
    inside = (q >= 0) & (q < length)
    index = q.clamp(0, length - 1)
    if kernel.dim() == 1:
        value = kernel[index]
    else:
        value = kernel[batch.view(-1, *([1] * (q.dim() - 1))).to(kernel.device), index]
    return torch.where(inside, value, torch.full_like(value, float("-inf")))


def _pair(value: int | Sequence[int]) -> tuple[int, int]:
    pair = (int(value), int(value)) if isinstance(value, int) else tuple(int(v) for v in value)
    if len(pair) != 2 or min(pair) < 1:
        raise ValueError(f"a bin size must be a positive int or a pair (y, x), got {value!r}")
    return pair  # type: ignore[return-value]


def _root_first(root: int, children: list[list[int]], k: int) -> list[int]:
    order, frontier = [root], [root]
    while frontier:  # the order of Skeleton.order
        kids = children[frontier.pop()]
        order.extend(kids)
        frontier.extend(kids)
    if len(order) != k:
        raise ValueError("parents do not form a tree: some part is not below the root (a cycle)")
    return order
