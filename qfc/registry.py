"""Modules by name: configs say ``type = "ftsmo"`` and the loop asks the registry to build it.

A module registers itself with ``@register(kind, name)`` and provides
``from_config(section, params, n_vehicles, dt)`` (a trajectory: ``from_config(section, n_vehicles)``). What the
loop calls on a module of each kind is that kind's Protocol in qfc/contracts.py. Later observers, diagnosers,
supervisors and controllers plug in here without touching the loop.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from qfc.config import ConfigError, Section

KINDS = ("trajectory", "observer", "diagnoser", "fault_estimator", "supervisor", "position_controller",
         "attitude_controller", "allocation")
OPTIONAL_KINDS = ("diagnoser", "fault_estimator", "supervisor")  # a config may leave these out
_REGISTRY: dict[str, dict[str, type]] = {k: {} for k in KINDS}


def register(kind: str, name: str) -> Callable[[type], type]:
    if kind not in _REGISTRY:
        raise KeyError(f"unknown module kind {kind!r}")

    def deco(cls: type) -> type:
        _REGISTRY[kind][name] = cls
        return cls

    return deco


def names(kind: str) -> list[str]:
    _load_builtin()
    return sorted(_REGISTRY[kind])


def build(kind: str, section: Section, *args: Any) -> Any:
    _load_builtin()
    name = section.string("type")
    cls = _REGISTRY[kind].get(name)
    if cls is None:
        raise ConfigError(f"{section.where} type: unknown {kind} {name!r} (known: {', '.join(names(kind))})")
    return cls.from_config(section, *args)


def _load_builtin() -> None:
    # Importing the packages runs their @register decorators.
    import importlib

    for package in ("qfc.allocation", "qfc.controllers", "qfc.observers", "qfc.trajectory", "qfc.diagnosers",
                    "qfc.supervisor"):
        try:
            importlib.import_module(package)
        except ModuleNotFoundError as exc:
            if exc.name != package:
                raise
