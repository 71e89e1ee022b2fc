"""CRF parameter estimation (the paper's "Learning"): minimise the mean of -log P(L_gt | I).

``prepare`` turns labelled examples into feature maps once; ``train`` fits a :class:`PoseModel`
with torch.optim on minibatches, seeded and reproducible, checkpointing atomically after every
epoch; ``evaluate`` reports the paper's score, strict PCP and PCK.
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import signal
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .data.base import Example
from .model import PoseModel, UnsupportedPoseError, model_from_config

__all__ = [
    "Prepared",
    "TrainConfig",
    "TrainingInterruptedError",
    "batches",
    "concat_prepared",
    "evaluate",
    "load_checkpoint",
    "prepare",
    "read_checkpoint",
    "save_checkpoint",
    "shard_batch",
    "train",
]

logger = logging.getLogger(__name__)


@dataclass
class Prepared:
    """Examples with their features computed once: all lists of the same length ``N``.

    Attributes:
        features: ``N`` tensors ``(C, h, w)``.
        joints: ``(N, J, 2)`` float64 keypoints; labelled: ``(N, J)`` bool.
        names: image names.
        images: the RGB uint8 images ``(h, w, 3)`` when kept (the region model needs them).
        edge_unaries: for a region model's examples, the edge responses ``phi^e`` ``(K, T, h', w')``
            to use instead of its own edge model's (out-of-fold responses, see
            :mod:`torchparse.stacking`); ``None``: computed by the region model's edge model.
        skipped: why examples of the source were left out (e.g. an image file that cannot be read).
    """

    features: list[Tensor]
    joints: np.ndarray
    labelled: np.ndarray
    names: list[str]
    images: list[np.ndarray] | None = None
    skipped: list[str] = field(default_factory=list)
    edge_unaries: list[Tensor] | None = None

    def __len__(self) -> int:
        return len(self.features)

    @property
    def sizes(self) -> list[tuple[int, int]]:
        """Each example's real ``(h, w)``."""
        return [tuple(f.shape[-2:]) for f in self.features]


def prepare(
    examples: Sequence[Example], featurize: Callable[[np.ndarray], Tensor], keep_images: bool = False
) -> Prepared:
    """Compute features ``(C, h, w)`` of every example's image with ``featurize`` (and keep the
    images themselves if asked)."""
    feats = [featurize(e.image) for e in examples]
    joints = np.stack([e.joints for e in examples]) if examples else np.zeros((0, 0, 2))
    labelled = np.stack([e.labelled for e in examples]) if examples else np.zeros((0, 0), bool)
    labelled = labelled & np.isfinite(joints).all(-1)  # a joint without coordinates cannot be labelled
    _report_joints_outside(examples, joints, labelled)
    images = [e.image for e in examples] if keep_images else None
    return Prepared(feats, joints, labelled, [e.name for e in examples], images)


def _report_joints_outside(examples: Sequence[Example], joints: np.ndarray, labelled: np.ndarray) -> None:
    """Warn (naming an example) about labelled joints outside their image: their parts' anchors
    are clamped into the image when poses are encoded."""
    outside = []
    for i, example in enumerate(examples):
        height, width = example.image.shape[:2]
        x, y = joints[i, :, 0], joints[i, :, 1]
        off = labelled[i] & ((x < -0.5) | (y < -0.5) | (x > width - 0.5) | (y > height - 0.5))
        if off.any():
            j = int(np.flatnonzero(off)[0])
            outside.append(f"{example.name}: joint {j} at ({x[j]:.1f}, {y[j]:.1f}) in a {width} x {height} image")
    if outside:
        logger.warning(
            "%d of %d images have labelled joints outside the image, e.g. %s; their parts are clamped into the image",
            len(outside),
            len(examples),
            outside[0],
        )


def concat_prepared(parts: Sequence[Prepared]) -> Prepared:
    """One :class:`Prepared` holding the examples of all ``parts`` in order (same keypoint set)."""
    if len({p.joints.shape[1:] for p in parts}) > 1:
        raise ValueError(f"cannot join data sets with different keypoints: {[p.joints.shape[1:] for p in parts]}")
    images = None if any(p.images is None for p in parts) else [im for p in parts for im in p.images]
    given = [p.edge_unaries is not None for p in parts]
    if any(given) and not all(given):
        raise ValueError("cannot join examples with and without edge_unaries")
    return Prepared(
        [f for p in parts for f in p.features],
        np.concatenate([p.joints for p in parts]),
        np.concatenate([p.labelled for p in parts]),
        [n for p in parts for n in p.names],
        images,
        edge_unaries=[u for p in parts for u in p.edge_unaries] if all(given) else None,
    )


def pad_batch(features: Sequence[Tensor]) -> Tensor:
    """Stack ``(C, h, w)`` maps into ``(B, C, H, W)``, zero-padding bottom and right."""
    height = max(f.shape[-2] for f in features)
    width = max(f.shape[-1] for f in features)
    return torch.stack([F.pad(f, (0, width - f.shape[-1], 0, height - f.shape[-2])) for f in features])


def batches(data: Prepared, batch_size: int, order: Sequence[int] | None = None) -> Iterator[list[int]]:
    """Index lists of consecutive minibatches over ``order`` (default: data order)."""
    order = list(range(len(data))) if order is None else list(order)
    for start in range(0, len(order), batch_size):
        yield order[start : start + batch_size]


@dataclass
class TrainConfig:
    """Optimisation settings (model sizes live in the model's own config)."""

    epochs: int = 6
    batch_size: int = 8
    lr: float = 0.02
    weight_decay: float = 1e-3
    optimizer: str = "adam"
    seed: int = 0

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.epochs, int) or self.epochs < 0:
            problems.append(f"epochs must be a whole number >= 0, got {self.epochs!r}")
        if not isinstance(self.batch_size, int) or self.batch_size < 1:
            problems.append(f"batch_size must be a whole number >= 1, got {self.batch_size!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            problems.append(f"the learning rate must be positive and finite, got {self.lr!r}")
        if not (self.weight_decay >= 0 and math.isfinite(self.weight_decay)):
            problems.append(f"weight_decay must be >= 0 and finite, got {self.weight_decay!r}")
        if self.optimizer not in ("adam", "sgd"):
            problems.append(f"optimizer must be 'adam' or 'sgd', got {self.optimizer!r}")
        if problems:
            raise ValueError("; ".join(problems))


def _optimizer(model: PoseModel, config: TrainConfig) -> torch.optim.Optimizer:
    params = [p for p in model.parameters() if p.requires_grad]  # frozen stages stay as they are
    if config.optimizer == "adam":
        return torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    if config.optimizer == "sgd":
        return torch.optim.SGD(params, lr=config.lr, weight_decay=config.weight_decay, momentum=0.9)
    raise ValueError(f"optimizer must be 'adam' or 'sgd', got {config.optimizer!r}")


def _batch_inputs(model: PoseModel, data: Prepared, index: list[int]) -> tuple[Tensor, Tensor, Tensor, list]:
    sizes = [data.sizes[i] for i in index]
    feats = pad_batch([data.features[i] for i in index]).to(model._device, model._dtype)
    poses, known = model.encode(data.joints[index], data.labelled[index], sizes)
    return feats, poses, known, sizes


def _batch_edge_unaries(model: PoseModel, data: Prepared, index: list[int]) -> Tensor | None:
    """The examples' given edge responses ``(B, K, T, H', W')``, zero-padded (the support masks
    the padding), or ``None`` when the data carry none."""
    if data.edge_unaries is None:
        return None
    return pad_batch([data.edge_unaries[i] for i in index]).to(model._device, model._dtype)


def unreachable_poses(model: PoseModel, data: Prepared, batch_size: int = 16) -> list[int]:
    """Indices of the examples whose labelled pose the model cannot hold: a pair of labelled parts
    outside the pairwise bins, or labelled parts that no pose joins through the unlabelled
    (latent) ones (log Z with the labelled parts clamped is ``-inf``)."""
    bad: list[int] = []
    for index in batches(data, batch_size):
        feats, poses, known, sizes = _batch_inputs(model, data, index)
        outside = torch.zeros(len(index), dtype=torch.bool, device=poses.device)
        for i, part in enumerate(model.crf.parts):
            j = model.crf.skeleton.parents[i]
            if j >= 0:
                outside |= torch.isinf(part.pairwise(poses[:, i], poses[:, j])) & known[:, i] & known[:, j]
        bad.extend(index[b] for b in outside.nonzero().flatten().tolist())
        keep = ~outside
        feats, poses, known = feats[keep], poses[keep], known[keep]
        index = [i for i, k in zip(index, keep.tolist(), strict=True) if k]
        sizes = [data.sizes[i] for i in index]
        latent = (~known.all(1)).nonzero().flatten().tolist()
        if not latent:
            continue
        with torch.no_grad():
            nll = model.nll(feats[latent], poses[latent], [sizes[b] for b in latent], known=known[latent])
        bad.extend(index[latent[b]] for b in (~torch.isfinite(nll)).nonzero().flatten().tolist())
    return bad


def check_training_poses(model: PoseModel, data: Prepared, batch_size: int = 64) -> None:
    """Raise :class:`~torchparse.model.UnsupportedPoseError` for the first training pose the model
    cannot hold. Unlabelled parts are latent; an image whose labelled parts no pose of the model
    can join through them is refused too (see :func:`unreachable_poses`)."""
    for index in batches(data, batch_size):
        _, poses, known, _ = _batch_inputs(model, data, index)
        names = [data.names[i] for i in index]
        if not bool(known.any(1).all()):
            raise ValueError(f"image {names[int((~known.any(1)).nonzero()[0])]}: no part is labelled")
        model.check_supported(poses, names, known)
    unreachable = unreachable_poses(model, data)
    if unreachable:
        raise UnsupportedPoseError(
            f"images {[data.names[i] for i in unreachable]}: no pose of the model joins their labelled parts "
            "through the unlabelled ones; leave them out (see unreachable_poses) or widen the bins"
        )


def subset(data: Prepared, keep: Sequence[int]) -> Prepared:
    """The examples ``keep`` of ``data``, in that order."""
    keep = [int(i) for i in keep]
    return Prepared(
        [data.features[i] for i in keep],
        data.joints[keep],
        data.labelled[keep],
        [data.names[i] for i in keep],
        None if data.images is None else [data.images[i] for i in keep],
        edge_unaries=None if data.edge_unaries is None else [data.edge_unaries[i] for i in keep],
    )


CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout this torchparse writes (files without one are version 1)."""


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Write ``payload`` with ``torch.save`` atomically: a temporary file, then a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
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
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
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


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return f"{type(err).__name__}: {text.splitlines()[0] if text else ''}"


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> tuple[PoseModel, dict]:
    """Load a model saved by :func:`train`; returns ``(model, checkpoint dict)``.

    Raises:
        FileNotFoundError, ValueError: see :func:`read_checkpoint`; also for settings that describe
            no model, or weights that do not fit the model the settings describe.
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


class TrainingInterruptedError(Exception):
    """Training was interrupted (Ctrl-C) and its state saved: ``checkpoint`` resumes it exactly."""

    def __init__(self, message: str, checkpoint: str | Path | None) -> None:
        where = f"; saved to {checkpoint} (resume from it to continue)" if checkpoint is not None else ""
        super().__init__(message + where)
        self.checkpoint = checkpoint


class _StopRequested:
    """Turns Ctrl-C into a flag checked between steps, so the epoch's state can be saved."""

    def __init__(self) -> None:
        self.requested = False
        self._previous = None

    def __enter__(self) -> _StopRequested:
        def handler(signum, frame):
            if self.requested:  # a second Ctrl-C stops at once
                raise KeyboardInterrupt
            self.requested = True
            logger.warning("interrupt: stopping after this step and saving the checkpoint")

        try:
            self._previous = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            self._previous = None
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def train(
    model: PoseModel,
    data: Prepared,
    config: TrainConfig,
    checkpoint: str | Path | None = None,
    resume: dict | None = None,
    progress: Callable | None = None,
    extra_payload: dict | None = None,
) -> list[float]:
    """Fit the model's CRF parameters by minimising the mean of -log P(L_gt | I).

    Args:
        model: the model to train (its geometry already fitted).
        data: prepared training examples; every labelled pose must be supported. Unlabelled parts
            are latent: their likelihood is marginalised (see :meth:`PoseModel.nll`).
        config: optimisation settings.
        checkpoint: where to save ``model.pt`` after every epoch (atomically).
        resume: a loaded checkpoint dict to continue from (its epoch, optimiser state and history).
        progress: optional wrapper of the batch iterator (e.g. a tqdm factory) taking
            ``(iterable, total, description)`` and returning an iterable with ``set_postfix``.
        extra_payload: plain data stored in every checkpoint (e.g. the data set's name).

    Returns:
        The mean training loss of every epoch (including those before a resume).

    Raises:
        UnsupportedPoseError, ValueError: before any step, for a pose the model cannot hold.
        FloatingPointError: when a loss turns NaN or infinite, naming the step; the last
            checkpoint is kept.
        TrainingInterruptedError: after Ctrl-C, once the step in progress is done and the state (also
            inside an epoch) is saved to ``checkpoint``; resuming from it gives the same result
            as training straight through.
    """
    check_training_poses(model, data)
    optimizer = _optimizer(model, config)
    rank, world = _rank_and_world()
    net = _SummedLoss(model)
    if world > 1:  # gradients averaged over the processes by DistributedDataParallel
        device = model._device
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device] if device.type == "cuda" else None)
    history: list[float] = []
    start_epoch = 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        history = list(resume.get("history", []))
        start_epoch = int(resume["epoch"])
    partial = (resume or {}).get("partial")  # stopped inside an epoch: where, and its loss so far
    step = start_epoch * math.ceil(len(data) / config.batch_size) + (partial["batches"] if partial else 0)

    def payload(epoch: int, **more) -> dict:
        return {
            "model_config": model.config(),
            "state_dict": model.state_dict(),
            "skeleton": model.crf.skeleton.to_dict(),
            "optimizer": optimizer.state_dict(),
            "epoch": epoch,
            "history": history,
            "train_config": _plain(config),
            **(extra_payload or {}),
            **more,
        }

    with _StopRequested() as stop:
        for epoch in range(start_epoch, config.epochs):
            chunks = _epoch_batches(data, config.batch_size, config.seed * 1000 + epoch)
            done, total, count, stop_seen = 0, 0.0, 0, False
            if partial and epoch == start_epoch:  # the batches of this epoch done before the stop
                done, total, count = partial["batches"], partial["total"], partial["count"]
            todo = chunks[done:]
            iterator = todo if progress is None else progress(todo, len(todo), f"epoch {epoch + 1}/{config.epochs}")
            for index in iterator:
                shard, weight = shard_batch(index, rank, world)
                feats, poses, known, sizes = _batch_inputs(model, data, shard)
                shard_sum = net(feats, poses, sizes, known, _batch_edge_unaries(model, data, shard)) * weight
                # every process sees the whole batch's loss and anyone's stop request
                stats = torch.stack([shard_sum.detach().double().cpu(), torch.tensor(float(stop.requested))])
                if world > 1:
                    stats = _all_reduce(stats, model._device)
                loss = float(stats[0]) / len(index)
                if not math.isfinite(loss):
                    raise FloatingPointError(
                        f"loss became {loss} at step {step} (epoch {epoch + 1}); the last checkpoint is kept"
                    )
                optimizer.zero_grad(set_to_none=True)
                # DistributedDataParallel averages over processes: scale so that the mean is the batch's
                (shard_sum * (world / len(index))).backward()
                optimizer.step()
                step += 1
                total += loss * len(index)
                count += len(index)
                if hasattr(iterator, "set_postfix"):
                    iterator.set_postfix(loss=f"{loss:.3f}")
                logger.debug("epoch %d step %d: loss %.4f", epoch + 1, step, loss)
                done += 1
                if float(stats[1]) > 0:
                    stop_seen = True
                    break
            if stop_seen and done < len(chunks):
                if checkpoint is not None and rank == 0:
                    save_checkpoint(
                        checkpoint, payload(epoch, partial={"batches": done, "total": total, "count": count})
                    )
                raise TrainingInterruptedError(
                    f"stopped after batch {done} of {len(chunks)} in epoch {epoch + 1}", checkpoint
                )
            history.append(total / max(count, 1))
            logger.info("epoch %d: mean -log P(L_gt | I) = %.4f", epoch + 1, history[-1])
            if checkpoint is not None and rank == 0:
                save_checkpoint(checkpoint, payload(epoch + 1))
            if world > 1:
                torch.distributed.barrier()
            if stop_seen and epoch + 1 < config.epochs:
                raise TrainingInterruptedError(f"stopped at the end of epoch {epoch + 1}", checkpoint)
    return history


class _SummedLoss(torch.nn.Module):
    """The sum of -log P(L_gt | I) over a batch as a module's forward (what DistributedDataParallel wraps)."""

    def __init__(self, model: PoseModel) -> None:
        super().__init__()
        self.model = model

    def forward(
        self, features: Tensor, poses: Tensor, sizes: list, known: Tensor, edge_unaries: Tensor | None = None
    ) -> Tensor:
        return self.model.nll(features, poses, sizes, known=known, edge_unaries=edge_unaries).sum()


def _rank_and_world() -> tuple[int, int]:
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _all_reduce(stats: Tensor, device: torch.device) -> Tensor:
    backend_device = device if torch.distributed.get_backend() == "nccl" else torch.device("cpu")
    stats = stats.to(backend_device)
    torch.distributed.all_reduce(stats)
    return stats.cpu()


def shard_batch(index: Sequence[int], rank: int, world: int) -> tuple[list[int], float]:
    """This process's share of a batch (every ``world``-th example from ``rank``) and its weight.

    A process whose share would be empty (a batch smaller than the number of processes) takes the
    batch's first example with weight 0, so that every process still runs a step.
    """
    shard = list(index)[rank::world]
    return (shard, 1.0) if shard else ([index[0]], 0.0)


def _epoch_batches(data: Prepared, batch_size: int, seed: int, pool: int = 8) -> list[list[int]]:
    """A seeded shuffle into minibatches of similar image sizes (less padding): shuffle, sort each
    pool of ``pool`` batches by image area, cut it into batches, and shuffle the batches."""
    generator = torch.Generator().manual_seed(seed)
    order = torch.randperm(len(data), generator=generator).tolist()
    sizes = data.sizes
    out: list[list[int]] = []
    for start in range(0, len(order), batch_size * pool):
        group = sorted(order[start : start + batch_size * pool], key=lambda i: sizes[i][0] * sizes[i][1])
        out.extend(group[k : k + batch_size] for k in range(0, len(group), batch_size))
    return [out[i] for i in torch.randperm(len(out), generator=generator).tolist()]


def _plain(config: TrainConfig) -> dict:
    return asdict(config)


@torch.inference_mode()
def evaluate(model: PoseModel, data: Prepared, batch_size: int = 8) -> dict:
    """MAP keypoints and ``log P(L_gt | I)`` of every example.

    Returns:
        ``{"joints": (N, J, 2) predicted keypoints, "log_prob": (N,) with -inf for ground-truth
        poses outside the model's support; unlabelled parts are marginalised}``.
    """
    predicted, log_probs = [], []
    for index in batches(data, batch_size):
        feats, poses, known, sizes = _batch_inputs(model, data, index)
        best = model.predict(feats, sizes)
        predicted.append(model.decode(best))
        lp = -model.nll(feats, poses, sizes, known=known)
        log_probs.append(lp.cpu().numpy())
    return {"joints": np.concatenate(predicted), "log_prob": np.concatenate(log_probs)}
