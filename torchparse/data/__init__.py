"""Labelled images: PARSE, LSP, COCO keypoints and synthetic figures, with mirroring."""

from .base import PARSE_JOINTS, PARSE_MIRROR, Example, JointDataset
from .coco import CocoKeypoints
from .lsp import LSPDataset
from .matfile import load_mat
from .parse import ParseDataset
from .synthetic import SyntheticFigures
from .transforms import MirroredDataset, mirror_example, mirror_map_from_names

__all__ = [
    "PARSE_JOINTS",
    "PARSE_MIRROR",
    "CocoKeypoints",
    "Example",
    "JointDataset",
    "LSPDataset",
    "MirroredDataset",
    "ParseDataset",
    "SyntheticFigures",
    "load_mat",
    "mirror_example",
    "mirror_map_from_names",
]
