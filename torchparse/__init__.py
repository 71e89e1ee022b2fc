"""torchparse: articulated pose estimation with tree-structured CRFs (pictorial structures).

Implements D. Ramanan, "Learning to parse images of articulated bodies" (NIPS 2006) as PyTorch
modules: exact sum-product inference (log Z and marginals), max-product (MAP) and exact sampling,
CRF learning, and iterative parsing with per-image colour models (``IterativeParser``).

Examples:
    >>> import torch
    >>> import torchparse as tp
    >>> sk = tp.Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
    >>> crf = tp.TreeCRF(sk, in_channels=1, num_orientations=4, stride=2)
    >>> dist = crf(torch.randn(2, 1, 8, 8))  # a PoseDistribution per image of the batch
    >>> type(dist).__name__, dist.log_partition.shape
    ('PoseDistribution', torch.Size([2]))
"""

from .allocator import keep_freed_memory
from .core.crf import TreeCRF
from .core.distribution import PoseDistribution, StructuredDistribution
from .core.mixture import MixtureDistribution
from .core.pairwise import BinnedPairwise
from .core.part import Part
from .core.part_tree import PartSpec, PartTree
from .core.repulsion import Repulsion, repelled_argmax
from .core.semiring import LogSemiring, MaxSemiring
from .core.skeleton import HUMAN10_NAMES, PARSE_JOINTS, Skeleton
from .parsing.model import PoseModel, RegionModel, UnsupportedPoseError
from .parsing.parser import IterativeParser, ParseResult, load_parser
from .parsing.people import Detection, detect_people
from .parsing.pose import PartGeometry, fit_geometry
from .parsing.pretrained import PRETRAINED, pretrained
from .parsing.region import ColourSettings, clear_caches, parse_maps
from .parsing.scales import PersonParse, ScaleMixture, ScaleParse, ScaleSearch, figure_height
from .unary.conv import ConvFeatures, feature_module, feature_module_config
from .unary.features import EdgeFeatures
from .unary.filters import OrientedFilterBank, oriented_filter_responses
from .unary.gradients import OrientedGradients
from .unary.rotation import FilterRotator, orientation_angles

__all__ = [
    "HUMAN10_NAMES",
    "PARSE_JOINTS",
    "PRETRAINED",
    "BinnedPairwise",
    "ColourSettings",
    "ConvFeatures",
    "Detection",
    "EdgeFeatures",
    "FilterRotator",
    "IterativeParser",
    "LogSemiring",
    "MaxSemiring",
    "MixtureDistribution",
    "OrientedFilterBank",
    "OrientedGradients",
    "ParseResult",
    "Part",
    "PartGeometry",
    "PartSpec",
    "PartTree",
    "PersonParse",
    "PoseDistribution",
    "PoseModel",
    "RegionModel",
    "Repulsion",
    "ScaleMixture",
    "ScaleParse",
    "ScaleSearch",
    "Skeleton",
    "StructuredDistribution",
    "TreeCRF",
    "UnsupportedPoseError",
    "clear_caches",
    "detect_people",
    "feature_module",
    "feature_module_config",
    "figure_height",
    "fit_geometry",
    "keep_freed_memory",
    "load_parser",
    "orientation_angles",
    "oriented_filter_responses",
    "parse_maps",
    "pretrained",
    "repelled_argmax",
]

__version__ = "0.1.0"
