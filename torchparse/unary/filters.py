"""The unary term as a layer: a bank of oriented part filters correlated with a feature map.

:class:`OrientedFilterBank` holds one filter ``beta_i`` ``(C_i, h_i, w_i)`` per part and maps
features ``(B, C, H, W)`` to the unary potentials ``(B, K, T, H', W')`` of the paper's eq. 3:
each filter rotated to every orientation (:class:`~torchparse.unary.rotation.FilterRotator`) and
correlated with the features at every state of the grid. :func:`oriented_filter_responses` is
the same without a module, for filters that come from elsewhere (another network, say).

Two methods compute the same numbers (to rounding): ``"direct"`` (``conv2d`` with each rotation
cropped to the box its pixels fill; parts sharing a box size and their channels in one call) and
``"fft"`` (a polyphase FFT on the state grid); ``"auto"`` decides per filter by its support box
(the box that holds every rotation's pixels): the FFT where the box's area reaches a threshold
that grows with the stride (``stride ** 1.5``) and is lower when the features have the previous
call's size, so that the filter spectra are kept (:meth:`OrientedFilterBank.uses_fft`); the
feature map's size plays no other part. The choice is the same whether or not gradients are
recorded, so the unaries are too, bit for bit; with gradients recorded, ``"auto"`` differentiates
the filters it correlates directly through the FFT all the same (the weight gradient of a
strided ``conv2d`` is several times slower), by :func:`~torchparse.gradmode.values_with_gradient_of`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..caching import Cache
from ..gradmode import records_graph, values_with_gradient_of
from .rotation import FilterRotator

__all__ = ["OrientedFilterBank", "fast_length", "oriented_filter_responses", "stacked"]

# Under method="auto", filters whose support boxes (see FilterRotator.support_boxes) hold at least
# _FFT_MIN_BOX * stride ** 1.5 pixels are correlated through the (polyphase) FFT. At T = 12 with
# the filter spectra computed afresh (a new image size), conv2d of the boxes was as fast as the
# FFT near boxes of 450 pixels at stride 1 (16 channels, a 200 x 170 map), 2000 at stride 2 and
# 2500 at stride 4 (1 channel, 800 x 600), faster below. When the features have the size of the
# previous call (a batch of one size, the region passes of a parse) the spectra are kept and
# only their products remain: the FFT then paid from about a third of those boxes (the paper's
# human at T = 24, stride 2: 15.8 ms against 22.6 with every 29 x 29 box correlated directly).
_FFT_MIN_BOX = 450
_FFT_MIN_BOX_KEPT = 150
_METHODS = ("auto", "direct", "fft")


class OrientedFilterBank(nn.Module):
    """``K`` part filters, each rotated to ``T`` orientations: features -> unaries.

    ``phi_i(t, y, x) = <rotate(beta_i, theta_t), features at the patch anchored at (stride*y,
    stride*x)>``, the features read as zero outside the map.

    Args:
        sizes: ``(h_i, w_i)`` of each filter, in feature pixels.
        in_channels: ``C`` of the feature maps.
        num_orientations: ``T``.
        stride: state-grid step; the grid is ``H' = ceil(H / stride)`` by ``W' = ceil(W / stride)``.
        part_channels: optionally, for each filter the feature channels it reads (filter ``i``
            then has ``len(part_channels[i])`` channels); by default every filter reads all ``C``.
        method: ``"direct"``, ``"fft"`` or ``"auto"`` (see the module docstring).
        channel_span: where the features' channels are orientation bins over this angle (``pi``
            for unsigned gradients, ``2 pi`` for signed ones, e.g. :class:`OrientedGradients`),
            turning a filter by ``theta_t`` also rolls its channels by ``theta_t`` over the bin
            width (linearly between two rolls where that is not a whole number of bins), so that
            a template learned for one orientation is the same template turned; ``None``: the
            channels are not orientations.

    Attributes:
        filters: ``K`` parameters ``(C_i, h_i, w_i)``, initialised to zero.
        rotators: one :class:`~torchparse.unary.rotation.FilterRotator` per filter.
        cache: the :class:`~torchparse.caching.Cache` of the rotated banks, their crops and
            their spectra (kept while the filters are unchanged) and of the support boxes.

    Convention:
        Angles, anchors and canvases as in :class:`~torchparse.unary.rotation.FilterRotator`
        (``theta_t = 2 pi t / T``, 0 = pointing down the image, counter-clockwise as displayed;
        filter row 0 at the anchor). State ``(t, y, x)`` puts the anchor on pixel
        ``(stride*y, stride*x)``.

    Examples:
        >>> bank = OrientedFilterBank([(5, 3), (4, 2)], in_channels=2, num_orientations=6, stride=2)
        >>> bank(torch.randn(1, 2, 16, 12)).shape
        torch.Size([1, 2, 6, 8, 6])
    """

    def __init__(
        self,
        sizes: Sequence[tuple[int, int]],
        in_channels: int,
        num_orientations: int,
        stride: int = 1,
        part_channels: Sequence[Sequence[int]] | None = None,
        method: str = "auto",
        channel_span: float | None = None,
    ) -> None:
        super().__init__()
        if channel_span is not None and not channel_span > 0:
            raise ValueError(f"channel_span must be a positive angle (pi or 2 pi, say), got {channel_span}")
        if method not in _METHODS:
            raise ValueError(f"method must be 'auto', 'direct' or 'fft', got {method!r}")
        if num_orientations < 1:
            raise ValueError(f"num_orientations must be at least 1, got {num_orientations}")
        if int(in_channels) < 1 or int(stride) < 1:
            raise ValueError(f"in_channels and stride must be positive, got {in_channels} and {stride}")
        if len(sizes) == 0:
            raise ValueError("an OrientedFilterBank needs at least one filter size")
        self.in_channels = int(in_channels)
        self.num_orientations = int(num_orientations)
        self.stride = int(stride)
        self.method = method
        self.channel_span = channel_span
        self.part_channels = _check_channels(part_channels, len(sizes), self.in_channels)
        self.rotators = nn.ModuleList(FilterRotator(tuple(size), num_orientations) for size in sizes)
        self.filters = nn.ParameterList(
            nn.Parameter(torch.zeros(len(ch), *rot.size))
            for ch, rot in zip(self.part_channels, self.rotators, strict=True)
        )
        for i, ch in enumerate(self.part_channels):
            self.register_buffer(f"_channels_{i}", torch.tensor(ch, dtype=torch.long), persistent=False)
        self.cache = Cache()
        self._last_size: tuple[int, ...] | None = None  # the features' (H, W) at the previous call

    def __len__(self) -> int:
        return len(self.filters)

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """State grid ``(H', W')`` for a feature map of ``(H, W)`` pixels.

        Examples:
            >>> OrientedFilterBank([(3, 1)], in_channels=1, num_orientations=4, stride=3).grid_size(10, 9)
            (4, 3)
        """
        return -(-height // self.stride), -(-width // self.stride)

    def reach(self, i: int) -> int:
        """How far (in pixels) filter ``i``'s rotated canvas extends from its anchor in any direction.

        Examples:
            >>> OrientedFilterBank([(3, 1), (6, 3)], in_channels=1, num_orientations=4).reach(0)  # 3 x 1: 2 pixels
            2
        """
        (hc, wc), (ay, ax) = self.rotators[i].canvas_size, self.rotators[i].anchor
        return max(ay, hc - 1 - ay, ax, wc - 1 - ax)

    def bank(self, i: int) -> Tensor:
        """Filter ``i`` rotated to every orientation, ``(T, C_i, Hc, Wc)`` (anchor at ``rotators[i].anchor``).

        Where no graph is recorded it is kept until the filter changes (rotating ten filters
        cost a quarter of the direct unaries of small parts).

        Examples:
            >>> bank = OrientedFilterBank([(3, 1)], in_channels=2, num_orientations=4)
            >>> bank.bank(0).shape, bank.rotators[0].anchor
            (torch.Size([4, 2, 5, 5]), (2, 2))
        """
        filt = self.filters[i]
        return self.cache.get(("bank", i), lambda: self._turned(i, filt), (filt,), key=self.channel_span)

    def _turned(self, i: int, filt: Tensor) -> Tensor:
        """``filt``, filter ``i``'s weights, rotated to every orientation: ``(T, C_i, Hc, Wc)``."""
        bank = self.rotators[i](filt)
        if self.channel_span is None:
            return bank
        # the filter's channels are orientation bins over channel_span: turning the filter by
        # theta_t turns every orientation it holds, so its channels roll by theta_t / bin width
        channels = bank.shape[1]
        steps = [2 * math.pi * t / self.num_orientations / (self.channel_span / channels) for t in range(len(bank))]
        turned = []
        for t, step in enumerate(steps):
            low = math.floor(step + 1e-9)
            frac = step - low if step - low > 1e-9 else 0.0
            rolled = torch.roll(bank[t], low, 0)
            turned.append(rolled if frac == 0.0 else (1 - frac) * rolled + frac * torch.roll(bank[t], low + 1, 0))
        return torch.stack(turned)

    def uses_fft(self, i: int, repeated: bool = False) -> bool:
        """Whether filter ``i``'s unaries are computed by FFT (``repeated``: the features have the
        size of the previous call, so that filter spectra computed now are kept for the next).
        The answer does not depend on whether gradients are recorded.

        Examples:
            >>> bank = OrientedFilterBank([(3, 1), (16, 8)], in_channels=1, num_orientations=4)  # method "auto"
            >>> bank.uses_fft(0), bank.uses_fft(0, repeated=True)  # a small filter: conv2d
            (False, False)
            >>> bank.uses_fft(1), bank.uses_fft(1, repeated=True)  # a larger one: the FFT once its spectra are kept
            (False, True)
        """
        if self.method != "auto":
            return self.method == "fft"
        h, w = self._support_boxes(i)[1]
        return h * w >= (_FFT_MIN_BOX_KEPT if repeated else _FFT_MIN_BOX) * self.stride**1.5

    def forward(self, features: Tensor, check_values: bool = True) -> Tensor:
        """Unaries ``(B, K, T, H', W')`` of features ``(B, C, H, W)``.

        ``check_values=False`` leaves out the scan for NaN and infinite values (shapes, dtypes and
        devices are still checked): it reads a value back from the device, which callers whose
        inputs are computed, not given, need not pay on a GPU.

        Examples:
            >>> bank = OrientedFilterBank([(1, 1)], in_channels=1, num_orientations=2)
            >>> _ = nn.init.constant_(bank.filters[0], 2.0)
            >>> x = torch.arange(6.0).view(1, 1, 2, 3)
            >>> phi = bank(x)  # a 1 x 1 filter reads the pixel under its anchor, at every orientation
            >>> phi.shape, torch.allclose(phi, 2 * x.unsqueeze(2).expand(1, 1, 2, 2, 3))
            (torch.Size([1, 1, 2, 2, 3]), True)
        """
        self._check_features(features, check_values)
        backward = records_graph(features, *self.filters)
        return stacked(len(self), self._responses(features, backward), differentiable=backward)

    def _responses(self, features: Tensor, backward: bool) -> Iterator[tuple[int, Tensor]]:
        """Each filter's response ``(B, T, H', W')`` with its index, as it is computed."""
        size = tuple(features.shape[2:])
        repeated, self._last_size = size == self._last_size, size
        fft = [i for i in range(len(self)) if self.uses_fft(i, repeated)]
        spectra: dict[tuple, tuple[Tensor, tuple[int, int]]] = {}  # shared by filters of one reach and channels
        for i in fft:
            key = (self.reach(i), self.part_channels[i])
            if key not in spectra:
                spectra[key] = _feature_spectrum(self.own_channels(i, features), self.reach(i), self.stride)
            own, size = spectra[key]
            yield i, _fft_response(own, self._filter_spectrum(i, size), self.grid_size(*features.shape[2:]))
        direct: dict[tuple, list[int]] = {}  # filters correlated together, by support box and channels
        for i in range(len(self)):
            if i not in fft:
                box = self._support_boxes(i)[1]
                direct.setdefault((box, self.part_channels[i]), []).append(i)
        for members in direct.values():
            yield from zip(members, self._direct(members, features, backward and self.method == "auto"), strict=True)

    def _check_features(self, features: Tensor, check_values: bool) -> None:
        if not isinstance(features, Tensor) or features.dim() != 4:
            shape = tuple(features.shape) if isinstance(features, Tensor) else type(features).__name__
            raise ValueError(f"features must be a (B, C, H, W) tensor, got {shape}")
        if features.shape[1] != self.in_channels:
            raise ValueError(f"features have {features.shape[1]} channels, the model expects {self.in_channels}")
        if features.shape[0] == 0 or features.shape[2] == 0 or features.shape[3] == 0:
            raise ValueError(f"features must be non-empty, got shape {tuple(features.shape)}")
        like = self.filters[0]
        if features.dtype != like.dtype:
            raise ValueError(f"features are {features.dtype} but the model is {like.dtype}: convert one of them")
        if features.device != like.device:
            raise ValueError(f"features are on {features.device} but the model is on {like.device}")
        if check_values and not bool(torch.isfinite(features).all()):
            raise ValueError("features contain NaN or infinite values")

    def own_channels(self, i: int, x: Tensor) -> Tensor:
        """The channels of features ``x`` ``(B, C, H, W)`` that filter ``i`` reads: ``(B, C_i, H, W)``.

        Examples:
            >>> bank = OrientedFilterBank([(1, 1), (1, 1)], 3, num_orientations=4, part_channels=[[0, 2], [1]])
            >>> x = torch.arange(3.0).view(1, 3, 1, 1).expand(1, 3, 4, 4)
            >>> bank.own_channels(0, x)[0, :, 0, 0].tolist(), bank.own_channels(1, x).shape, bank.filters[0].shape
            ([0.0, 2.0], torch.Size([1, 1, 4, 4]), torch.Size([2, 1, 1]))
        """
        if self.part_channels[i] == tuple(range(self.in_channels)):
            return x
        return x.index_select(1, getattr(self, f"_channels_{i}"))

    def _direct(self, members: list[int], features: Tensor, fft_gradient: bool) -> list[Tensor]:
        """Responses of filters sharing a support box and their channels by one conv2d: each
        orientation of each rotated bank cropped to the box that holds its pixels (the canvas,
        which holds every rotation about the anchor, is 2.7-5x larger for the human's limbs),
        the responses read at each crop's offset from the anchor. Filters reading different
        channels as one grouped conv2d gained nothing, so they are not merged. With
        ``fft_gradient`` (a graph recorded, method ``"auto"``) the gradient is that of the FFT's
        responses."""
        grid = self.grid_size(*features.shape[2:])

        def values(features: Tensor, *_filters: Tensor) -> Tensor:
            kernels, offsets = self._boxed_kernels(members)
            return _boxed_response(self.own_channels(members[0], features), kernels, offsets, self.stride, grid)

        def graph(features: Tensor, *filters: Tensor) -> Tensor:
            spectra: dict[int, tuple[Tensor, tuple[int, int]]] = {}  # the members read the same channels
            out = []
            for i, filt in zip(members, filters, strict=True):
                reach = self.reach(i)
                if reach not in spectra:
                    spectra[reach] = _feature_spectrum(self.own_channels(i, features), reach, self.stride)
                own, size = spectra[reach]
                kernel = _filter_spectrum(self._turned(i, filt), self.rotators[i].anchor, self.stride, size)
                out.append(_fft_response(own, kernel, grid))
            return torch.cat(out, 1)

        if not fft_gradient:
            return list(values(features).split(self.num_orientations, 1))
        responses = values_with_gradient_of(values, graph, features, *(self.filters[i] for i in members))
        return list(responses.split(self.num_orientations, 1))

    def _support_boxes(self, i: int) -> tuple[list[tuple[int, int]], tuple[int, int]]:
        return self.cache.get(("boxes", i), lambda: self.rotators[i].support_boxes(self.stride))  # geometry alone

    def _boxed_kernels(self, members: list[int]) -> tuple[Tensor, list[tuple[int, int]]]:
        """The members' banks cropped to their support boxes, ``(len(members) * T, C, h, w)``, and
        each crop's offset ``(dy, dx)`` from its anchor; kept while the filters are unchanged."""

        def crop() -> Tensor:
            crops = []
            for i in members:
                corners, (h, w) = self._support_boxes(i)
                bank = F.pad(self.bank(i), (w, w, h, h))  # a box may reach past the canvas
                crops += [bank[t, :, y + h : y + 2 * h, x + w : x + 2 * w] for t, (y, x) in enumerate(corners)]
            return torch.stack(crops)

        offsets = []
        for i in members:
            ay, ax = self.rotators[i].anchor
            offsets += [(y - ay, x - ax) for y, x in self._support_boxes(i)[0]]
        filters = [self.filters[i] for i in members]
        return self.cache.get(("boxed", tuple(members)), crop, filters, key=self.channel_span), offsets

    def _filter_spectrum(self, i: int, size: tuple[int, int]) -> Tensor:
        """Conjugate polyphase spectra of filter ``i``'s rotated bank on the circular grid ``size``,
        ``(T, C, s, s, P, Q//2 + 1)``; where no graph is recorded kept for the next call at the
        same size (the region passes of a parse, images of one size) until the filter changes."""
        rot = self.rotators[i]
        return self.cache.get(
            ("spectrum", i),
            lambda: _filter_spectrum(self.bank(i), rot.anchor, self.stride, size),
            (self.filters[i],),
            key=(size, self.channel_span),
        )


def oriented_filter_responses(
    features: Tensor,
    filters: Sequence[Tensor],
    num_orientations: int,
    stride: int = 1,
    part_channels: Sequence[Sequence[int]] | None = None,
    method: str = "auto",
) -> Tensor:
    """The unaries of :class:`OrientedFilterBank` for given filters, without a module.

    Args:
        features: ``(B, C, H, W)``.
        filters: ``K`` tensors ``(C_i, h_i, w_i)`` (differentiable).
        num_orientations: as for :class:`OrientedFilterBank`.
        stride: as for :class:`OrientedFilterBank`.
        part_channels: as for :class:`OrientedFilterBank`.
        method: as for :class:`OrientedFilterBank`.

    Returns:
        ``(B, K, T, H', W')``.

    Examples:
        >>> filters = [torch.ones(1, 3, 1)]
        >>> oriented_filter_responses(torch.ones(1, 1, 4, 4), filters, num_orientations=4).shape
        torch.Size([1, 1, 4, 4, 4])
    """
    if isinstance(filters, Tensor) or len(filters) == 0:
        raise ValueError("filters must be a non-empty sequence of (C_i, h_i, w_i) tensors")
    for i, f in enumerate(filters):
        if not isinstance(f, Tensor) or f.dim() != 3:
            shape = tuple(f.shape) if isinstance(f, Tensor) else type(f).__name__
            raise ValueError(f"filter {i} must be a (C_i, h_i, w_i) tensor, got {shape}")
    if not isinstance(features, Tensor) or features.dim() != 4:
        raise ValueError("features must be a (B, C, H, W) tensor")
    sizes = [tuple(f.shape[1:]) for f in filters]
    bank = OrientedFilterBank(sizes, features.shape[1], num_orientations, stride, part_channels, method)
    bank = bank.to(features.device, features.dtype)
    for i, (mine, given) in enumerate(zip(bank.filters, filters, strict=True)):
        if mine.shape != given.shape:
            raise ValueError(f"filter {i} has {given.shape[0]} channels, its part reads {mine.shape[0]}")
    # the given tensors stand in for the module's parameters (gradients flow to them)
    return torch.func.functional_call(bank, {f"filters.{i}": f for i, f in enumerate(filters)}, (features,))


def _check_channels(part_channels: Sequence[Sequence[int]] | None, k: int, in_channels: int) -> list[tuple[int, ...]]:
    if part_channels is None:
        return [tuple(range(in_channels))] * k
    if len(part_channels) != k:
        raise ValueError(f"part_channels needs one channel list per part ({k}), got {len(part_channels)}")
    out = []
    for i, ch in enumerate(part_channels):
        ch = tuple(int(c) for c in ch)
        if not ch or any(not 0 <= c < in_channels for c in ch):
            raise ValueError(f"part {i} reads channels {ch}: they must be a non-empty subset of 0..{in_channels - 1}")
        out.append(ch)
    return out


def _boxed_response(
    features: Tensor, kernels: Tensor, offsets: Sequence[tuple[int, int]], stride: int, grid: tuple[int, int]
) -> Tensor:
    """Strided correlation of features ``(B, C, H, W)`` with kernels ``(N, C, h, w)`` whose top-left
    pixel lies at ``offsets[n]`` ``(dy, dx)`` from the anchor (multiples of the stride), on the
    state grid ``(H', W')``: ``(B, N, H', W')``. One conv2d over the features padded for every
    offset; each kernel's responses are then read at its own offset."""
    (height, width), (rows, cols), (h, w) = features.shape[2:], grid, kernels.shape[2:]
    dys, dxs = [dy for dy, _ in offsets], [dx for _, dx in offsets]
    top, left = max(0, -min(dys)), max(0, -min(dxs))
    first_rows = [(dy + top) // stride for dy in dys]  # the output cell of state 0, per kernel
    first_cols = [(dx + left) // stride for dx in dxs]
    bottom = max(0, (max(first_rows) + rows - 1) * stride + h - height - top)
    right = max(0, (max(first_cols) + cols - 1) * stride + w - width - left)
    out = F.conv2d(F.pad(features, (left, right, top, bottom)), kernels, stride=stride)
    if len(set(first_rows)) == 1 and len(set(first_cols)) == 1:
        return out[:, :, first_rows[0] : first_rows[0] + rows, first_cols[0] : first_cols[0] + cols]
    return torch.stack(
        [out[:, n, y : y + rows, x : x + cols] for n, (y, x) in enumerate(zip(first_rows, first_cols, strict=True))],
        1,
    )


def _fft_size(image_size: Sequence[int], reach: int, stride: int) -> tuple[int, int]:
    """The circular grid ``(P, Q)`` of the strided correlation of filters reaching ``reach`` pixels:
    at least the state grid plus ``reach // stride + 1`` cells (so no wrapped value reaches a
    state) and ``2 * reach + 1`` pixels (so a filter canvas does not overlap itself)."""
    grid = (-(-image_size[0] // stride), -(-image_size[1] // stride))
    least = -(-(2 * reach + 1) // stride)
    return tuple(fast_length(max(n + reach // stride + 1, least)) for n in grid)  # type: ignore[return-value]


def _feature_spectrum(features: Tensor, reach: int, stride: int) -> tuple[Tensor, tuple[int, int]]:
    """Real spectra of the features' ``s x s`` polyphase components, zero-padded to the circular
    grid: ``(B, C, s, s, P, Q//2 + 1)`` and ``(P, Q)``."""
    height, width = features.shape[2:]
    size = _fft_size((height, width), reach, stride)
    padded = F.pad(features, (0, stride * size[1] - width, 0, stride * size[0] - height))
    return torch.fft.rfft2(_phases(padded, stride)), size


def _filter_spectrum(bank: Tensor, anchor: tuple[int, int], stride: int, size: tuple[int, int]) -> Tensor:
    """Conjugate spectra of a rotated bank ``(T, C, Hc, Wc)``, polyphase as the features, each
    canvas shifted circularly so that its anchor sits at the origin: ``(T, C, s, s, P, Q//2 + 1)``.

    The canvas is small beside the grid: it is split into phases at its own size, laid on the
    grid's columns and transformed along ``x`` row by row, and only then laid on the grid's rows
    for the transform along ``y`` (conjugated before it: the unnormalised inverse transform then
    gives the conjugate spectrum). Cells that wrap onto the same grid cell hold disjoint phases
    of it, so they are summed."""
    (hc, wc), (ay, ax), s = bank.shape[-2:], anchor, stride
    before_y, before_x = -(-ay // s), -(-ax // s)  # whole cells in front of the anchor's
    top, left = before_y * s - ay, before_x * s - ax  # padding that starts the phases on a cell
    rows, cols = -(-(hc + top) // s) * s, -(-(wc + left) // s) * s
    phases = _phases(F.pad(bank, (left, cols - wc - left, top, rows - hc - top)), s)  # (T, C, s, s, h, w)
    height, width = phases.shape[-2:]
    on_columns = phases.new_zeros(*phases.shape[:-1], size[1])
    on_columns.index_add_(-1, (torch.arange(width, device=bank.device) - before_x) % size[1], phases)
    along_x = torch.fft.rfft(on_columns, dim=-1).conj()
    on_rows = along_x.new_zeros(*along_x.shape[:-2], size[0], along_x.shape[-1])
    on_rows = on_rows.index_add(-2, (torch.arange(height, device=bank.device) - before_y) % size[0], along_x)
    return torch.fft.ifft(on_rows, dim=-2, norm="forward")


def _fft_response(own: Tensor, kernel: Tensor, grid: tuple[int, int]) -> Tensor:
    """Strided correlation by real FFTs on the state grid (polyphase): with both the features and
    the anchored filter split into their ``s x s`` phases, the response on the grid is the sum
    over phases of circular correlations ``s^2`` times smaller than at full resolution, read at
    ``[:H', :W']`` (the circular grid leaves no wrapped value there).

    ``own``: the spectrum of the filter's feature channels ``(B, C, s, s, P, Q//2 + 1)``;
    ``kernel``: the filter's, ``(T, C, s, s, P, Q//2 + 1)``. Returns ``(B, T, H', W')``."""
    height, width = grid
    width_full = 2 * (own.shape[-1] - 1)
    own, kernel = own.flatten(1, 3)[:, None], kernel.flatten(1, 3)[None]
    # summed over channels and phases in place (a broadcast product then a sum is 7x slower)
    product = own[:, :, 0] * kernel[:, :, 0]  # (B, T, P, Q//2 + 1)
    for c in range(1, own.shape[2]):
        product.addcmul_(own[:, :, c], kernel[:, :, c])
    # rows past the grid are not needed: inverse along y, keep the grid's rows, then along x
    return torch.fft.irfft(torch.fft.ifft(product, dim=-2)[:, :, :height], n=width_full, dim=-1)[..., :width]


def _phases(x: Tensor, step: int) -> Tensor:
    """``(..., s*P, s*Q) -> (..., s, s, P, Q)``: ``out[..., i, j, p, q] = x[..., s*p + i, s*q + j]``."""
    *lead, height, width = x.shape
    split = x.reshape(*lead, height // step, step, width // step, step)
    n = len(lead)
    return split.permute(*range(n), n + 1, n + 3, n, n + 2)


def fast_length(n: int) -> int:
    """Smallest even length >= n whose only prime factors are 2, 3 and 5 (quick for the FFT; real
    FFTs of odd length, 125 say, ran 1.5-2x slower here than of the next even one, 128).

    Examples:
        >>> fast_length(125), fast_length(11), fast_length(60)
        (128, 12, 60)
    """
    n = max(2, n + n % 2)
    while True:
        m = n
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return n
        n += 2


def stacked(count: int, maps: Iterable[tuple[int, Tensor]], differentiable: bool) -> Tensor:
    """Per-part maps ``(B, T, H', W')``, given as ``(part, map)`` in any order, stacked along dim 1:
    ``(B, count, T, H', W')``. With ``differentiable`` (a gradient will be taken through any of
    them) plainly ``torch.stack``; otherwise each map is copied into one buffer as it comes, while
    it is still in the cache (a stack at the end reads them all back from memory).

    Examples:
        >>> maps = iter([(1, torch.ones(1, 3, 2, 2)), (0, torch.zeros(1, 3, 2, 2))])
        >>> stacked(2, maps, differentiable=False)[0, :, 0, 0, 0].tolist()
        [0.0, 1.0]
    """
    if differentiable:
        collected: list[Tensor | None] = [None] * count
        for part, one in maps:
            collected[part] = one
        return torch.stack(collected, 1)  # type: ignore[arg-type]
    buffer: Tensor | None = None
    for part, one in maps:
        if buffer is None:
            buffer = one.new_empty(one.shape[0], count, *one.shape[1:])
        buffer[:, part] = one
    return buffer  # type: ignore[return-value]
