"""Models shipped with torchparse as package data (``torchparse/weights/NAME.pt``)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import torch

from .parser import IterativeParser

__all__ = ["PRETRAINED", "pretrained", "pretrained_checkpoint", "pretrained_path"]

PRETRAINED = ("people", "parse")
"""Names of the shipped models (the commands that make them are in the README):

- ``"people"``: the default, the best at finding people: the 10-part human with a small CNN
  (:class:`~torchparse.ConvFeatures`) under its part filters at stride 4, trained end to end
  through the CRF's likelihood on PARSE, LSP and all of LSP-extended; it parses with the edge
  model alone by default (``iterations=0``; a colour re-parse on request), its responses averaged
  with the mirror image's, and its symmetric limbs kept apart.
- ``"parse"``: the paper's model, edge features and colour re-parses, trained on PARSE 1..100
  and their mirror images.
"""


def pretrained_path(name: str = "people") -> Path:
    """The file of the shipped weights ``name`` (``torchparse/weights/NAME.pt``; its calibration,
    :func:`~torchparse.evaluation.calibration.load_calibration`, lies beside it).

    Examples:
        >>> from torchparse.parsing.pretrained import pretrained_path
        >>> pretrained_path("parse").name, pretrained_path("parse").parent.name
        ('parse.pt', 'weights')
    """
    if name not in PRETRAINED:
        raise ValueError(f"no pretrained model {name!r}; available: {', '.join(PRETRAINED)}")
    return Path(str(resources.files("torchparse").joinpath("weights", f"{name}.pt")))


def pretrained_checkpoint(name: str = "people") -> dict:
    """The shipped checkpoint dict (plain tensors and data, loaded with ``weights_only=True``).

    Examples:
        >>> from torchparse.parsing.pretrained import PRETRAINED, pretrained_checkpoint
        >>> checkpoint = pretrained_checkpoint("parse")
        >>> PRETRAINED, {"model_config", "state_dict", "parser"} <= set(checkpoint), checkpoint["model_config"]["kind"]
        (('people', 'parse'), True, 'region')
    """
    source = pretrained_path(name)
    if not source.is_file():
        raise FileNotFoundError(f"the pretrained weights {name}.pt are missing from this installation ({source})")
    with source.open("rb") as fh:
        return torch.load(fh, map_location="cpu", weights_only=True)


def pretrained(name: str = "people", device: str | torch.device = "cpu") -> IterativeParser:
    """The shipped :class:`~torchparse.IterativeParser` ``name`` on ``device``, in eval mode.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.data import SyntheticFigures
        >>> parser = tp.pretrained("parse")
        >>> image = SyntheticFigures(1, image_size=(150, 120))[0].image  # RGB uint8 (H, W, 3)
        >>> results = parser([image])
        >>> results[-1].map_joints[0].shape  # (14, 2) PARSE joints (x, y)
        (14, 2)
    """
    return IterativeParser.from_checkpoint(pretrained_checkpoint(name)).to(device).eval()
