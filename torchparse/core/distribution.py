"""``PoseDistribution``: the tree CRF's P(L | I) as a structured distribution over poses, and
``StructuredDistribution``, the contract it shares with every distribution over poses (a mixture
over scales, :class:`~torchparse.core.mixture.MixtureDistribution`, among them).

A :class:`PoseDistribution` is built from unaries ``(B, K, T, H', W')`` and pairwise terms (a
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
from torch.distributions import Distribution

from ..gradmode import records_graph
from . import fastpaths
from .pairwise import BinnedPairwise
from .passing import descend, downward, upward
from .reference import marginals_of
from .semiring import DeferredChecks, LogSemiring, MaxSemiring

__all__ = [
    "CONFIDENCE_WINDOW",
    "CallableTensor",
    "PoseDistribution",
    "StructuredDistribution",
    "marginals_of",
    "part_confidence",
]

logger = logging.getLogger(__name__)

#: The default window ``(radius, orientation_radius)`` of a part's confidence
#: (:func:`part_confidence`): within 2 state-grid cells in ``y`` and ``x`` and 1 orientation step
#: of the part's state. Every confidence of the package defaults to it: this function,
#: :meth:`PoseDistribution.confidence`, :attr:`~torchparse.ParseResult.confidence`,
#: :class:`~torchparse.ScaleSearch` and the ``confidence`` of ``python -m torchparse parse``'s
#: JSON. With the shipped ``people`` model (stride 4, 12 orientations) that is 8 pixels and 30
#: degrees.
CONFIDENCE_WINDOW: tuple[int, int] = (2, 1)

_STATE_DIMS = (1, 2, 3)


class CallableTensor(Tensor):
    """A tensor that, called with no arguments, gives itself back as a plain tensor.

    :attr:`StructuredDistribution.entropy` is one: read as a value (``d.entropy[b]``) and called
    as :class:`torch.distributions.Distribution` calls it (``d.entropy()``), both give the same
    numbers. Operations on it give plain tensors (``__torch_function__`` is disabled), and it
    pickles and copies as a plain tensor.

    Examples:
        >>> value = torch.tensor([0.5, 1.5]).as_subclass(CallableTensor)
        >>> value[1], value(), type(value * 2).__name__, type(value()).__name__
        (tensor(1.5000), tensor([0.5000, 1.5000]), 'Tensor', 'Tensor')
    """

    __torch_function__ = torch._C._disabled_torch_function_impl

    def __call__(self) -> Tensor:
        return self.as_subclass(Tensor)

    def __repr__(self, *, tensor_contents=None) -> str:
        return repr(self.as_subclass(Tensor))

    def __reduce_ex__(self, protocol):
        return self.as_subclass(Tensor).__reduce_ex__(protocol)

    def __deepcopy__(self, memo) -> Tensor:
        return self.as_subclass(Tensor).__deepcopy__(memo)


class StructuredDistribution(Distribution):
    """A distribution over poses for a batch of images: the contract of
    :class:`PoseDistribution` and of a mixture of such distributions
    (:class:`~torchparse.core.mixture.MixtureDistribution`).

    A :class:`torch.distributions.Distribution` with ``batch_shape`` ``(B,)`` (one distribution
    per image) and ``event_shape`` the shape of one pose (``(K, 3)`` for a tree CRF's states
    ``(t, y, x)``). Every value is computed when first asked for and kept (the inputs do not
    change). What it gives:

    - :attr:`log_partition` ``(B,)`` log Z, :attr:`marginals`, :attr:`argmax` (the most likely
      pose; :attr:`mode` is its ``torch.distributions`` name), :attr:`max_score` (its score);
    - :meth:`score` (unnormalised log-potential) and :meth:`log_prob` ``= score - log Z`` of
      poses;
    - :meth:`sample` exact samples, for an int ``n`` (``(n, B, *event)``) or any sample shape;
    - :attr:`entropy` ``(B,)``: a :class:`CallableTensor`, so that ``d.entropy[b]`` and
      ``d.entropy()`` (as ``torch.distributions`` calls it) both work.

    An implementation gives :attr:`log_partition`, :attr:`argmax`, :meth:`score`,
    :meth:`_sample` ``(n, generator) -> (n, B, *event)`` and :meth:`_entropy`, and where it has
    them :attr:`marginals` and :attr:`max_score`.

    Examples:
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
        >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)(torch.randn(2, 1, 8, 8))
        >>> isinstance(d, torch.distributions.Distribution), d.batch_shape, d.event_shape
        (True, torch.Size([2]), torch.Size([2, 3]))
        >>> d.sample().shape, d.sample(5).shape, d.sample((2, 3)).shape
        (torch.Size([2, 2, 3]), torch.Size([5, 2, 2, 3]), torch.Size([2, 3, 2, 2, 3]))
        >>> torch.equal(d.mode, d.argmax), torch.equal(d.entropy(), d.entropy), d.entropy[1].shape
        (True, True, torch.Size([]))
    """

    arg_constraints: dict = {}  # noqa: RUF012 - torch.distributions reads it; nothing to check
    has_rsample = False

    def __init__(self, batch_shape: Sequence[int], event_shape: Sequence[int]) -> None:
        super().__init__(torch.Size(batch_shape), torch.Size(event_shape), validate_args=False)

    @property
    def log_partition(self) -> Tensor:
        """``(B,)`` log Z."""
        raise NotImplementedError

    @property
    def argmax(self) -> Tensor:
        """Long ``(B, *event)``: the most likely pose."""
        raise NotImplementedError

    @property
    def marginals(self):
        """The marginal probabilities of each part's states."""
        raise NotImplementedError(f"{type(self).__name__} keeps no marginals")

    @property
    def mode(self) -> Tensor:
        """:attr:`argmax`, under its ``torch.distributions`` name."""
        return self.argmax

    @property
    def max_score(self) -> Tensor:
        """``(B,)`` the score of :attr:`argmax`, the largest of any pose."""
        return self.score(self.argmax)

    def score(self, value: Tensor) -> Tensor:
        """``(B,)`` the unnormalised log-potential of poses ``(B, *event)``."""
        raise NotImplementedError

    def log_prob(self, value: Tensor) -> Tensor:
        """``log P(value | I)`` = score - log Z of poses ``(*sample_shape, B, *event)``:
        ``(*sample_shape, B)`` (``-inf`` where nothing is supported)."""
        extra = value.dim() - 1 - len(self.event_shape) if isinstance(value, Tensor) else 0
        if extra > 0:  # one score per pose of the batch, each sample in turn
            flat = value.reshape(-1, *value.shape[extra:])
            return torch.stack([self.log_prob(v) for v in flat]).view(*value.shape[:extra], -1)
        log_z = self.log_partition
        return torch.where(torch.isfinite(log_z), self.score(value) - log_z, torch.full_like(log_z, -math.inf))

    def sample(
        self, sample_shape: int | Sequence[int] = torch.Size(), generator: torch.Generator | None = None
    ) -> Tensor:
        """Exact samples, long ``(*sample_shape, B, *event)`` (no gradient); an int ``n`` is the
        sample shape ``(n,)``.

        Raises:
            ValueError: for a count or shape that is not positive.
        """
        if isinstance(sample_shape, int) and not isinstance(sample_shape, bool):
            if sample_shape < 1:
                raise ValueError(f"the number of samples must be a positive int, got {sample_shape!r}")
            return self._sample(sample_shape, generator)
        try:
            shape = torch.Size(sample_shape)
        except TypeError:
            raise ValueError(f"the number of samples must be a positive int or a shape, got {sample_shape!r}") from None
        if any(size < 1 for size in shape):
            raise ValueError(f"a sample shape must have positive sizes, got {tuple(shape)}")
        drawn = self._sample(math.prod(shape), generator)
        return drawn.view(*shape, *drawn.shape[1:])

    def _sample(self, n: int, generator: torch.Generator | None) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} cannot be sampled")

    @cached_property
    def entropy(self) -> CallableTensor:
        """``(B,)`` the exact entropy in nats: a :class:`CallableTensor`, also read as
        ``entropy()``."""
        return self._entropy().as_subclass(CallableTensor)

    def _entropy(self) -> Tensor:
        raise NotImplementedError(f"{type(self).__name__} has no entropy")


class PoseDistribution(StructuredDistribution):
    """P(L | I) ``= exp(sum_i phi_i(l_i) + sum_i psi_i(l_i, l_parent(i)) - log Z)`` for a batch of images.

    A :class:`StructuredDistribution` (a :class:`torch.distributions.Distribution`) with
    ``batch_shape`` ``(B,)`` and ``event_shape`` ``(K, 3)``.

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
        super().__init__(unaries.shape[:1], (k, 3))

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
        """``(B,)`` log Z (the upward pass alone, unless the marginals or samples ran it first).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> d.log_partition.shape, torch.allclose(d.log_partition, torch.tensor(24.0).log())
            (torch.Size([1]), True)
        """
        return LogSemiring.sum(self._inside()[self.pairwise.root], _STATE_DIMS)

    def _inside(self) -> list[Tensor]:
        """The upward beliefs ``a_i`` ``(B, T, H', W')`` per part, from whichever pass made them
        first (log Z, the marginals or sampling): the samples then descend from the very beliefs
        whose root sum is log Z, and no upward pass is run twice for them."""
        kept = self.__dict__.get("_beliefs")
        # beliefs made without a graph cannot serve a call that records one
        if kept is not None and (records_graph(kept[self.pairwise.root]) or not self._records_grad()):
            return kept
        beliefs, _ = self._checked(lambda log: upward(self.unaries, self.pairwise, log))
        self._beliefs = beliefs
        return beliefs

    def _records_grad(self) -> bool:
        """Whether a pass run now records a graph (a gradient is on and some input requires one)."""
        return records_graph(self.unaries, *self.pairwise.weights())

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
        self.__dict__.setdefault("_beliefs", beliefs)
        if "log_partition" not in self.__dict__:
            self.log_partition = LogSemiring.sum(beliefs[self.pairwise.root], _STATE_DIMS)
        probs, logs = fastpaths.marginals(beliefs, outside)
        # each part's map is normalised by its own total; where log Z is -inf (nothing supported,
        # or float32 sums that vanish at the root but not at every part) the contract is zeros
        unsupported = ~torch.isfinite(self.log_partition).view(-1, 1, 1, 1, 1)
        # on the CPU reading the test back is free; elsewhere mask without a device sync
        if self.unaries.device.type != "cpu" or bool(unsupported.any()):
            probs = probs.masked_fill(unsupported, 0.0)
            logs = logs.masked_fill(unsupported, -math.inf)
        return probs, logs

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
        """Long ``(B, K, 3)``: the most likely pose (max-product and backtracking), the MAP pose;
        :attr:`mode` is the same under its ``torch.distributions`` name. For an image where
        nothing is supported the pose returned scores ``-inf``.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> phi = torch.zeros(1, 1, 2, 3, 4)
            >>> phi[0, 0, 1, 2, 3] = 1.0
            >>> PoseDistribution(phi, pw).argmax.tolist()
            [[[1, 2, 3]]]
        """
        return descend(self._max_beliefs, self.pairwise, MaxSemiring)[0]

    @cached_property
    def _max_beliefs(self) -> list[Tensor]:
        """The max-product upward beliefs per part ``(B, T, H', W')`` (no gradient), shared by the
        MAP pose, the root's max-scores and the best poses at given roots."""
        with torch.no_grad():
            return upward(self.unaries, self.pairwise, MaxSemiring)[0]

    @property
    def root_max_scores(self) -> Tensor:
        """``(B, T, H', W')``: for each state of the root part, the largest score of any pose with
        the root there (the root's max-marginal, unnormalised; ``-inf`` where no pose is
        supported; no gradient). Its peaks are where whole figures fit best: the detection
        scores of part-based detectors, one per root placement.

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.randn(1, 1, 6, 6))
            >>> d.root_max_scores.shape, bool(torch.isclose(d.root_max_scores.amax(), d.max_score[0]))
            (torch.Size([1, 4, 6, 6]), True)
        """
        return self._max_beliefs[self.pairwise.root]

    def best_poses(self, roots: Tensor) -> Tensor:
        """The best pose with the root part at each of the given states, by backtracking from it:
        roots long ``(n, B, 3)`` ``(t, y, x)`` -> poses long ``(n, B, K, 3)``; pose ``[j, b]``
        scores ``root_max_scores[b]`` at ``roots[j, b]`` (no gradient).

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.randn(1, 1, 6, 6))
            >>> roots = torch.tensor([[[0, 1, 1]], [[2, 4, 3]]])  # two placements of the torso
            >>> poses = d.best_poses(roots)
            >>> poses.shape, poses[:, 0, 0].tolist()
            (torch.Size([2, 1, 2, 3]), [[0, 1, 1], [2, 4, 3]])
        """
        batch, _, num_t, height, width = self.unaries.shape
        well_formed = isinstance(roots, Tensor) and roots.dtype == torch.long and roots.dim() == 3
        if not well_formed or roots.shape[1:] != (batch, 3):
            shape = tuple(roots.shape) if isinstance(roots, Tensor) else type(roots).__name__
            raise ValueError(f"roots must be a long tensor (n, B={batch}, 3) of states (t, y, x), got {shape}")
        for axis, (name, limit) in enumerate(zip("tyx", (num_t, height, width), strict=True)):
            values = roots[..., axis]
            if bool(((values < 0) | (values >= limit)).any()):
                span = f"{values.min().item()}..{values.max().item()}"
                raise ValueError(f"roots have {name} outside 0..{limit - 1}: {span}")
        return descend(self._max_beliefs, self.pairwise, MaxSemiring, roots=roots.to(self.unaries.device))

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

    def sample(
        self, sample_shape: int | Sequence[int] = torch.Size(), generator: torch.Generator | None = None
    ) -> Tensor:
        """Exact samples by ancestral sampling: long ``(n, B, K, 3)`` for an int ``n``,
        ``(*sample_shape, B, K, 3)`` for a shape (one sample ``(B, K, 3)`` by default; no gradient).

        The samples descend from the upward beliefs that log Z or the marginals computed, when
        either was asked for first (no upward pass of its own then).

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.zeros(2, 1, 6, 6))
            >>> poses = d.sample(5, generator=torch.Generator().manual_seed(0))
            >>> poses.shape, poses.dtype
            (torch.Size([5, 2, 2, 3]), torch.int64)
            >>> d.sample((2, 3)).shape, d.sample().shape
            (torch.Size([2, 3, 2, 2, 3]), torch.Size([2, 2, 3]))

        Raises:
            ValueError: for a count or shape that is not positive, or an image where no pose is
                supported.
        """
        return super().sample(sample_shape, generator)

    def _sample(self, n: int, generator: torch.Generator | None) -> Tensor:
        with torch.no_grad():
            beliefs = self._inside()
            root = beliefs[self.pairwise.root]
            impossible = ~torch.isfinite(root.flatten(1).amax(1))
            if bool(impossible.any()):
                raise ValueError(
                    f"cannot sample images {impossible.nonzero().flatten().tolist()}: no pose is supported "
                    "(log Z = -inf); check the mean offsets, bins and any -inf unary"
                )
            return descend(beliefs, self.pairwise, LogSemiring, n, generator)

    def tempered(self, temperature: float) -> PoseDistribution:
        """P_T(L | I) ``proportional to P(L | I) ** (1 / T)``: every unary and pairwise weight
        divided by ``temperature`` (``T < 1`` sharpens the posterior, ``T > 1`` spreads it; the
        MAP pose is the same for every ``T``). What a calibration's temperature applies to the
        CRF's energy before its samples are drawn.

        Raises:
            ValueError: for a temperature that is not a positive finite number.

        Examples:
            >>> import torchparse as tp
            >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> d = tp.TreeCRF(sk, in_channels=1, num_orientations=4)(torch.randn(1, 1, 6, 6))
            >>> sharp = d.tempered(0.5)
            >>> pose = d.sample(1, torch.Generator().manual_seed(0))[0]  # (B, K, 3)
            >>> bool(torch.allclose(sharp.score(pose), 2 * d.score(pose))), bool((sharp.argmax == d.argmax).all())
            (True, True)
        """
        if (
            isinstance(temperature, bool)
            or not isinstance(temperature, (int, float))
            or not (math.isfinite(temperature) and temperature > 0)
        ):
            raise ValueError(f"temperature must be a positive finite number, got {temperature!r}")
        if temperature == 1:
            return self
        pw = self.pairwise
        ay, ax, at = (
            [None if a is None else a / temperature for a in alphas]
            for alphas in (pw.alpha_y, pw.alpha_x, pw.alpha_theta)
        )
        return PoseDistribution(self.unaries / temperature, pw.with_weights(ay, ax, at), self.defer_checks, self.names)

    def confidence(
        self,
        poses: Tensor | None = None,
        radius: int = CONFIDENCE_WINDOW[0],
        orientation_radius: int | None = CONFIDENCE_WINDOW[1],
    ) -> Tensor:
        """``(B, K)`` each part's confidence in its state in ``poses`` (default: :attr:`argmax`),
        :func:`part_confidence` of :attr:`marginals`: the posterior mass of the part within
        ``radius`` grid cells and ``orientation_radius`` orientation steps of that state (by
        default :data:`CONFIDENCE_WINDOW`, the window of every confidence in the package).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> c = d.confidence(torch.tensor([[[0, 0, 0]]]), radius=1, orientation_radius=None)
            >>> round(c.item(), 4)  # a corner: 2 x 2 cells, both orientations, 8 of 24 states
            0.3333
        """
        poses = self.argmax if poses is None else poses
        self._check_poses(poses)
        return part_confidence(self.marginals, poses, radius, orientation_radius)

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

    def log_prob(self, value: Tensor) -> Tensor:
        """``log P(poses | I)`` = score - log Z of poses ``(B, K, 3)``: ``(B,)``, or of
        ``(*sample_shape, B, K, 3)``: ``(*sample_shape, B)`` (``-inf`` where nothing is supported).

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> torch.allclose(d.log_prob(torch.tensor([[[1, 2, 3]]])), -torch.tensor(24.0).log())
            True
            >>> d.log_prob(d.sample(5)).shape
            torch.Size([5, 1])
        """
        return super().log_prob(value)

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
    def entropy(self) -> CallableTensor:
        """``(B,)`` the exact entropy ``-sum_L P(L | I) log P(L | I)`` in nats, one number for the
        uncertainty of each image's parse (NaN where nothing is supported); a
        :class:`CallableTensor`: ``d.entropy()`` gives the same numbers, as ``torch.distributions``
        reads them.

        ``H = log Z - E[score]``, the expectation from the gradient of log Z: the marginals for
        the unaries, the expected bin counts for the pairwise weights. Differentiable when a
        gradient is being recorded (then a second-order graph); otherwise computed on detached
        copies, under ``torch.inference_mode`` too. It costs an upward pass recorded for autograd
        and its backward pass, about three times the marginals.

        Examples:
            >>> pw = BinnedPairwise([-1], [None], [None], [None], [None], [None])  # one part: no pairwise term
            >>> d = PoseDistribution(torch.zeros(1, 1, 2, 3, 4), pw)  # uniform over 2 * 3 * 4 states
            >>> torch.allclose(d.entropy, torch.tensor([24.0]).log())  # uniform: H = log(number of poses)
            True
            >>> torch.equal(d.entropy(), d.entropy)
            True
        """
        return self._entropy().as_subclass(CallableTensor)

    def _entropy(self) -> Tensor:
        weights = self.pairwise.weights()
        differentiable = records_graph(self.unaries, *weights)
        with nullcontext() if differentiable else _AutogradAllowed():
            # one image at a time: the gradient of its own log Z with respect to weights that all
            # images share is that image's expected bin counts, at the cost of one pass in all
            entropy = torch.stack([self._image_entropy(b, weights, differentiable) for b in range(len(self.unaries))])
        return entropy if differentiable else entropy.detach()

    def _image_entropy(self, b: int, weights: list[Tensor], differentiable: bool) -> Tensor:
        phi = self.unaries[b : b + 1]
        own = [a if a.dim() == 1 else a[b] for a in weights]
        # gradients are needed with respect to each: a tensor outside the graph enters as a leaf
        phi = phi if differentiable and records_graph(phi) else _leaf(phi)
        own = [a if differentiable and records_graph(a) else _leaf(a) for a in own]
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


def part_confidence(
    marginals: Tensor,
    poses: Tensor,
    radius: int = CONFIDENCE_WINDOW[0],
    orientation_radius: int | None = CONFIDENCE_WINDOW[1],
) -> Tensor:
    """How sure the posterior is of each part's state in a pose: the marginal mass near it.

    For part ``i`` of image ``b`` at state ``(t_i, y_i, x_i)`` (typically the MAP pose),

    ``c_bi = sum P(l_i = (t, y, x) | I)`` over ``|y - y_i| <= radius``, ``|x - x_i| <= radius``
    (grid cells; cells off the grid simply count nothing) and ``d(t, t_i) <= orientation_radius``,
    ``d`` the circular distance between orientation indices (``None``, or a radius reaching every
    orientation: all of them).

    So ``c`` is the probability, under the model's own marginal, that the part lies within that
    window of the pose's placement: near 1 when the posterior agrees with the pose, small when
    the mass is spread over other placements (an image the model does not fit). A part with a
    marginal that is all zero (nothing supported) gets 0.

    Args:
        marginals: ``(B, K, T, H', W')`` P(l_i | I), e.g. :attr:`PoseDistribution.marginals`.
        poses: long ``(B, K, 3)`` states ``(t, y, x)`` on the same grid.
        radius: the window's half-width in grid cells, ``>= 0`` (0: the state's own cell;
            default: :data:`CONFIDENCE_WINDOW`'s).
        orientation_radius: the window's half-width in orientation steps, ``>= 0``, or ``None``
            (default: :data:`CONFIDENCE_WINDOW`'s).

    Returns:
        ``(B, K)`` in ``[0, 1]``, the marginals' dtype.

    Raises:
        ValueError: for shapes that do not match or a negative radius.

    Examples:
        >>> marginals = torch.zeros(1, 2, 4, 5, 5)  # B = 1, K = 2, T = 4 on a 5 x 5 grid
        >>> marginals[0, 0, 1, 2, 2] = 0.7  # part 0: 0.7 at its pose's state, 0.3 one cell to the right
        >>> marginals[0, 0, 1, 2, 3] = 0.3
        >>> marginals[0, 1, 0, 0, 0] = marginals[0, 1, 2, 4, 4] = 0.5  # part 1: split between two far states
        >>> poses = torch.tensor([[[1, 2, 2], [0, 0, 0]]])
        >>> [[round(c, 4) for c in row] for row in part_confidence(marginals, poses, radius=0).tolist()]
        [[0.7, 0.5]]
        >>> part_confidence(marginals, poses, radius=1).tolist()
        [[1.0, 0.5]]
    """
    if marginals.dim() != 5:
        raise ValueError(f"marginals must be (B, K, T, H', W'), got {tuple(marginals.shape)}")
    batch, k, num_t, height, width = marginals.shape
    if not isinstance(poses, Tensor) or poses.dtype != torch.long or tuple(poses.shape) != (batch, k, 3):
        shape = tuple(poses.shape) if isinstance(poses, Tensor) else type(poses).__name__
        raise ValueError(f"poses must be a long tensor (B, K, 3) = {(batch, k, 3)}, got {shape}")
    for name, value in (("radius", radius), ("orientation_radius", orientation_radius)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    if orientation_radius is None or 2 * orientation_radius + 1 >= num_t:
        # every orientation: a wider window would count some twice around the circle
        mass, steps = marginals.sum(2, keepdim=True), torch.zeros(1, dtype=torch.long, device=poses.device)
        t = torch.zeros_like(poses[..., :1])
        num_t = 1
    else:
        mass = marginals
        steps = torch.arange(-orientation_radius, orientation_radius + 1, device=poses.device)
        t = poses[..., :1]
    offsets = torch.arange(-radius, radius + 1, device=poses.device)
    ts = ((t + steps) % num_t)[..., :, None, None]  # (B, K, nt, 1, 1)
    ys = (poses[..., 1:2] + offsets)[..., None, :, None]  # (B, K, 1, ny, 1)
    xs = (poses[..., 2:3] + offsets)[..., None, None, :]  # (B, K, 1, 1, nx)
    inside = (ys >= 0) & (ys < height) & (xs >= 0) & (xs < width)
    index = (ts * height + ys.clamp(0, height - 1)) * width + xs.clamp(0, width - 1)
    index = index.expand(-1, -1, len(steps), len(offsets), len(offsets))
    values = mass.flatten(2).gather(2, index.flatten(2)).view(index.shape)
    total = torch.where(inside, values, torch.zeros_like(values)).sum((2, 3, 4))
    return total.clamp(0, 1)
