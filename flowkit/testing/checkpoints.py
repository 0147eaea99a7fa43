"""A tiny untrained generator checkpoint, for tests that need a model policy to run, not to succeed."""

from __future__ import annotations

from pathlib import Path


def write_tiny_checkpoint(run: Path, *, seed: int = 0) -> Path:
    """Write ``run/checkpoints/step_000001`` (a tiny ``ContactFlowGenerator``, 16 cloud tokens) and the
    ``latest`` pointer; returns ``run`` (what ``flowkit deploy --checkpoint`` takes)."""
    import torch

    from flowkit.model import ContactFlowGenerator, Normalization
    from flowkit.model.checkpoint import LATEST_FILE, write_model_files
    from flowkit.train.synthetic import tiny_model_config

    torch.manual_seed(seed)
    model = ContactFlowGenerator(tiny_model_config(cloud_tokens=16),
                                 Normalization(mean=(0, 0, 0, 0.3), std=(0.002, 0.002, 0.002, 0.3))).eval()
    run = Path(run)
    write_model_files(run / "checkpoints" / "step_000001", model)
    (run / "checkpoints" / LATEST_FILE).write_text("step_000001\n")
    return run
