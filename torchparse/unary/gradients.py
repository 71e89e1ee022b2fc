"""Oriented-gradient features (HOG-like) as a differentiable layer.

:class:`OrientedGradients` maps an RGB batch ``(B, 3, H, W)`` to ``bins`` orientation channels
``(B, bins, H / stride, W / stride)``: image gradients (kornia's Sobel), their magnitudes softly
binned by orientation, pooled over cells and contrast-normalised over blocks of cells, as
Dalal and Triggs' histograms of oriented gradients are, but computed at every pixel of the output
grid (no cell grid of its own), so that a part filter of the tree CRF reads them like any other
feature map. Every step is a torch operation: gradients reach the image (and whatever made it).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from kornia.color import rgb_to_grayscale
from kornia.filters import spatial_gradient
from torch import Tensor, nn

__all__ = ["OrientedGradients"]


class OrientedGradients(nn.Module):
    """Histograms of oriented gradients at every pixel: RGB ``(B, 3, H, W)`` -> ``(B, bins, H', W')``.

    Args:
        bins: orientation channels.
        signed: directions over ``2 pi`` (a dark-to-light edge differs from a light-to-dark one)
            instead of ``pi``.
        cell: side of the square window each histogram pools (pixels; odd sizes keep the window
            centred, so the layer commutes with quarter turns of the image).
        block: side of the window, in cells, whose energy normalises each histogram.
        clip: the largest value of a normalised bin (Dalal and Triggs' 0.2); ``None``: no clip.
        stride: output step in pixels, ``H' = ceil(H / stride)``.
        colour: ``"max"``: at each pixel the gradient of the colour channel with the largest
            magnitude (Dalal and Triggs); ``"gray"``: the gradient of the grey image.
        eps: added under square roots (zero gradients stay differentiable).

    Convention:
        Angles as in the tree CRF: ``0`` points down the image (+y) and angles turn
        counter-clockwise as displayed (y down), so direction ``a`` is ``(x, y) = (sin a, cos a)``
        and a gradient ``(g_x, g_y)`` has angle ``atan2(g_x, g_y)``. Channel ``k`` is centred on
        ``a_k = k * span / bins`` (``span`` = ``pi``, or ``2 pi`` when signed); a gradient's
        magnitude is shared between the two nearest channels linearly in angle. Images are
        float RGB with values in ``[0, 1]``. At the border the gradients replicate the edge
        pixels (kornia) and the pools average only the pixels inside the image. Each histogram
        is divided by the L2 norm of the ``block x block`` cells around it.

    Examples:
        >>> layer = OrientedGradients(bins=6, cell=3, stride=2)
        >>> layer(torch.rand(2, 3, 20, 16)).shape
        torch.Size([2, 6, 10, 8])
    """

    def __init__(
        self,
        bins: int = 9,
        signed: bool = False,
        cell: int = 5,
        block: int = 2,
        clip: float | None = 0.2,
        stride: int = 1,
        colour: str = "max",
        eps: float = 1e-6,
    ) -> None:
        super().__init__()
        if bins < 2:
            raise ValueError(f"bins must be at least 2, got {bins}")
        if cell < 1 or block < 1 or stride < 1:
            raise ValueError(f"cell, block and stride must be positive, got {cell}, {block} and {stride}")
        if colour not in ("max", "gray"):
            raise ValueError(f"colour must be 'max' or 'gray', got {colour!r}")
        if clip is not None and clip <= 0:
            raise ValueError(f"clip must be positive or None, got {clip}")
        self.bins, self.signed, self.cell, self.block = int(bins), bool(signed), int(cell), int(block)
        self.clip, self.stride, self.colour, self.eps = clip, int(stride), colour, float(eps)

    def extra_repr(self) -> str:
        return (
            f"bins={self.bins}, signed={self.signed}, cell={self.cell}, block={self.block}, clip={self.clip}, "
            f"stride={self.stride}, colour={self.colour!r}"
        )

    @property
    def span(self) -> float:
        """The range of gradient angles the channels cover: ``pi``, or ``2 pi`` when signed."""
        return 2 * math.pi if self.signed else math.pi

    def forward(self, images: Tensor) -> Tensor:
        """Features ``(B, bins, H', W')`` of float RGB images ``(B, 3, H, W)``.

        Examples:
            >>> layer = OrientedGradients(bins=4, cell=1, clip=None)
            >>> ramp = torch.arange(8.0).repeat(8, 1).expand(1, 3, 8, 8) / 8  # brighter to the right
            >>> int(layer(ramp)[0, :, 4, 4].argmax())  # the gradient points along +x: angle pi/2
            2
        """
        if not isinstance(images, Tensor) or images.dim() != 4 or images.shape[1] != 3:
            shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be an RGB batch (B, 3, H, W), got {shape}")
        if not images.is_floating_point():
            raise ValueError(f"images must be float (values in [0, 1]), got {images.dtype}")
        gx, gy = self._gradients(images)
        magnitude = torch.sqrt(gx * gx + gy * gy + self.eps)
        histogram = self._binned(magnitude, torch.atan2(gx, gy))
        pooled = _box_mean(histogram, self.cell)
        energy = _box_mean(pooled.pow(2).sum(1, keepdim=True), self.cell * self.block)
        normalised = pooled / torch.sqrt(energy * self.block**2 + self.eps)  # the block's L2 norm
        if self.clip is not None:
            normalised = normalised.clamp_max(self.clip)
        return normalised[..., :: self.stride, :: self.stride]

    def _gradients(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """``(g_x, g_y)``, each ``(B, 1, H, W)``."""
        if self.colour == "gray":
            grads = spatial_gradient(rgb_to_grayscale(images))[:, 0]  # (B, 2, H, W)
            return grads[:, :1], grads[:, 1:]
        grads = spatial_gradient(images)  # (B, 3, 2, H, W)
        strongest = (grads * grads).sum(2).argmax(1, keepdim=True)  # (B, 1, H, W)
        gx = grads[:, :, 0].gather(1, strongest)
        gy = grads[:, :, 1].gather(1, strongest)
        return gx, gy

    def _binned(self, magnitude: Tensor, angle: Tensor) -> Tensor:
        """Each magnitude shared between its two nearest orientation channels: ``(B, bins, H, W)``."""
        width = self.span / self.bins
        position = torch.remainder(angle, self.span) / width  # in [0, bins)
        centres = torch.arange(self.bins, device=angle.device, dtype=angle.dtype).view(1, -1, 1, 1)
        distance = torch.remainder(position - centres + self.bins / 2, self.bins) - self.bins / 2
        return magnitude * (1 - distance.abs()).clamp_min(0)


def _box_mean(x: Tensor, size: int) -> Tensor:
    """The mean over a ``size x size`` window centred on each pixel (for even sizes the window
    reaches one pixel further down and right), over the pixels inside the map."""
    if size == 1:
        return x
    low, high = (size - 1) // 2, size // 2
    padded = F.pad(x, (low, high, low, high))
    ones = F.pad(torch.ones_like(x[:1, :1]), (low, high, low, high))
    return F.avg_pool2d(padded, size, stride=1) / F.avg_pool2d(ones, size, stride=1)
