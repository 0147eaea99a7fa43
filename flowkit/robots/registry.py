"""Registry of robot adapters by stable name (``dvrk``, ``lapsurgie``): the single source of truth.

Manifests and the CLI name robots only through it. Registering a name twice raises.
"""

from __future__ import annotations

from flowkit.errors import ConfigError
from flowkit.robots.base import Robot, RobotFeatures

_ROBOTS: dict[str, type[Robot]] = {}


def register_robot(cls: type[Robot]) -> type[Robot]:
    """Class decorator: register ``cls`` under ``cls.name``. Raises ConfigError if the name is taken."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{cls.__qualname__}: set a class attribute `name = '<robot>'` before registering")
    if name in _ROBOTS:
        raise ConfigError(f"robot {name!r} is already registered by {_ROBOTS[name].__module__}."
                          f"{_ROBOTS[name].__qualname__}; pick another name")
    _ROBOTS[name] = cls
    return cls


def robot_class(name: str) -> type[Robot]:
    """The class registered as ``name``; ConfigError lists the known robots."""
    _load_builtin()
    try:
        return _ROBOTS[name]
    except KeyError:
        raise ConfigError(f"unknown robot {name!r}; known robots: {sorted(_ROBOTS)}") from None


def get_robot(name: str, config=None, **overrides) -> Robot:
    """Build robot ``name``, e.g. ``get_robot("dvrk")`` or ``get_robot("lapsurgie", noise_std_mm=0.5)``.

    ``config``: a full config instance of the robot's ``config_class``; ``overrides``: fields passed to
    the config class (applied on top of ``config`` with ``dataclasses.replace`` when both are given).
    No simulator is needed; call ``robot.connect(client_id)`` to load it into pybullet.
    """
    import dataclasses

    cls = robot_class(name)
    cfg_cls = cls.config_class
    if config is None:
        try:
            config = cfg_cls(**overrides)
        except TypeError as e:
            fields = [f.name for f in dataclasses.fields(cfg_cls)]
            raise ConfigError(f"robot {name}: {e}; {cfg_cls.__name__} fields: {fields}") from None
    elif overrides:
        config = dataclasses.replace(config, **overrides)
    return cls(config)


def available_robots() -> list[str]:
    """Sorted names of the registered robots."""
    _load_builtin()
    return sorted(_ROBOTS)


def robot_features(name: str, **overrides) -> RobotFeatures:
    """Static features of robot ``name`` (with config ``overrides``), without any simulator."""
    return get_robot(name, **overrides).features


def _load_builtin() -> None:
    # Importing the embodiment packages registers them; lazy so `import flowkit.robots` stays light.
    import flowkit.robots.dvrk
    import flowkit.robots.lapsurgie  # noqa: F401
