"""Per-channel standardization of contact-flow targets (Sec. "Training and Inference objectives").

Each of the four target channels (dx, dy, dz in metres, contact) gets its own mean and standard deviation,
computed over the valid targets of the training split; ``normalization.json`` stores them next to every
checkpoint so inference inverts exactly the standardization training used.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowkit.errors import ConfigError, InputError

CHANNELS: tuple[str, ...] = ("dx_m", "dy_m", "dz_m", "contact")
MIN_STD = 1e-6  # below this a channel is (nearly) constant: standardize with std 1 instead of blowing up


@dataclass(frozen=True, kw_only=True)
class Normalization:
    """Mean and standard deviation of the 4 target channels (``CHANNELS``), in physical units."""

    mean: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    std: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    count: int = 0
    """Number of valid (query, step) targets the statistics were computed from (0: identity)."""

    def __post_init__(self) -> None:
        if len(self.mean) != 4 or len(self.std) != 4:
            raise ConfigError(f"Normalization needs 4 channels {CHANNELS}; got mean={self.mean}, std={self.std}")
        if not all(math.isfinite(m) for m in self.mean) or not all(math.isfinite(s) and s > 0 for s in self.std):
            raise ConfigError(f"Normalization: mean must be finite and std positive; got {self.mean}, {self.std}")

    @classmethod
    def from_targets(cls, targets: np.ndarray, valid: np.ndarray) -> Normalization:
        """Statistics over valid targets.

        Args:
            targets: (M, K, H, 4) contact flow (displacement m, contact).
            valid: (M, K, H) nonzero where the target is usable.
        """
        t = np.asarray(targets, dtype=np.float64).reshape(-1, 4)
        v = np.asarray(valid).reshape(-1) > 0
        v &= np.isfinite(t).all(axis=1)
        sel = t[v]
        if sel.shape[0] == 0:
            raise InputError(
                "no valid contact-flow targets in the training split (contact_flow_valid is 0 everywhere); "
                "check the dataset's contact_flow_valid feature or the train/validation split"
            )
        mean = sel.mean(axis=0)
        std = sel.std(axis=0)
        std = np.where(std < MIN_STD, 1.0, std)
        return cls(mean=tuple(float(x) for x in mean), std=tuple(float(x) for x in std), count=int(sel.shape[0]))

    def to_json(self, path: str | Path) -> None:
        """Write ``normalization.json`` (channels named)."""
        Path(path).write_text(
            json.dumps({"channels": list(CHANNELS), "mean": list(self.mean), "std": list(self.std),
                        "count": self.count}, indent=2)
        )

    @classmethod
    def from_json(cls, path: str | Path) -> Normalization:
        """Read ``normalization.json``; a missing or malformed file raises :class:`InputError`."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
            return cls(mean=tuple(d["mean"]), std=tuple(d["std"]), count=int(d.get("count", 0)))
        except FileNotFoundError:
            raise InputError(f"{path}: normalization file missing; a checkpoint folder must contain it") from None
        except (KeyError, TypeError, ValueError, json.JSONDecodeError, ConfigError) as exc:
            raise InputError(f"{path}: malformed normalization ({exc}); expected keys mean, std (4 each)") from exc
