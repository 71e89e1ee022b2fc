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

from ..core.crf import TreeCRF
from ..core.distribution import PoseDistribution
from ..core.semiring import _needs_grad
from ..core.skeleton import Skeleton
from .pose import PartGeometry, PartTree, decode_poses, encode_poses
from .region import ColourSettings, part_groups

__all__ = ["PoseModel", "RegionModel", "UnsupportedPoseError", "clamp_unary", "model_from_config"]

logger = logging.getLogger(__name__)


class UnsupportedPoseError(ValueError):
    """A labelled pose lies outside the model's pairwise support (its probability is zero)."""


class PoseModel(nn.Module):
    """Pictorial structure over image features with keypoint input and output.

    Args:
        tree: the part tree (keypoints, parts, mirror map).
        geometry: part lengths, widths, mean offsets and bins (see :func:`~torchparse.parsing.pose.fit_geometry`).
        num_orientations: ``T``.
        stride: state-grid step in pixels.
        in_channels: feature channels.
        angle_bin_size: orientation steps per angular bin.
        part_channels: optional channels each part's filter sees (see :class:`~torchparse.TreeCRF`).
        orientation_prior: learn a bias ``b[i, t]`` for every part and absolute orientation
            (``orientation_prior``, ``(K, T)``, starting at 0), added to each part's unary: the
            tree's pairwise terms only relate a part to its parent, so without it nothing in the
            model prefers an upright figure to an upside-down one.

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
        part_channels: Sequence[Sequence[int]] | None = None,
        orientation_prior: bool = False,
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
            part_channels=part_channels,
        )
        for part, mu in zip(self.crf.parts, geometry.mean_offsets, strict=True):
            part.set_mean_offset(mu)
        self.settings = {
            "num_orientations": num_orientations,
            "stride": stride,
            "in_channels": in_channels,
            "angle_bin_size": angle_bin_size,
            "part_channels": None if part_channels is None else [list(c) for c in part_channels],
            "orientation_prior": bool(orientation_prior),
        }
        self.orientation_prior = (
            nn.Parameter(torch.zeros(len(tree.names), num_orientations)) if orientation_prior else None
        )

    @property
    def num_orientations(self) -> int:
        """``T``."""
        return self.crf.num_orientations

    @property
    def stride(self) -> int:
        """State-grid step in pixels."""
        return self.crf.stride

    # -- plain-data form ---------------------------------------------------------------------------

    def config(self) -> dict:
        """Everything but the weights, as plain data (for ``torch.load(weights_only=True)``)."""
        return {"tree": self.tree.to_dict(), "geometry": self.geometry.to_dict(), **self.settings}

    @classmethod
    def from_config(cls, config: dict) -> PoseModel:
        """Rebuild from :meth:`config` (the weights are loaded separately)."""
        return cls(
            PartTree.from_dict(config["tree"]),
            PartGeometry.from_dict(config["geometry"]),
            config["num_orientations"],
            config["stride"],
            config["in_channels"],
            config["angle_bin_size"],
            config.get("part_channels"),
            config.get("orientation_prior", False),
        )

    # -- between keypoints and states --------------------------------------------------------------

    def support(self, sizes: Sequence[tuple[int, int]], shape: tuple[int, int]) -> Tensor | None:
        """Additive unary ``(B, K, T, H', W')``: 0 inside each image's real area, ``-inf`` outside;
        ``None`` when every image fills the map."""
        if all(tuple(s) == tuple(shape) for s in sizes):
            return None
        grid = self.crf.grid_size(*shape)
        ys = torch.arange(grid[0], device=self.device) * self.stride
        xs = torch.arange(grid[1], device=self.device) * self.stride
        rows = torch.stack([ys < h for h, _ in sizes])[:, :, None] & torch.stack([xs < w for _, w in sizes])[:, None]
        outside = torch.zeros(rows.shape, dtype=self.dtype, device=self.device).masked_fill(~rows, float("-inf"))
        return outside[:, None, None].expand(-1, self.crf.num_parts, self.num_orientations, -1, -1)

    @property
    def device(self) -> torch.device:
        """Where the model's weights are."""
        return self.crf.filter_bank.filters[0].device

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the model's weights."""
        return self.crf.filter_bank.filters[0].dtype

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
            torch.as_tensor(np.stack(poses), device=self.device),
            torch.as_tensor(np.stack(known), device=self.device),
        )

    def decode(self, poses: Tensor) -> np.ndarray:
        """Long poses ``(..., K, 3)`` to keypoints ``(..., J, 2)`` (``nan`` where no part end is one)."""
        return decode_poses(self.tree, poses.cpu().numpy(), self.geometry.lengths, self.num_orientations, self.stride)

    # -- learning and prediction -------------------------------------------------------------------

    def check_supported(self, poses: Tensor, names: Sequence[str] | None = None, known: Tensor | None = None) -> None:
        """Raise :class:`UnsupportedPoseError` naming the image and part of any pose that the
        pairwise bins cannot hold (only between parts that are both ``known``, when given)."""
        pairwise = self.crf.pairwise()
        for i, part in enumerate(self.crf.parts):
            j = self.crf.skeleton.parents[i]
            if j < 0:
                continue
            bad = torch.isinf(pairwise.score(i, poses[:, i], poses[:, j]))
            if known is not None:
                bad &= known[:, i] & known[:, j]
            if bool(bad.any()):
                b = int(bad.nonzero()[0])
                who = names[b] if names is not None else f"#{b}"
                (ky, sy), (kx, sx) = pairwise.spatial_kernels(i)
                oy, ox = (int(v) for v in part.offsets()[poses[b, j, 0]])
                dy = int(poses[b, i, 1] - poses[b, j, 1]) - oy
                dx = int(poses[b, i, 2] - poses[b, j, 2]) - ox
                raise UnsupportedPoseError(
                    f"image {who}: part {self.tree.names[i]!r} deviates by (dy, dx) = ({dy}, {dx}) cells from "
                    f"its expected place relative to {self.tree.names[j]!r}, outside the bins "
                    f"({sy}..{sy + len(ky) - 1}, {sx}..{sx + len(kx) - 1}); fit the geometry on data that "
                    "includes this pose or add margin bins"
                )

    def unaries(
        self,
        features: Tensor,
        sizes: Sequence[tuple[int, int]],
        unary: Tensor | None = None,
        edge_unaries: Tensor | None = None,
    ) -> Tensor:
        """Unary potentials ``(B, K, T, H', W')`` with each image's support (``-inf`` outside it).
        ``edge_unaries`` are a region model's input (:meth:`RegionModel.unaries`), refused here."""
        if edge_unaries is not None:
            raise ValueError("edge_unaries are an input of a region model; an edge model computes its own unaries")
        return self.crf.unaries(features, self.with_support(unary, sizes, tuple(features.shape[-2:])))

    def nll(
        self,
        features: Tensor,
        poses: Tensor,
        sizes: Sequence[tuple[int, int]],
        unary: Tensor | None = None,
        known: Tensor | None = None,
        edge_unaries: Tensor | None = None,
    ) -> Tensor:
        """``-log P(L_gt | I)`` per image, ``(B,)``.

        ``known`` ``(B, K)`` marks the labelled parts; the others are latent and marginalised:
        ``log P(L_known | I) = log Z(labelled parts clamped) - log Z``. ``edge_unaries``: a region
        model's edge responses when given (see :meth:`RegionModel.unaries`); an edge model has none.
        """
        return self.nll_unaries(self.unaries(features, sizes, unary, edge_unaries=edge_unaries), poses, known)

    def nll_unaries(
        self, phi: Tensor, poses: Tensor, known: Tensor | None = None, log_z: Tensor | None = None
    ) -> Tensor:
        """:meth:`nll` given unaries ``(B, K, T, H', W')`` (and optionally their log Z)."""
        posterior = self.crf.distribution(phi)
        log_z = posterior.log_partition if log_z is None else log_z
        if known is None or bool(known.all()):
            return log_z - posterior.score(poses)
        return log_z - self.crf.distribution(phi + clamp_unary(phi, poses, known)).log_partition

    def posterior(
        self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None
    ) -> PoseDistribution:
        """P(L | I) of each image, its support kept (see :class:`~torchparse.PoseDistribution`)."""
        return self.crf.distribution(self.unaries(features, sizes, unary))

    @torch.no_grad()
    def predict(self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None) -> Tensor:
        """MAP poses, long ``(B, K, 3)``."""
        return self.posterior(features, sizes, unary).argmax

    def with_support(
        self, unary: Tensor | None, sizes: Sequence[tuple[int, int]], shape: tuple[int, int]
    ) -> Tensor | None:
        """``unary`` ``(B, K, T, H', W')`` (or ``None``) plus each image's support for feature maps
        padded to ``shape`` = ``(H, W)`` (``-inf`` at states outside an image's real size) and the
        orientation prior, if the model has one."""
        terms = [t for t in (unary, self.support(sizes, shape), self._prior(len(sizes), shape)) if t is not None]
        return sum(terms[1:], terms[0]) if terms else None

    def _prior(self, batch: int, shape: tuple[int, int]) -> Tensor | None:
        """The orientation prior as an additive unary ``(B, K, T, H', W')`` (a broadcast view)."""
        if self.orientation_prior is None:
            return None
        grid = self.crf.grid_size(*shape)
        prior = self.orientation_prior.to(self.dtype)[None, :, :, None, None]
        return prior.expand(batch, -1, -1, *grid)


def clamp_unary(phi: Tensor, poses: Tensor, known: Tensor) -> Tensor:
    """Additive unary like ``phi`` ``(B, K, T, H', W')`` that clamps every known part to its pose:
    ``-inf`` at all other states of a known part, ``0`` everywhere for a latent one."""
    batch, parts = known.shape
    keep = ~known[:, :, None, None, None].expand_as(phi).clone()
    b = torch.arange(batch, device=phi.device)[:, None].expand(-1, parts)
    k = torch.arange(parts, device=phi.device)[None].expand(batch, -1)
    t, y, x = poses.unbind(-1)
    keep[b, k, t, y, x] = True
    return torch.zeros_like(phi).masked_fill(~keep, float("-inf"))


class RegionModel(PoseModel):
    """The region-based deformable model Theta^r (paper, section 4).

    Its features are the label images of the part groups (one channel per group, each part's filter
    sees its own group's); the frozen edge model's filter responses ``phi^e`` are added as one more
    feature with a learned weight per part. It starts as the edge model itself (the edge model's
    spatial terms and orientation prior, zero region filters, edge weight 1) and learning moves it from there.

    Args:
        edge_model: the trained edge model Theta^e (kept frozen, saved with this model).
        colour: how the label images are made.

    Convention:
        ``features`` are ``(B, C_e + G, H, W)``: the edge model's ``C_e`` feature channels followed
        by the ``G`` label images (see :func:`~torchparse.parsing.region.label_images`).
    """

    def __init__(self, edge_model: PoseModel, colour: ColourSettings | None = None) -> None:
        groups = part_groups(edge_model.crf.skeleton)
        super().__init__(
            edge_model.tree,
            edge_model.geometry,
            edge_model.num_orientations,
            edge_model.stride,
            in_channels=max(groups) + 1,
            angle_bin_size=edge_model.settings["angle_bin_size"],
            part_channels=[[g] for g in groups],
            orientation_prior=edge_model.settings.get("orientation_prior", False),
        )
        self.edge_model = edge_model.requires_grad_(False)
        self.colour = colour or ColourSettings()
        self.groups = groups
        self.edge_weight = nn.Parameter(torch.ones(len(groups)))
        with torch.no_grad():
            for mine, theirs in zip(self.crf.parts, edge_model.crf.parts, strict=True):
                for name in ("alpha_y", "alpha_x", "alpha_theta"):
                    if hasattr(theirs, name):
                        getattr(mine, name).copy_(getattr(theirs, name))
            if self.orientation_prior is not None:
                self.orientation_prior.copy_(edge_model.orientation_prior)

    @property
    def edge_channels(self) -> int:
        """``C_e``, the edge model's feature channels (the first of the region model's features)."""
        return self.edge_model.settings["in_channels"]

    @property
    def num_groups(self) -> int:
        """``G``, the number of colour-model groups (label images)."""
        return max(self.groups) + 1

    def config(self) -> dict:
        """Everything but the weights, as plain data (the edge model's included)."""
        return {"kind": "region", "edge": self.edge_model.config(), "colour": self.colour.to_dict()}

    @classmethod
    def from_config(cls, config: dict) -> RegionModel:
        """Rebuild from :meth:`config` (the weights are loaded separately)."""
        return cls(PoseModel.from_config(config["edge"]), ColourSettings(**config["colour"]))

    def unaries(
        self,
        features: Tensor,
        sizes: Sequence[tuple[int, int]],
        unary: Tensor | None = None,
        edge_unaries: Tensor | None = None,
        check_values: bool = True,
    ) -> Tensor:
        """Unary potentials ``(B, K, T, H', W')``; ``edge_unaries``: the frozen edge model's filter
        responses to the same edge channels ``(B, K, T, H', W')``, when already computed;
        ``check_values``: see :meth:`TreeCRF.unaries`."""
        expected = self.edge_channels + self.num_groups
        if features.dim() != 4 or features.shape[1] != expected:
            raise ValueError(
                f"region model features must be (B, C_e + G = {self.edge_channels} + {self.num_groups}, H, W), "
                f"got {tuple(features.shape)}"
            )
        edges, labels = features.split([self.edge_channels, self.num_groups], 1)
        if edge_unaries is None:
            with torch.no_grad():
                edge_unaries = self.edge_model.crf.unaries(edges)
        support = self.with_support(unary, sizes, tuple(features.shape[-2:]))
        phi = self.crf.unaries(labels, support, check_values=check_values)
        weight = self.edge_weight.view(1, -1, 1, 1, 1).to(edge_unaries.dtype)
        if _needs_grad(phi, weight, edge_unaries):
            return phi + weight * edge_unaries
        return phi.addcmul_(weight, edge_unaries)  # no product map written and read back


def model_from_config(config: dict) -> PoseModel:
    """Rebuild an edge model (:class:`PoseModel`) or a :class:`RegionModel` from its ``config()``."""
    return RegionModel.from_config(config) if config.get("kind") == "region" else PoseModel.from_config(config)
