"""Learning: CRF training by torch.optim (:mod:`.learn`), out-of-fold (stacked) training data
(:mod:`.stacking`), and the whole pipeline trained in one call (:mod:`.pipeline`, its settings in
:mod:`.config`, its data in :mod:`.sources`, its metrics in :mod:`.report`). The training API is
re-exported here: ``from torchparse.learning import PipelineConfig, train_pipeline`` (the
pipeline), ``from torchparse.learning import TrainConfig, prepare, train`` (one model)."""

from . import config as _config
from . import learn as _learn
from .config import *  # noqa: F403 (the pipeline's settings, as config.__all__ names them)
from .learn import *  # noqa: F403 (the training API, as learn.__all__ names it)
from .pipeline import PipelineResult, saved_config, train_pipeline

__all__ = [*_learn.__all__, *_config.__all__, "PipelineResult", "saved_config", "train_pipeline"]
