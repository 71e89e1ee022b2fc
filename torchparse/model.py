"""The edge-based deformable model Theta^e: a part tree, its geometry and a TreeCRF over features.

``PoseModel`` turns images and keypoints into what the TreeCRF works on (feature maps, discrete
poses, a unary that keeps parts inside each image) and back (MAP keypoints), and computes the
training loss -log P(L_gt | I).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from .crf import TreeCRF
from .pose import PartGeometry, PartTree, decode_poses, encode_poses
from .skeleton import Skeleton

__all__ = ["PoseModel", "UnsupportedPoseError"]

logger = logging.getLogger(__name__)


class UnsupportedPoseError(ValueError):
    """A labelled pose lies outside the model's pairwise support (its probability is zero)."""


class PoseModel(nn.Module):
    """Pictorial structure over image features with keypoint input and output.

    Args:
        tree: the part tree (keypoints, parts, mirror map).
        geometry: part lengths, widths, mean offsets and bins (see :func:`~torchparse.pose.fit_geometry`).
        num_orientations: ``T``.
        stride: state-grid step in pixels.
        in_channels: feature channels.
        angle_bin_size: orientation steps per angular bin.

    Convention:
        Keypoints are ``(x, y)`` in 0-based pixels of the feature map (= the image). Feature maps
        of a batch share one size; ``sizes`` gives each image's real ``(h, w)``: states whose anchor
        falls outside it are forbidden, so each image's distribution is its own.
    """

    def __init__(
        self,
        tree: PartTree,
        geometry: PartGeometry,
        num_orientations: int = 24,
        stride: int = 2,
        in_channels: int = 1,
        angle_bin_size: int = 1,
    ) -> None:
        super().__init__()
        self.tree = tree
        self.geometry = geometry
        skeleton = Skeleton(tree.names, tree.parents, geometry.part_sizes, tree.symmetric_pairs)
        self.crf = TreeCRF(
            skeleton,
            in_channels,
            num_orientations,
            stride,
            num_bins=geometry.num_bins,
            bin_size=geometry.bin_size,
            angle_bin_size=angle_bin_size,
        )
        for part, mu in zip(self.crf.parts, geometry.mean_offsets, strict=True):
            part.set_mean_offset(mu)
        self.settings = {
            "num_orientations": num_orientations,
            "stride": stride,
            "in_channels": in_channels,
            "angle_bin_size": angle_bin_size,
        }

    @property
    def num_orientations(self) -> int:
        return self.crf.num_orientations

    @property
    def stride(self) -> int:
        return self.crf.stride

    # -- plain-data form ---------------------------------------------------------------------------

    def config(self) -> dict:
        """Everything but the weights, as plain data (for ``torch.load(weights_only=True)``)."""
        return {"tree": self.tree.to_dict(), "geometry": self.geometry.to_dict(), **self.settings}

    @classmethod
    def from_config(cls, config: dict) -> PoseModel:
        return cls(
            PartTree.from_dict(config["tree"]),
            PartGeometry.from_dict(config["geometry"]),
            config["num_orientations"],
            config["stride"],
            config["in_channels"],
            config["angle_bin_size"],
        )

    # -- between keypoints and states --------------------------------------------------------------

    def support(self, sizes: Sequence[tuple[int, int]], shape: tuple[int, int]) -> Tensor | None:
        """Additive unary ``(B, K, T, H', W')``: 0 inside each image's real area, ``-inf`` outside;
        ``None`` when every image fills the map."""
        if all(tuple(s) == tuple(shape) for s in sizes):
            return None
        grid = self.crf.grid_size(*shape)
        ys = torch.arange(grid[0], device=self._device) * self.stride
        xs = torch.arange(grid[1], device=self._device) * self.stride
        rows = torch.stack([ys < h for h, _ in sizes])[:, :, None] & torch.stack([xs < w for _, w in sizes])[:, None]
        outside = torch.zeros(rows.shape, dtype=self._dtype, device=self._device).masked_fill(~rows, float("-inf"))
        return outside[:, None, None].expand(-1, self.crf.num_parts, self.num_orientations, -1, -1)

    @property
    def _device(self) -> torch.device:
        return self.crf.parts[0].filter.device

    @property
    def _dtype(self) -> torch.dtype:
        return self.crf.parts[0].filter.dtype

    def encode(
        self, joints: np.ndarray, labelled: np.ndarray | None, sizes: Sequence[tuple[int, int]]
    ) -> tuple[Tensor, Tensor]:
        """Keypoints ``(B, J, 2)`` to long poses ``(B, K, 3)`` and ``known`` ``(B, K)``, anchors
        clamped into each image's grid."""
        poses, known = [], []
        for b, (h, w) in enumerate(sizes):
            p, k = encode_poses(
                self.tree,
                joints[b : b + 1],
                None if labelled is None else labelled[b : b + 1],
                self.num_orientations,
                self.stride,
                self.crf.grid_size(h, w),
            )
            poses.append(p[0])
            known.append(k[0])
        return (
            torch.as_tensor(np.stack(poses), device=self._device),
            torch.as_tensor(np.stack(known), device=self._device),
        )

    def decode(self, poses: Tensor) -> np.ndarray:
        """Long poses ``(..., K, 3)`` to keypoints ``(..., J, 2)`` (``nan`` where no part end is one)."""
        return decode_poses(self.tree, poses.cpu().numpy(), self.geometry.lengths, self.num_orientations, self.stride)

    # -- learning and prediction -------------------------------------------------------------------

    def check_supported(self, poses: Tensor, names: Sequence[str] | None = None) -> None:
        """Raise :class:`UnsupportedPoseError` naming the image and part of any pose that the
        pairwise bins cannot hold."""
        for i, part in enumerate(self.crf.parts):
            j = self.crf.skeleton.parents[i]
            if j < 0:
                continue
            bad = torch.isinf(part.pairwise(poses[:, i], poses[:, j]))
            if bool(bad.any()):
                b = int(bad.nonzero()[0])
                who = names[b] if names is not None else f"#{b}"
                (ky, sy), (kx, sx) = part.spatial_kernels()
                oy, ox = (int(v) for v in part.offsets()[poses[b, j, 0]])
                dy = int(poses[b, i, 1] - poses[b, j, 1]) - oy
                dx = int(poses[b, i, 2] - poses[b, j, 2]) - ox
                raise UnsupportedPoseError(
                    f"image {who}: part {self.tree.names[i]!r} deviates by (dy, dx) = ({dy}, {dx}) cells from "
                    f"its expected place relative to {self.tree.names[j]!r}, outside the bins "
                    f"({sy}..{sy + len(ky) - 1}, {sx}..{sx + len(kx) - 1}); fit the geometry on data that "
                    "includes this pose or add margin bins"
                )

    def nll(
        self, features: Tensor, poses: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None
    ) -> Tensor:
        """``-log P(L_gt | I)`` per image, ``(B,)``."""
        phi = self.crf.unaries(features, self._with_support(unary, sizes, features))
        return self.crf.log_partition_unaries(phi) - self.crf.score_unaries(phi, poses)

    @torch.no_grad()
    def predict(self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None) -> Tensor:
        """MAP poses, long ``(B, K, 3)``."""
        return self.crf.map(features, self._with_support(unary, sizes, features))

    def _with_support(self, unary: Tensor | None, sizes: Sequence[tuple[int, int]], features: Tensor) -> Tensor | None:
        support = self.support(sizes, tuple(features.shape[-2:]))
        if unary is None or support is None:
            return support if unary is None else unary
        return unary + support
