"""torchparse: articulated pose estimation with tree-structured CRFs (pictorial structures).

Implements D. Ramanan, "Learning to parse images of articulated bodies" (NIPS 2006) as PyTorch
modules: exact sum-product inference (log Z and marginals), max-product (MAP) and exact sampling,
CRF learning, and iterative parsing with per-image colour models (``IterativeParser``).
"""

from .allocator import keep_freed_memory
from .crf import TreeCRF
from .distribution import PoseDistribution
from .features import EdgeFeatures
from .filters import OrientedFilterBank, oriented_filter_responses
from .model import PoseModel, RegionModel, UnsupportedPoseError
from .pairwise import BinnedPairwise
from .parser import IterativeParser, ParseResult, load_parser
from .part import Part
from .pose import PartGeometry, PartSpec, PartTree, fit_geometry
from .pretrained import pretrained
from .region import ColourSettings, clear_caches, parse_maps
from .rotation import FilterRotator, orientation_angles
from .semiring import LogSemiring, MaxSemiring
from .skeleton import HUMAN10_NAMES, Skeleton

__all__ = [
    "HUMAN10_NAMES",
    "BinnedPairwise",
    "ColourSettings",
    "EdgeFeatures",
    "FilterRotator",
    "IterativeParser",
    "LogSemiring",
    "MaxSemiring",
    "OrientedFilterBank",
    "ParseResult",
    "Part",
    "PartGeometry",
    "PartSpec",
    "PartTree",
    "PoseDistribution",
    "PoseModel",
    "RegionModel",
    "Skeleton",
    "TreeCRF",
    "UnsupportedPoseError",
    "clear_caches",
    "fit_geometry",
    "keep_freed_memory",
    "load_parser",
    "orientation_angles",
    "oriented_filter_responses",
    "parse_maps",
    "pretrained",
]

__version__ = "0.1.0"
