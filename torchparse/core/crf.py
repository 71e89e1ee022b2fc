"""The tree-structured CRF over part poses: a filter bank for the unaries, a binned offset
term per part for the pairwise potentials, and the :class:`~torchparse.PoseDistribution` they
define."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..caching import Cache
from ..unary.filters import OrientedFilterBank
from .distribution import PoseDistribution
from .pairwise import BinnedPairwise
from .part import Part
from .skeleton import Skeleton

__all__ = ["TreeCRF"]

logger = logging.getLogger(__name__)


class TreeCRF(nn.Module):
    """Pictorial structure over a :class:`Skeleton`: ``log P(L | I) = sum phi + sum psi - log Z``.

    Args:
        skeleton: the part tree.
        in_channels: ``C`` of the feature maps.
        num_orientations: ``T``.
        stride: state-grid step in feature pixels; the grid is ``H' = ceil(H / stride)`` by
            ``W' = ceil(W / stride)``, state ``(y, x)`` sitting on pixel ``(stride*y, stride*x)``.
        num_bins: the pairwise bin grid (see :class:`Part`): an int, a pair ``(y, x)``,
            or a list with one of those per part (the root's entry is ignored; on a two-part tree a
            list of two ints is read as one pair, so give per-part values as pairs there).
        bin_size: the size of a pairwise bin in state cells, given as ``num_bins`` is.
        angle_bin_size: orientation steps per angular bin.
        part_channels: optionally, for each part the feature channels it reads (a part's filter
            then has ``len(part_channels[i])`` channels); by default every part reads all ``C``.
        unary_method: ``"direct"``, ``"fft"`` or ``"auto"``: how the filter bank correlates
            (see :class:`~torchparse.OrientedFilterBank`; they agree to rounding).
        channel_span: the angle the feature channels span where they are orientation bins (see
            :class:`~torchparse.OrientedFilterBank`), else ``None``.

    Attributes:
        filter_bank: the unary term, an :class:`~torchparse.OrientedFilterBank` of one filter per part.
        parts: the pairwise term of each part, a :class:`Part` (the root's holds no weights).
        defer_checks: passed to every :class:`~torchparse.PoseDistribution` (see there).
        cache: the :class:`~torchparse.caching.Cache` of the pairwise terms (see :meth:`pairwise`)
            and of what :func:`~torchparse.parse_maps` derives from the parts' rectangles.

    Convention:
        A pose is a long tensor ``(..., K, 3)`` of ``(t, y, x)`` on the state grid, part order as
        in the skeleton. Angles, anchors and bins are described in :class:`Part` and
        :class:`~torchparse.unary.rotation.FilterRotator`. The methods that take features also take an
        optional additive ``unary`` of shape ``(B, K, T, H', W')``, added to the filter responses
        (``-inf`` forbids a state).

    Examples:
        >>> import torchparse as tp
        >>> sk = tp.Skeleton(["torso", "head", "arm"], [-1, 0, 0], [(4, 3), (2, 2), (3, 1)])
        >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=6, stride=2)
        >>> d = crf(torch.randn(2, 1, 12, 10))
        >>> d.log_partition.shape, d.marginals.shape
        (torch.Size([2]), torch.Size([2, 3, 6, 6, 5]))
    """

    def __init__(
        self,
        skeleton: Skeleton,
        in_channels: int,
        num_orientations: int = 24,
        stride: int = 1,
        num_bins: int | Sequence[int] = 9,
        bin_size: int | Sequence[int] = 3,
        angle_bin_size: int = 1,
        part_channels: Sequence[Sequence[int]] | None = None,
        unary_method: str = "auto",
        channel_span: float | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(skeleton, Skeleton):
            raise TypeError(f"skeleton must be a torchparse.Skeleton, got {type(skeleton).__name__}")
        if num_orientations < 1:
            raise ValueError(f"num_orientations must be at least 1, got {num_orientations}")
        self.skeleton = skeleton
        self.num_orientations = int(num_orientations)
        self.stride = int(stride)
        self.filter_bank = OrientedFilterBank(
            skeleton.part_sizes, in_channels, num_orientations, stride, part_channels, unary_method, channel_span
        )
        bins, cells = _per_part(num_bins, len(skeleton), "num_bins"), _per_part(bin_size, len(skeleton), "bin_size")
        self.parts = nn.ModuleList(
            Part(num_orientations, stride, nb, bs, angle_bin_size, has_parent=parent != -1)
            for parent, nb, bs in zip(skeleton.parents, bins, cells, strict=True)
        )
        self.angle_bin_size = int(angle_bin_size)
        self.defer_checks: bool | None = None
        self.cache = Cache()
        self._register_load_state_dict_pre_hook(_filters_of_old_checkpoints)

    @property
    def num_parts(self) -> int:
        """``K``, the number of parts.

        Examples:
            >>> TreeCRF(Skeleton.human10(), in_channels=1, num_orientations=4).num_parts
            10
        """
        return len(self.skeleton)

    @property
    def in_channels(self) -> int:
        """``C`` of the feature maps.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> TreeCRF(sk, in_channels=3, num_orientations=4).in_channels
            3
        """
        return self.filter_bank.in_channels

    @property
    def part_channels(self) -> list[tuple[int, ...]]:
        """The feature channels each part's filter reads.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> TreeCRF(sk, in_channels=3, num_orientations=4, part_channels=[[0, 1], [2]]).part_channels
            [(0, 1), (2,)]
            >>> TreeCRF(sk, in_channels=2, num_orientations=4).part_channels
            [(0, 1), (0, 1)]
        """
        return self.filter_bank.part_channels

    @property
    def unary_method(self) -> str:
        """How the filter bank correlates: ``"auto"``, ``"direct"`` or ``"fft"``.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> crf.unary_method = "fft"
            >>> crf.unary_method, crf.filter_bank.method
            ('fft', 'fft')
        """
        return self.filter_bank.method

    @unary_method.setter
    def unary_method(self, method: str) -> None:
        if method not in ("auto", "direct", "fft"):
            raise ValueError(f"unary_method must be 'auto', 'direct' or 'fft', got {method!r}")
        self.filter_bank.method = method

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """State grid ``(H', W')`` for a feature map of ``(H, W)`` pixels.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> TreeCRF(sk, in_channels=1, num_orientations=4, stride=2).grid_size(11, 8)
            (6, 4)
        """
        return self.filter_bank.grid_size(height, width)

    # -- the potentials ----------------------------------------------------------------------------

    def unaries(self, features: Tensor, unary: Tensor | None = None, check_values: bool = True) -> Tensor:
        """Unary potentials ``phi`` (eq. 3) plus the optional additive ``unary``: ``(B, K, T, H', W')``.

        ``check_values=False`` leaves out the scans for NaN and infinite values (shapes, dtypes
        and devices are still checked): each reads a value back from the device, which callers
        whose inputs are computed, not given, need not pay on a GPU.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> extra = torch.arange(2 * 4 * 6 * 5.0).view(1, 2, 4, 6, 5)
            >>> phi = crf.unaries(torch.ones(1, 1, 6, 5), unary=extra)
            >>> phi.shape, torch.equal(phi, extra)  # the filters start at zero
            (torch.Size([1, 2, 4, 6, 5]), True)
        """
        phi = self.filter_bank(features, check_values)
        if unary is None:
            return phi
        self._check_unary(unary, phi, check_values)
        return phi.add_(unary)  # a new tensor: the sum may go into it

    def _check_unary(self, unary: Tensor, phi: Tensor, check_values: bool) -> None:
        if not isinstance(unary, Tensor) or tuple(unary.shape) != tuple(phi.shape):
            shape = tuple(unary.shape) if isinstance(unary, Tensor) else type(unary).__name__
            raise ValueError(f"the additive unary must have shape (B, K, T, H', W') = {tuple(phi.shape)}, got {shape}")
        if not check_values:
            return
        largest = unary.detach().amax()  # NaN if any is NaN: one pass over the unary
        if bool(torch.isnan(largest) | (largest == float("inf"))):
            raise ValueError("the additive unary contains NaN or +inf (use -inf to forbid states)")

    def pairwise(self) -> BinnedPairwise:
        """The pairwise terms of the parts' parameters; where no graph is recorded kept in
        :attr:`cache` (with the message stages derived from it) until a weight or mean offset
        changes.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> pw = crf.pairwise()
            >>> pw.parents, pw.num_orientations, [w.shape for w in pw.weights()]
            ([-1, 0], 4, [torch.Size([9]), torch.Size([9]), torch.Size([4])])
        """
        tensors = [t for part in self.parts for t in (*part.parameters(), part.mu)]
        return self.cache.get("pairwise", self._pairwise, tensors)

    def _pairwise(self) -> BinnedPairwise:
        terms = [part.term() for part in self.parts]
        columns = [[None if t is None else t[n] for t in terms] for n in range(5)]
        return BinnedPairwise(self.skeleton.parents, *columns, angle_bin_size=self.angle_bin_size)

    # -- the distribution --------------------------------------------------------------------------

    def distribution(self, phi: Tensor, pairwise: BinnedPairwise | None = None) -> PoseDistribution:
        """The :class:`~torchparse.PoseDistribution` of unaries ``phi`` ``(B, K, T, H', W')`` and
        the given pairwise terms (default: this model's, :meth:`pairwise`).

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> d = crf.distribution(torch.zeros(2, 2, 4, 5, 5))
            >>> d.batch_shape, d.marginals.shape
            (torch.Size([2]), torch.Size([2, 2, 4, 5, 5]))
        """
        if (
            not isinstance(phi, Tensor)
            or phi.dim() != 5
            or tuple(phi.shape[1:3]) != (self.num_parts, self.num_orientations)
        ):
            shape = tuple(phi.shape) if isinstance(phi, Tensor) else type(phi).__name__
            raise ValueError(f"unaries must be (B, K={self.num_parts}, T={self.num_orientations}, H', W'), got {shape}")
        pairwise = self.pairwise() if pairwise is None else pairwise
        return PoseDistribution(phi, pairwise, self.defer_checks, self.skeleton.names)

    def forward(self, features: Tensor, unary: Tensor | None = None) -> PoseDistribution:
        """P(L | I) of features ``(B, C, H, W)`` (plus an optional additive ``unary``
        ``(B, K, T, H', W')``): a :class:`~torchparse.PoseDistribution`, computing log Z,
        marginals, the most likely pose and samples when asked.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> d = crf(torch.ones(2, 1, 6, 5))
            >>> type(d).__name__, d.log_partition.shape, d.argmax.shape
            ('PoseDistribution', torch.Size([2]), torch.Size([2, 2, 3]))
        """
        return self.distribution(self.unaries(features, unary))

    # -- conveniences over the distribution --------------------------------------------------------

    def log_partition(self, features: Tensor, unary: Tensor | None = None) -> Tensor:
        """``(B,)`` log Z from the upward pass alone.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> x = torch.ones(2, 1, 6, 5)
            >>> crf.log_partition(x).shape, torch.allclose(crf.log_partition(x), crf(x).log_partition)
            (torch.Size([2]), True)
        """
        return self(features, unary).log_partition

    def score(self, features: Tensor, poses: Tensor, unary: Tensor | None = None) -> Tensor:
        """Unnormalised log-potential of ``poses`` ``(B, K, 3)``: ``(B,)``, ``-inf`` if unsupported.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> x = torch.ones(1, 1, 6, 5)
            >>> torch.allclose(crf.score(x, crf.argmax(x)), crf(x).max_score)
            True
        """
        return self(features, unary).score(poses)

    def log_prob(self, features: Tensor, poses: Tensor, unary: Tensor | None = None) -> Tensor:
        """``log P(poses | I)`` = score - log Z, ``(B,)``.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> x, poses = torch.ones(1, 1, 6, 5), torch.tensor([[[0, 2, 2], [1, 3, 2]]])
            >>> torch.allclose(crf.log_prob(x, poses), crf.score(x, poses) - crf.log_partition(x))
            True
        """
        return self(features, unary).log_prob(poses)

    def argmax(self, features: Tensor, unary: Tensor | None = None) -> Tensor:
        """The most likely pose by max-product, the MAP pose: long ``(B, K, 3)``
        (:attr:`PoseDistribution.argmax <torchparse.core.distribution.PoseDistribution.argmax>`
        of ``self(features, unary)``, without a graph).

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> pose = crf.argmax(torch.ones(2, 1, 6, 5))
            >>> pose.shape, pose.dtype
            (torch.Size([2, 2, 3]), torch.int64)
        """
        with torch.no_grad():
            return self(features, unary).argmax

    def map(self, features: Tensor, unary: Tensor | None = None) -> Tensor:
        """:meth:`argmax` under another name (an alias, kept for code that calls it so).

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf, x = TreeCRF(sk, in_channels=1, num_orientations=4), torch.ones(1, 1, 6, 5)
            >>> torch.equal(crf.map(x), crf.argmax(x))
            True
        """
        return self.argmax(features, unary)

    def sample(
        self, features: Tensor, n: int, unary: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """``n`` exact samples from P(L | I) by ancestral sampling: long ``(n, B, K, 3)``.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> crf = TreeCRF(sk, in_channels=1, num_orientations=4)
            >>> crf.sample(torch.ones(2, 1, 6, 5), 3, generator=torch.Generator().manual_seed(0)).shape
            torch.Size([3, 2, 2, 3])
        """
        with torch.no_grad():
            return self(features, unary).sample(n, generator)


def _filters_of_old_checkpoints(state_dict: dict, prefix: str, *args) -> None:
    """Checkpoints written when each part held its filter (``parts.i.filter``) load into the bank."""
    for key in [k for k in state_dict if k.startswith(prefix + "parts.") and k.endswith(".filter")]:
        index = key[len(prefix + "parts.") : -len(".filter")]
        state_dict[f"{prefix}filter_bank.filters.{index}"] = state_dict.pop(key)


def _per_part(value, k: int, what: str) -> list:
    """An int, a pair, or one of those per part -> a list of ``k`` entries."""
    if isinstance(value, int) or (len(value) == 2 and all(isinstance(v, int) for v in value)):
        return [value] * k
    if len(value) != k:
        raise ValueError(f"{what} must be an int, a pair (y, x) or one per part ({k}); got {len(value)} entries")
    return list(value)
