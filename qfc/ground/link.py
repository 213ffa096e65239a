"""The ground side of the telemetry: a zenoh session that hands every qfc/<vehicle>/** sample and every
liveliness change to callbacks (used by ``qfc monitor``, ``qfc record`` and the tests).

Callbacks run on zenoh's threads: they must be quick (store the sample, append to a list).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

from qfc.ground import keys
from qfc.ground.session import SessionSettings, open_session

SampleCallback = Callable[[str, dict[str, Any], float], None]  # (key name, sample, wall time received)
AliveCallback = Callable[[str, bool, float], None]  # (token key name, alive, wall time)


class GroundLink:
    def __init__(self, settings: SessionSettings, vehicle: str, on_sample: SampleCallback,
                 on_alive: AliveCallback | None = None, include_raw: bool = False):
        import zenoh

        self._zenoh = zenoh
        self.vehicle = keys.check_vehicle(vehicle)
        self.on_sample = on_sample
        self.on_alive = on_alive
        self.include_raw = include_raw
        self.received = 0
        self.undecodable = 0
        self.session = open_session(settings)
        self._subs = [self.session.declare_subscriber(keys.key(self.vehicle, "**"), self._sample)]
        if on_alive is not None:
            self._subs.append(self.session.liveliness().declare_subscriber(
                keys.key(self.vehicle, "**"), self._alive, history=True))

    def _sample(self, sample) -> None:
        now = time.time()
        name = keys.name_of(str(sample.key_expr))
        try:
            data = json.loads(sample.payload.to_bytes())
        except (ValueError, UnicodeDecodeError):
            self.undecodable += 1
            return
        self.received += 1
        if self.include_raw:
            data["_encoding"] = str(sample.encoding)
        self.on_sample(name, data, now)

    def _alive(self, sample) -> None:
        alive = sample.kind == self._zenoh.SampleKind.PUT
        assert self.on_alive is not None
        self.on_alive(keys.name_of(str(sample.key_expr)), alive, time.time())

    def query_status(self, timeout: float = 2.0) -> dict[str, Any] | None:
        """The companion's qfc/<vehicle>/status, or None when nobody answers in ``timeout``."""
        for reply in self.session.get(keys.status_key(self.vehicle), timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return None
        return None

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        self.session.close()
