"""Rotating a part filter to every orientation, exactly mass-preserving, with a cached splat map."""

from __future__ import annotations

import math

import torch
from kornia.geometry.conversions import angle_to_rotation_matrix
from torch import Tensor, nn

__all__ = ["FilterRotator", "orientation_angles"]

# Rotated positions are snapped to this grid so that 90-degree turns land exactly on pixels.
_SNAP = 1e-6


def orientation_angles(num_orientations: int, dtype: torch.dtype = torch.float64) -> Tensor:
    """Angles in radians of the ``T`` orientations, ``theta_t = 2 pi t / T``, shape ``(T,)``.

    Examples:
        >>> theta = orientation_angles(6)
        >>> theta.shape, theta.dtype, [round(a) for a in torch.rad2deg(theta).tolist()]
        (torch.Size([6]), torch.float64, [0, 60, 120, 180, 240, 300])
    """
    return torch.arange(num_orientations, dtype=dtype) * (2 * math.pi / num_orientations)


class FilterRotator(nn.Module):
    """Turns a filter of shape ``(C, h, w)`` into a bank ``(T, C, Hc, Wc)`` of rotated copies.

    Each filter pixel is rotated about the anchor and splatted bilinearly onto the canvas, so the
    bank is linear in the filter, differentiable, and every rotation keeps the filter's sum exactly
    (the splat weights of a pixel add up to one and none fall off the canvas). Rotated positions
    are snapped to a 1e-6 pixel grid so that quarter turns land exactly on pixels, and splat
    weights of 1e-6 or less are dropped with the pixel's other weights renormalised (so the bank
    can differ from an unsnapped splat by about 1e-6 of a filter value). The canvas is the smallest
    rectangle that holds all ``T`` rotations. The splat map (target cell, source pixel, weight) is
    built once, with kornia's rotation matrices, and cached as buffers.

    Convention:
        Filter row ``r`` runs along the part, away from the anchor; column ``c`` across it. The
        anchor is the centre of pixel ``(0, w // 2)``. Orientation ``t`` has angle
        ``theta_t = 2 pi t / T``; ``theta = 0`` points the part down the image (+y) and a positive
        angle turns it counter-clockwise as displayed (y down), as kornia does. So a pixel at
        ``(r, c)`` lands at image offset ``(dy, dx) = (r cos t - u sin t, r sin t + u cos t)`` from
        the anchor, ``u = c - w // 2``. ``anchor`` gives the anchor's ``(row, col)`` in the canvas.

    Args:
        size: ``(h, w)`` of the filter.
        num_orientations: ``T``.

    Examples:
        >>> rot = FilterRotator((3, 1), num_orientations=4)
        >>> bank = rot(torch.ones(2, 3, 1))
        >>> rot.canvas_size, rot.anchor, bank.shape, torch.allclose(bank.sum((1, 2, 3)), torch.full((4,), 6.0))
        ((5, 5), (2, 2), torch.Size([4, 2, 5, 5]), True)
    """

    def __init__(self, size: tuple[int, int], num_orientations: int) -> None:
        super().__init__()
        h, w = (int(v) for v in size)
        if h <= 0 or w <= 0:
            raise ValueError(f"filter size must be positive, got {size}")
        if num_orientations < 1:
            raise ValueError(f"num_orientations must be at least 1, got {num_orientations}")
        self.size = (h, w)
        self.num_orientations = num_orientations
        target, source, weight, (y0, x0, hc, wc) = _splat_map(h, w, num_orientations)
        self.canvas_size = (hc, wc)
        self.anchor = (-y0, -x0)
        self.register_buffer("_target", target, persistent=False)
        self.register_buffer("_source", source, persistent=False)
        self.register_buffer("_weight", weight, persistent=False)

    def support_boxes(self, stride: int = 1) -> tuple[list[tuple[int, int]], tuple[int, int]]:
        """Where each rotation's splatted pixels lie on the canvas: the top-left corner
        ``(row, col)`` of a box per orientation and one box size ``(h, w)`` that holds every
        orientation's pixels; each corner's offset from the anchor is a multiple of ``stride``
        (a box may reach past the canvas on any side, where the bank reads as zero).

        Examples:
            >>> rot = FilterRotator((3, 1), num_orientations=4)  # a 5 x 5 canvas, anchor (2, 2)
            >>> rot.support_boxes()
            ([(2, 2), (2, 2), (0, 2), (2, 0)], (3, 3))
            >>> rot.support_boxes(stride=2)[0][0], rot.support_boxes(stride=2)[1]  # corners on the anchor's phase
            ((2, 2), (3, 3))
        """
        hc, wc = self.canvas_size
        covered = torch.zeros(self.num_orientations * hc * wc, dtype=torch.bool)
        covered[self._target[self._weight != 0].cpu()] = True
        corners, extents = [], []
        for mask in covered.view(self.num_orientations, hc, wc):
            rows, cols = mask.any(1).nonzero().flatten(), mask.any(0).nonzero().flatten()
            if len(rows) == 0:  # nothing splatted (no filter pixels): any box at the anchor
                rows = cols = torch.tensor([self.anchor[0]]), torch.tensor([self.anchor[1]])
            top = int(rows[0]) - (int(rows[0]) - self.anchor[0]) % stride
            left = int(cols[0]) - (int(cols[0]) - self.anchor[1]) % stride
            corners.append((top, left))
            extents.append((int(rows[-1]) - top + 1, int(cols[-1]) - left + 1))
        return corners, (max(h for h, _ in extents), max(w for _, w in extents))

    def forward(self, filt: Tensor) -> Tensor:
        """Rotate ``filt`` ``(C, h, w)`` to the bank ``(T, C, Hc, Wc)``.

        Examples:
            >>> bank = FilterRotator((3, 1), num_orientations=4)(torch.ones(1, 3, 1))
            >>> bank[0, 0, :, 2].tolist(), bank[1, 0, 2].tolist()  # down the image from the anchor, then to the right
            ([0.0, 0.0, 1.0, 1.0, 1.0], [0.0, 0.0, 1.0, 1.0, 1.0])
        """
        if filt.dim() != 3 or tuple(filt.shape[1:]) != self.size:
            raise ValueError(f"expected a filter of shape (C, {self.size[0]}, {self.size[1]}), got {tuple(filt.shape)}")
        c = filt.shape[0]
        hc, wc = self.canvas_size
        flat = filt.reshape(c, -1)
        values = flat[:, self._source] * self._weight.to(filt.dtype)
        bank = flat.new_zeros(c, self.num_orientations * hc * wc).index_add(1, self._target, values)
        return bank.reshape(c, self.num_orientations, hc, wc).transpose(0, 1)


def _splat_map(h: int, w: int, num_orientations: int) -> tuple[Tensor, Tensor, Tensor, tuple[int, int, int, int]]:
    rows, cols = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    along, across = rows.reshape(-1), cols.reshape(-1) - (w // 2)
    points_xy = torch.stack([across, along], 0)  # (2, h*w) as (x, y) column vectors
    degrees = torch.rad2deg(orientation_angles(num_orientations))
    rotation = angle_to_rotation_matrix(degrees)  # (T, 2, 2), acting on (x, y)
    moved = rotation @ points_xy  # (T, 2, h*w)
    moved = torch.round(moved / _SNAP) * _SNAP
    x, y = moved[:, 0], moved[:, 1]
    x_lo, y_lo = torch.floor(x), torch.floor(y)
    fx, fy = x - x_lo, y - y_lo
    corners = []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            corners.append((y_lo + dy, x_lo + dx, wy * wx))
    cy = torch.stack([c[0] for c in corners], -1).long()  # (T, h*w, 4)
    cx = torch.stack([c[1] for c in corners], -1).long()
    cw = torch.stack([c[2] for c in corners], -1)
    keep = cw > _SNAP
    y0, x0 = int(cy[keep].min()), int(cx[keep].min())
    hc, wc = int(cy[keep].max()) - y0 + 1, int(cx[keep].max()) - x0 + 1
    t_index = torch.arange(num_orientations).view(-1, 1, 1).expand_as(cy)
    s_index = torch.arange(h * w).view(1, -1, 1).expand_as(cy)
    target = (t_index * hc + (cy - y0)) * wc + (cx - x0)
    weight = torch.where(keep, cw, torch.zeros_like(cw))
    weight = weight / weight.sum(-1, keepdim=True)  # dropped slivers must not leak mass
    return target[keep], s_index[keep], weight[keep], (y0, x0, hc, wc)
