"""Coercion of YAML / CLI values to a config field's annotated type, shared by every config base.

:class:`flowkit.etl.stage.StageConfig` and :class:`flowkit.model.config.Config` both build frozen
dataclasses from plain mappings (``from_dict``); this module is the one place that turns the plain values
into the annotated types, so the two cannot drift apart:

- ``X | None`` / ``Optional[X]``: None stays None, otherwise the first member that accepts the value.
- ``Literal[...]``: the value must be one of the listed ones.
- a nested config (a class with ``from_dict(values, where=...)``): built from a mapping.
- ``tuple[T, ...]`` / ``tuple[A, B]``: from a list, a tuple or a ``"320x240"`` / ``"1,2"`` string,
  elements coerced.
- ``bool``: true/false (or the strings true/false/yes/no/1/0, as CLI options arrive).
- ``int`` / ``float``: numbers (or numeric strings); ``int`` refuses non-integral values, both refuse bools.
- ``str``: strings only.

Every refusal raises :class:`flowkit.errors.ConfigError` naming ``where`` (e.g. ``x.yaml: model.width``).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from typing import Any

from flowkit.errors import ConfigError


def build_config(cls: type, values: Mapping[str, Any] | None, where: str) -> Any:
    """``cls(**values)`` for a config dataclass, every value coerced to its field's annotated type.

    Unknown fields, a non-mapping and values the dataclass refuses raise :class:`ConfigError` naming
    ``where`` (e.g. ``pipelines/default.yaml: stages.disparity``). The body of every ``from_dict``.
    """
    if values is not None and not isinstance(values, Mapping):
        raise ConfigError(f"{where}: expected a mapping of fields for {cls.__name__}, got {values!r}")
    values = dict(values or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown} for {cls.__name__}; known fields: {sorted(known)}")
    hints = typing.get_type_hints(cls)
    coerced = {k: coerce_value(v, hints.get(k), f"{where}.{k}") for k, v in values.items()}
    try:
        return cls(**coerced)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def coerce_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` converted to the annotated type ``hint`` (see the module docstring); ``where`` names the field."""
    if hint is None or hint is Any:
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return coerce_value(value, a, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: cannot use {value!r} as {hint}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: expected one of {list(args)}, got {value!r}")
        return value
    if isinstance(hint, type) and callable(getattr(hint, "from_dict", None)):  # a nested config
        if isinstance(value, hint):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping of {hint.__name__} fields, got {value!r}")
        return hint.from_dict(value, where=where)
    if origin is tuple:
        if isinstance(value, str):
            value = [v for v in value.replace("x", ",").split(",") if v.strip()]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce_value(v, args[0], where) for v in value)
        if args and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}: {value!r}")
        return tuple(coerce_value(v, a, where) for v, a in zip(value, args or [None] * len(value), strict=True))
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if hint is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            return int(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected an integer, got {value!r}") from None
    if hint is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected a number, got {value!r}") from None
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return value


__all__ = ["coerce_value"]
