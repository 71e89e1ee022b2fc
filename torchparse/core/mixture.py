"""A mixture of structured distributions: a latent choice of member (a scale of the image, a
person, a facing state) joined with each member's own distribution over poses.

``P(L, s | I) = w_s exp(score_s(L)) / Z``, ``Z = sum_s w_s Z_s``,

with ``Z_s`` and ``score_s`` member ``s``'s own and ``log w_s`` a log weight per member. When the
members' pose sets are disjoint (each pose belongs to one member) the mixture is exact wherever
its members are: ``log Z`` is the log-sum-exp of ``log Z_s + log w_s``, ``P(s | I) = w_s Z_s /
Z``, the marginals are each member's times ``P(s | I)``, the MAP pose is the best ``(s, L)`` of
any member, samples draw the member first, and the entropy is ``H(s) + sum_s P(s | I) H(L | s)``.

All of that arithmetic lives here: :class:`MixtureDistribution` (itself a
:class:`~torchparse.core.distribution.StructuredDistribution`, so a mixture is a distribution of
the same kind as its members) and :class:`RunningMixture`, the posterior-weighted sum of values
the members give one at a time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import cached_property

import torch
from torch import Tensor

from .distribution import CallableTensor, StructuredDistribution

__all__ = ["MixtureDistribution", "RunningMixture"]


class MixtureDistribution(StructuredDistribution):
    """``P(L, s | I)`` over members ``s = 0 .. S-1`` with log weights ``log w_s`` (see the module).

    Args:
        members: ``S`` :class:`~torchparse.core.distribution.StructuredDistribution` objects over
            the same batch of ``B`` images and the same event shape ``(K, 3)`` (their grids may
            differ); only what is asked of the mixture is read of them (``log_partition`` always,
            then ``argmax`` and ``max_score``, ``sample``, ``marginals``, ``entropy``, ``score``).
        log_weights: ``(S,)`` or ``(B, S)``: ``log w_s`` (``-inf``: the member has weight 0).

    Every value is computed when first read and kept (the members do not change).

    Convention:
        A pose of the mixture carries its member: a long tensor ``(B, K, 4)`` of ``(s, t, y, x)``
        per part, ``s`` the same for every part and ``(t, y, x)`` the state on member ``s``'s
        grid; the event shape is ``(K, 4)``. :meth:`split` and :meth:`join` go between it and the
        pair ``(members (B,), poses (B, K, 3))``.

    Examples:
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
        >>> small, large = crf(torch.randn(1, 1, 8, 8)), crf(torch.randn(1, 1, 12, 12))
        >>> mix = MixtureDistribution([small, large], torch.tensor([-math.log(64.0), -math.log(144.0)]))
        >>> mix.batch_shape, mix.event_shape, mix.member_posterior.sum(-1).tolist()
        (torch.Size([1]), torch.Size([2, 4]), [1.0])
        >>> member, pose = mix.split(mix.argmax)
        >>> bool(torch.allclose(mix.log_prob(mix.argmax), mix.max_score - mix.log_partition))
        True
        >>> mix.sample(3).shape, mix.log_prob(mix.sample(3)).shape
        (torch.Size([3, 1, 2, 4]), torch.Size([3, 1]))
    """

    def __init__(self, members: Sequence[StructuredDistribution], log_weights: Tensor) -> None:
        if len(members) == 0:
            raise ValueError(f"a {type(self).__name__} needs at least one member")
        for s, member in enumerate(members):
            if not isinstance(member, StructuredDistribution):
                raise TypeError(f"member {s} is a {type(member).__name__}, not a torchparse StructuredDistribution")
        log_weights = torch.as_tensor(log_weights)
        if log_weights.shape[-1:] != (len(members),) or log_weights.dim() > 2:
            raise ValueError(
                f"log_weights must be (S,) or (B, S) with S = {len(members)}, got {tuple(log_weights.shape)}"
            )
        event = members[0].event_shape
        if len(event) != 2 or event[1] != 3 or any(m.event_shape != event for m in members):
            raise ValueError(
                f"the members must share one event shape (K, 3), got {[tuple(m.event_shape) for m in members]}"
            )
        self.members = list(members)
        first = self.members[0].log_partition
        self.log_weights = log_weights.to(first.device, first.dtype).expand(first.shape[0], len(self.members))
        super().__init__(first.shape[:1], (event[0], 4))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(members={len(self.members)}, batch_shape={tuple(self.batch_shape)})"

    @staticmethod
    def split(value: Tensor) -> tuple[Tensor, Tensor]:
        """A mixture pose ``(..., K, 4)`` as ``(members (...), poses (..., K, 3))``.

        Examples:
            >>> MixtureDistribution.split(torch.tensor([[[1, 0, 2, 3], [1, 2, 2, 2]]]))
            (tensor([1]), tensor([[[0, 2, 3],
                     [2, 2, 2]]]))
        """
        if not isinstance(value, Tensor) or value.dim() < 2 or value.shape[-1] != 4:
            shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
            raise ValueError(f"a mixture pose must be (..., K, 4) holding (s, t, y, x), got {shape}")
        return value[..., 0, 0], value[..., 1:]

    @staticmethod
    def join(members: Tensor, poses: Tensor) -> Tensor:
        """Members ``(...)`` and poses ``(..., K, 3)`` as one mixture pose ``(..., K, 4)``.

        Examples:
            >>> pose = MixtureDistribution.join(torch.tensor([1]), torch.tensor([[[0, 2, 3], [2, 2, 2]]]))
            >>> pose.tolist()
            [[[1, 0, 2, 3], [1, 2, 2, 2]]]
        """
        index = members.to(poses.device, poses.dtype)[..., None, None].expand(*poses.shape[:-1], 1)
        return torch.cat([index, poses], -1)

    @staticmethod
    def posterior_of(log_partitions: Tensor, log_weights: Tensor) -> Tensor:
        """``P(s | I)`` ``(..., S)`` of members with log Z ``(..., S)`` and these log weights: what
        :attr:`member_posterior` is, for members known only by their log Z (a cascade's first
        pass, which keeps no more of them).

        Examples:
            >>> MixtureDistribution.posterior_of(torch.tensor([0.0, 0.0]), torch.tensor([0.0, -math.inf])).tolist()
            [1.0, 0.0]
        """
        return torch.softmax(log_partitions + log_weights, -1)

    def _stacked(self, name: str) -> Tensor:
        return torch.stack([getattr(m, name) for m in self.members], -1)  # (B, S)

    @cached_property
    def log_partition(self) -> Tensor:
        """``(B,)`` log Z over every member and pose."""
        return torch.logsumexp(self._stacked("log_partition") + self.log_weights, -1)

    @cached_property
    def member_posterior(self) -> Tensor:
        """``(B, S)`` P(s | I), each row summing to 1."""
        return self.posterior_of(self._stacked("log_partition"), self.log_weights)

    @cached_property
    def max_score(self) -> Tensor:
        """``(B,)`` the largest ``log w_s + score_s(L)`` of any member and pose."""
        return (self._stacked("max_score") + self.log_weights).amax(-1)

    @cached_property
    def argmax(self) -> Tensor:
        """Long ``(B, K, 4)``: the most likely member and pose together, ``(s, t, y, x)`` per
        part (:meth:`split` gives the pair; :attr:`mode` is the same)."""
        best = (self._stacked("max_score") + self.log_weights).argmax(-1)
        poses = torch.stack([m.argmax for m in self.members])  # (S, B, K, 3)
        return self.join(best, poses[best, torch.arange(best.shape[0], device=best.device)])

    @cached_property
    def marginals(self) -> tuple[Tensor, ...]:
        """``S`` tensors ``(B, K, T, H'_s, W'_s)``, one per member (their grids may differ):
        P(l_i, s | I); for each part they sum to 1 over all members."""
        weights = self.member_posterior
        return tuple(m.marginals * weights[:, s, None, None, None, None] for s, m in enumerate(self.members))

    @cached_property
    def entropy(self) -> CallableTensor:
        """``(B,)`` the exact entropy ``H(s) + sum_s P(s | I) H(L | s)`` in nats (a
        :class:`~torchparse.core.distribution.CallableTensor`: ``entropy()`` is the same)."""
        return self._entropy().as_subclass(CallableTensor)

    def _entropy(self) -> Tensor:
        p = self.member_posterior
        member_entropy = -(p * torch.where(p > 0, p.log(), torch.zeros_like(p))).sum(-1)
        conditional = torch.where(p > 0, p * self._stacked("entropy"), torch.zeros_like(p)).sum(-1)
        return member_entropy + conditional

    def _sample(self, n: int, generator: torch.Generator | None) -> Tensor:
        members = torch.multinomial(self.member_posterior, n, replacement=True, generator=generator).T  # (n, B)
        poses: Tensor | None = None
        for s in members.unique().tolist():  # each member drawn gives as many poses as it was drawn
            drawn = members == s  # (n, B)
            own = self.members[s].sample(int(drawn.sum(0).max()), generator)  # (count, B, K, 3)
            rank = (drawn.cumsum(0) - 1).clamp(min=0).to(own.device)  # the j-th draw of s in a column: sample j
            picked = own.gather(0, rank[..., None, None].expand(n, *own.shape[1:]))
            # each draw belongs to one member: a later member overwrites the first one's picks where it is drawn
            poses = picked if poses is None else torch.where(drawn[..., None, None].to(own.device), picked, poses)
        return self.join(members, poses)

    def score(self, value: Tensor) -> Tensor:
        """``(B,)`` ``log w_s + score_s(L)`` of mixture poses ``(B, K, 4)`` (``(s, t, y, x)``)."""
        members, poses = self.split(value)
        if tuple(members.shape) != tuple(self.batch_shape):
            raise ValueError(
                f"mixture poses must be (B, K, 4) with B = {self.batch_shape[0]}, got {tuple(value.shape)}"
            )
        if bool(((members < 0) | (members >= len(self.members))).any()):
            raise ValueError(f"a mixture pose names a member outside 0..{len(self.members) - 1}: {members.tolist()}")
        picked = torch.full(members.shape, -math.inf, dtype=self.log_weights.dtype, device=self.log_weights.device)
        for s in members.unique().tolist():
            rows = members == s
            # a member reads only its own rows: the others' states may lie off its grid
            own = torch.where(rows[:, None, None], poses, torch.zeros_like(poses))
            picked = torch.where(rows.to(picked.device), self.members[s].score(own).to(picked.dtype), picked)
        return picked + self.log_weights.gather(-1, members.view(-1, 1).to(self.log_weights.device)).squeeze(-1)

    def log_prob(self, value: Tensor, poses: Tensor | None = None) -> Tensor:
        """``log P(L, s | I)`` of mixture poses ``(B, K, 4)``: ``(B,)``, or of ``(*sample_shape,
        B, K, 4)``: ``(*sample_shape, B)``. ``log_prob(members, poses)``, members ``(B,)`` and
        poses ``(B, K, 3)``, is the same for the pair (an alias of :meth:`join`, kept for one
        release)."""
        return super().log_prob(value if poses is None else self.join(value, poses))

    def marginal_log_prob(self, conditional: Tensor) -> Tensor:
        """``log P(x | I) = logsumexp_s (log P(s | I) + log P(x | I, s))`` of something each
        member gives a log-probability: ``conditional`` ``(B, S)``, ``log P(x | I, s)`` (``-inf``
        where member ``s`` does not support ``x``); ``(B,)`` in float64, on ``conditional``'s
        device. A ground-truth pose given in the photo's pixels is one: at every scale its own
        states, and its probability the scales' posterior-weighted sum.

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
            >>> mix = MixtureDistribution([crf(torch.randn(1, 1, 8, 8)), crf(torch.randn(1, 1, 8, 8))], torch.zeros(2))
            >>> equal = mix.marginal_log_prob(torch.full((1, 2), -3.0, dtype=torch.float64))
            >>> round(float(equal[0].detach()), 6)  # the same at every member: that value
            -3.0
        """
        conditional = torch.as_tensor(conditional, dtype=torch.float64)
        expected = (self.batch_shape[0], len(self.members))
        if tuple(conditional.shape) != expected:
            raise ValueError(f"conditional must be (B, S) = {expected}, got {tuple(conditional.shape)}")
        log_posterior = torch.log(self.member_posterior.double().to(conditional.device))
        return torch.logsumexp(conditional + log_posterior, -1)


class RunningMixture:
    """``sum_s P(s | I) values_s`` of values given one member at a time with their unnormalised
    log posterior ``log Z_s + log w_s``, exactly: the running sum is kept relative to the largest
    log posterior seen so far, so that only one member's values and the sum are in memory.

    A member of log posterior ``-inf`` adds nothing; before any member of finite weight the
    :meth:`value` is zeros (of the first value's shape).

    Examples:
        >>> running = RunningMixture()
        >>> running.add(math.log(3.0), torch.tensor([1.0, 0.0]))
        >>> running.add(-math.inf, torch.tensor([5.0, 5.0]))
        >>> running.add(math.log(1.0), torch.tensor([0.0, 1.0]))
        >>> running.value().tolist()  # posterior 3/4 and 1/4
        [0.75, 0.25]
    """

    def __init__(self) -> None:
        self.top = -math.inf
        self.total: Tensor | None = None
        self.norm = 0.0

    def add(self, log_weight: float, values: Tensor) -> None:
        """Add one member's ``values`` with its unnormalised log posterior ``log_weight``."""
        if not math.isfinite(log_weight):
            if self.total is None:
                self.total = torch.zeros_like(values)
            return
        if log_weight > self.top:
            shrink = math.exp(self.top - log_weight) if math.isfinite(self.top) else 0.0
            self.total = values.clone() if self.total is None else self.total * shrink + values
            self.norm = self.norm * shrink + 1.0
            self.top = log_weight
        else:
            weight = math.exp(log_weight - self.top)
            self.total = self.total + weight * values
            self.norm += weight

    def value(self) -> Tensor:
        """The posterior-weighted sum of the values added (``None`` before any was)."""
        return self.total / self.norm if self.norm > 0 else self.total
