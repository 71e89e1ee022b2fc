"""Random similarity transforms of training examples (rotations and scalings about the image
centre), drawn afresh for every minibatch: training with a feature module sees each image at
many small turns and sizes, as Yang & Ramanan trained on rotated copies."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

__all__ = ["RandomSimilarity"]


@dataclass(frozen=True)
class RandomSimilarity:
    """Turn an example by an angle drawn uniformly from ``[-rotation, rotation]`` degrees and
    scale it by a factor drawn log-uniformly from ``[1 / scale, scale]``, about the image centre,
    on a canvas of the same size (pixels the transform brings in from outside are black).

    Attributes:
        rotation: the largest turn in degrees (``0``: none).
        scale: the largest scale factor (``1``: none).

    Convention:
        Images are ``(C, H, W)`` float tensors, keypoints ``(J, 2)`` as ``(x, y)`` 0-based pixels
        (``nan`` for unlabelled ones, kept so). Positive angles turn the content counter-clockwise
        as displayed. Keypoints that leave the canvas are left where the transform puts them (the
        model clamps a part's anchor into the image).

    Examples:
        >>> import numpy as np, torch
        >>> from torchparse.data.augment import RandomSimilarity
        >>> image, joints = torch.zeros(3, 20, 30), np.array([[14.5, 9.5], [20.5, 9.5]])  # the first at the centre
        >>> turned, moved = RandomSimilarity(rotation=90, scale=1.0)(image, joints, torch.Generator().manual_seed(0))
        >>> turned.shape, bool(np.allclose(moved[0], joints[0])), round(float(np.linalg.norm(moved[1] - moved[0])), 6)
        (torch.Size([3, 20, 30]), True, 6.0)
    """

    rotation: float = 15.0
    scale: float = 1.15

    def __post_init__(self) -> None:
        if not (0 <= self.rotation <= 180):
            raise ValueError(f"rotation must be in [0, 180] degrees, got {self.rotation}")
        if not self.scale >= 1:
            raise ValueError(f"scale must be >= 1 (the largest factor; 1 / scale is the smallest), got {self.scale}")

    def matrix(self, size: tuple[int, int], generator: torch.Generator) -> np.ndarray:
        """A random ``2 x 3`` affine matrix (pixels to pixels) for an image of ``size = (H, W)``."""
        u = torch.rand(2, generator=generator, dtype=torch.float64).tolist()
        angle = (2 * u[0] - 1) * self.rotation
        factor = math.exp((2 * u[1] - 1) * math.log(self.scale))
        height, width = size
        return cv2.getRotationMatrix2D(((width - 1) / 2, (height - 1) / 2), angle, factor)

    def __call__(self, image: Tensor, joints: np.ndarray, generator: torch.Generator) -> tuple[Tensor, np.ndarray]:
        """The transformed ``(image, joints)``."""
        if image.dim() != 3:
            raise ValueError(f"image must be (C, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        m = self.matrix((height, width), generator)
        pixels = image.detach().cpu().permute(1, 2, 0).numpy()
        warped = cv2.warpAffine(pixels, m, (width, height), flags=cv2.INTER_LINEAR, borderValue=0)
        warped = warped.reshape(height, width, -1)  # cv2 drops a single channel's axis
        moved = joints @ m[:, :2].T + m[:, 2]
        return torch.from_numpy(np.ascontiguousarray(warped)).permute(2, 0, 1).to(image), moved
