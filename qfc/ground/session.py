"""Zenoh sessions of qfc: embedded peer on loopback by default, or a client of a router.

Multicast scouting is always off (nothing leaves the endpoints named); peers still learn each other's
locators by gossip over the links they have, so a monitor connected to the companion also reaches the plant.
Settings come from ``configs/telemetry/default.toml`` (or ``--telemetry-config``) and the CLI options.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from qfc.config import ConfigError, Section, load_toml, resolve
from qfc.ground.keys import check_vehicle

DEFAULT_COMPANION_ENDPOINT = "tcp/127.0.0.1:7450"
ROLES = ("companion", "plant", "ground")
RETRY = {"period_init_ms": 200, "period_max_ms": 1000, "period_increase_factor": 2}  # connect/retry of every session
MODES = ("peer", "client")
PUBLISHERS = ("process", "thread")  # where the loop's samples are encoded and put (qfc/ground/publisher.py)


@dataclass
class SessionSettings:
    """Where one process's zenoh session listens and what it connects to."""

    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)

    def zenoh_config(self, router: bool = False):
        import zenoh

        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router" if router else self.mode))
        # A client cannot listen; peers and routers listen where told (nothing when empty).
        conf.insert_json5("listen/endpoints", json.dumps([] if self.mode == "client" and not router
                                                         else self.listen))
        conf.insert_json5("connect/endpoints", json.dumps(self.connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if not router:
            # Keep trying the endpoints in the background (the other side may start later, or come back), and
            # soon: a peer's links, and a client's router after it went away (zenoh's default for clients backs
            # off to 4 s: a restarted router got samples again up to 4 s after it was listening).
            conf.insert_json5("connect/retry", json.dumps(RETRY))
        return conf


def open_session(settings: SessionSettings, router: bool = False):
    """zenoh.open() with a one-line error naming the endpoints when it fails (e.g. the port is taken)."""
    import zenoh

    try:
        return zenoh.open(settings.zenoh_config(router))
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh {'router' if router else settings.mode} session (listen={settings.listen}, "
                          f"connect={settings.connect}) failed: {exc}") from None


@dataclass
class TelemetryConfig:
    """The [telemetry] settings: vehicle name, rates, queue, one SessionSettings per role, and where the samples
    are encoded and put: ``publisher = "process"`` (a process of its own, the default) or ``"thread"`` (a thread
    of the loop's process, which then shares its GIL)."""

    vehicle: str = "qball2"
    state_rate_hz: float = 100.0
    health_rate_hz: float = 10.0
    queue_length: int = 4096
    sessions: dict[str, SessionSettings] = field(default_factory=dict)
    source: str = ""
    publisher: str = "process"

    @classmethod
    def load(cls, name: str | Path = "default") -> TelemetryConfig:
        path = resolve(name, "telemetry")
        return cls.from_table(load_toml(path), str(path))

    @classmethod
    def from_table(cls, table: dict[str, Any], source: str) -> TelemetryConfig:
        root = Section(table, source).sub("telemetry")
        root.check_known({"vehicle", "mode", "state_rate_hz", "health_rate_hz", "queue_length", "publisher",
                          *ROLES})
        vehicle = root.string("vehicle", "qball2")
        try:
            check_vehicle(vehicle)
        except ValueError as exc:
            raise ConfigError(f"{root.where} vehicle: {exc}") from None
        mode = root.string("mode", "peer", choices=MODES)
        sessions = {}
        for role in ROLES:
            s = root.sub(role)
            s.check_known({"listen", "connect", "mode"})
            sessions[role] = SessionSettings(s.string("mode", mode, choices=MODES), _endpoints(s, "listen"),
                                             _endpoints(s, "connect"))
        return cls(vehicle, root.number("state_rate_hz", 100.0, lo=0.0, lo_open=True, hi=1000.0),
                   root.number("health_rate_hz", 10.0, lo=0.0, lo_open=True, hi=1000.0),
                   root.integer("queue_length", 4096, lo=1), sessions, source,
                   root.string("publisher", "process", choices=PUBLISHERS))

    def session(self, role: str, *, mode: str | None = None, listen: list[str] | None = None,
                connect: list[str] | None = None) -> SessionSettings:
        """This role's settings with the CLI's overrides (None = keep the config's)."""
        s = self.sessions.get(role, SessionSettings())
        if mode is not None:
            s = replace(s, mode=mode)
        if listen is not None:
            s = replace(s, listen=list(listen))
        if connect is not None:
            s = replace(s, connect=list(connect))
        return s


def _endpoints(s: Section, key: str) -> list[str]:
    value = s.table.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, str) and "/" in v for v in value):
        raise ConfigError(f"{s.where} {key}: must be a list of zenoh endpoints such as "
                          f"\"tcp/127.0.0.1:7450\", got {value!r}")
    return list(value)
