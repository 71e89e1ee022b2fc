"""Checkpoint files: written atomically, read with ``weights_only=True`` only, and turned back
into the model they hold."""

from __future__ import annotations

import os
import pickle
import re
import tempfile
import warnings
from pathlib import Path

import torch

from .model import PoseModel, model_from_config

__all__ = ["CHECKPOINT_FORMAT", "load_checkpoint", "read_checkpoint", "save_checkpoint"]


CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout this torchparse writes (files without one are version 1)."""


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Write ``payload`` with ``torch.save`` atomically: a temporary file, then a rename.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from torchparse.parsing.checkpoint import read_checkpoint, save_checkpoint
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "runs" / "model.pt"
        ...     save_checkpoint(path, {"model_config": {}, "epoch": 3})  # makes runs/ too
        ...     [p.name for p in path.parent.iterdir()], read_checkpoint(path)  # no temporary file left
        (['model.pt'], {'format': 1, 'model_config': {}, 'epoch': 3})
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes it private (0600); a checkpoint is an ordinary file
        with os.fdopen(fd, "wb") as fh:
            torch.save({"format": CHECKPOINT_FORMAT, **payload}, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """The checkpoint dict at ``path``, loaded with ``weights_only=True`` only.

    Raises:
        FileNotFoundError: no such file.
        ValueError: naming the file, for a file that is truncated or not a checkpoint, one that
            carries pickled Python objects (refused: they could run code), or one written by a
            newer torchparse.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torch
        >>> from torchparse.parsing.checkpoint import read_checkpoint
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     torch.save({"model_config": {}, "state_dict": {"w": torch.ones(2)}}, Path(folder) / "old.pt")
        ...     read_checkpoint(Path(folder) / "old.pt")  # no "format": version 1
        {'model_config': {}, 'state_dict': {'w': tensor([1., 1.])}}
        >>> read_checkpoint("no/such/model.pt")
        Traceback (most recent call last):
            ...
        FileNotFoundError: checkpoint not found: no/such/model.pt
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of files it then refuses anyway
            warnings.simplefilter("ignore", UserWarning)
            checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # the weights-only unpickler raises many kinds on a corrupt file
        if isinstance(err, pickle.UnpicklingError) and "global" in str(err).lower():
            raise ValueError(
                f"refusing {path}: it carries pickled Python objects beyond tensors and plain data, and "
                f"torchparse loads checkpoints with weights_only=True only ({_first_line(err)})"
            ) from None
        raise ValueError(f"cannot read {path}: truncated or not a torch checkpoint ({_first_line(err)})") from None
    if not isinstance(checkpoint, dict) or "model_config" not in checkpoint:
        raise ValueError(f"{path} is not a torchparse checkpoint (no 'model_config')")
    version = checkpoint.get("format", 1)
    if not isinstance(version, int) or version > CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} was written by a newer torchparse (checkpoint format {version}); this one reads "
            f"format {CHECKPOINT_FORMAT}: upgrade torchparse"
        )
    return checkpoint


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _first_line(err: BaseException) -> str:
    """What a load error says, in one line; PyTorch's advice to load with ``weights_only=False``
    (which would run whatever code the file carries) is left out, keeping only what it refused."""
    text = str(err).strip()
    refused = re.search(r"Unsupported global: GLOBAL [\w.]+", text)
    if refused:
        return refused.group(0)
    line = text.splitlines()[0] if text else ""
    return type(err).__name__ if "weights_only" in line or "Weights only" in line else f"{type(err).__name__}: {line}"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[PoseModel, dict]:
    """Load a model saved by :func:`torchparse.learning.learn.train`; returns ``(model, checkpoint dict)``.

    Raises:
        FileNotFoundError, ValueError: see :func:`read_checkpoint`; also for settings that describe
            no model, or weights that do not fit the model the settings describe.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> import torchparse as tp
        >>> from torchparse.parsing.checkpoint import load_checkpoint, save_checkpoint
        >>> edge = tp.pretrained("parse").edge_model
        >>> with tempfile.TemporaryDirectory() as folder:
        ...     path = Path(folder) / "edge.pt"
        ...     save_checkpoint(path, {"model_config": edge.config(), "state_dict": edge.state_dict()})
        ...     model, checkpoint = load_checkpoint(path)
        >>> type(model).__name__, model.config() == edge.config(), sorted(checkpoint)
        ('PoseModel', True, ['format', 'model_config', 'state_dict'])
    """
    checkpoint = read_checkpoint(path, map_location)
    try:
        model = model_from_config(checkpoint["model_config"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: its settings do not describe a torchparse model ({err!r})") from None
    try:
        model.load_state_dict(checkpoint["state_dict"])
    except (KeyError, RuntimeError) as err:
        raise ValueError(
            f"{path}: the weights do not fit the model its settings describe (edited, or from another skeleton "
            f"or version?): {_first_line(err)}"
        ) from None
    return model, checkpoint
