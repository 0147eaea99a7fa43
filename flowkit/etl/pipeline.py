"""Pipelines: which implementation fills each stage slot, with which config (``pipelines/*.yaml``).

A pipeline file::

    name: default
    dataset: {horizon: 16}          # options for the dataset writer
    stages:
      rectify:   {impl: opencv, config: {alpha: 0.0}}
      disparity: {impl: sgbm, config: {num_disparities: 64}}

Stages run in file order; each stage's inputs must come earlier. Any value can be overridden from the
command line with ``--set disparity.num_disparities=96`` or ``--set disparity.impl=sgbm``.

``pixel_scale: {reference_width_px: 640}`` says that the stages' pixel lengths (windows and radii: each
config's ``pixel_fields``) are given for 640-pixel-wide images; the drivers scale them to
each episode's width (:meth:`Pipeline.at_image_width`). ``--set pixel_scale.reference_width_px=null`` makes
them absolute.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from flowkit.errors import ConfigError
from flowkit.etl.registry import get_stage
from flowkit.etl.stage import Stage, StageConfig
from flowkit.resources import data_dir

SPECIAL_INPUTS = ("frames", "prompts")
PIPELINES_DIR = data_dir("pipelines")


@dataclass(frozen=True)
class StageSpec:
    """One slot of a pipeline: the implementation class and its validated config."""

    name: str
    impl: str
    cls: type[Stage]
    config: StageConfig

    def build(self) -> Stage:
        """An instance of the implementation with this config."""
        return self.cls(self.config)


@dataclass(frozen=True)
class Pipeline:
    """An ordered, validated list of stages plus the dataset writer's options."""

    name: str
    stages: tuple[StageSpec, ...]
    dataset: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    reference_width_px: int | None = None
    """``pixel_scale.reference_width_px``: the image width at which the stages' pixel lengths
    (``StageConfig.pixel_fields``) are given; :meth:`at_image_width` scales them to the episode's images.
    None: pixel lengths are absolute."""

    def at_image_width(self, width_px: int) -> Pipeline:
        """The pipeline for images ``width_px`` wide: every stage's pixel lengths multiplied by
        ``width_px / reference_width_px`` (:meth:`StageConfig.at_pixel_scale`); ``self`` when there is no
        reference or the width is the reference. The drivers (the episode runner, the online driver) call
        it with the rectified image width, so the cache keys carry the scaled values."""
        if self.reference_width_px is None or int(width_px) == self.reference_width_px:
            return self
        if not int(width_px) > 0:
            raise ConfigError(f"pipeline {self.name!r}: image width must be > 0 pixels, got {width_px!r}")
        factor = int(width_px) / self.reference_width_px
        return dataclasses.replace(self, stages=tuple(
            dataclasses.replace(s, config=s.config.at_pixel_scale(factor)) for s in self.stages))

    @property
    def stage_names(self) -> list[str]:
        return [s.name for s in self.stages]

    def index(self, name: str) -> int:
        """Position of stage ``name``; a ConfigError lists the stages when it is not in the pipeline."""
        try:
            return self.stage_names.index(name)
        except ValueError:
            raise ConfigError(f"stage {name!r} is not in pipeline {self.name!r} ({self.source}); "
                              f"stages: {self.stage_names}") from None

    def resolved(self) -> dict[str, Any]:
        """The fully resolved pipeline (every config field), as saved next to the outputs."""
        return {
            "name": self.name,
            "source": self.source,
            "dataset": dict(self.dataset),
            "pixel_scale": {"reference_width_px": self.reference_width_px},
            "stages": {s.name: {"impl": s.impl, "version": s.cls.version, "config": s.config.to_dict()}
                       for s in self.stages},
        }


def find_pipeline(name_or_path: str | Path) -> Path:
    """A pipeline file by path, or by name in the project's ``pipelines/`` folder."""
    p = Path(name_or_path)
    if p.exists():
        return p
    cand = PIPELINES_DIR / f"{name_or_path}.yaml"
    if cand.exists():
        return cand
    known = sorted(x.stem for x in PIPELINES_DIR.glob("*.yaml")) if PIPELINES_DIR.exists() else []
    raise ConfigError(f"pipeline {name_or_path!r} not found: no such file, and not one of {known} in {PIPELINES_DIR}")


def load_pipeline(name_or_path: str | Path = "default", overrides: list[str] | tuple[str, ...] = ()) -> Pipeline:
    """Read a pipeline file, apply ``section.field=value`` overrides and validate every stage config."""
    path = find_pipeline(name_or_path)
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict) or not isinstance(raw.get("stages"), dict):
        raise ConfigError(f"{path}: expected a mapping with a 'stages' mapping; see pipelines/default.yaml")
    return pipeline_from_dict(raw, source=str(path), overrides=overrides)


def apply_overrides(raw: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Apply ``stage.field=value`` / ``stage.impl=name`` / ``dataset.field=value`` to a raw pipeline dict.

    ``stage.impl=name`` that changes a stage's implementation keeps only the pipeline file's config fields that
    the new implementation also has (``--set disparity.impl=raft`` on the default pipeline drops SGBM's
    ``block_size``, ``mode``, ...; the new one's defaults apply); fields given by ``--set`` are always kept, so a
    field the new implementation lacks is still refused by name.
    """
    raw = copy.deepcopy(raw)
    explicit: dict[str, set[str]] = {}
    file_impl = {name: (entry or {}).get("impl") for name, entry in (raw.get("stages") or {}).items()}
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"override {item!r}: expected SECTION.FIELD=VALUE, e.g. disparity.num_disparities=96")
        lhs, value_text = item.split("=", 1)
        section, fieldname = lhs.split(".", 1)
        try:
            value = yaml.safe_load(value_text) if value_text != "" else ""
        except yaml.YAMLError:
            value = value_text
        if section in ("dataset", "pixel_scale"):
            raw.setdefault(section, {})[fieldname] = value
            continue
        stages = raw.setdefault("stages", {})
        if section not in stages:
            raise ConfigError(f"override {item!r}: stage {section!r} is not in the pipeline; stages: {list(stages)}")
        entry = stages[section] or {}
        if fieldname == "impl":
            get_stage(section, str(value))  # an unknown impl is refused here, naming the known ones
            entry["impl"] = value
        else:
            entry.setdefault("config", {})[fieldname] = value
            explicit.setdefault(section, set()).add(fieldname)
        stages[section] = entry
    # Once, against each stage's final impl: a file's fields stay only where the impl is still the file's or the
    # new impl has them too (switching away and back keeps the file's values).
    for section, entry in raw.get("stages", {}).items():
        if not entry or entry.get("impl") == file_impl.get(section) or not entry.get("config"):
            continue
        new_fields = {f.name for f in dataclasses.fields(get_stage(section, str(entry["impl"])).config_cls)}
        keep = new_fields | explicit.get(section, set())
        entry["config"] = {k: v for k, v in entry["config"].items() if k in keep}
    return raw


def pipeline_from_dict(raw: dict[str, Any], *, source: str = "<memory>",
                       overrides: list[str] | tuple[str, ...] = ()) -> Pipeline:
    """Build and validate a :class:`Pipeline` from its dict form (as in the YAML file)."""
    raw = apply_overrides(raw, overrides)
    specs: list[StageSpec] = []
    seen: list[str] = []
    for name, entry in raw["stages"].items():
        entry = entry or {}
        if not isinstance(entry, dict) or "impl" not in entry:
            raise ConfigError(f"{source}: stages.{name} needs an 'impl' (e.g. impl: sgbm)")
        cls = get_stage(name, str(entry["impl"]))
        config = cls.config_cls.from_dict(entry.get("config"), where=f"{source}: stages.{name}.config")
        for inp in cls.inputs:
            if inp not in SPECIAL_INPUTS and inp not in seen:
                raise ConfigError(f"{source}: stage {name} ({entry['impl']}) reads {inp!r}, which must come "
                                  f"earlier in the pipeline; order: {list(raw['stages'])}")
        specs.append(StageSpec(name=name, impl=str(entry["impl"]), cls=cls, config=config))
        seen.append(name)
    return Pipeline(name=str(raw.get("name", Path(source).stem)), stages=tuple(specs),
                    dataset=dict(raw.get("dataset") or {}), source=source,
                    reference_width_px=_reference_width(raw.get("pixel_scale"), source))


def _reference_width(section: Any, source: str) -> int | None:
    """``pixel_scale: {reference_width_px: W}`` (W > 0, or null for absolute pixel lengths)."""
    if section is None:
        return None
    if not isinstance(section, dict) or set(section) - {"reference_width_px"}:
        raise ConfigError(f"{source}: pixel_scale must be a mapping with only reference_width_px "
                          f"(e.g. pixel_scale: {{reference_width_px: 640}}), got {section!r}")
    w = section.get("reference_width_px")
    if w is None:
        return None
    if isinstance(w, bool) or not isinstance(w, int) or w <= 0:
        raise ConfigError(f"{source}: pixel_scale.reference_width_px must be a positive integer (pixels) or null, "
                          f"got {w!r}")
    return w
