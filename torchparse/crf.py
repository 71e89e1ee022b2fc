"""The tree-structured CRF over part poses: exact sum-product, max-product and sampling."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .part import Part, kept_while_unchanged
from .semiring import (
    DeferredChecks,
    LogSemiring,
    MaxSemiring,
    Semiring,
    _exp_normal_,
    _finite_shift,
    _needs_grad,
    exp_normal,
    safe_log,
)
from .skeleton import Skeleton

__all__ = ["CRFOutput", "TreeCRF"]

logger = logging.getLogger(__name__)

_STATE_DIMS = (1, 2, 3)
# Under unary_method="auto", canvases of at least this many pixels per unit of stride are
# correlated through the (polyphase) FFT, its filter spectra computed afresh; measured on a
# 200 x 170 image at T = 24: the FFT is as fast as conv2d near 31 x 31 canvases at stride 1 and
# 35 x 35 at stride 2, faster beyond (at stride 4 conv2d stays faster up to 51 x 51 at least).
_FFT_MIN_CANVAS = 600


@dataclass
class CRFOutput:
    """Result of :meth:`TreeCRF.forward`.

    Attributes:
        log_partition: ``(B,)`` log Z(I).
        marginals: ``(B, K, T, H', W')`` P(l_i | I); each part's map sums to 1 (to 0 for an
            image where no pose is supported, whose ``log_partition`` is ``-inf``).
        log_marginals: ``(B, K, T, H', W')`` their logs (``-inf`` for unsupported states).
        unaries: ``(B, K, T, H', W')`` the unary potentials used (filter responses plus any
            additive unary), so that :meth:`TreeCRF.score_unaries` can reuse them.
    """

    log_partition: Tensor
    marginals: Tensor
    log_marginals: Tensor
    unaries: Tensor


class TreeCRF(nn.Module):
    """Pictorial structure over a :class:`Skeleton`: ``log P(L | I) = sum phi + sum psi - log Z``.

    Args:
        skeleton: the part tree.
        in_channels: ``C`` of the feature maps.
        num_orientations: ``T``.
        stride: state-grid step in feature pixels; the grid is ``H' = ceil(H / stride)`` by
            ``W' = ceil(W / stride)``, state ``(y, x)`` sitting on pixel ``(stride*y, stride*x)``.
        num_bins, bin_size: the pairwise bin grid (see :class:`Part`): an int, a pair ``(y, x)``,
            or a list with one of those per part (the root's entry is ignored).
        angle_bin_size: orientation steps per angular bin.
        part_channels: optionally, for each part the feature channels it reads (a part's filter
            then has ``len(part_channels[i])`` channels); by default every part reads all ``C``.
        unary_method: ``"direct"`` (conv2d; one for the parts that share a canvas and their
            channels), ``"fft"`` (polyphase, on the state grid) or ``"auto"`` (FFT for large
            canvases, and for all when a gradient will be taken); they agree to rounding
            (``python -m torchparse.bench`` times each).

    Attributes:
        defer_checks: whether sum-product passes test the accuracy of their fused messages on
            the device and read the result once per pass (recomputing the pass exactly in the
            rare case it is needed) instead of once per message; ``None`` (default): on for any
            device but the CPU, where reading a value costs nothing.

    Convention:
        A pose is a long tensor ``(..., K, 3)`` of ``(t, y, x)`` on the state grid, part order as
        in the skeleton. Angles, anchors and bins are described in :class:`Part` and
        :class:`~torchparse.rotation.FilterRotator`. Every method accepts an optional additive
        ``unary`` of shape ``(B, K, T, H', W')``, added to the filter responses (``-inf`` forbids
        a state).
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
    ) -> None:
        super().__init__()
        if not isinstance(skeleton, Skeleton):
            raise TypeError(f"skeleton must be a torchparse.Skeleton, got {type(skeleton).__name__}")
        if unary_method not in ("auto", "direct", "fft"):
            raise ValueError(f"unary_method must be 'auto', 'direct' or 'fft', got {unary_method!r}")
        if num_orientations < 1:
            raise ValueError(f"num_orientations must be at least 1, got {num_orientations}")
        self.skeleton = skeleton
        self.in_channels = int(in_channels)
        self.num_orientations = int(num_orientations)
        self.stride = int(stride)
        self.unary_method = unary_method
        channels = self._check_channels(part_channels)
        bins, cells = _per_part(num_bins, len(skeleton), "num_bins"), _per_part(bin_size, len(skeleton), "bin_size")
        self.parts = nn.ModuleList(
            Part(size, len(ch), num_orientations, stride, nb, bs, angle_bin_size, has_parent=parent != -1)
            for size, ch, parent, nb, bs in zip(
                skeleton.part_sizes, channels, skeleton.parents, bins, cells, strict=True
            )
        )
        self.part_channels = channels
        for i, ch in enumerate(channels):
            self.register_buffer(f"_channels_{i}", torch.tensor(ch, dtype=torch.long), persistent=False)
        self._children = [skeleton.children(i) for i in range(len(skeleton))]
        self._filter_spectra: dict[int, tuple] = {}
        self.defer_checks: bool | None = None

    def _check_channels(self, part_channels: Sequence[Sequence[int]] | None) -> list[tuple[int, ...]]:
        k = len(self.skeleton)
        if part_channels is None:
            return [tuple(range(self.in_channels))] * k
        if len(part_channels) != k:
            raise ValueError(f"part_channels needs one channel list per part ({k}), got {len(part_channels)}")
        out = []
        for i, ch in enumerate(part_channels):
            ch = tuple(int(c) for c in ch)
            if not ch or any(not 0 <= c < self.in_channels for c in ch):
                raise ValueError(
                    f"part {i} reads channels {ch}: they must be a non-empty subset of 0..{self.in_channels - 1}"
                )
            out.append(ch)
        return out

    @property
    def num_parts(self) -> int:
        """``K``, the number of parts."""
        return len(self.skeleton)

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """State grid ``(H', W')`` for a feature map of ``(H, W)`` pixels."""
        return -(-height // self.stride), -(-width // self.stride)

    # -- input checks ------------------------------------------------------------------------------

    def _check_features(self, features: Tensor, check_values: bool = True) -> None:
        if not isinstance(features, Tensor) or features.dim() != 4:
            shape = tuple(features.shape) if isinstance(features, Tensor) else type(features).__name__
            raise ValueError(f"features must be a (B, C, H, W) tensor, got {shape}")
        if features.shape[1] != self.in_channels:
            raise ValueError(f"features have {features.shape[1]} channels, the model expects {self.in_channels}")
        if features.shape[0] == 0 or features.shape[2] == 0 or features.shape[3] == 0:
            raise ValueError(f"features must be non-empty, got shape {tuple(features.shape)}")
        dtype = self.parts[0].filter.dtype
        if features.dtype != dtype:
            raise ValueError(f"features are {features.dtype} but the model is {dtype}: convert one of them")
        if features.device != self.parts[0].filter.device:
            raise ValueError(f"features are on {features.device} but the model is on {self.parts[0].filter.device}")
        if check_values and not bool(torch.isfinite(features).all()):
            raise ValueError("features contain NaN or infinite values")

    def _check_unary(self, unary: Tensor | None, features: Tensor, check_values: bool = True) -> None:
        if unary is None:
            return
        expected = (features.shape[0], self.num_parts, self.num_orientations, *self.grid_size(*features.shape[2:]))
        if tuple(unary.shape) != expected:
            raise ValueError(
                f"the additive unary must have shape (B, K, T, H', W') = {expected}, got {tuple(unary.shape)}"
            )
        if not check_values:
            return
        largest = unary.detach().amax()  # NaN if any is NaN: one pass over the unary
        if bool(torch.isnan(largest) | (largest == float("inf"))):
            raise ValueError("the additive unary contains NaN or +inf (use -inf to forbid states)")

    def _check_phi(self, phi: Tensor) -> None:
        if (
            not isinstance(phi, Tensor)
            or phi.dim() != 5
            or tuple(phi.shape[1:3]) != (self.num_parts, self.num_orientations)
        ):
            shape = tuple(phi.shape) if isinstance(phi, Tensor) else type(phi).__name__
            raise ValueError(f"unaries must be (B, K={self.num_parts}, T={self.num_orientations}, H', W'), got {shape}")

    def _check_poses(self, poses: Tensor, batch: int, grid: tuple[int, int]) -> None:
        if not isinstance(poses, Tensor) or poses.dtype != torch.long:
            raise ValueError("poses must be a long tensor of shape (B, K, 3) holding (t, y, x)")
        if tuple(poses.shape) != (batch, self.num_parts, 3):
            expected = (batch, self.num_parts, 3)
            raise ValueError(f"poses must have shape (B, K, 3) = {expected}, got {tuple(poses.shape)}")
        limits = (self.num_orientations, *grid)
        for axis, name in enumerate("tyx"):
            values = poses[..., axis]
            bad = (values < 0) | (values >= limits[axis])
            if bool(bad.any()):
                b, k = (int(v) for v in bad.nonzero()[0])
                raise ValueError(
                    f"pose {b}, part {k} ({self.skeleton.names[k]!r}) has {name} = "
                    f"{int(values[b, k])}, outside 0..{limits[axis] - 1}"
                )

    # -- unary -------------------------------------------------------------------------------------

    def unaries(self, features: Tensor, unary: Tensor | None = None, check_values: bool = True) -> Tensor:
        """Unary potentials ``phi`` (eq. 3) plus the optional additive ``unary``: ``(B, K, T, H', W')``.

        ``check_values=False`` leaves out the scans for NaN and infinite values (shapes, dtypes
        and devices are still checked): each reads a value back from the device, which callers
        whose inputs are computed, not given, need not pay on a GPU.
        """
        self._check_features(features, check_values)
        self._check_unary(unary, features, check_values)
        # feature spectra of the channels parts read, by reach: shared by the parts that agree on both
        spectra: dict[tuple, tuple[Tensor, tuple[int, int]]] = {}
        backward = _needs_grad(features, *(part.filter for part in self.parts))
        direct: dict[tuple, list[int]] = {}  # parts correlated directly, by canvas, anchor and channels
        # Without gradients each response is put in place while it is still in the cache (a stack
        # of all of them at the end reads them back from memory).
        phi = _PlacedMaps(self.num_parts, enabled=not backward)
        for i, part in enumerate(self.parts):
            if self._use_fft(part, backward):
                key = (part.reach, self.part_channels[i])
                if key not in spectra:
                    spectra[key] = self._feature_spectrum(self._own_channels(i, features), part.reach)
                phi.put(i, self._fft_unary(i, *spectra[key], features.shape[2:]))
            else:
                canvas = (part.rotator.canvas_size, part.rotator.anchor, self.part_channels[i])
                direct.setdefault(canvas, []).append(i)
        for members in direct.values():
            for i, response in zip(members, self._direct_unaries(members, features), strict=True):
                phi.put(i, response)
        phi = phi.stacked()
        if unary is None:
            return phi
        return phi.add_(unary) if unary.shape == phi.shape else phi + unary

    def _use_fft(self, part: Part, backward: bool = False) -> bool:
        if self.unary_method != "auto":
            return self.unary_method == "fft"
        if backward:  # the weight gradient of a strided conv2d is several times slower than the FFT's
            return True
        hc, wc = part.rotator.canvas_size
        return hc * wc >= _FFT_MIN_CANVAS * self.stride

    def _direct_unaries(self, members: list[int], features: Tensor) -> list[Tensor]:
        """Responses of parts sharing a canvas, an anchor and their channels by one conv2d with
        their rotated banks stacked (ten small parts: 1.1-1.2x over a conv2d per part; parts
        reading different channels as one grouped conv2d gained nothing, so they are not
        merged; the benchmark's unary rows)."""
        first = members[0]
        if len(members) == 1:
            return [self.parts[first].unary(self._own_channels(first, features))]
        banks = torch.cat([self.parts[i].filter_bank() for i in members])
        return list(self.parts[first].unary(self._own_channels(first, features), banks).split(self.num_orientations, 1))

    def _own_channels(self, i: int, x: Tensor) -> Tensor:
        if self.part_channels[i] == tuple(range(self.in_channels)):
            return x
        return x.index_select(1, getattr(self, f"_channels_{i}"))

    def _fft_size(self, image_size: Sequence[int], reach: int) -> tuple[int, int]:
        """The circular grid ``(P, Q)`` of the strided correlation of parts reaching ``reach`` pixels:
        at least the state grid plus ``reach // stride + 1`` cells (so no wrapped value reaches a
        state) and ``2 * reach + 1`` pixels (so a filter canvas does not overlap itself)."""
        grid = self.grid_size(*image_size)
        least = -(-(2 * reach + 1) // self.stride)
        return tuple(fast_length(max(n + reach // self.stride + 1, least)) for n in grid)  # type: ignore[return-value]

    def _feature_spectrum(self, features: Tensor, reach: int) -> tuple[Tensor, tuple[int, int]]:
        """Real spectra of the features' ``s x s`` polyphase components, zero-padded to the
        circular grid: ``(B, C, s, s, P, Q//2 + 1)`` and ``(P, Q)``."""
        step, (height, width) = self.stride, features.shape[2:]
        size = self._fft_size((height, width), reach)
        padded = F.pad(features, (0, step * size[1] - width, 0, step * size[0] - height))
        return torch.fft.rfft2(_phases(padded, step)), size

    def _filter_spectrum(self, i: int, size: tuple[int, int]) -> Tensor:
        """Conjugate spectra of part ``i``'s rotated filters, polyphase as the features, each canvas
        rolled so that its anchor sits at the origin: ``(T, C, s, s, P, Q//2 + 1)``.

        Under ``torch.no_grad`` or ``torch.inference_mode`` the spectra are kept for the next call
        at the same size (the region passes of a parse, images of one size) until the filter
        changes.
        """
        part, step = self.parts[i], self.stride

        def compute() -> Tensor:
            bank = part.filter_bank()
            (hc, wc), (ay, ax) = bank.shape[-2:], part.rotator.anchor
            canvas = F.pad(bank, (0, step * size[1] - wc, 0, step * size[0] - hc))
            canvas = torch.roll(canvas, (-ay, -ax), (2, 3))
            return torch.fft.rfft2(_phases(canvas, step)).conj().resolve_conj()  # once, not per product

        return kept_while_unchanged(self._filter_spectra, i, (part.filter,), compute, extra=size)

    def _fft_unary(self, i: int, own: Tensor, size: tuple[int, int], image_size: tuple[int, int]) -> Tensor:
        """Strided correlation by real FFTs on the state grid (polyphase): with both the features
        and the anchored filter split into their ``s x s`` phases, the response on the grid is the
        sum over phases of circular correlations ``s^2`` times smaller than at full resolution,
        read at ``[:H', :W']`` (the grid ``(P, Q)`` leaves no wrapped value there). ``own``: the
        spectrum of the part's own feature channels, ``(B, C, s, s, P, Q//2 + 1)``."""
        height, width = self.grid_size(*image_size)
        kernel = self._filter_spectrum(i, size)  # (T, C, s, s, P, Q//2 + 1)
        own, kernel = own.flatten(1, 3)[:, None], kernel.flatten(1, 3)[None]
        # summed over channels and phases in place (a broadcast product then a sum is 7x slower)
        product = own[:, :, 0] * kernel[:, :, 0]  # (B, T, P, Q//2 + 1)
        for c in range(1, own.shape[2]):
            product.addcmul_(own[:, :, c], kernel[:, :, c])
        # rows past the grid are not needed: inverse along y, keep the grid's rows, then along x
        return torch.fft.irfft(torch.fft.ifft(product, dim=-2)[:, :, :height], n=size[1], dim=-1)[..., :width]

    # -- message passing ---------------------------------------------------------------------------

    def _upward(self, phi: Tensor, semiring: type[Semiring]) -> tuple[list[Tensor], list[Tensor | None]]:
        """Beliefs ``a_i`` (eq. 5) and messages ``m_i`` to the parent (eq. 4), leaves first."""
        k = self.num_parts
        beliefs: list[Tensor] = [phi[:, 0]] * k
        messages: list[Tensor | None] = [None] * k
        for i in reversed(self.skeleton.order):
            belief = phi[:, i]
            for n, child in enumerate(self._children[i]):
                # the first sum is a new tensor: the later ones may go into it in place
                belief = belief + messages[child] if n == 0 else belief.add_(messages[child])
            beliefs[i] = belief
            if self.skeleton.parents[i] != -1:
                messages[i] = self.parts[i].message_up(semiring, belief)
        return beliefs, messages

    def _downward(self, phi: Tensor, messages: list[Tensor | None]) -> list[Tensor]:
        """Unnormalised log-beliefs from outside each part (eq. 6), root first (root: zeros)."""
        outside: list[Tensor] = [torch.zeros_like(phi[:, 0])] * self.num_parts
        for i in self.skeleton.order[1:]:
            j = self.skeleton.parents[i]
            # Built from the parent's other inputs, not as belief minus message: no cancellation.
            rest = phi[:, j] + outside[j]
            for sibling in self._children[j]:
                if sibling != i:
                    rest.add_(messages[sibling])
            outside[i] = self.parts[i].message_down(LogSemiring, rest)
        return outside

    def forward(self, features: Tensor, unary: Tensor | None = None) -> CRFOutput:
        """Exact sum-product: log Z and every part's marginal.

        Args:
            features: ``(B, C, H, W)``.
            unary: optional additive unary ``(B, K, T, H', W')``.

        Returns:
            :class:`CRFOutput`; both ``log_partition`` and ``marginals`` are differentiable.
        """
        return self.forward_unaries(self.unaries(features, unary))

    def _log_passes(self, phi: Tensor, downward: bool) -> tuple[list[Tensor], list[Tensor] | None]:
        """Sum-product beliefs (eq. 5) and, if asked, outside beliefs (eq. 6) of every part.

        With deferred checks (:attr:`defer_checks`) the passes read nothing back from the device
        until they end; if some message then proves inaccurate, they are run again exactly.
        """

        def run() -> tuple[list[Tensor], list[Tensor] | None]:
            beliefs, messages = self._upward(phi, LogSemiring)
            return beliefs, self._downward(phi, messages) if downward else None

        defer = self.defer_checks if self.defer_checks is not None else phi.device.type != "cpu"
        if not defer:
            return run()
        with DeferredChecks() as checks:
            result = run()
        if not checks.inaccurate():
            return result
        logger.debug("a fused message was not accurate: the sum-product passes are run again exactly")
        return run()

    def forward_unaries(self, phi: Tensor) -> CRFOutput:
        """:meth:`forward` given precomputed unaries ``(B, K, T, H', W')``."""
        self._check_phi(phi)
        beliefs, outside = self._log_passes(phi, downward=True)
        log_z = LogSemiring.sum(beliefs[self.skeleton.root], _STATE_DIMS)
        marginals, log_marginals = _normalised(_summed_beliefs(beliefs, outside))
        return CRFOutput(log_z, marginals, log_marginals, phi)

    def log_partition(self, features: Tensor, unary: Tensor | None = None) -> Tensor:
        """``(B,)`` log Z from the upward pass alone (cheaper than :meth:`forward`)."""
        return self.log_partition_unaries(self.unaries(features, unary))

    def log_partition_unaries(self, phi: Tensor) -> Tensor:
        """``(B,)`` log Z given precomputed unaries ``(B, K, T, H', W')``."""
        beliefs, _ = self._log_passes(phi, downward=False)
        return LogSemiring.sum(beliefs[self.skeleton.root], _STATE_DIMS)

    # -- poses -------------------------------------------------------------------------------------

    def score(self, features: Tensor, poses: Tensor, unary: Tensor | None = None) -> Tensor:
        """Unnormalised log-potential of ``poses`` ``(B, K, 3)``: ``(B,)``, ``-inf`` if unsupported."""
        return self.score_unaries(self.unaries(features, unary), poses)

    def score_unaries(self, phi: Tensor, poses: Tensor) -> Tensor:
        """:meth:`score` given precomputed unaries ``(B, K, T, H', W')``."""
        batch = phi.shape[0]
        self._check_poses(poses, batch, tuple(phi.shape[-2:]))
        b = torch.arange(batch, device=phi.device)
        total = phi.new_zeros(batch)
        for i, part in enumerate(self.parts):
            t, y, x = poses[:, i].unbind(-1)
            total = total + phi[b, i, t, y, x]
            parent = self.skeleton.parents[i]
            if parent != -1:
                total = total + part.pairwise(poses[:, i], poses[:, parent]).to(phi.dtype)
        return total

    def log_prob(self, features: Tensor, poses: Tensor, unary: Tensor | None = None) -> Tensor:
        """``log P(poses | I)`` = score - log Z, ``(B,)``."""
        phi = self.unaries(features, unary)
        log_z = self.log_partition_unaries(phi)
        # Where nothing is supported (log Z = -inf) every pose has probability 0, not nan.
        return torch.where(
            torch.isfinite(log_z), self.score_unaries(phi, poses) - log_z, torch.full_like(log_z, -math.inf)
        )

    @torch.no_grad()  # not inference_mode: the poses may index tensors that autograd tracks
    def map(self, features: Tensor, unary: Tensor | None = None) -> Tensor:
        """The most likely pose by max-product: long ``(B, K, 3)``.

        For an image where no pose is supported (log Z = -inf) the pose returned scores ``-inf``.
        """
        return self.map_unaries(self.unaries(features, unary))

    @torch.no_grad()  # not inference_mode: the poses may index tensors that autograd tracks
    def map_unaries(self, phi: Tensor) -> Tensor:
        """:meth:`map` given precomputed unaries ``(B, K, T, H', W')``."""
        self._check_phi(phi)
        beliefs, _ = self._upward(phi, MaxSemiring)
        root = beliefs[self.skeleton.root]
        flat = root.flatten(1).argmax(1)
        return self._descend(beliefs, _unravel(flat, root.shape[1:]), lambda s: s.argmax(1))

    @torch.no_grad()  # not inference_mode: the poses may index tensors that autograd tracks
    def sample(
        self, features: Tensor, n: int, unary: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """``n`` exact samples from P(L | I) by ancestral sampling: long ``(n, B, K, 3)``."""
        return self.sample_unaries(self.unaries(features, unary), n, generator)

    @torch.no_grad()  # not inference_mode: the poses may index tensors that autograd tracks
    def sample_unaries(self, phi: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """:meth:`sample` given precomputed unaries ``(B, K, T, H', W')``."""
        self._check_phi(phi)
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"the number of samples must be a positive int, got {n!r}")
        beliefs, _ = self._log_passes(phi, downward=False)
        root = beliefs[self.skeleton.root]
        batch = root.shape[0]
        impossible = ~torch.isfinite(root.flatten(1).amax(1))
        if bool(impossible.any()):
            raise ValueError(
                f"cannot sample images {impossible.nonzero().flatten().tolist()}: no pose is supported "
                "(log Z = -inf); check the mean offsets, bins and any -inf unary"
            )
        flat = _draw(root.flatten(1), n, generator).t().reshape(-1)  # (n*B,), sample-major

        def draw(scores: Tensor) -> Tensor:
            return _draw(scores, 1, generator).squeeze(1)

        states = self._descend(
            beliefs, _unravel(flat, root.shape[1:]), draw, batch=torch.arange(batch, device=root.device).repeat(n)
        )
        return states.reshape(n, batch, self.num_parts, 3)

    def _descend(self, beliefs: list[Tensor], root_states: Tensor, choose, batch: Tensor | None = None) -> Tensor:
        """Choose each part's state given its parent's, root first (MAP backtracking or sampling)."""
        if batch is None:
            batch = torch.arange(root_states.shape[0], device=root_states.device)
        states: list[Tensor] = [root_states] * self.num_parts
        for i in self.skeleton.order[1:]:
            scores, origin = self.parts[i].conditional(beliefs[i], batch, states[self.skeleton.parents[i]])
            local = _unravel(choose(scores.flatten(1)), scores.shape[1:])
            states[i] = local + torch.cat([torch.zeros_like(origin[:, :1]), origin], 1)
        return torch.stack(states, 1)


class _PlacedMaps:
    """Per-part maps ``(B, T, H', W')`` stacked along dim 1: copied into one buffer as they come
    when ``enabled`` (no gradients), else kept and stacked at the end."""

    def __init__(self, parts: int, enabled: bool) -> None:
        self.maps: list[Tensor | None] = [None] * parts
        self.enabled = enabled
        self.buffer: Tensor | None = None

    def put(self, i: int, response: Tensor) -> None:
        if not self.enabled:
            self.maps[i] = response
            return
        if self.buffer is None:
            self.buffer = response.new_empty(response.shape[0], len(self.maps), *response.shape[1:])
        self.buffer[:, i] = response

    def stacked(self) -> Tensor:
        return self.buffer if self.buffer is not None else torch.stack(self.maps, 1)  # type: ignore[arg-type]


def _summed_beliefs(beliefs: list[Tensor], outside: list[Tensor]) -> Tensor:
    """Every part's inside plus outside log-beliefs, ``(B, K, T, H', W')``."""
    if _needs_grad(*beliefs, *outside):
        return torch.stack([b + o for b, o in zip(beliefs, outside, strict=True)], 1)
    full = beliefs[0].new_empty(beliefs[0].shape[0], len(beliefs), *beliefs[0].shape[1:])
    for k, (b, o) in enumerate(zip(beliefs, outside, strict=True)):
        torch.add(b, o, out=full[:, k])  # into place: no stacked copy
    return full


def _normalised(full: Tensor) -> tuple[Tensor, Tensor]:
    """Each part's log-beliefs ``(B, K, T, H', W')`` normalised: ``(marginals, log_marginals)``.

    One exponential serves both; probabilities below the float's normal range are 0
    (subnormals would slow every later use). An image without any supported pose (log Z =
    -inf) gets all-zero marginals, not NaN. Without gradients ``full`` becomes the log-marginals
    in place.
    """
    shift = _finite_shift(full, (2, 3, 4))
    grad = _needs_grad(full)
    weights = exp_normal(full - shift) if grad else _exp_normal_(full - shift)
    total = weights.sum((2, 3, 4), keepdim=True)
    norm = safe_log(total) + shift
    norm = torch.where(torch.isfinite(norm), norm, torch.zeros_like(norm))
    divisor = torch.where(total > 0, total, torch.ones_like(total))
    if grad:
        return weights / divisor, full - norm
    return weights.div_(divisor), full.sub_(norm)


def _per_part(value, k: int, what: str) -> list:
    """An int, a pair, or one of those per part -> a list of ``k`` entries."""
    if isinstance(value, int) or (len(value) == 2 and all(isinstance(v, int) for v in value)):
        return [value] * k
    if len(value) != k:
        raise ValueError(f"{what} must be an int, a pair (y, x) or one per part ({k}); got {len(value)} entries")
    return list(value)


def _draw(scores: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
    """``n`` states per row of log-weights ``(N, S)``, drawn by inverting the cumulative sum: long ``(N, n)``.

    (``torch.multinomial`` draws one exponential per state and row, far slower for wide rows.)
    States of zero weight are never drawn: the first state whose cumulative weight exceeds ``u``
    has positive weight.
    """
    weights = torch.exp(scores - scores.amax(1, keepdim=True)).to(torch.float64)
    cdf = weights.cumsum(1)
    u = torch.rand(scores.shape[0], n, generator=generator, dtype=torch.float64, device=scores.device)
    index = torch.searchsorted(cdf, u * cdf[:, -1:], right=True)
    return index.clamp_max(scores.shape[1] - 1)


def _phases(x: Tensor, step: int) -> Tensor:
    """``(..., s*P, s*Q) -> (..., s, s, P, Q)``: ``out[..., i, j, p, q] = x[..., s*p + i, s*q + j]``."""
    *lead, height, width = x.shape
    split = x.reshape(*lead, height // step, step, width // step, step)
    n = len(lead)
    return split.permute(*range(n), n + 1, n + 3, n, n + 2)


def _unravel(flat: Tensor, shape: Sequence[int]) -> Tensor:
    """Flat indices ``(N,)`` into a ``(T, H, W)`` grid -> long ``(N, 3)``."""
    _, height, width = shape
    return torch.stack([flat // (height * width), (flat // width) % height, flat % width], -1)


def fast_length(n: int) -> int:
    """Smallest even length >= n whose only prime factors are 2, 3 and 5 (quick for the FFT; real
    FFTs of odd length, 125 say, ran 1.5-2x slower here than of the next even one, 128)."""
    n += n % 2
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 2
