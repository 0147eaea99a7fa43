"""flowkit.model: the SurgFlow contact-flow generator f_theta (Sec. "Contact Flow Generation").

- :class:`ModelConfig` (``config.py``): the architecture, frozen and validated.
- ``pointnet2.py``: PointNet++ (FPS, ball query, set abstraction, feature propagation) in plain PyTorch.
- ``encoder.py``: the observation encoder g_phi (Eq. 5) -> :class:`Conditioning` z_t.
- ``dit.py``: the velocity field v_theta (DiT, adaLN-Zero, self- + cross-attention).
- ``generator.py``: :class:`ContactFlowGenerator` (training forward, Euler sampling, Eq. 9).
- ``normalization.py``: per-channel target standardization; ``checkpoint.py``: checkpoint folders.
- ``predictor.py``: the :class:`Predictor` facade, ``Predictor.from_checkpoint(path).predict(...)``.
"""

from flowkit.model.config import ModelConfig
from flowkit.model.encoder import Conditioning
from flowkit.model.generator import ContactFlowGenerator
from flowkit.model.normalization import Normalization
from flowkit.model.predictor import Predictor

__all__ = ["Conditioning", "ContactFlowGenerator", "ModelConfig", "Normalization", "Predictor"]
