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
import torch.nn.functional as F
from torch import Tensor, nn

from ..core import fastpaths
from ..core.crf import TreeCRF
from ..core.distribution import PoseDistribution
from ..core.part_tree import PartTree
from ..core.repulsion import Repulsion
from ..core.skeleton import Skeleton
from ..unary.conv import feature_channels, feature_module, feature_module_config
from .pose import PartGeometry, decode_poses, encode_poses
from .region import ColourSettings, parse_maps, part_groups

__all__ = ["PoseModel", "RegionModel", "UnsupportedPoseError", "clamp_unary", "model_from_config"]

logger = logging.getLogger(__name__)


class UnsupportedPoseError(ValueError):
    """A labelled pose lies outside the model's pairwise support (its probability is zero).

    Raised by :meth:`PoseModel.check_supported`.

    Examples:
        >>> import torchparse as tp
        >>> issubclass(tp.UnsupportedPoseError, ValueError)
        True
    """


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
        features: optionally, a feature module (:class:`~torchparse.ConvFeatures` or
            :class:`~torchparse.OrientedGradients`) that the model applies to its input first, so
            that it is trained with the CRF; its ``stride`` must divide ``stride``. The input is
            then float RGB ``(B, 3, H, W)`` in ``[0, 1]``, ``in_channels`` is taken from the
            module, and the part filters and the CRF work on the module's coarser grid.

    Convention:
        Keypoints are ``(x, y)`` in 0-based pixels of the input (the image; a feature module's
        coarser output is scaled back by its stride). Inputs of a batch share one size; ``sizes``
        gives each image's real ``(h, w)``: states whose anchor falls outside it are forbidden, so
        each image's distribution is its own.

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.testing import toy_model
        >>> model = toy_model()
        >>> model.crf.num_parts, model.num_orientations, model.stride, model.crf.grid_size(16, 12)
        (2, 4, 2, (8, 6))
        >>> model.device, model.dtype  # where the weights are
        (device(type='cpu'), torch.float32)
        >>> model.posterior(torch.zeros(2, 1, 16, 12), sizes=[(16, 12), (8, 12)]).marginals.shape  # (B, K, T, H', W')
        torch.Size([2, 2, 4, 8, 6])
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
        features: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.tree = tree
        self.geometry = geometry
        self.features = features
        scale = 1 if features is None else features.stride
        if stride % scale:
            raise ValueError(f"the feature module's stride ({scale}) must divide the model's stride ({stride})")
        if features is not None:
            in_channels = feature_channels(features)
        sizes = [(max(1, round(length / scale)), max(1, round(width / scale))) for length, width in geometry.part_sizes]
        skeleton = Skeleton(tree.names, tree.parents, sizes, tree.symmetric_pairs)
        self.crf = TreeCRF(
            skeleton,
            in_channels,
            num_orientations,
            stride // scale,
            num_bins=geometry.num_bins,
            bin_size=geometry.bin_size,
            angle_bin_size=angle_bin_size,
            part_channels=part_channels,
        )
        for part, (dy, dx) in zip(self.crf.parts, geometry.mean_offsets, strict=True):
            part.set_mean_offset((dy / scale, dx / scale))
        self.settings = {
            "num_orientations": num_orientations,
            "stride": stride,
            "in_channels": in_channels,
            "angle_bin_size": angle_bin_size,
            "part_channels": None if part_channels is None else [list(c) for c in part_channels],
            "orientation_prior": bool(orientation_prior),
            "features": None if features is None else feature_module_config(features),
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
        """State-grid step in pixels of the input."""
        return self.crf.stride * self.feature_stride

    @property
    def feature_stride(self) -> int:
        """Input pixels per pixel of the feature map the CRF reads (1 without a feature module)."""
        return 1 if self.features is None else self.features.stride

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """The state grid ``(H', W')`` of an input of ``height x width`` pixels.

        Examples:
            >>> import torchparse as tp
            >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
            >>> geometry = tp.PartGeometry([8.0, 4.0], [3, 3], [(0.0, 0.0), (8.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
            >>> model = tp.PoseModel(tree, geometry, 4, stride=4, features=tp.ConvFeatures(width=4, depth=1, stride=2))
            >>> model.grid_size(30, 21), model.stride, model.feature_stride, model.crf.stride
            ((8, 6), 4, 2, 2)
        """
        scale = self.feature_stride
        return self.crf.grid_size(-(-height // scale), -(-width // scale))

    # -- plain-data form ---------------------------------------------------------------------------

    def repulsion(self, weight: float = 8.0, reach: float = 0.5, exclusion: float = 0.5) -> Repulsion:
        """A :class:`~torchparse.Repulsion` between this model's symmetric parts (the tree's
        ``symmetric_pairs``), with the parts' lengths on its state grid.

        Examples:
            >>> import torchparse as tp
            >>> rep = tp.pretrained("people").edge_model.repulsion(weight=4.0)
            >>> len(rep.pairs), rep.weight  # left and right upper and lower arms and legs
            (4, 4.0)
        """
        lengths = [length / self.stride for length in self.geometry.lengths]
        return Repulsion(tuple(self.tree.symmetric_pairs), tuple(lengths), weight, reach, exclusion)

    def config(self) -> dict:
        """Everything but the weights, as plain data (for ``torch.load(weights_only=True)``).

        Examples:
            >>> import torchparse as tp
            >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
            >>> geometry = tp.PartGeometry([6.0, 4.0], [3, 3], [(0.0, 0.0), (6.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> model = tp.PoseModel(tp.PartTree(["a", "b", "c"], specs, [0, 1, 2]), geometry, 4, stride=2)
            >>> sorted(model.config())  # doctest: +NORMALIZE_WHITESPACE
            ['angle_bin_size', 'features', 'geometry', 'in_channels', 'num_orientations', 'orientation_prior',
             'part_channels', 'stride', 'tree']
            >>> model.config()["stride"], model.config()["geometry"]["num_bins"]
            (2, [[1, 1], [3, 3]])
        """
        return {"tree": self.tree.to_dict(), "geometry": self.geometry.to_dict(), **self.settings}

    @classmethod
    def from_config(cls, config: dict) -> PoseModel:
        """Rebuild from :meth:`config` (the weights are loaded separately).

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> clone = tp.PoseModel.from_config(model.config())
            >>> clone.load_state_dict(model.state_dict())
            <All keys matched successfully>
            >>> clone.config() == model.config()
            True
        """
        return cls(
            PartTree.from_dict(config["tree"]),
            PartGeometry.from_dict(config["geometry"]),
            config["num_orientations"],
            config["stride"],
            config["in_channels"],
            config["angle_bin_size"],
            config.get("part_channels"),
            config.get("orientation_prior", False),
            None if config.get("features") is None else feature_module(config["features"]),
        )

    # -- between keypoints and states --------------------------------------------------------------

    def support(self, sizes: Sequence[tuple[int, int]], shape: tuple[int, int]) -> Tensor | None:
        """Additive unary ``(B, K, T, H', W')``: 0 inside each image's real area, ``-inf`` outside;
        ``None`` when every image fills the map.

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> support = model.support([(16, 12), (8, 12)], shape=(16, 12))  # image 1 is padded to 16 rows
            >>> support.shape, int(support[0].isinf().sum()), int(support[1, 0, 0].isinf().sum())  # 4 rows x 6
            (torch.Size([2, 2, 4, 8, 6]), 0, 24)
            >>> model.support([(16, 12)], shape=(16, 12)) is None
            True
        """
        if all(tuple(s) == tuple(shape) for s in sizes):
            return None
        grid = self.grid_size(*shape)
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
        clamped into each image's grid.

        Examples:
            >>> import numpy as np
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> joints = np.array([[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]], [[8.0, 4.0], [8.0, 10.0], [8.0, 30.0]]])
            >>> poses, known = model.encode(joints, None, sizes=[(16, 12), (16, 12)])
            >>> poses.tolist(), known.tolist()  # the second tail's anchor stays inside its 8 x 6 grid
            ([[[0, 2, 4], [0, 5, 4]], [[0, 2, 4], [0, 5, 4]]], [[True, True], [True, True]])
        """
        poses, known = [], []
        for b, (h, w) in enumerate(sizes):
            p, k = encode_poses(
                self.tree,
                joints[b : b + 1],
                None if labelled is None else labelled[b : b + 1],
                self.num_orientations,
                self.stride,
                self.grid_size(h, w),
            )
            poses.append(p[0])
            known.append(k[0])
        return (
            torch.as_tensor(np.stack(poses), device=self.device),
            torch.as_tensor(np.stack(known), device=self.device),
        )

    def decode(self, poses: Tensor) -> np.ndarray:
        """Long poses ``(..., K, 3)`` to keypoints ``(..., J, 2)`` (``nan`` where no part end is one).

        Examples:
            >>> import numpy as np
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> model.decode(torch.tensor([[[0, 2, 4], [0, 5, 4]]])).tolist()  # anchors at (x, y) = (8, 4) and (8, 10)
            [[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]]
            >>> joints = np.array([[[8.0, 4.0], [8.0, 10.0], [8.0, 14.0]]])
            >>> bool(np.array_equal(model.decode(model.encode(joints, None, [(16, 12)])[0]), joints))
            True
        """
        return decode_poses(self.tree, poses.cpu().numpy(), self.geometry.lengths, self.num_orientations, self.stride)

    def parse_maps(self, marginals: Tensor, image_size: tuple[int, int]) -> Tensor:
        """The parse maps ``(B, K, H, W)`` of marginals ``(B, K, T, H', W')`` over an input of
        ``image_size = (H, W)`` (see :func:`~torchparse.parse_maps`); with a feature module they
        are painted on its grid and resized bilinearly to the input's pixels.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
            >>> geometry = tp.PartGeometry([8.0, 4.0], [3, 3], [(0.0, 0.0), (8.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
            >>> model = tp.PoseModel(tree, geometry, 4, stride=4, features=tp.ConvFeatures(width=4, depth=1, stride=2))
            >>> marginals = model.posterior(torch.rand(1, 3, 16, 12), [(16, 12)]).marginals
            >>> model.parse_maps(marginals, (16, 12)).shape
            torch.Size([1, 2, 16, 12])
        """
        scale = self.feature_stride
        if scale == 1:
            return parse_maps(marginals, self.crf, image_size)
        coarse = parse_maps(marginals, self.crf, tuple(-(-n // scale) for n in image_size))
        # coarse pixel p is image pixel scale * p (the features' convention): corners aligned on
        # those pixels, the last coarse row and column held over the image's remaining pixels
        height, width = coarse.shape[-2:]
        size = ((height - 1) * scale + 1, (width - 1) * scale + 1)
        fine = F.interpolate(coarse, size=size, mode="bilinear", align_corners=True)
        fine = F.pad(fine, (0, scale - 1, 0, scale - 1), mode="replicate")
        return fine[..., : image_size[0], : image_size[1]].clamp(0.0, 1.0)

    # -- learning and prediction -------------------------------------------------------------------

    def check_supported(self, poses: Tensor, names: Sequence[str] | None = None, known: Tensor | None = None) -> None:
        """Raise :class:`UnsupportedPoseError` naming the image and part of any pose that the
        pairwise bins cannot hold (only between parts that are both ``known``, when given).

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> model.check_supported(torch.tensor([[[0, 2, 4], [0, 5, 4]]]))  # the tail where the body ends: fine
            >>> model.check_supported(torch.tensor([[[0, 2, 4], [0, 0, 0]]]), names=["im1"])  # doctest: +ELLIPSIS
            Traceback (most recent call last):
                ...
            torchparse.parsing.model.UnsupportedPoseError: image im1: part 'tail' deviates by (dy, dx) = (-5, -4) ...
            >>> model.check_supported(torch.tensor([[[0, 2, 4], [0, 0, 0]]]), known=torch.tensor([[True, False]]))
        """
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
        ``edge_unaries`` are a region model's input (:meth:`RegionModel.unaries`), refused here.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> phi = model.unaries(torch.zeros(2, 1, 16, 12), sizes=[(16, 12), (8, 12)])
            >>> phi.shape, int(phi[0].isinf().sum()), int(phi[1].isinf().sum())  # image 1: 2 parts x 4 angles x 4 x 6
            (torch.Size([2, 2, 4, 8, 6]), 0, 192)
        """
        if edge_unaries is not None:
            raise ValueError("edge_unaries are an input of a region model; an edge model computes its own unaries")
        support = self.with_support(unary, sizes, tuple(features.shape[-2:]))
        return self.crf.unaries(self.feature_maps(features), support)

    def responses(self, inputs: Tensor) -> Tensor:
        """The part filters' responses ``(B, K, T, H', W')`` to an input batch (its feature maps),
        without each image's support or the orientation prior (see :meth:`unaries`).

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> model.responses(torch.zeros(1, 1, 16, 12)).shape
            torch.Size([1, 2, 4, 8, 6])
        """
        return self.crf.unaries(self.feature_maps(inputs))

    def mirror_averaged_responses(self, inputs: Tensor, own: Tensor | None = None) -> Tensor:
        """:meth:`responses` averaged with those of the mirror image: ``(B, K, T, H', W')``;
        ``own``: the input's own :meth:`responses`, when already computed.

        The input is flipped left to right, its responses are flipped back with each part read
        off its mirror part (left and right swapped, the tree's ``symmetric_pairs``) and each
        orientation ``theta`` off ``-theta``, and the two are averaged: a test-time ensemble of
        the model with itself, which was trained on mirrored images too. The input is first
        widened on the right (edge pixels repeated) to a width of ``stride * m + 1`` pixels, so
        that the flip maps the state grid onto itself.

        Convention:
            Input channels must not change meaning under a flip (RGB, or a single edge
            channel); features with orientation channels are refused.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> symmetric = torch.rand(1, 1, 16, 13)
            >>> symmetric = symmetric + symmetric.flip(-1)  # a picture that is its own mirror image
            >>> both = model.mirror_averaged_responses(symmetric)
            >>> both.shape, bool(torch.allclose(both, model.responses(symmetric), atol=1e-5))
            (torch.Size([1, 2, 4, 8, 7]), True)
        """
        if inputs.shape[1] not in (1, 3):
            raise ValueError(
                f"mirror-averaged responses need inputs whose channels a flip leaves as they are (RGB or one edge "
                f"channel), got {inputs.shape[1]} channels"
            )
        width = inputs.shape[-1]
        widened = F.pad(inputs, (0, (1 - width) % self.stride, 0, 0), mode="replicate")
        own = self.responses(inputs) if own is None else own
        mirrored = self.responses(widened.flip(-1)).flip(-1)[..., : own.shape[-1]]
        partner = list(range(len(self.tree.names)))
        for a, b in self.tree.symmetric_pairs:
            partner[a], partner[b] = b, a
        turned = [(-t) % self.num_orientations for t in range(self.num_orientations)]
        return 0.5 * (own + mirrored[:, partner][:, :, turned])

    def feature_maps(self, inputs: Tensor) -> Tensor:
        """What the CRF's filters read: the feature module's output ``(B, C, H / s, W / s)`` for
        RGB inputs ``(B, 3, H, W)``, or the inputs themselves when the model has no module.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> specs = [tp.PartSpec("body", None, ("a",), ("b",)), tp.PartSpec("tail", "body", ("b",), ("c",))]
            >>> geometry = tp.PartGeometry([8.0, 4.0], [3, 3], [(0.0, 0.0), (8.0, 0.0)], [(1, 1), (3, 3)], bin_size=1)
            >>> tree = tp.PartTree(["a", "b", "c"], specs, [0, 1, 2])
            >>> model = tp.PoseModel(tree, geometry, 4, stride=4, features=tp.ConvFeatures(width=4, depth=1, stride=2))
            >>> model.feature_maps(torch.rand(1, 3, 16, 12)).shape, model.crf.in_channels
            (torch.Size([1, 32, 8, 6]), 32)
        """
        if self.features is None:
            return inputs
        if inputs.dim() != 4 or inputs.shape[1] != 3:
            raise ValueError(f"a model with a feature module reads RGB images (B, 3, H, W), got {tuple(inputs.shape)}")
        return self.features(inputs)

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

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> features, poses = torch.zeros(1, 1, 16, 12), torch.tensor([[[0, 2, 4], [0, 5, 4]]])
            >>> loss = model.nll(features, poses, sizes=[(16, 12)])
            >>> loss.shape, bool(torch.allclose(loss, -model.posterior(features, [(16, 12)]).log_prob(poses)))
            (torch.Size([1]), True)
            >>> bool(model.nll(features, poses, [(16, 12)], known=torch.tensor([[True, False]])) < loss)  # tail latent
            True
        """
        return self.nll_unaries(self.unaries(features, sizes, unary, edge_unaries=edge_unaries), poses, known)

    def nll_unaries(
        self, phi: Tensor, poses: Tensor, known: Tensor | None = None, log_z: Tensor | None = None
    ) -> Tensor:
        """:meth:`nll` given unaries ``(B, K, T, H', W')`` (and optionally their log Z).

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> features, poses = torch.zeros(1, 1, 16, 12), torch.tensor([[[0, 2, 4], [0, 5, 4]]])
            >>> phi = model.unaries(features, sizes=[(16, 12)])
            >>> bool(torch.allclose(model.nll_unaries(phi, poses), model.nll(features, poses, [(16, 12)])))
            True
        """
        posterior = self.crf.distribution(phi)
        log_z = posterior.log_partition if log_z is None else log_z
        if known is None or bool(known.all()):
            return log_z - posterior.score(poses)
        return log_z - self.crf.distribution(phi + clamp_unary(phi, poses, known)).log_partition

    def posterior(
        self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None
    ) -> PoseDistribution:
        """P(L | I) of each image, its support kept (see :class:`~torchparse.PoseDistribution`).

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> posterior = model.posterior(torch.zeros(2, 1, 16, 12), sizes=[(16, 12), (8, 12)])
            >>> posterior.log_partition.shape, posterior.marginals.shape
            (torch.Size([2]), torch.Size([2, 2, 4, 8, 6]))
            >>> bool((posterior.marginals[1, :, :, 4:] == 0).all())  # no part of image 1 anchored below its 8 rows
            True
        """
        return self.crf.distribution(self.unaries(features, sizes, unary))

    @torch.no_grad()
    def argmax(self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None) -> Tensor:
        """MAP poses, long ``(B, K, 3)``: :attr:`PoseDistribution.argmax
        <torchparse.core.distribution.PoseDistribution.argmax>` of :meth:`posterior`.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> poses = model.argmax(torch.zeros(2, 1, 16, 12), sizes=[(16, 12), (8, 12)])
            >>> poses.shape, poses.dtype, bool((poses[1, :, 1] < 4).all())  # (t, y, x); image 1 has 4 rows of states
            (torch.Size([2, 2, 3]), torch.int64, True)
        """
        return self.posterior(features, sizes, unary).argmax

    def predict(self, features: Tensor, sizes: Sequence[tuple[int, int]], unary: Tensor | None = None) -> Tensor:
        """:meth:`argmax` under another name (an alias, kept for code that calls it so).

        Examples:
            >>> import torch
            >>> from torchparse.testing import toy_model
            >>> model, x = toy_model(), torch.zeros(1, 1, 16, 12)
            >>> torch.equal(model.predict(x, [(16, 12)]), model.argmax(x, [(16, 12)]))
            True
        """
        return self.argmax(features, sizes, unary)

    def with_support(
        self, unary: Tensor | None, sizes: Sequence[tuple[int, int]], shape: tuple[int, int]
    ) -> Tensor | None:
        """``unary`` ``(B, K, T, H', W')`` (or ``None``) plus each image's support for feature maps
        padded to ``shape`` = ``(H, W)`` (``-inf`` at states outside an image's real size) and the
        orientation prior, if the model has one.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> model.with_support(None, [(16, 12)], shape=(16, 12)) is None  # nothing to add
            True
            >>> int(model.with_support(torch.zeros(1, 2, 4, 8, 6), [(8, 12)], shape=(16, 12)).isinf().sum())
            192
        """
        terms = [t for t in (unary, self.support(sizes, shape), self._prior(len(sizes), shape)) if t is not None]
        return sum(terms[1:], terms[0]) if terms else None

    def _prior(self, batch: int, shape: tuple[int, int]) -> Tensor | None:
        """The orientation prior as an additive unary ``(B, K, T, H', W')`` (a broadcast view)."""
        if self.orientation_prior is None:
            return None
        grid = self.grid_size(*shape)
        prior = self.orientation_prior.to(self.dtype)[None, :, :, None, None]
        return prior.expand(batch, -1, -1, *grid)


def clamp_unary(phi: Tensor, poses: Tensor, known: Tensor) -> Tensor:
    """Additive unary like ``phi`` ``(B, K, T, H', W')`` that clamps every known part to its pose:
    ``-inf`` at all other states of a known part, ``0`` everywhere for a latent one.

    Examples:
        >>> import torch
        >>> from torchparse.parsing.model import clamp_unary
        >>> phi, poses = torch.zeros(1, 2, 4, 8, 6), torch.tensor([[[0, 2, 4], [0, 5, 4]]])
        >>> clamp = clamp_unary(phi, poses, known=torch.tensor([[True, False]]))
        >>> clamp.isfinite().sum((2, 3, 4)).tolist(), float(clamp[0, 0, 0, 2, 4])  # 1 state of 192 left to part 0
        ([[1, 192]], 0.0)
    """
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

    Examples:
        >>> import torch
        >>> import torchparse as tp
        >>> from torchparse.testing import toy_model
        >>> model = toy_model()
        >>> region = tp.RegionModel(model)
        >>> edges = torch.rand(1, 1, 16, 12, generator=torch.Generator().manual_seed(0))
        >>> features = torch.cat([edges, torch.zeros(1, region.num_groups, 16, 12)], 1)  # edges, then G label images
        >>> log_z = region.posterior(features, [(16, 12)]).log_partition
        >>> bool(torch.allclose(log_z, model.posterior(edges, [(16, 12)]).log_partition))  # it starts as the edge model
        True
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
        """``C_e``, the edge model's feature channels (the first of the region model's features).

        Examples:
            >>> import torchparse as tp
            >>> region = tp.pretrained("parse").region_model
            >>> region.edge_channels, region.crf.in_channels  # edge channels, then one label image per group
            (1, 6)
        """
        return 3 if self.edge_model.features is not None else self.edge_model.settings["in_channels"]

    @property
    def num_groups(self) -> int:
        """``G``, the number of colour-model groups (label images).

        Examples:
            >>> import torchparse as tp
            >>> region = tp.pretrained("parse").region_model
            >>> region.num_groups, region.groups  # left/right parts share a colour model
            (6, [0, 1, 2, 3, 2, 3, 4, 5, 4, 5])
        """
        return max(self.groups) + 1

    def config(self) -> dict:
        """Everything but the weights, as plain data (the edge model's included).

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> config = tp.RegionModel(model).config()
            >>> sorted(config), config["kind"], config["edge"] == model.config()
            (['colour', 'edge', 'kind'], 'region', True)
        """
        return {"kind": "region", "edge": self.edge_model.config(), "colour": self.colour.to_dict()}

    @classmethod
    def from_config(cls, config: dict) -> RegionModel:
        """Rebuild from :meth:`config` (the weights are loaded separately).

        Examples:
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> region = tp.RegionModel(model, tp.ColourSettings(bins=4))
            >>> clone = tp.RegionModel.from_config(region.config())
            >>> clone.load_state_dict(region.state_dict())
            <All keys matched successfully>
            >>> clone.colour.bins, clone.edge_model.config() == model.config()
            (4, True)
        """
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
        ``check_values``: see :meth:`TreeCRF.unaries`.

        Examples:
            >>> import torch
            >>> import torchparse as tp
            >>> from torchparse.testing import toy_model
            >>> model = toy_model()
            >>> region, features = tp.RegionModel(model), torch.zeros(1, 1 + 2, 16, 12)  # C_e = 1 edge channel, G = 2
            >>> phi = region.unaries(features, sizes=[(16, 12)])
            >>> phi_e = model.crf.unaries(features[:, :1])  # the frozen edge model's responses, computed once
            >>> phi.shape, bool(torch.equal(phi, region.unaries(features, [(16, 12)], edge_unaries=phi_e)))
            (torch.Size([1, 2, 4, 8, 6]), True)
        """
        expected = self.edge_channels + self.num_groups
        if features.dim() != 4 or features.shape[1] != expected:
            raise ValueError(
                f"region model features must be (B, C_e + G = {self.edge_channels} + {self.num_groups}, H, W), "
                f"got {tuple(features.shape)}"
            )
        edges, labels = features.split([self.edge_channels, self.num_groups], 1)
        if edge_unaries is None:
            with torch.no_grad():
                edge_unaries = self.edge_model.responses(edges)
        support = self.with_support(unary, sizes, tuple(features.shape[-2:]))
        phi = self.crf.unaries(labels, support, check_values=check_values)
        weight = self.edge_weight.view(1, -1, 1, 1, 1).to(edge_unaries.dtype)
        return fastpaths.plus_product(phi, weight, edge_unaries)


def model_from_config(config: dict) -> PoseModel:
    """Rebuild an edge model (:class:`PoseModel`) or a :class:`RegionModel` from its ``config()``.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.parsing.model import model_from_config
        >>> from torchparse.testing import toy_model
        >>> model = toy_model()
        >>> edge, region = model_from_config(model.config()), model_from_config(tp.RegionModel(model).config())
        >>> type(edge).__name__, type(region).__name__
        ('PoseModel', 'RegionModel')
    """
    return RegionModel.from_config(config) if config.get("kind") == "region" else PoseModel.from_config(config)
