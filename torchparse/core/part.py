"""One part's pairwise term in a pictorial structure: its binned offset weights relative to its
parent, and the expected offset they are centred on."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from kornia.geometry.conversions import angle_to_rotation_matrix
from torch import Tensor, nn

from ..unary.rotation import orientation_angles

__all__ = ["Part", "rotated_offsets"]


def _pair(value: int | Sequence[int], what: str) -> tuple[int, int]:
    pair = (int(value), int(value)) if isinstance(value, int) else tuple(int(v) for v in value)
    if len(pair) != 2:
        raise ValueError(f"{what} must be an int or a pair (y, x), got {value!r}")
    return pair  # type: ignore[return-value]


class Part(nn.Module):
    """The pairwise term of one part relative to its parent: offset weights ``alpha`` and the
    expected offset ``mu`` (the root's module holds nothing but ``mu``).

    ``psi = alpha_theta[bin_theta((t - t') mod T)] + alpha_y[bin_y(dy)] + alpha_x[bin_x(dx)]``
    (the paper's eq. 2) with ``l = (t, y, x)`` for this part and ``(t', y', x')`` for its parent,
    ``(dy, dx) = (y - y' - oy[t'], x - x' - ox[t'])`` the deviation from the expected anchor and
    ``psi = -inf`` outside the bin grid; :meth:`term` gives it as data for
    :class:`~torchparse.core.pairwise.BinnedPairwise`.

    Convention:
        Angles as in :class:`~torchparse.unary.rotation.FilterRotator` (``theta_t = 2 pi t / T``,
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
        num_orientations: ``T``.
        stride: grid step in feature-map pixels.
        num_bins: odd number of spatial bins along ``(y, x)`` (an int for both).
        bin_size: cells per spatial bin along ``(y, x)``.
        angle_bin_size: orientation steps per angular bin; must divide ``T``.
        has_parent: ``False`` for the root, which has no pairwise term.

    Examples:
        >>> part = Part(num_orientations=4, num_bins=5, bin_size=2)
        >>> part.alpha_y.shape, part.alpha_x.shape, part.alpha_theta.shape, part.mu.tolist()
        (torch.Size([5]), torch.Size([5]), torch.Size([4]), [0.0, 0.0])
        >>> [name for name, _ in Part(4, has_parent=False).named_parameters()]
        []
    """

    def __init__(
        self,
        num_orientations: int,
        stride: int = 1,
        num_bins: int | Sequence[int] = 9,
        bin_size: int | Sequence[int] = 3,
        angle_bin_size: int = 1,
        has_parent: bool = True,
    ) -> None:
        super().__init__()
        bins, cells = _pair(num_bins, "num_bins"), _pair(bin_size, "bin_size")
        if stride < 1 or num_orientations < 1:
            raise ValueError(f"num_orientations and stride must be positive, got {num_orientations} and {stride}")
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
        if has_parent:
            self.alpha_y = nn.Parameter(torch.zeros(bins[0]))
            self.alpha_x = nn.Parameter(torch.zeros(bins[1]))
            self.alpha_theta = nn.Parameter(torch.zeros(num_orientations // angle_bin_size))
        self.register_buffer("mu", torch.zeros(2))

    def set_mean_offset(self, mu: Sequence[float] | Tensor) -> None:
        """Set ``mu = (dy, dx)``, the expected anchor offset from the parent (pixels, parent at 0).

        Examples:
            >>> part = Part(num_orientations=4)
            >>> part.set_mean_offset((3.0, -1.0))
            >>> part.mu.tolist()
            [3.0, -1.0]
        """
        mu = torch.as_tensor(mu, dtype=self.mu.dtype, device=self.mu.device).reshape(-1)
        if mu.numel() != 2 or not torch.isfinite(mu).all():
            raise ValueError(f"mu must be two finite numbers (dy, dx), got {mu.tolist()}")
        self.mu.copy_(mu)

    def offsets(self) -> Tensor:
        """Expected anchor offset from the parent per parent orientation, long ``(T, 2)`` as (oy, ox).

        Examples:
            >>> part = Part(num_orientations=4)
            >>> part.set_mean_offset((3.0, 0.0))  # 3 pixels below the parent's anchor
            >>> part.offsets().tolist()  # the parent turned by 0, 90, 180 and 270 degrees
            [[3, 0], [0, 3], [-3, 0], [0, -3]]
        """
        return rotated_offsets(self.mu, self.num_orientations, self.stride)

    def term(self) -> tuple[Tensor, Tensor, Tensor, Tensor, tuple[int, int]] | None:
        """``(alpha_y, alpha_x, alpha_theta, offsets, bin_size)``, or ``None`` for the root.

        Examples:
            >>> alpha_y, alpha_x, alpha_theta, offsets, bin_size = Part(num_orientations=4, num_bins=5).term()
            >>> alpha_y.shape, offsets.shape, bin_size
            (torch.Size([5]), torch.Size([4, 2]), (3, 3))
            >>> Part(4, has_parent=False).term() is None
            True
        """
        if not self.has_parent:
            return None
        return self.alpha_y, self.alpha_x, self.alpha_theta, self.offsets(), self.bin_size


def rotated_offsets(mu: Tensor, num_orientations: int, stride: int) -> Tensor:
    """``mu = (dy, dx)`` pixels rotated by every orientation, in grid cells rounded half away from
    zero: long ``(T, 2)`` as ``(oy, ox)`` (see :class:`Part` for the convention).

    Examples:
        >>> rotated_offsets(torch.tensor([3.0, 0.0]), num_orientations=4, stride=2).tolist()  # 1.5 cells -> 2
        [[2, 0], [0, 2], [-2, 0], [0, -2]]
    """
    mu = torch.as_tensor(mu)
    degrees = torch.rad2deg(orientation_angles(num_orientations)).to(mu.device)
    rotation = angle_to_rotation_matrix(degrees)  # acts on (x, y)
    mu_xy = torch.stack([mu[1], mu[0]]).to(torch.float64)
    moved = (rotation @ mu_xy) / stride  # (T, 2) as (x, y)
    moved = torch.round(moved * 1e6) / 1e6  # so that cos(90 deg) ~ 6e-17 cannot tip a half
    rounded = torch.sign(moved) * torch.floor(moved.abs() + 0.5)
    return rounded.flip(-1).long()
