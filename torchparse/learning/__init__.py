"""Learning: CRF training by torch.optim (:mod:`.learn`) and out-of-fold (stacked) training data
(:mod:`.stacking`). The training API is re-exported here: ``from torchparse.learning import
TrainConfig, prepare, train``."""

from .learn import (
    CHECKPOINT_FORMAT,
    Prepared,
    TrainConfig,
    TrainingInterruptedError,
    batches,
    concat_prepared,
    evaluate,
    load_checkpoint,
    pad_batch,
    prepare,
    read_checkpoint,
    save_checkpoint,
    shard_batch,
    subset,
    train,
    unreachable_poses,
)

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
