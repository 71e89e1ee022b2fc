"""``PoseDistribution``: the tree CRF's P(L | I) as a structured distribution over poses.

Built from unaries ``(B, K, T, H', W')`` and pairwise terms (a
:class:`~torchparse.core.pairwise.BinnedPairwise`), it computes what is asked when it is first asked
and keeps it: log Z, the marginals, the most likely pose, exact samples, the score and
probability of given poses, and the exact entropy. Every value is differentiable where that
means something (log Z, marginals, scores, log-probabilities, entropy); poses are long tensors.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from contextlib import nullcontext
from functools import cached_property

import torch
from torch import Tensor

from . import fastpaths
from .pairwise import BinnedPairwise
from .passing import descend, downward, upward
from .semiring import DeferredChecks, LogSemiring, MaxSemiring, _finite_shift, exp_normal, safe_log

__all__ = ["PoseDistribution", "marginals_of"]

logger = logging.getLogger(__name__)

_STATE_DIMS = (1, 2, 3)


class PoseDistribution:
    """P(L | I) ``= exp(sum_i phi_i(l_i) + sum_i psi_i(l_i, l_parent(i)) - log Z)`` for a batch of images.

    Args:
        unaries: ``(B, K, T, H', W')`` log-potentials ``phi`` (``-inf`` forbids a state).
        pairwise: the pairwise terms of the ``K`` parts; batched weights must have ``B`` rows.
        defer_checks: whether sum-product passes test the accuracy of their fused messages on
            the device and read the result once per pass (recomputing the pass exactly in the
            rare case it is needed) instead of once per message; ``None``: on for any device but
            the CPU, where reading a value costs nothing.
        names: optional part names, for error messages.

    Attributes:
        unaries: the ``phi`` given.
        pairwise: the pairwise terms given.

    Convention:
        A pose is a long tensor ``(B, K, 3)`` of states ``(t, y, x)`` on the state grid, part
        order as in the pairwise terms (see :class:`~torchparse.TreeCRF` for the grid and the
        angles). An image where no pose is supported has log Z ``= -inf``, all-zero marginals,
        ``log_prob`` ``-inf`` and a NaN entropy; sampling it is refused.

    Examples:
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
        >>> d = crf(torch.randn(2, 1, 8, 8))
        >>> d.marginals.shape, d.argmax.shape, d.sample(5).shape
        (torch.Size([2, 2, 4, 4, 4]), torch.Size([2, 2, 3]), torch.Size([5, 2, 2, 3]))
        >>> bool(torch.allclose(d.log_prob(d.argmax), d.max_score - d.log_partition))
        True
    """

    def __init__(
        self,
        unaries: Tensor,
        pairwise: BinnedPairwise,
        defer_checks: bool | None = None,
        names: Sequence[str] | None = None,
    ) -> None:
        if not isinstance(pairwise, BinnedPairwise):
            raise TypeError(f"pairwise must be a torchparse.BinnedPairwise, got {type(pairwise).__name__}")
        k, num_t = pairwise.num_parts, pairwise.num_orientations
        if not isinstance(unaries, Tensor) or unaries.dim() != 5 or unaries.shape[1] != k:
            shape = tuple(unaries.shape) if isinstance(unaries, Tensor) else type(unaries).__name__
            raise ValueError(f"unaries must be (B, K={k}, T, H', W'), got {shape}")
        if k > 1 and unaries.shape[2] != num_t:
            raise ValueError(f"unaries have T = {unaries.shape[2]} orientations, the pairwise terms {num_t}")
        if pairwise.batch_size is not None and pairwise.batch_size != unaries.shape[0]:
            raise ValueError(f"batched pairwise weights have {pairwise.batch_size} rows for {unaries.shape[0]} images")
        self.unaries = unaries
        self.pairwise = pairwise
        self.defer_checks = defer_checks
        self.names = None if names is None else list(names)

    @property
    def batch_shape(self) -> torch.Size:
        """``(B,)``.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> d.batch_shape
            torch.Size([1])
        """
        return self.unaries.shape[:1]

    @property
    def num_parts(self) -> int:
        """``K``.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> d.num_parts
            1
        """
        return self.unaries.shape[1]

    def __repr__(self) -> str:
        batched = self.pairwise.batch_size is not None
        return f"PoseDistribution(unaries={tuple(self.unaries.shape)}, batched_pairwise={batched})"

    # -- sum-product -------------------------------------------------------------------------------

    @cached_property
    def log_partition(self) -> Tensor:
        """``(B,)`` log Z (the upward pass alone, unless the marginals were computed first).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> d.log_partition.shape, torch.allclose(d.log_partition, torch.tensor(24.0).log())
            (torch.Size([1]), True)
        """
        beliefs, _ = self._checked(lambda log: upward(self.unaries, self.pairwise, log))
        return LogSemiring.sum(beliefs[self.pairwise.root], _STATE_DIMS)

    @property
    def marginals(self) -> Tensor:
        """``(B, K, T, H', W')`` P(l_i | I); each part's map sums to 1 (0 where nothing is supported).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> d.marginals.shape, torch.allclose(d.marginals, torch.full((1, 1, 2, 3, 4), 1 / 24))
            (torch.Size([1, 1, 2, 3, 4]), True)
        """
        return self._marginals[0]

    @property
    def log_marginals(self) -> Tensor:
        """``(B, K, T, H', W')`` log P(l_i | I) (``-inf`` for unsupported states).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.tensor([0.0, -math.inf]).view(1, 1, 2, 1, 1), pw)
            >>> d.log_marginals.flatten().tolist()
            [0.0, -inf]
        """
        return self._marginals[1]

    @cached_property
    def _marginals(self) -> tuple[Tensor, Tensor]:
        def passes(log):
            beliefs, messages = upward(self.unaries, self.pairwise, log)
            return beliefs, downward(self.unaries, messages, self.pairwise, log)

        beliefs, outside = self._checked(passes)
        if "log_partition" not in self.__dict__:
            self.log_partition = LogSemiring.sum(beliefs[self.pairwise.root], _STATE_DIMS)
        return fastpaths.marginals(beliefs, outside)

    def _checked(self, run):
        """``run(semiring)`` in the log semiring; with deferred checks (see the class) reading
        nothing back until it ends, and run again with every check if some fused message proved
        inaccurate."""
        defer = self.defer_checks if self.defer_checks is not None else self.unaries.device.type != "cpu"
        if not defer:
            return run(LogSemiring)
        checks = DeferredChecks()
        result = run(checks.semiring)
        if not checks.inaccurate():
            return result
        logger.debug("a fused message was not accurate: the sum-product passes are run again exactly")
        return run(LogSemiring)

    # -- poses -------------------------------------------------------------------------------------

    @cached_property
    def argmax(self) -> Tensor:
        """Long ``(B, K, 3)``: the most likely pose (max-product and backtracking). For an image
        where nothing is supported the pose returned scores ``-inf``.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> phi = torch.zeros(1, 1, 2, 3, 4)
            >>> phi[0, 0, 1, 2, 3] = 1.0
            >>> PoseDistribution(phi, pw).argmax.tolist()
            [[[1, 2, 3]]]
        """
        with torch.no_grad():
            beliefs, _ = upward(self.unaries, self.pairwise, MaxSemiring)
            return descend(beliefs, self.pairwise, MaxSemiring)[0]

    @property
    def max_score(self) -> Tensor:
        """``(B,)`` the score of :attr:`argmax`, the largest of any pose (differentiable).

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.zeros(1, 1, 6, 6))
            >>> all(bool((d.max_score >= d.score(pose)).all()) for pose in d.sample(8))
            True
        """
        return self.score(self.argmax)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` exact samples by ancestral sampling: long ``(n, B, K, 3)`` (no gradient).

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.zeros(2, 1, 6, 6))
            >>> poses = d.sample(5, generator=torch.Generator().manual_seed(0))
            >>> poses.shape, poses.dtype
            (torch.Size([5, 2, 2, 3]), torch.int64)
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"the number of samples must be a positive int, got {n!r}")
        with torch.no_grad():
            beliefs, _ = self._checked(lambda log: upward(self.unaries, self.pairwise, log))
            root = beliefs[self.pairwise.root]
            impossible = ~torch.isfinite(root.flatten(1).amax(1))
            if bool(impossible.any()):
                raise ValueError(
                    f"cannot sample images {impossible.nonzero().flatten().tolist()}: no pose is supported "
                    "(log Z = -inf); check the mean offsets, bins and any -inf unary"
                )
            return descend(beliefs, self.pairwise, LogSemiring, n, generator)

    def score(self, poses: Tensor) -> Tensor:
        """Unnormalised log-potential ``sum phi + sum psi`` of ``poses`` ``(B, K, 3)``: ``(B,)``,
        ``-inf`` where a pose leaves the pairwise bins or meets a forbidden state.

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4, num_bins=3, bin_size=1)(torch.zeros(1, 1, 6, 6))
            >>> near, far = torch.tensor([[[0, 2, 2], [1, 3, 2]]]), torch.tensor([[[0, 2, 2], [1, 5, 2]]])
            >>> d.score(near).tolist(), d.score(far).tolist()  # the head 1 cell off its torso, then 3 (off the bins)
            ([0.0], [-inf])
        """
        phi = self.unaries
        batch = phi.shape[0]
        self._check_poses(poses)
        b = torch.arange(batch, device=phi.device)
        total = phi.new_zeros(batch)
        for i, parent in enumerate(self.pairwise.parents):
            t, y, x = poses[:, i].unbind(-1)
            total = total + phi[b, i, t, y, x]
            if parent != -1:
                total = total + self.pairwise.score(i, poses[:, i], poses[:, parent], b).to(phi.dtype)
        return total

    def log_prob(self, poses: Tensor) -> Tensor:
        """``log P(poses | I)`` = score - log Z, ``(B,)`` (``-inf`` where nothing is supported).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> torch.allclose(d.log_prob(torch.tensor([[[1, 2, 3]]])), -torch.tensor(24.0).log())
            True
        """
        log_z = self.log_partition
        return torch.where(torch.isfinite(log_z), self.score(poses) - log_z, torch.full_like(log_z, -math.inf))

    def _check_poses(self, poses: Tensor) -> None:
        batch, k, num_t, height, width = self.unaries.shape
        if not isinstance(poses, Tensor) or poses.dtype != torch.long:
            raise ValueError("poses must be a long tensor of shape (B, K, 3) holding (t, y, x)")
        if tuple(poses.shape) != (batch, k, 3):
            raise ValueError(f"poses must have shape (B, K, 3) = {(batch, k, 3)}, got {tuple(poses.shape)}")
        limits = (num_t, height, width)
        for axis, name in enumerate("tyx"):
            values = poses[..., axis]
            bad = (values < 0) | (values >= limits[axis])
            if bool(bad.any()):
                b, part = (int(v) for v in bad.nonzero()[0])
                who = f"part {part}" if self.names is None else f"part {part} ({self.names[part]!r})"
                raise ValueError(f"pose {b}, {who} has {name} = {int(values[b, part])}, outside 0..{limits[axis] - 1}")

    # -- entropy -----------------------------------------------------------------------------------

    @cached_property
    def entropy(self) -> Tensor:
        """``(B,)`` the exact entropy ``-sum_L P(L | I) log P(L | I)`` in nats, one number for the
        uncertainty of each image's parse (NaN where nothing is supported).

        ``H = log Z - E[score]``, the expectation from the gradient of log Z: the marginals for
        the unaries, the expected bin counts for the pairwise weights. Differentiable when a
        gradient is being recorded (then a second-order graph); otherwise computed on detached
        copies, under ``torch.inference_mode`` too.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> torch.allclose(d.entropy, torch.tensor([24.0]).log())  # uniform: H = log(number of poses)
            True
        """
        weights = self.pairwise.weights()
        differentiable = torch.is_grad_enabled() and any(t.requires_grad for t in (self.unaries, *weights))
        with nullcontext() if differentiable else _AutogradAllowed():
            # one image at a time: the gradient of its own log Z with respect to weights that all
            # images share is that image's expected bin counts, at the cost of one pass in all
            entropy = torch.stack([self._image_entropy(b, weights, differentiable) for b in range(len(self.unaries))])
        return entropy if differentiable else entropy.detach()

    def _image_entropy(self, b: int, weights: list[Tensor], differentiable: bool) -> Tensor:
        phi = self.unaries[b : b + 1]
        own = [a if a.dim() == 1 else a[b] for a in weights]
        # gradients are needed with respect to each: a tensor outside the graph enters as a leaf
        phi = phi if differentiable and phi.requires_grad else _leaf(phi)
        own = [a if differentiable and a.requires_grad else _leaf(a) for a in own]
        pairwise = self._with_weights(own)
        beliefs, _ = upward(phi, pairwise, LogSemiring)
        log_z = LogSemiring.sum(beliefs[pairwise.root], _STATE_DIMS)[0]
        if not bool(torch.isfinite(log_z)):
            return torch.full_like(log_z, math.nan)
        grads = torch.autograd.grad(log_z, [phi, *own], create_graph=differentiable, allow_unused=True)
        expected = _expected(phi, grads[0])
        for alpha, grad in zip(own, grads[1:], strict=True):
            if grad is not None:
                expected = expected + _expected(alpha, grad)
        return log_z - expected

    def _with_weights(self, weights: list[Tensor]) -> BinnedPairwise:
        """The pairwise terms with these weights (in the order of :meth:`BinnedPairwise.weights`)."""
        pw = self.pairwise
        ay, ax, at = list(pw.alpha_y), list(pw.alpha_x), list(pw.alpha_theta)
        it = iter(weights)
        for i in pw.order[1:]:
            ay[i], ax[i], at[i] = next(it), next(it), next(it)
        return pw.with_weights(ay, ax, at)


def _leaf(x: Tensor) -> Tensor:
    """A detached copy of ``x`` that records gradients (a normal tensor even for an inference one)."""
    return x.clone().detach().requires_grad_()


def _expected(values: Tensor, weights: Tensor) -> Tensor:
    """``sum weights * values``, terms of zero weight left out (their value may be -inf)."""
    return torch.where(weights != 0, weights * values, torch.zeros_like(values)).sum()


class _AutogradAllowed:
    """Gradients recorded even inside ``torch.inference_mode`` or ``torch.no_grad`` (on fresh copies)."""

    def __enter__(self):
        self._modes = [torch.inference_mode(False), torch.enable_grad()]
        for mode in self._modes:
            mode.__enter__()
        return self

    def __exit__(self, *exc):
        for mode in reversed(self._modes):
            mode.__exit__(*exc)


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
    shift = _finite_shift(full, (2, 3, 4))
    weights = exp_normal(full - shift)
    total = weights.sum((2, 3, 4), keepdim=True)
    norm = _log_norm(total, shift)
    return weights / torch.where(total > 0, total, torch.ones_like(total)), full - norm


def _log_norm(total: Tensor, shift: Tensor) -> Tensor:
    """``log(total) + shift``, 0 where nothing is supported (so that log-marginals stay -inf, not NaN)."""
    norm = safe_log(total) + shift
    return torch.where(torch.isfinite(norm), norm, torch.zeros_like(norm))
