"""Registry of stage implementations, keyed by ``(slot, impl)`` such as ``("disparity", "sgbm")``.

The registry is the single source of truth: pipelines, the CLI and manifests name implementations only
through it. Registering a name twice raises.
"""

from __future__ import annotations

from flowkit.errors import ConfigError
from flowkit.etl.stage import Stage

_STAGES: dict[tuple[str, str], type[Stage]] = {}


def register_stage(cls: type[Stage]) -> type[Stage]:
    """Class decorator: register a stage implementation under ``(cls.name, cls.impl)``."""
    key = (cls.name, cls.impl)
    if key in _STAGES and _STAGES[key] is not cls:
        raise ValueError(f"stage {cls.name}: {cls.impl} is already registered by {_STAGES[key].__qualname__}")
    _STAGES[key] = cls
    return cls


def get_stage(name: str, impl: str) -> type[Stage]:
    """The implementation registered as ``name: impl``; a :class:`ConfigError` lists the known ones."""
    _load_builtin()
    try:
        return _STAGES[(name, impl)]
    except KeyError:
        known = sorted(i for (n, i) in _STAGES if n == name)
        if not known:
            slots = sorted({n for (n, _) in _STAGES})
            raise ConfigError(f"unknown stage {name!r}; known stages: {slots}") from None
        raise ConfigError(f"unknown implementation {impl!r} for stage {name!r}; known: {known}") from None


def available(name: str | None = None) -> list[tuple[str, str]]:
    """Registered ``(slot, impl)`` pairs, optionally for one slot."""
    _load_builtin()
    return sorted(k for k in _STAGES if name is None or k[0] == name)


def _load_builtin() -> None:
    # Importing the stage modules registers them; kept lazy so `import flowkit` stays light.
    import flowkit.etl.stages  # noqa: F401
