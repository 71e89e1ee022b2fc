"""Labelled images: PARSE, LSP, COCO keypoints and synthetic figures, with mirroring; canvases of
several people made from them."""

from .base import PARSE_JOINTS, PARSE_MIRROR, Example, JointDataset
from .coco import CocoKeypoints
from .crowds import Crowd, CrowdCanvases, joint_boxes
from .images import ImageFiles, ImageReadError, image_paths, read_rgb
from .lsp import LSPDataset, LSPExtendedDataset
from .matfile import load_mat
from .parse import ParseDataset
from .synthetic import SyntheticFigures
from .transforms import (
    CroppedToJoints,
    FirstImages,
    ImageRange,
    MirroredDataset,
    Resized,
    crop_to_joints,
    mirror_example,
    mirror_map_from_names,
    resize_example,
)

__all__ = [
    "PARSE_JOINTS",
    "PARSE_MIRROR",
    "CocoKeypoints",
    "CroppedToJoints",
    "Crowd",
    "CrowdCanvases",
    "Example",
    "FirstImages",
    "ImageFiles",
    "ImageRange",
    "ImageReadError",
    "JointDataset",
    "LSPDataset",
    "LSPExtendedDataset",
    "MirroredDataset",
    "ParseDataset",
    "Resized",
    "SyntheticFigures",
    "crop_to_joints",
    "image_paths",
    "joint_boxes",
    "load_mat",
    "mirror_example",
    "mirror_map_from_names",
    "read_rgb",
    "resize_example",
]
