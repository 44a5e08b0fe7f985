"""Backends by name: ``register("vehicle", "pymavlink")(cls)`` and ``create("vehicle", name, **cfg)``.

Config names a backend; adding one is a class plus a ``register`` line (or an entry point in the
``aerograsp.drivers.<family>`` group). :func:`from_config` builds the backend a config section
names (``section.backend``) through the class's ``from_config(section, **context)``.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib import import_module
from importlib.metadata import entry_points
from typing import Any, TypeVar

from bridge.errors import ConfigError

T = TypeVar("T")

_REGISTRY: dict[str, dict[str, type[Any]]] = {"vehicle": {}, "arm": {}, "mocap": {}}

# Built-in backends, imported lazily so that e.g. a mocap-only tool never loads mavsdk.
_BUILTIN: dict[str, dict[str, str]] = {
    "vehicle": {
        "pymavlink": "drivers.vehicle.pymavlink_backend",
        "mavsdk": "drivers.vehicle.mavsdk_backend",
    },
    "arm": {
        "dynamixel": "drivers.arm.dynamixel.backend",
        "can": "drivers.arm.can.backend",
    },
    "mocap": {"zenoh": "drivers.mocap.zenoh_backend"},
}


def register(family: str, name: str) -> Callable[[type[T]], type[T]]:
    def deco(cls: type[T]) -> type[T]:
        _REGISTRY.setdefault(family, {})[name] = cls
        return cls

    return deco


def lookup(family: str, name: str) -> type[Any]:
    if family not in _REGISTRY:
        raise ConfigError(f"unknown driver family {family!r}")
    reg = _REGISTRY[family]
    if name not in reg:
        mod = _BUILTIN.get(family, {}).get(name)
        if mod is not None:
            import_module(mod)
        else:
            for ep in entry_points(group=f"aerograsp.drivers.{family}"):
                if ep.name == name:
                    reg[name] = ep.load()
    if name not in reg:
        known = sorted(set(reg) | set(_BUILTIN.get(family, {})))
        raise ConfigError(f"{family} backend {name!r} is unknown (known: {', '.join(known)})")
    return reg[name]


def create(family: str, name: str, **kwargs: Any) -> Any:
    return lookup(family, name)(**kwargs)


def from_config(family: str, section: Any, **context: Any) -> Any:
    """The ``family`` backend named by ``section.backend``, built by its classmethod
    ``from_config(section, **context)`` (context: what is not in the section, e.g. the clock)."""
    name = getattr(section, "backend", None)
    if not isinstance(name, str):
        raise ConfigError(f"{family}: the config section names no backend")
    cls = lookup(family, name)
    build = getattr(cls, "from_config", None)
    if build is None:
        raise ConfigError(
            f"{family} backend {name!r} cannot be built from its config section "
            "(it has no from_config classmethod)"
        )
    return build(section, **context)
