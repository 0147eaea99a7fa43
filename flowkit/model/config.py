"""Frozen configuration of the contact-flow generator f_theta (Sec. "Contact Flow Generation").

:class:`Config` is the small base shared by :mod:`flowkit.model` and :mod:`flowkit.train`: frozen,
keyword-only dataclasses validated in ``__post_init__``, convertible to and from plain YAML/JSON values
(nested configs included) so the resolved config can be saved next to every run and hashed.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Self

from flowkit.config_coerce import build_config
from flowkit.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class Config:
    """Base of flowkit's model/train configs: ``to_dict`` / ``from_dict`` round trip, nested configs allowed."""

    def to_dict(self) -> dict[str, Any]:
        """The config as plain values (tuples become lists, nested configs become dicts)."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None, *, where: str = "config") -> Self:
        """Build from a mapping (e.g. a YAML file); unknown or mistyped fields raise :class:`ConfigError`.

        ``where`` names the source in messages, e.g. ``pipelines/train/cpu_small.yaml: model``.
        """
        return build_config(cls, values, where)

    def replace(self, **changes: Any) -> Self:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)


def _plain(v: Any) -> Any:
    if isinstance(v, Config):
        return v.to_dict()
    if isinstance(v, tuple | list):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def _check(cond: bool, cls: str, name: str, value: Any, fix: str) -> None:
    if not cond:
        raise ConfigError(f"{cls}.{name} = {value!r} is invalid: {fix}")


MOTION_CUES: tuple[str, ...] = ("aligned", "nearest")
QUERY_STATES: tuple[str, ...] = ("flag_mask", "flag", "mask", "none")
# Values of fields added after checkpoints were first written: a checkpoint's config.yaml without them
# was trained with these (see flowkit.model.checkpoint.read_model_config).
LEGACY_MODEL_FIELDS: dict[str, Any] = {"motion_cue": "nearest", "query_state": "none"}


@dataclass(frozen=True, kw_only=True)
class ModelConfig(Config):
    """Architecture of the contact-flow generator: PointNet++ encoder g_phi (Eq. 5) + DiT velocity v_theta.

    ``num_queries`` (K) is not part of the architecture: any K works. ``horizon`` (H) fixes the in/out
    projections (4H values per query token).
    """

    horizon: int = 16
    """H: future steps predicted per query (the 4H-dim token input/output)."""
    width: int = 128
    """C: token width of the velocity transformer and of every encoder feature."""
    depth: int = 4
    """Number of DiT blocks (self-attention over queries, cross-attention to z_t, MLP)."""
    num_heads: int = 4
    """Attention heads per block; ``width`` must be divisible by it."""
    mlp_ratio: float = 2.0
    """Hidden size of each block's MLP, as a multiple of ``width``."""
    sa_points: tuple[int, ...] = (128, 32)
    """PointNet++ set-abstraction levels: FPS centres kept at each level."""
    sa_radii: tuple[float, ...] = (0.01, 0.02)
    """Ball-query radius of each level, metres in the object frame (surgical objects span a few cm)."""
    sa_samples: tuple[int, ...] = (16, 16)
    """Neighbours grouped per centre at each level (ball query, padded with the first hit)."""
    sa_mlp: tuple[int, ...] = (64, 128)
    """Output width of each level's shared MLP."""
    position_scale_m: float | None = None
    """Query and token positions (object frame) enter their position embedding divided by this, metres. None: 4 x the
    last ``sa_radii`` (0.08 m by default). A smaller scale makes absolute position, and with it a goal fixed in the
    object frame, a larger input (docs/benchmarks.md, session 11)."""
    query_knn: int = 3
    """k of the inverse-distance interpolation giving per-query features z^q_t from P_t."""
    cloud_tokens: int = 128
    """Cloud tokens per frame in z_t: 0 keeps all N per-point features (the paper); a positive number
    keeps that many FPS-selected points of each cloud (faster cross-attention, see docs/model.md)."""
    euler_steps: int = 10
    """Default number of fixed Euler steps from tau = 0 to 1 at inference (Eq. 9)."""
    motion_scale_m: float = 0.0
    """0: each cloud's points enter the backbone with their positions only. > 0: every point of P_t also
    carries its offset from its nearest neighbour in P_{t-1} (and every point of P_{t-1} the offset to
    its nearest neighbour in P_t), divided by this scale (metres, about one frame's motion, e.g. 0.001).
    Without it the model has to compare positions across the two token sets to see motion, and on
    needle_pickup it did not (predictions changed by 0.03 mm when P_{t-1} was replaced by P_t)."""

    motion_cue: str = "aligned"
    """How the motion features of ``motion_scale_m`` are computed (only used when it is > 0), both on
    the real points only (``count`` rows; the cyclic padding of a sparse cloud never enters):
    ``aligned`` (default): the shift s between the centroids of the real points of P_{t-1} and P_t, then
    the nearest real neighbour of p + s, so a translation larger than the point spacing (a needle's ~93
    points move ~1 mm a frame) gives exactly the shift and a static cloud exactly 0; ``nearest``: the
    nearest neighbour of p itself over all rows (checkpoints written before this field)."""
    query_state: str = "flag_mask"
    """What the model is told about queries whose position at t is not observed (the dataset holds
    them at their last covered position, ``observation.query_known`` 0 before the first one):
    ``flag``: a learned embedding of the query's state (visible, held, never seen) is added to its
    features; ``mask``: never-seen queries are removed from the attention keys (self-attention and
    the conditioning tokens); ``flag_mask`` (default): both; ``none``: neither (checkpoints written
    before this field)."""

    def __post_init__(self) -> None:
        c = type(self).__name__
        _check(self.horizon >= 1, c, "horizon", self.horizon, "use at least 1 future step")
        _check(self.width >= 8, c, "width", self.width, "use a width of at least 8")
        _check(self.depth >= 1, c, "depth", self.depth, "use at least one DiT block")
        _check(
            self.num_heads >= 1 and self.width % self.num_heads == 0, c, "num_heads", self.num_heads,
            f"width ({self.width}) must be divisible by num_heads",
        )
        _check(self.mlp_ratio > 0, c, "mlp_ratio", self.mlp_ratio, "use a positive ratio")
        _check(self.position_scale_m is None or self.position_scale_m > 0, c, "position_scale_m",
               self.position_scale_m, "give metres > 0, or null for 4 x the last sa_radii")
        n = len(self.sa_points)
        _check(n >= 1, c, "sa_points", self.sa_points, "give at least one set-abstraction level")
        for name in ("sa_radii", "sa_samples", "sa_mlp"):
            v = getattr(self, name)
            _check(len(v) == n, c, name, v, f"give one value per set-abstraction level ({n}, like sa_points)")
        _check(all(p >= 1 for p in self.sa_points), c, "sa_points", self.sa_points, "use positive counts")
        _check(
            all(a >= b for a, b in zip(self.sa_points, self.sa_points[1:])), c, "sa_points",
            self.sa_points, "levels must not grow (e.g. 128, 32)",
        )
        _check(all(r > 0 for r in self.sa_radii), c, "sa_radii", self.sa_radii, "use positive radii (m)")
        _check(all(s >= 1 for s in self.sa_samples), c, "sa_samples", self.sa_samples, "use >= 1")
        _check(all(m >= 1 for m in self.sa_mlp), c, "sa_mlp", self.sa_mlp, "use positive widths")
        _check(self.query_knn >= 1, c, "query_knn", self.query_knn, "use k >= 1")
        _check(self.cloud_tokens >= 0, c, "cloud_tokens", self.cloud_tokens, "use 0 (all points) or > 0")
        _check(self.euler_steps >= 1, c, "euler_steps", self.euler_steps, "use at least one Euler step")
        _check(self.motion_scale_m >= 0, c, "motion_scale_m", self.motion_scale_m,
               "use 0 (no motion features) or a positive scale in metres, e.g. 0.001")
        _check(self.motion_cue in MOTION_CUES, c, "motion_cue", self.motion_cue, f"choose one of {MOTION_CUES}")
        _check(self.query_state in QUERY_STATES, c, "query_state", self.query_state,
               f"choose one of {QUERY_STATES}")

    @property
    def query_flag(self) -> bool:
        """True when the query-state embedding is an input (``query_state`` ``flag`` or ``flag_mask``)."""
        return self.query_state in ("flag", "flag_mask")

    @property
    def query_mask(self) -> bool:
        """True when never-seen queries are masked out of attention keys (``mask`` or ``flag_mask``)."""
        return self.query_state in ("mask", "flag_mask")

    def build(self):
        """The :class:`flowkit.model.generator.ContactFlowGenerator` this config describes."""
        from flowkit.model.generator import ContactFlowGenerator

        return ContactFlowGenerator(self)
