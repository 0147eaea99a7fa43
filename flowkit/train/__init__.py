"""flowkit.train: flow-matching training of the contact-flow generator (Eqs. 7-8).

- :class:`TrainConfig` and presets (``config.py``, ``pipelines/train/*.yaml``).
- :func:`train` (``trainer.py``): ``train(cfg) -> TrainResult``, checkpoints, resume, validation.
- ``data.py`` (LeRobot v3.0 reading), ``augment.py`` (rotation, patch masking), ``loss.py`` (Eq. 8 and its
  weights), ``metrics.py`` (ADE/FDE, contact F1, grasp-point error), ``checkpoint.py``, ``distributed.py``.
- ``synthetic.py``: tiny synthetic datasets for tests and smoke runs.
"""

from flowkit.train.config import (
    AugmentConfig,
    DataConfig,
    LossConfig,
    OptimConfig,
    TrainConfig,
    available_presets,
    load_preset,
)
from flowkit.train.trainer import TrainResult, train

__all__ = [
    "AugmentConfig",
    "DataConfig",
    "LossConfig",
    "OptimConfig",
    "TrainConfig",
    "TrainResult",
    "available_presets",
    "load_preset",
    "train",
]
