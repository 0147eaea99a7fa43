"""Rerun logging of training metrics: one scalar entity per metric under ``train/`` and ``val/``.

The trainer calls :class:`TrainRerunLogger` only when ``TrainConfig.rerun`` is set; compute code never
imports rerun. Open the recording with ``rerun runs/NAME/metrics.rrd``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path


class TrainRerunLogger:
    """Writes metrics as rerun scalars on the ``step`` timeline to an ``.rrd`` file."""

    def __init__(self, path: str | Path, *, run_name: str):
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(application_id="flowkit_train", recording_id=run_name)
        self.rec.save(str(path))

    def log(self, step: int, metrics: Mapping[str, float], *, prefix: str) -> None:
        """Log ``metrics`` at ``step`` as ``{prefix}/{name}`` scalars (NaN values are skipped)."""
        rr = self._rr
        self.rec.set_time("step", sequence=int(step))
        for name, value in metrics.items():
            if value is None or not math.isfinite(float(value)):
                continue
            self.rec.log(f"{prefix}/{name}", rr.Scalars(float(value)))

    def close(self) -> None:
        """Flush and close the recording."""
        self.rec.flush()
        self.rec.disconnect()
