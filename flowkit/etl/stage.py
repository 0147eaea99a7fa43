"""The stage contract of flowkit's extraction pipeline.

A stage is a named slot of the pipeline (``disparity``) filled by a registered implementation
(``sgbm``). An implementation declares a ``version``, a frozen config dataclass, the upstream stages it
reads and the arrays it writes. Stages are pure: they take arrays and a config and return arrays; the
runner (:mod:`flowkit.etl.runner`) owns reading inputs, caching, atomic writes, progress and parallelism.

Two shapes of stage exist:

- :class:`EpisodeStage` maps whole-episode arrays to whole-episode arrays (small: tracks, contact).
- :class:`FrameStage` maps a stream of per-frame inputs to a stream of per-frame outputs; the runner
  appends each yielded frame to the stage's ``(T, ...)`` ``.npy`` file, hashing it as it is written
  (:class:`flowkit.etl.cache.FrameFile`), so a long video's outputs never sit in memory.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from flowkit.config_coerce import build_config
from flowkit.errors import ConfigError

Arrays = dict[str, np.ndarray]


@dataclass(frozen=True, kw_only=True)
class StageConfig:
    """Base of every stage's frozen config. Subclasses validate their fields in ``__post_init__``.

    Field docstrings (a string literal right after the field) are the ``--help`` text. A config holds only
    JSON-serialisable values (numbers, strings, bools, tuples, None) so it can be hashed into a cache key.
    """

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON-serialisable values (tuples become lists)."""

        def plain(v: Any) -> Any:
            if isinstance(v, tuple | list):
                return [plain(x) for x in v]
            if isinstance(v, dict):
                return {str(k): plain(x) for k, x in v.items()}
            return v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None, *, where: str = "config") -> StageConfig:
        """Build from a mapping (e.g. a YAML section); unknown or mistyped fields raise :class:`ConfigError`.

        ``where`` names the source for the message, e.g. ``pipelines/default.yaml: stages.disparity``.
        """
        return build_config(cls, values, where)

    def replace(self, **changes: Any) -> StageConfig:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    #: Fields that are lengths in image pixels, tuned at the pipeline's ``pixel_scale.reference_width_px``,
    #: which :meth:`at_pixel_scale` scales with the image (a subclass lists them; the rest are left alone).
    pixel_fields: ClassVar[tuple[str, ...]] = ()

    def at_pixel_scale(self, factor: float) -> StageConfig:
        """A copy whose :attr:`pixel_fields` are multiplied by ``factor`` (the image width over the reference
        width): floats exactly, integers rounded half up (at least 1), window sides (names with ``win_size``)
        to the smallest odd number covering the scaled side (at least 3). A value <= 0 (off, or "under the
        mask only") is kept. ``factor`` 1 returns ``self``."""
        if not factor > 0:
            raise ValueError(f"at_pixel_scale: factor must be > 0, got {factor!r}")
        if factor == 1.0 or not self.pixel_fields:
            return self
        changes: dict[str, Any] = {}
        for name in self.pixel_fields:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or v <= 0:
                continue
            if isinstance(v, float):
                changes[name] = float(v * factor)
            elif "win_size" in name:  # the smallest odd side that covers the scaled window
                changes[name] = max(3, 2 * math.ceil((v * factor - 1) / 2) + 1)
            else:  # rounded half up
                changes[name] = max(1, math.floor(v * factor + 0.5))
        return self.replace(**changes)


@dataclass
class StageOutput:
    """What a stage returns besides its arrays: JSON-serialisable metadata and warnings for the user."""

    meta: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


class Stage(ABC):
    """Base of every stage implementation. Subclasses set the class variables and register themselves.

    Class variables:
        name: the pipeline slot (``"disparity"``); impl: the implementation (``"sgbm"``), stable, written
        into every manifest; version: bump when outputs change for the same config; config_cls: the frozen
        config dataclass; inputs: upstream slots whose outputs are read (``"frames"`` is the rectified
        stereo frame stream the runner provides, ``"prompts"`` the frame-0 prompts in ``ctx.prompts``);
        optional_inputs: slots read when the pipeline has them (e.g. masks as a disparity region of
        interest); outputs: names of the arrays written.
    """

    name: ClassVar[str]
    impl: ClassVar[str]
    version: ClassVar[str]
    config_cls: ClassVar[type[StageConfig]]
    inputs: ClassVar[tuple[str, ...]] = ()
    optional_inputs: ClassVar[tuple[str, ...]] = ()
    outputs: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: StageConfig | None = None):
        self.config = config if config is not None else self.config_cls()
        if not isinstance(self.config, self.config_cls):
            raise ConfigError(
                f"stage {self.name}: {self.impl} expects {self.config_cls.__name__}, "
                f"got {type(self.config).__name__}"
            )


    def external_files(self, ctx: Any) -> list[Path]:
        """Files outside the pipeline's arrays that this stage reads for the episode (e.g. a recorded camera
        pose stream): the runner puts their sha256 into the stage's cache key, so editing one recomputes the
        stage. Default: none."""
        return []

    def online_problem(self) -> str | None:
        """Why this configured stage cannot run in the online driver at all, with the fix (a live stream has no
        recording beside it; ``batch_size > 1`` reads frames ahead); None otherwise. Whole-episode stages
        that simply run offline return None: the driver leaves them out. Default: None."""
        return None

    def reads_frames(self) -> bool:
        """Whether the runner must decode and rectify frames for this stage (``"frames"`` in inputs)."""
        return "frames" in self.inputs


class EpisodeStage(Stage):
    """A stage over whole-episode arrays."""

    @abstractmethod
    def process(self, ctx: Any, inputs: Mapping[str, Arrays]) -> tuple[Arrays, StageOutput]:
        """Compute this stage's arrays.

        ``ctx`` is the :class:`flowkit.etl.context.EpisodeContext` (calibration, rectification, prompts,
        fps, frame count); ``inputs[slot][array]`` are upstream arrays (read-only, possibly memory-mapped).
        Returns the arrays named in ``outputs`` and a :class:`StageOutput`.
        """


class FrameStage(Stage):
    """A stage over a stream of frames; per-frame outputs are stacked by the runner into ``(T, ...)``."""

    @abstractmethod
    def process_frames(
        self, ctx: Any, inputs: Mapping[str, Arrays], frames: Iterator[Arrays]
    ) -> Iterator[Arrays]:
        """Yield one dict of per-frame arrays (the names in ``outputs``) for each item of ``frames``.

        Each item of ``frames`` holds ``left``/``right`` (rectified RGB uint8, (H, W, 3)) when the stage
        lists ``"frames"`` among its inputs, and the frame's slice ``<slot>.<array>`` of every per-frame
        upstream array it reads. Every frame's arrays must have the same shapes and dtypes.
        """

    def finalize(self, ctx: Any) -> tuple[Arrays, StageOutput]:
        """Whole-episode arrays and metadata to add after the last frame (default: none)."""
        return {}, StageOutput()
