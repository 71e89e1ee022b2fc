"""CRF parameter estimation (the paper's "Learning"): minimise the mean of -log P(L_gt | I).

``train`` fits a :class:`PoseModel` on examples prepared once (``prepare``, from
:mod:`torchparse.data.prepared`) with torch.optim on minibatches, seeded and reproducible,
checkpointing atomically after every epoch (:mod:`torchparse.parsing.checkpoint`); ``evaluate`` reports
the paper's score, strict PCP and PCK.
"""

from __future__ import annotations

import logging
import math
import signal
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..data.prepared import Prepared, batches, concat_prepared, pad_batch, prepare, subset, tracked_batches
from ..parsing.checkpoint import CHECKPOINT_FORMAT, load_checkpoint, read_checkpoint, save_checkpoint
from ..parsing.model import PoseModel, UnsupportedPoseError

# Re-exported with the training API: prepared examples (torchparse.data.prepared) and checkpoint files
# (torchparse.parsing.checkpoint), which parsing uses too without importing training.
__all__ = [
    "CHECKPOINT_FORMAT",
    "Prepared",
    "TrainConfig",
    "TrainingInterruptedError",
    "batches",
    "concat_prepared",
    "evaluate",
    "load_checkpoint",
    "pad_batch",
    "prepare",
    "read_checkpoint",
    "save_checkpoint",
    "shard_batch",
    "subset",
    "train",
    "unreachable_poses",
]

logger = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Optimisation settings (model sizes live in the model's own config).

    Examples:
        >>> from torchparse.learning import TrainConfig
        >>> TrainConfig(epochs=1, batch_size=4)
        TrainConfig(epochs=1, batch_size=4, lr=0.02, weight_decay=0.001, optimizer='adam', seed=0, schedule='constant')
        >>> TrainConfig(optimizer="lbfgs")
        Traceback (most recent call last):
        ...
        ValueError: optimizer must be 'adam' or 'sgd', got 'lbfgs'
    """

    epochs: int = 9
    batch_size: int = 8
    lr: float = 0.02
    weight_decay: float = 1e-3
    optimizer: str = "adam"
    seed: int = 0
    schedule: str = "constant"
    """``"constant"``, or ``"cosine"``: the learning rate falls from ``lr`` to 0 along half a
    cosine over all the steps of all the epochs."""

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
        if self.schedule not in ("constant", "cosine"):
            problems.append(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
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
    sizes = [data.size(i) for i in index]
    feats = pad_batch([data.features[i] for i in index]).to(model.device, model.dtype)
    poses, known = model.encode(data.joints[index], data.labelled[index], sizes)
    return feats, poses, known, sizes


def _augmented_inputs(
    model: PoseModel, data: Prepared, index: list[int], augment: Callable, seed: int
) -> tuple[Tensor, Tensor, Tensor, list]:
    """:func:`_batch_inputs` of randomly transformed examples; those whose transformed labelled
    parts leave the pairwise support are used as they are."""
    generator = torch.Generator().manual_seed(seed)
    feats, joints = zip(*(augment(data.features[i], data.joints[i], generator) for i in index), strict=True)
    feats = list(feats)
    sizes = [data.size(i) for i in index]
    poses, known = model.encode(np.stack(joints), data.labelled[index], sizes)
    plain_poses, plain_known = model.encode(data.joints[index], data.labelled[index], sizes)
    for b in _outside_support(model, poses, known).nonzero().flatten().tolist():
        feats[b], poses[b], known[b] = data.features[index[b]], plain_poses[b], plain_known[b]
    return pad_batch(feats).to(model.device, model.dtype), poses, known, sizes


def _outside_support(model: PoseModel, poses: Tensor, known: Tensor) -> Tensor:
    """``(B,)`` whether some pair of known parts lies outside the pairwise bins."""
    outside = torch.zeros(len(poses), dtype=torch.bool, device=poses.device)
    pairwise = model.crf.pairwise()
    for i, j in enumerate(model.crf.skeleton.parents):
        if j >= 0:
            outside |= torch.isinf(pairwise.score(i, poses[:, i], poses[:, j])) & known[:, i] & known[:, j]
    return outside


def _batch_edge_unaries(model: PoseModel, data: Prepared, index: list[int]) -> Tensor | None:
    """The examples' given edge responses ``(B, K, T, H', W')``, zero-padded (the support masks
    the padding), or ``None`` when the data carry none."""
    if data.edge_unaries is None:
        return None
    return pad_batch([data.edge_unaries[i] for i in index]).to(model.device, model.dtype)


def unreachable_poses(model: PoseModel, data: Prepared, batch_size: int = 16) -> list[int]:
    """Indices of the examples whose labelled pose the model cannot hold: a pair of labelled parts
    outside the pairwise bins, or labelled parts that no pose joins through the unlabelled
    (latent) ones (log Z with the labelled parts clamped is ``-inf``).

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.learning import prepare, unreachable_poses
        >>> data = prepare(list(tp.data.SyntheticFigures(4, image_size=(48, 40), seed=0)), tp.EdgeFeatures())
        >>> tree = tp.PartTree.human10()
        >>> model = tp.PoseModel(tree, tp.fit_geometry(tree, data.joints, data.labelled, 4, 4), 4, 4)
        >>> unreachable_poses(model, data)  # the geometry was fitted on these very poses
        []
    """
    bad: list[int] = []
    for index in batches(data, batch_size):
        feats, poses, known, sizes = _batch_inputs(model, data, index)
        outside = _outside_support(model, poses, known)
        bad.extend(index[b] for b in outside.nonzero().flatten().tolist())
        keep = ~outside
        feats, poses, known = feats[keep], poses[keep], known[keep]
        index = [i for i, k in zip(index, keep.tolist(), strict=True) if k]
        sizes = [data.size(i) for i in index]
        latent = (~known.all(1)).nonzero().flatten().tolist()
        if not latent:
            continue
        # Reachability depends on the support and the pairwise bins only, not on the unaries' values:
        # zero unaries spare the features and filters (a feature module's CNN above all).
        shape = tuple(feats.shape[-2:])
        flat = torch.zeros(len(latent), model.crf.num_parts, model.num_orientations, *model.grid_size(*shape))
        phi = model.with_support(flat.to(model.device, model.dtype), [sizes[b] for b in latent], shape)
        with torch.no_grad():
            nll = model.nll_unaries(phi, poses[latent], known=known[latent])
        bad.extend(index[latent[b]] for b in (~torch.isfinite(nll)).nonzero().flatten().tolist())
    return bad


def check_training_poses(model: PoseModel, data: Prepared, batch_size: int = 64) -> None:
    """Raise :class:`~torchparse.parsing.model.UnsupportedPoseError` for the first training pose the model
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


class TrainingInterruptedError(Exception):
    """Training was interrupted (Ctrl-C) and its state saved: ``checkpoint`` resumes it exactly.

    Examples:
        >>> from torchparse.learning import TrainingInterruptedError
        >>> err = TrainingInterruptedError("stopped at the end of epoch 2", "run/model.pt")
        >>> str(err), err.checkpoint
        ('stopped at the end of epoch 2; saved to run/model.pt (resume from it to continue)', 'run/model.pt')
    """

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
    augment: Callable | None = None,
    check_poses: bool = True,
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
        augment: optionally, a random transform of each example, ``augment(features (C, h, w),
            joints (J, 2), generator) -> (features, joints)`` (e.g.
            :class:`~torchparse.data.augment.RandomSimilarity` for a model that reads images),
            drawn afresh for every batch from a generator seeded by the step (so that a resumed
            run draws the same); an example whose transformed pose leaves the model's support
            is used as it is.
        check_poses: first check every training pose against the model
            (:func:`check_training_poses`); ``False`` only for data just filtered with
            :func:`unreachable_poses` against this very model (the check costs minutes on tens of
            thousands of images).

    Returns:
        The mean training loss of every epoch (including those before a resume).

    Raises:
        UnsupportedPoseError, ValueError: before any step, for a pose the model cannot hold.
        FloatingPointError: when a loss turns NaN or infinite, naming the step; the last
            checkpoint is kept.
        TrainingInterruptedError: after Ctrl-C, once the step in progress is done and the state (also
            inside an epoch) is saved to ``checkpoint``; resuming from it gives the same result
            as training straight through.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.learning import TrainConfig, prepare, train
        >>> data = prepare(list(tp.data.SyntheticFigures(4, image_size=(48, 40), seed=0)), tp.EdgeFeatures())
        >>> tree = tp.PartTree.human10()
        >>> model = tp.PoseModel(tree, tp.fit_geometry(tree, data.joints, data.labelled, 4, 4), 4, 4)
        >>> train(model, data, TrainConfig(epochs=1, batch_size=4))[0] > 0  # one epoch's mean -log P(L_gt | I)
        True
    """
    if check_poses:
        check_training_poses(model, data)
    optimizer = _optimizer(model, config)
    rank, world = _rank_and_world()
    net = _SummedLoss(model)
    if world > 1:  # gradients averaged over the processes by DistributedDataParallel
        device = model.device
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device] if device.type == "cuda" else None)
    history: list[float] = []
    start_epoch = 0
    if resume is not None:
        optimizer.load_state_dict(resume["optimizer"])
        history = list(resume.get("history", []))
        start_epoch = int(resume["epoch"])
    partial = (resume or {}).get("partial")  # stopped inside an epoch: where, and its loss so far
    per_epoch = math.ceil(len(data) / config.batch_size)
    step = start_epoch * per_epoch + (partial["batches"] if partial else 0)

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
                if augment is None:
                    feats, poses, known, sizes = _batch_inputs(model, data, shard)
                else:
                    seed = (config.seed * 1_000_003 + step) * 64 + rank
                    feats, poses, known, sizes = _augmented_inputs(model, data, shard, augment, seed)
                shard_sum = net(feats, poses, sizes, known, _batch_edge_unaries(model, data, shard)) * weight
                if augment is not None and not bool(torch.isfinite(shard_sum)):  # no pose joins the turned labels
                    feats, poses, known, sizes = _batch_inputs(model, data, shard)
                    shard_sum = net(feats, poses, sizes, known, _batch_edge_unaries(model, data, shard)) * weight
                # every process sees the whole batch's loss and anyone's stop request
                stats = torch.stack([shard_sum.detach().double().cpu(), torch.tensor(float(stop.requested))])
                if world > 1:
                    stats = _all_reduce(stats, model.device)
                loss = float(stats[0]) / len(index)
                if not math.isfinite(loss):
                    raise FloatingPointError(
                        f"loss became {loss} at step {step} (epoch {epoch + 1}); the last checkpoint is kept"
                    )
                _set_learning_rate(optimizer, config, step, config.epochs * per_epoch)
                optimizer.zero_grad(set_to_none=True)
                # DistributedDataParallel averages over processes: scale so that the mean is the batch's
                (shard_sum * (world / len(index))).backward()
                optimizer.step()
                zero_subnormal_(p for group in optimizer.param_groups for p in group["params"])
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


@torch.no_grad()
def zero_subnormal_(parameters: Iterable[Tensor]) -> None:
    """Set parameters that weight decay has shrunk to subnormal values to zero, in place:
    arithmetic on subnormal floats is many times slower on CPUs (a CNN's dead filters made
    training steps 3x slower) and such values are zero to any precision that matters.

    Examples:
        >>> import torch
        >>> from torchparse.learning.learn import zero_subnormal_
        >>> w = torch.nn.Parameter(torch.tensor([1e-40, 1e-3, -2e-39]))
        >>> zero_subnormal_([w])
        >>> w.tolist()[0], w.tolist()[2], round(w.tolist()[1], 6)
        (0.0, 0.0, 0.001)
    """
    for p in parameters:
        if p.is_floating_point():
            p.masked_fill_(p.abs() < torch.finfo(p.dtype).tiny, 0.0)


def _set_learning_rate(optimizer: torch.optim.Optimizer, config: TrainConfig, step: int, total: int) -> None:
    """The learning rate of ``step`` of ``total`` under the configured schedule."""
    lr = config.lr
    if config.schedule == "cosine":
        lr = 0.5 * config.lr * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))
    for group in optimizer.param_groups:
        group["lr"] = lr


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

    Examples:
        >>> from torchparse.learning import shard_batch
        >>> shard_batch([10, 11, 12, 13, 14], rank=1, world=2)
        ([11, 13], 1.0)
        >>> shard_batch([10], rank=1, world=2)
        ([10], 0.0)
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
def evaluate(model: PoseModel, data: Prepared, batch_size: int = 8, progress: Callable | None = None) -> dict:
    """MAP keypoints and ``log P(L_gt | I)`` of every example (``progress``: an optional wrapper
    of the batches, as :func:`train` takes).

    Returns:
        ``{"joints": (N, J, 2) predicted keypoints, "log_prob": (N,) with -inf for ground-truth
        poses outside the model's support; unlabelled parts are marginalised}``.

    Examples:
        >>> import torchparse as tp
        >>> from torchparse.learning import evaluate, prepare
        >>> data = prepare(list(tp.data.SyntheticFigures(4, image_size=(48, 40), seed=0)), tp.EdgeFeatures())
        >>> tree = tp.PartTree.human10()
        >>> model = tp.PoseModel(tree, tp.fit_geometry(tree, data.joints, data.labelled, 4, 4), 4, 4)
        >>> {key: value.shape for key, value in evaluate(model, data, batch_size=2).items()}
        {'joints': (4, 14, 2), 'log_prob': (4,)}
    """
    predicted, log_probs = [], []
    for index in tracked_batches(data, batch_size, progress, "evaluating"):
        feats, poses, known, sizes = _batch_inputs(model, data, index)
        best = model.predict(feats, sizes)
        predicted.append(model.decode(best))
        lp = -model.nll(feats, poses, sizes, known=known)
        log_probs.append(lp.cpu().numpy())
    return {"joints": np.concatenate(predicted), "log_prob": np.concatenate(log_probs)}
