"""The most likely pose with left and right limbs kept apart: a repulsion between symmetric parts.

A tree CRF relates each part only to its parent, so nothing in it says that the left and the
right leg are two legs: both may take the same strong evidence, the tree's best-known failure
(double counting). :class:`Repulsion` adds the term the tree cannot express, a penalty
``weight`` for every symmetric pair whose far ends lie within ``reach`` times the part's length
of each other, and :func:`repelled_argmax` searches for the best pose under

    ``score(L) - weight * #{symmetric pairs (a, b) of L with |end_a - end_b| < reach * length}``

by constrained max-product: for each pair that the current pose double counts, it runs two exact
MAP passes of the tree, one with part ``a`` forbidden near ``b``'s end and one the other way round
(keeping every constraint already taken), and keeps whichever of the three poses scores best
under the objective. Each candidate is the exact MAP of the tree under its constraints; the
search over them is greedy, pair by pair, so the result is not promised to be the objective's
global maximum, only never worse than the plain MAP under it. A pose that double counts nothing
is returned as it is, with no extra pass.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .distribution import PoseDistribution

__all__ = ["Repulsion", "repelled_argmax"]


@dataclass(frozen=True)
class Repulsion:
    """A penalty on symmetric parts whose far ends meet.

    Args:
        pairs: ``(a, b)`` part indices of left/right mirror parts (e.g.
            :attr:`~torchparse.Skeleton.symmetric_pairs`).
        lengths: ``K`` part lengths in state-grid cells (anchor to far end).
        weight: the penalty in nats (log-potential) for each pair that meets; ``math.inf`` makes
            the search prefer any pose that keeps the pairs apart.
        reach: ends closer than ``reach`` times the mean length of the pair's parts meet.
        exclusion: when a part is moved off its partner, the states whose far end lies within
            ``exclusion`` times the length of the partner's far end are forbidden to it.

    Convention:
        A state ``(t, y, x)`` is a part's anchor (its proximal end) at grid cell ``(y, x)``,
        turned by ``theta_t = 2 pi t / T``; its far end is ``(y, x) + length * (cos theta_t,
        sin theta_t)`` in ``(y, x)``, the orientation convention of :class:`~torchparse.TreeCRF`
        (``t = 0`` points down the image, ``theta`` grows towards ``+x``).

    Examples:
        >>> import torch
        >>> from torchparse.core.repulsion import Repulsion
        >>> rep = Repulsion(pairs=((1, 2),), lengths=(4.0, 3.0, 3.0), weight=5.0, reach=0.5)
        >>> apart = torch.tensor([[[0, 2, 2], [0, 5, 1], [0, 5, 4]]])  # two legs 3 cells apart
        >>> together = torch.tensor([[[0, 2, 2], [0, 5, 2], [0, 5, 3]]])  # 1 cell apart: meet
        >>> rep.meetings(apart, num_orientations=4).tolist(), rep.meetings(together, num_orientations=4).tolist()
        ([[False]], [[True]])
    """

    pairs: tuple[tuple[int, int], ...]
    lengths: tuple[float, ...]
    weight: float = 8.0
    reach: float = 0.5
    exclusion: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "pairs", tuple((int(a), int(b)) for a, b in self.pairs))
        object.__setattr__(self, "lengths", tuple(float(v) for v in self.lengths))
        k = len(self.lengths)
        for a, b in self.pairs:
            if not (0 <= a < k and 0 <= b < k) or a == b:
                raise ValueError(f"repulsion pair {(a, b)} must name two different parts of 0..{k - 1}")
        if min(self.lengths, default=1.0) <= 0:
            raise ValueError(f"part lengths must be positive, got {self.lengths}")
        if not self.weight > 0:
            raise ValueError(f"the repulsion weight must be positive, got {self.weight}")
        if not (self.reach > 0 and self.exclusion > 0):
            raise ValueError(f"reach and exclusion must be positive, got {self.reach} and {self.exclusion}")

    def far_ends(self, poses: Tensor, num_orientations: int) -> Tensor:
        """Float ``(..., K, 2)``: the far end ``(y, x)`` of every part of ``poses`` ``(..., K, 3)``."""
        if poses.shape[-2:] != (len(self.lengths), 3):
            raise ValueError(f"poses must have shape (..., {len(self.lengths)}, 3), got {tuple(poses.shape)}")
        theta = poses[..., 0].double() * (2 * math.pi / num_orientations)
        lengths = torch.tensor(self.lengths, dtype=torch.float64, device=poses.device)
        return poses[..., 1:].double() + lengths[:, None] * torch.stack([theta.cos(), theta.sin()], -1)

    def meetings(self, poses: Tensor, num_orientations: int) -> Tensor:
        """Bool ``(..., P)``: which pairs of ``poses`` ``(..., K, 3)`` have their far ends meet."""
        ends = self.far_ends(poses, num_orientations)
        out = []
        for a, b in self.pairs:
            scale = 0.5 * (self.lengths[a] + self.lengths[b])
            out.append((ends[..., a, :] - ends[..., b, :]).norm(dim=-1) < self.reach * scale)
        return torch.stack(out, -1) if out else ends.new_zeros((*ends.shape[:-2], 0), dtype=torch.bool)

    def objective(self, distribution: PoseDistribution, poses: Tensor) -> Tensor:
        """``(B,)`` the repelled score of ``poses`` ``(B, K, 3)``: ``score - weight * meetings``."""
        meets = self.meetings(poses, distribution.unaries.shape[2]).sum(-1)
        score = distribution.score(poses)
        # an infinite weight times no meeting would be nan: only poses that meet pay
        penalty = torch.where(meets > 0, meets.to(score.dtype) * self.weight, torch.zeros_like(score))
        return score - penalty

    def keep_off(self, length: float, end: Tensor, shape: Sequence[int]) -> Tensor:
        """Bool ``(B, T, H', W')`` over a grid of ``shape`` ``(T, H', W')``: the states of a part
        ``length`` cells long whose far end lies within ``exclusion * length`` of ``end`` ``(B, 2)``."""
        num_t, height, width = shape
        theta = torch.arange(num_t, dtype=torch.float64, device=end.device) * (2 * math.pi / num_t)
        anchor_y = end[:, None, 0] - length * theta.cos()  # (B, T): the anchor whose far end is `end`
        anchor_x = end[:, None, 1] - length * theta.sin()
        y = torch.arange(height, dtype=torch.float64, device=end.device)
        x = torch.arange(width, dtype=torch.float64, device=end.device)
        dist2 = (y[None, None, :, None] - anchor_y[..., None, None]) ** 2 + (
            x[None, None, None, :] - anchor_x[..., None, None]
        ) ** 2
        return dist2 < (self.exclusion * length) ** 2


def repelled_argmax(distribution: PoseDistribution, repulsion: Repulsion) -> Tensor:
    """Long ``(B, K, 3)``: the best pose found under :class:`Repulsion`'s objective.

    Starts from :attr:`PoseDistribution.argmax`; see the module's text for the search. Every
    pose it returns scores at least as high as the plain MAP under ``repulsion.objective``.

    Examples:
        Two legs under one torso, both drawn to the same strong evidence:

        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.core.repulsion import Repulsion, repelled_argmax
        >>> sk = tp.Skeleton(["torso", "left", "right"], [-1, 0, 0], [(3, 1), (3, 1), (3, 1)], [("left", "right")])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, num_bins=5, bin_size=1)
        >>> phi = torch.zeros(1, 3, 4, 8, 8)
        >>> phi[0, 1:, 0, 4, 3] = 3.0  # both legs like the same place best
        >>> phi[0, 2, 0, 4, 5] = 2.0  # the right leg's second best is two cells over
        >>> d = crf.distribution(phi)
        >>> d.argmax[0, 1:, 1:].tolist()  # the plain MAP: both on one spot
        [[4, 3], [4, 3]]
        >>> repelled_argmax(d, Repulsion(sk.symmetric_pairs, (3.0, 3.0, 3.0), weight=5.0))[0, 1:, 1:].tolist()
        [[4, 3], [4, 5]]
    """
    phi = distribution.unaries
    num_t = phi.shape[2]
    pose = distribution.argmax
    best = repulsion.objective(distribution, pose)
    allowed = torch.zeros_like(phi)  # the constraints taken so far, 0 or -inf
    for p, (a, b) in enumerate(repulsion.pairs):
        meets = repulsion.meetings(pose, num_t)[:, p]
        if not bool(meets.any()):
            continue
        ends = repulsion.far_ends(pose, num_t)
        trials = []
        for moved, fixed in ((a, b), (b, a)):
            banned = repulsion.keep_off(repulsion.lengths[moved], ends[:, fixed], phi.shape[2:])
            constraint = allowed.clone()
            constraint[:, moved] = constraint[:, moved].masked_fill(banned & meets[:, None, None, None], -math.inf)
            candidate = PoseDistribution(phi + constraint, distribution.pairwise).argmax
            trials.append((repulsion.objective(distribution, candidate), candidate, constraint))
        for value, candidate, constraint in trials:
            better = value > best
            best = torch.where(better, value, best)
            pose = torch.where(better[:, None, None], candidate, pose)
            allowed = torch.where(better[:, None, None, None, None], constraint, allowed)
    return pose
