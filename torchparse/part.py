"""One part of a pictorial structure: its oriented filter bank (unary) and its binned offset
kernel relative to its parent (pairwise)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import angle_to_rotation_matrix
from torch import Tensor, nn

from .rotation import FilterRotator, orientation_angles
from .semiring import Semiring, Stage

__all__ = ["Part"]


def _pair(value: int | Sequence[int], what: str) -> tuple[int, int]:
    pair = (int(value), int(value)) if isinstance(value, int) else tuple(int(v) for v in value)
    if len(pair) != 2:
        raise ValueError(f"{what} must be an int or a pair (y, x), got {value!r}")
    return pair  # type: ignore[return-value]


class Part(nn.Module):
    """A part: filter ``beta`` ``(C, h, w)``, and, below the root, offset weights ``alpha``.

    Unary (the paper's eq. 3): ``phi(t, y, x) = <rotate(beta, theta_t), features at the patch
    anchored at (stride*y, stride*x)>``, features read as zero outside the image.

    Pairwise (eq. 2), with ``l = (t, y, x)`` for this part and ``(t', y', x')`` for its parent:
    ``psi = alpha_theta[bin_theta((t - t') mod T)] + alpha_y[bin_y(dy)] + alpha_x[bin_x(dx)]``,
    where ``(dy, dx) = (y - y' - oy[t'], x - x' - ox[t'])`` is the deviation from the expected
    anchor, and ``psi = -inf`` outside the bin grid.

    Convention:
        Angles as in :class:`~torchparse.rotation.FilterRotator` (``theta_t = 2 pi t / T``,
        0 = pointing down the image, counter-clockwise as displayed). ``mu = (dy, dx)`` is the
        expected offset of this part's anchor from its parent's, in feature-map pixels, for a
        parent at ``theta = 0``; for a parent at orientation ``t'`` it is rotated by ``theta_t'``
        (kornia's rotation) and divided by the stride, and each coordinate is rounded to the
        nearest grid cell, halves away from zero (after snapping to 1e-6 of a cell, so that
        values within 5e-7 below a half count as halves), giving ``(oy[t'], ox[t'])``.
        Spatial bins: ``n`` bins (odd) of ``b`` cells; bin ``k`` in ``-(n//2) .. n//2`` holds the
        deviations ``k*b - b//2 .. k*b - b//2 + b - 1``; its weight is ``alpha[k + n//2]``.
        Angular bins: ``T / b_theta`` bins of
        ``b_theta`` orientation steps, bin ``k`` holding relative orientations ``d`` with
        ``((d + b_theta//2) mod T) // b_theta == k``; so bin 0 is centred on ``d = 0``
        when ``b_theta`` is odd.

    Args:
        size: ``(h, w)`` of the part in feature-map pixels.
        in_channels: ``C``, the number of feature channels this part reads.
        num_orientations: ``T``.
        stride: grid step in feature-map pixels.
        num_bins: odd number of spatial bins along ``(y, x)`` (an int for both).
        bin_size: cells per spatial bin along ``(y, x)``.
        angle_bin_size: orientation steps per angular bin; must divide ``T``.
        has_parent: ``False`` for the root, which has no pairwise term.
    """

    def __init__(
        self,
        size: tuple[int, int],
        in_channels: int,
        num_orientations: int,
        stride: int = 1,
        num_bins: int | Sequence[int] = 9,
        bin_size: int | Sequence[int] = 3,
        angle_bin_size: int = 1,
        has_parent: bool = True,
    ) -> None:
        super().__init__()
        bins, cells = _pair(num_bins, "num_bins"), _pair(bin_size, "bin_size")
        if in_channels < 1 or stride < 1:
            raise ValueError(f"in_channels and stride must be positive, got {in_channels} and {stride}")
        if any(n < 1 or n % 2 == 0 for n in bins):
            raise ValueError(f"num_bins must be odd and positive (bins are centred on 0), got {bins}")
        if min(cells) < 1:
            raise ValueError(f"bin_size must be positive, got {cells}")
        if angle_bin_size < 1 or num_orientations % angle_bin_size:
            raise ValueError(f"angle_bin_size ({angle_bin_size}) must divide num_orientations ({num_orientations})")
        self.num_orientations = num_orientations
        self.stride = stride
        self.num_bins, self.bin_size, self.angle_bin_size = bins, cells, angle_bin_size
        self.has_parent = has_parent
        self.rotator = FilterRotator(size, num_orientations)
        self.filter = nn.Parameter(torch.zeros(in_channels, *self.rotator.size))
        if has_parent:
            self.alpha_y = nn.Parameter(torch.zeros(bins[0]))
            self.alpha_x = nn.Parameter(torch.zeros(bins[1]))
            self.alpha_theta = nn.Parameter(torch.zeros(num_orientations // angle_bin_size))
        self.register_buffer("mu", torch.zeros(2))
        self._stage_cache: dict[str, tuple] = {}
        self._bank_cache: dict[str, tuple] = {}

    @property
    def size(self) -> tuple[int, int]:
        """``(h, w)`` of the part's filter in feature-map pixels."""
        return self.rotator.size

    @property
    def in_channels(self) -> int:
        """``C``, the feature channels this part reads."""
        return self.filter.shape[0]

    @property
    def reach(self) -> int:
        """How far (in pixels) the rotated canvas extends from the anchor in any direction."""
        (hc, wc), (ay, ax) = self.rotator.canvas_size, self.rotator.anchor
        return max(ay, hc - 1 - ay, ax, wc - 1 - ax)

    def set_mean_offset(self, mu: Sequence[float] | Tensor) -> None:
        """Set ``mu = (dy, dx)``, the expected anchor offset from the parent (pixels, parent at 0)."""
        mu = torch.as_tensor(mu, dtype=self.mu.dtype, device=self.mu.device).reshape(-1)
        if mu.numel() != 2 or not torch.isfinite(mu).all():
            raise ValueError(f"mu must be two finite numbers (dy, dx), got {mu.tolist()}")
        self.mu.copy_(mu)

    # -- unary -------------------------------------------------------------------------------------

    def filter_bank(self) -> Tensor:
        """The filter rotated to every orientation, ``(T, C, Hc, Wc)`` (anchor at ``rotator.anchor``).

        Under ``torch.no_grad`` or ``torch.inference_mode`` it is kept until the filter changes
        (rotating ten filters cost a quarter of the direct unaries of small parts)."""
        return kept_while_unchanged(self._bank_cache, "bank", (self.filter,), lambda: self.rotator(self.filter))

    def unary(self, features: Tensor, bank: Tensor | None = None, groups: int = 1) -> Tensor:
        """Filter responses by direct correlation: ``(B, C, H, W) -> (B, T, H', W')``.

        ``bank``: filters ``(N, C / groups, Hc, Wc)`` on this part's canvas and anchor to
        correlate instead of its own :meth:`filter_bank` (parts sharing a canvas stack theirs),
        as a conv2d of ``groups`` groups, giving ``(B, N, H', W')``."""
        (hc, wc), (ay, ax) = self.rotator.canvas_size, self.rotator.anchor
        padded = F.pad(features, (ax, wc - 1 - ax, ay, hc - 1 - ay))
        return F.conv2d(padded, self.filter_bank() if bank is None else bank, stride=self.stride, groups=groups)

    # -- pairwise ----------------------------------------------------------------------------------

    def offsets(self) -> Tensor:
        """Expected anchor offset from the parent per parent orientation, long ``(T, 2)`` as (oy, ox)."""
        return rotated_offsets(self.mu, self.num_orientations, self.stride)

    def spatial_kernels(self) -> tuple[tuple[Tensor, int], tuple[Tensor, int]]:
        """Per-cell kernels along y and x with their first deviation: ``((k_y, start_y), (k_x, start_x))``."""
        out = []
        for alpha, n, b in (
            (self.alpha_y, self.num_bins[0], self.bin_size[0]),
            (self.alpha_x, self.num_bins[1], self.bin_size[1]),
        ):
            out.append((alpha.repeat_interleave(b), -(n // 2) * b - b // 2))
        return out[0], out[1]

    def angle_kernel(self) -> Tensor:
        """``w[d]``, the angular potential of relative orientation ``d = (t - t') mod T``, ``(T,)``."""
        t, b = self.num_orientations, self.angle_bin_size
        bins = ((torch.arange(t, device=self.alpha_theta.device) + b // 2) % t) // b
        return self.alpha_theta[bins]

    def message_up(self, semiring: type[Semiring], belief: Tensor) -> Tensor:
        """Message to the parent (eq. 4): ``(B, T, H', W')`` over own states -> over parent states."""
        return semiring.message(belief, self.message_stages("up"))

    def message_down(self, semiring: type[Semiring], outside: Tensor) -> Tensor:
        """Message from the parent (eq. 6): ``(B, T, H', W')`` over parent states -> over own states."""
        return semiring.message(outside, self.message_stages("down"))

    def message_stages(self, direction: str) -> list[Stage]:
        """The stages of the message ``"up"`` to the parent or ``"down"`` from it.

        Under ``torch.no_grad`` or ``torch.inference_mode`` they are kept (with what the semirings
        derive from them) until a parameter or ``mu`` changes, so that repeated passes rebuild
        none of them.
        """
        if direction not in ("up", "down"):
            raise ValueError(f"direction must be 'up' or 'down', got {direction!r}")
        weights = (self.alpha_y, self.alpha_x, self.alpha_theta, self.mu)
        return kept_while_unchanged(self._stage_cache, direction, weights, lambda: self._build_stages(direction))

    def _build_stages(self, direction: str) -> list[Stage]:
        (ky, sy), (kx, sx) = self.spatial_kernels()
        offsets = self.offsets().tolist()
        oy, ox = [o[0] for o in offsets], [o[1] for o in offsets]
        if direction == "up":
            return [
                Stage(1, self.angle_kernel()),
                Stage(2, ky, [sy + o for o in oy]),
                Stage(3, kx, [sx + o for o in ox]),
            ]
        return [
            Stage(3, kx.flip(0), [-(sx + kx.shape[0] - 1) - o for o in ox]),
            Stage(2, ky.flip(0), [-(sy + ky.shape[0] - 1) - o for o in oy]),
            Stage(1, torch.roll(self.angle_kernel().flip(0), 1)),
        ]

    def pairwise(self, states: Tensor, parent_states: Tensor) -> Tensor:
        """``psi`` for long ``(N, 3)`` own and parent states ``(t, y, x)``; ``(N,)``, ``-inf`` off-grid."""
        (ky, sy), (kx, sx) = self.spatial_kernels()
        offset = self.offsets()[parent_states[:, 0]]
        qy = states[:, 1] - parent_states[:, 1] - offset[:, 0] - sy
        qx = states[:, 2] - parent_states[:, 2] - offset[:, 1] - sx
        inside = (qy >= 0) & (qy < ky.shape[0]) & (qx >= 0) & (qx < kx.shape[0])
        d = (states[:, 0] - parent_states[:, 0]) % self.num_orientations
        value = self.angle_kernel()[d] + ky[qy.clamp(0, ky.shape[0] - 1)] + kx[qx.clamp(0, kx.shape[0] - 1)]
        return torch.where(inside, value, torch.full_like(value, float("-inf")))

    def conditional(self, belief: Tensor, batch: Tensor, parent_states: Tensor) -> tuple[Tensor, Tensor]:
        """Scores of own states given parent states, over the box the pairwise term allows.

        Args:
            belief: ``(B, T, H', W')`` upward belief ``a`` of this part (eq. 5).
            batch: long ``(N,)`` image index of each query.
            parent_states: long ``(N, 3)``.

        Returns:
            ``scores`` ``(N, T, Ly, Lx)`` = ``psi + a`` (``-inf`` where unsupported) and the box
            origin, long ``(N, 2)`` as ``(y, x)``: score ``[n, t, i, j]`` is state
            ``(t, origin_y + i, origin_x + j)``.
        """
        _, num_t, height, width = belief.shape
        (ky, sy), (kx, sx) = self.spatial_kernels()
        offset = self.offsets()[parent_states[:, 0]]
        lo_y = parent_states[:, 1] + offset[:, 0] + sy
        lo_x = parent_states[:, 2] + offset[:, 1] + sx
        box_y, box_x = min(ky.shape[0], height), min(kx.shape[0], width)
        # The valid rows form an interval no longer than the box: clamping the box into the grid keeps it.
        origin_y = lo_y.clamp(0, height - box_y)
        origin_x = lo_x.clamp(0, width - box_x)
        ys = origin_y[:, None] + torch.arange(box_y, device=belief.device)  # (N, Ly)
        xs = origin_x[:, None] + torch.arange(box_x, device=belief.device)
        qy, qx = ys - lo_y[:, None], xs - lo_x[:, None]
        wy = _kernel_at(ky, qy)
        wx = _kernel_at(kx, qx)
        t = torch.arange(num_t, device=belief.device)
        wt = self.angle_kernel()[(t[None, :] - parent_states[:, :1]) % num_t]  # (N, T)
        # every box is a view of the belief: gathering N boxes by their origins is 5x faster than
        # indexing each of the N * T * Ly * Lx states
        boxes = belief.unfold(2, box_y, 1).unfold(3, box_x, 1)  # (B, T, H' - Ly + 1, W' - Lx + 1, Ly, Lx)
        scores = boxes[batch, :, origin_y, origin_x]  # a new tensor: the sums may go into it
        scores.add_(wt[:, :, None, None]).add_(wy[:, None, :, None]).add_(wx[:, None, None, :])
        return scores, torch.stack([origin_y, origin_x], -1)


def kept_while_unchanged(store: dict, slot, tensors: Sequence[Tensor], make, extra: tuple = ()):
    """``make()``, kept in ``store[slot]`` under ``torch.no_grad`` or ``torch.inference_mode`` and
    reused while ``tensors`` are unchanged (version counter, storage, dtype, device) and ``extra``
    is the same. With gradients enabled it is made afresh (a kept value may be an inference
    tensor, which autograd cannot save), and so it is for tensors that keep no version counter
    (made under inference_mode)."""
    if torch.is_grad_enabled():
        return make()
    try:
        key = (extra, tuple((t._version, t.data_ptr(), t.dtype, t.device) for t in tensors))
    except RuntimeError:
        return make()
    kept = store.get(slot)
    if kept is None or kept[0] != key:
        kept = store[slot] = (key, make())
    return kept[1]


def rotated_offsets(mu: Tensor, num_orientations: int, stride: int) -> Tensor:
    """``mu = (dy, dx)`` pixels rotated by every orientation, in grid cells rounded half away from
    zero: long ``(T, 2)`` as ``(oy, ox)`` (see :class:`Part` for the convention)."""
    mu = torch.as_tensor(mu)
    degrees = torch.rad2deg(orientation_angles(num_orientations)).to(mu.device)
    rotation = angle_to_rotation_matrix(degrees)  # acts on (x, y)
    mu_xy = torch.stack([mu[1], mu[0]]).to(torch.float64)
    moved = (rotation @ mu_xy) / stride  # (T, 2) as (x, y)
    moved = torch.round(moved * 1e6) / 1e6  # so that cos(90 deg) ~ 6e-17 cannot tip a half
    rounded = torch.sign(moved) * torch.floor(moved.abs() + 0.5)
    return rounded.flip(-1).long()


def _kernel_at(kernel: Tensor, q: Tensor) -> Tensor:
    inside = (q >= 0) & (q < kernel.shape[0])
    value = kernel[q.clamp(0, kernel.shape[0] - 1)]
    return torch.where(inside, value, torch.full_like(value, float("-inf")))
