"""Regenerate tests/model/data/predictor_regression.npz: a tiny seeded model's weights, inputs and outputs.

Run from the repository root after an intended change of the generator's numerics:

    .venv/bin/python tests/model/make_regression_artifact.py

and commit the new .npz (kept < 100 KB: width 16, one block). ``test_predictor.py`` rebuilds the model
from the stored config and weights and checks that ``Predictor.predict`` reproduces the stored outputs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from flowkit.model import ContactFlowGenerator, ModelConfig, Normalization, Predictor

OUT = Path(__file__).parent / "data" / "predictor_regression.npz"
CONFIG = ModelConfig(horizon=4, width=16, depth=1, num_heads=2, sa_points=(16, 4), sa_radii=(0.01, 0.02),
                     sa_samples=(8, 4), sa_mlp=(16, 16), cloud_tokens=8, euler_steps=5)
NORM = Normalization(mean=(0.001, -0.0005, 0.0002, 0.2), std=(0.002, 0.0015, 0.001, 0.3), count=1)


def build() -> tuple[ContactFlowGenerator, dict[str, np.ndarray]]:
    """The seeded model (every weight random, so no zero-initialised layer hides a regression) and inputs."""
    torch.manual_seed(0)
    model = ContactFlowGenerator(CONFIG, NORM)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.2)
    rng = np.random.default_rng(2)
    prev = (rng.normal(size=(2, 48, 3)) * np.array([0.02, 0.008, 0.004])).astype(np.float32)
    now = (prev + np.array([0.001, 0.0, 0.0005])).astype(np.float32)
    queries = now[:, :6].copy()
    noise = rng.normal(size=(2, 6, CONFIG.horizon, 4)).astype(np.float32)
    return model, {"cloud_prev": prev, "cloud_now": now, "queries": queries, "noise": noise}


def main() -> None:
    model, inputs = build()
    flow, contact = Predictor(model).predict(inputs["cloud_prev"], inputs["cloud_now"], inputs["queries"],
                                             noise=inputs["noise"])
    weights = {f"w/{k}": v.numpy() for k, v in model.state_dict().items()}
    OUT.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(OUT, **inputs, **weights, flow=flow, contact=contact,
                        config=np.array(json.dumps(CONFIG.to_dict())), norm=np.array(NORM.mean + NORM.std))
    print(f"wrote {OUT} ({OUT.stat().st_size / 1024:.1f} KB)")


if __name__ == "__main__":
    main()
