"""A learned convolutional feature module, and feature modules rebuilt from plain data.

:class:`ConvFeatures` is a small CNN, RGB ``(B, 3, H, W)`` to ``(B, C, H / stride, W / stride)``,
meant to be trained from scratch end to end through a tree CRF's negative log-likelihood (see
:class:`~torchparse.PoseModel`'s ``features``): a stem that halves the resolution ``log2(stride)``
times, then residual blocks of dilated 3 x 3 convolutions that widen the receptive field to a
limb's length without losing resolution, then a 1 x 1 projection to ``C`` channels.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .gradients import OrientedGradients

__all__ = ["ConvFeatures", "feature_channels", "feature_module", "feature_module_config"]


class _Residual(nn.Module):
    """``x + conv(relu(conv(x)))`` with 3 x 3 kernels, the first one dilated."""

    def __init__(self, channels: int, dilation: int) -> None:
        super().__init__()
        self.first = nn.Conv2d(channels, channels, 3, padding=dilation, dilation=dilation)
        self.second = nn.Conv2d(channels, channels, 3, padding=1)
        nn.init.zeros_(self.second.weight)  # each block starts as the identity: a deep stack trains from the start
        nn.init.zeros_(self.second.bias)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.second(torch.relu(self.first(x)))


class ConvFeatures(nn.Module):
    """A small CNN feature module: float RGB ``(B, 3, H, W)`` -> ``(B, out_channels, H', W')``.

    Args:
        width: channels of the full-resolution stem; every halving doubles them (at most
            ``4 * width``).
        depth: residual blocks at the output resolution.
        out_channels: ``C`` of the output.
        stride: output step in pixels, a power of two; ``H' = ceil(H / stride)``.
        dilations: the dilation of each residual block's first convolution, cycled over
            ``depth`` blocks (receptive field grows by ``2 * dilation * stride`` pixels a block).

    Convention:
        Images are float RGB with values in ``[0, 1]`` (the module centres them itself); output
        pixel ``(y, x)`` describes the image around pixel ``(stride * y, stride * x)``, which is
        how :class:`~torchparse.TreeCRF` places its states. Zero padding at the borders.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> net = tp.ConvFeatures(width=8, depth=2, out_channels=16, stride=4)
        >>> net(torch.rand(2, 3, 30, 21)).shape  # ceil(30 / 4), ceil(21 / 4)
        torch.Size([2, 16, 8, 6])
        >>> net.receptive_field  # pixels of the image that one output pixel sees
        49
        >>> tp.feature_module(net.config()).config() == net.config()  # rebuilt from plain data
        True
    """

    def __init__(
        self,
        width: int = 16,
        depth: int = 4,
        out_channels: int = 32,
        stride: int = 4,
        dilations: tuple[int, ...] = (1, 2, 4),
    ) -> None:
        super().__init__()
        if width < 1 or depth < 0 or out_channels < 1:
            raise ValueError(
                f"width and out_channels must be positive and depth >= 0, got {width}, {out_channels}, {depth}"
            )
        if stride < 1 or stride & (stride - 1):
            raise ValueError(f"stride must be a power of two (1, 2, 4, ...), got {stride}")
        if not dilations or min(dilations) < 1:
            raise ValueError(f"dilations must be positive whole numbers, got {dilations}")
        self.width, self.depth, self.out_channels, self.stride = int(width), int(depth), int(out_channels), int(stride)
        self.dilations = tuple(int(d) for d in dilations)
        layers: list[nn.Module] = [nn.Conv2d(3, width, 3, padding=1), nn.ReLU()]
        channels = width
        for _ in range(int(math.log2(stride))):
            wider = min(2 * channels, 4 * width)
            layers += [nn.Conv2d(channels, wider, 3, stride=2, padding=1), nn.ReLU()]
            channels = wider
        self.stem = nn.Sequential(*layers)
        self.blocks = nn.Sequential(
            *(_Residual(channels, self.dilations[i % len(self.dilations)]) for i in range(depth))
        )
        self.head = nn.Conv2d(channels, out_channels, 1)

    @property
    def receptive_field(self) -> int:
        """Side in pixels of the image window one output pixel depends on."""
        field, step = 3, 1
        for _ in range(int(math.log2(self.stride))):
            field, step = field + 2 * step, step * 2
        for i in range(self.depth):
            field += 2 * step * (self.dilations[i % len(self.dilations)] + 1)
        return field

    def extra_repr(self) -> str:
        return f"receptive_field={self.receptive_field}"

    def forward(self, images: Tensor) -> Tensor:
        """Features ``(B, out_channels, H', W')`` of float RGB images ``(B, 3, H, W)``."""
        if not isinstance(images, Tensor) or images.dim() != 4 or images.shape[1] != 3:
            shape = tuple(images.shape) if isinstance(images, Tensor) else type(images).__name__
            raise ValueError(f"images must be an RGB batch (B, 3, H, W), got {shape}")
        if not images.is_floating_point():
            raise ValueError(f"images must be float (values in [0, 1]), got {images.dtype}")
        if images.device.type == "cpu":  # channels-last convolutions run 1.1-1.6x faster on the CPU
            images = images.contiguous(memory_format=torch.channels_last)
        return self.head(torch.relu(self.blocks(self.stem((images - 0.5) * 4)))).contiguous()

    def config(self) -> dict:
        """Plain-data form (see :func:`feature_module`).

        Examples:
            >>> import torchparse as tp
            >>> tp.ConvFeatures(width=8, depth=2).config()
            {'kind': 'conv', 'width': 8, 'depth': 2, 'out_channels': 32, 'stride': 4, 'dilations': [1, 2, 4]}
        """
        return {
            "kind": "conv",
            "width": self.width,
            "depth": self.depth,
            "out_channels": self.out_channels,
            "stride": self.stride,
            "dilations": list(self.dilations),
        }


def feature_module_config(module: nn.Module) -> dict:
    """The plain-data form of a feature module :func:`feature_module` can rebuild.

    Examples:
        >>> import torchparse as tp
        >>> tp.feature_module_config(tp.OrientedGradients(bins=6, stride=4))["kind"]
        'gradients'
    """
    if isinstance(module, ConvFeatures):
        return module.config()
    if isinstance(module, OrientedGradients):
        return {
            "kind": "gradients",
            "bins": module.bins,
            "signed": module.signed,
            "cell": module.cell,
            "block": module.block,
            "clip": module.clip,
            "stride": module.stride,
            "colour": module.colour,
        }
    raise TypeError(
        f"cannot describe a {type(module).__name__} as plain data; a model's feature module must be a "
        "ConvFeatures or an OrientedGradients to be saved in a checkpoint"
    )


def feature_module(config: dict) -> nn.Module:
    """Rebuild a feature module from :func:`feature_module_config` (weights loaded separately).

    Examples:
        >>> import torchparse as tp
        >>> tp.feature_module({"kind": "gradients", "bins": 6, "stride": 4})
        OrientedGradients(bins=6, signed=False, cell=5, block=2, clip=0.2, stride=4, colour='max')
        >>> tp.feature_module({"kind": "sift"})
        Traceback (most recent call last):
        ...
        ValueError: unknown feature module kind 'sift'; expected 'conv' or 'gradients'
    """
    settings = {k: v for k, v in config.items() if k != "kind"}
    if config.get("kind") == "conv":
        if "dilations" in settings:
            settings["dilations"] = tuple(settings["dilations"])
        return ConvFeatures(**settings)
    if config.get("kind") == "gradients":
        return OrientedGradients(**settings)
    raise ValueError(f"unknown feature module kind {config.get('kind')!r}; expected 'conv' or 'gradients'")


def feature_channels(module: nn.Module) -> int:
    """``C`` of a feature module's output."""
    return module.out_channels if isinstance(module, ConvFeatures) else module.bins
