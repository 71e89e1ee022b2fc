"""torchparse: articulated pose estimation with tree-structured CRFs (pictorial structures).

Implements D. Ramanan, "Learning to parse images of articulated bodies" (NIPS 2006) as PyTorch
modules: exact sum-product inference (log Z and marginals), max-product (MAP) and exact sampling.
"""

from .crf import CRFOutput, TreeCRF
from .model import PoseModel, UnsupportedPoseError
from .part import Part
from .pose import PartGeometry, PartSpec, PartTree, fit_geometry
from .rotation import FilterRotator, orientation_angles
from .semiring import LogSemiring, MaxSemiring
from .skeleton import HUMAN10_NAMES, Skeleton

__all__ = [
    "HUMAN10_NAMES",
    "CRFOutput",
    "FilterRotator",
    "LogSemiring",
    "MaxSemiring",
    "Part",
    "PartGeometry",
    "PartSpec",
    "PartTree",
    "PoseModel",
    "Skeleton",
    "TreeCRF",
    "UnsupportedPoseError",
    "fit_geometry",
    "orientation_angles",
]

__version__ = "0.1.0"
