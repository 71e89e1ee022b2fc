"""Learning: CRF training by torch.optim (:mod:`.learn`) and out-of-fold (stacked) training data
(:mod:`.stacking`). The training API is re-exported here: ``from torchparse.learning import
TrainConfig, prepare, train``."""

from . import learn as _learn
from .learn import *  # noqa: F403 (the training API, as learn.__all__ names it)

__all__ = list(_learn.__all__)
