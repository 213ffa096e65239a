"""The companion's and the plant's telemetry publishers (keys and fields: qfc/telemetry/keys.py, README).

The control loop calls :class:`CompanionTelemetry` as a tap with each TickRecord. On most ticks it only
compares the sim time with the next decimation instant; on a state tick it copies the tick's arrays into one
flat row per vehicle (one ``np.concatenate``: the observer's estimate is a view of its state, so it must be
copied before the next tick) and hands it to a :class:`BackgroundQueue`; the worker thread turns rows into
JSON and puts them on zenoh. The loop never waits for zenoh.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from qfc.supervisor.modes import MODES
from qfc.telemetry import keys
from qfc.telemetry.mode import current_mode
from qfc.telemetry.queue import BackgroundQueue
from qfc.telemetry.session import SessionSettings, TelemetryConfig, open_session

# Flat row layout of one state tick: (key, field, width, getter over the TickRecord -> (N, width) or (N,)).
_LAYOUT: list[tuple[str, str, int, Callable[[Any], np.ndarray]]] = [
    ("state", "position", 3, lambda r: r.measurement.position),
    ("state", "attitude", 3, lambda r: r.measurement.eta1),
    ("reference", "position", 3, lambda r: r.reference.position),
    ("reference", "velocity", 3, lambda r: r.reference.velocity),
    ("reference", "acceleration", 3, lambda r: r.reference.acceleration),
    ("reference", "yaw", 1, lambda r: r.reference.yaw),
    ("reference", "yaw_rate", 1, lambda r: r.reference.yaw_rate),
    ("reference", "attitude", 3, lambda r: r.attitude_reference.angles),
    ("reference", "thrust", 1, lambda r: r.attitude_reference.thrust),
    ("estimate", "position", 3, lambda r: r.estimate.xi1),
    ("estimate", "velocity", 3, lambda r: r.estimate.xi2),
    ("estimate", "d_xi", 3, lambda r: r.estimate.xi3),
    ("estimate", "attitude", 3, lambda r: r.estimate.eta1),
    ("estimate", "rates", 3, lambda r: r.estimate.eta2),
    ("estimate", "d_eta", 3, lambda r: r.estimate.eta3),
    ("thrust", "thrust", 4, lambda r: r.rotors.thrust),
    ("thrust", "saturated", 1, lambda r: r.rotors.saturated),
    ("thrust", "u_z", 1, lambda r: r.wrench.thrust),
    ("thrust", "torque", 3, lambda r: r.wrench.torque),
]
_FD_LAYOUT: list[tuple[str, str, int, Callable[[Any], np.ndarray]]] = [
    ("residuals", "residuals", 4, lambda d: d.residuals),
    ("residuals", "filtered", 4, lambda d: d.filtered),
    ("fd", "detected", 1, lambda d: d.detected),
    ("fd", "alarms", 4, lambda d: d.alarms),
    ("fd", "fault_estimate", 4, lambda d: d.fault_estimate),
    ("fd", "loe_estimate", 4, lambda d: d.loe_estimate),
]
_SUPERVISOR_LAYOUT: list[tuple[str, str, int, Callable[[Any], np.ndarray]]] = [
    ("supervisor", "mode", 1, lambda r: r.decision.mode),
    ("supervisor", "failed_rotor", 1, lambda r: r.decision.failed_rotor),
    ("supervisor", "loe", 4, lambda r: r.decision.loe),
    ("supervisor", "margins", 3, lambda r: r.decision.margins),
]
_FAST_LAYOUT: list[tuple[str, str, int, Callable[[Any], np.ndarray]]] = [
    ("supervisor", "fast_loe", 4, lambda f: f.loe),
    ("supervisor", "fast_suspected", 4, lambda f: f.suspected),
    ("supervisor", "fast_statistic", 1, lambda f: f.statistic),
]
_BOOL_FIELDS = {("thrust", "saturated"), ("fd", "detected"), ("fd", "alarms"), ("supervisor", "fast_suspected")}
_TRUTH_FIELDS = [("position", 1, 4), ("velocity", 4, 7), ("attitude", 7, 10), ("rates", 10, 13),
                 ("thrust_cmd", 13, 17), ("thrust_delivered", 17, 21), ("loe", 21, 25), ("d_xi", 25, 28),
                 ("d_eta", 28, 31)]


def unpack_fields(fields: list[Any], layout, i: int, into: dict[str, dict[str, Any]]) -> None:
    """Vehicle i's values of one tick's ``[getter(record).tolist() for each layout entry]`` ->
    {key: {field: value}} (width-1 fields as scalars, boolean fields as bools)."""
    for (key, fieldname, _width, _getter), values in zip(layout, fields, strict=True):
        v: Any = values[i]
        if (key, fieldname) in _BOOL_FIELDS:
            v = bool(v) if not isinstance(v, list) else [bool(x) for x in v]
        into.setdefault(key, {})[fieldname] = v


class ZenohSink:
    """Owns one zenoh session: declared publishers per key (JSON), liveliness tokens, a queryable."""

    def __init__(self, settings: SessionSettings):
        import zenoh

        self._zenoh = zenoh
        self.settings = settings
        self.session = open_session(settings)
        self._publishers: dict[str, Any] = {}
        self._tokens: list[Any] = []
        self._queryables: list[Any] = []
        self.published = 0

    def declare_alive(self, key_expr: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key_expr))

    def declare_queryable(self, key_expr: str, answer: Callable[[], dict[str, Any]]) -> None:
        enc = self._zenoh.Encoding.APPLICATION_JSON

        def on_query(query) -> None:
            try:
                query.reply(key_expr, json.dumps(answer()), encoding=enc)
            except Exception as exc:
                query.reply_err(json.dumps({"error": repr(exc)}))

        self._queryables.append(self.session.declare_queryable(key_expr, on_query))

    def put(self, key_expr: str, sample: dict[str, Any]) -> None:
        pub = self._publishers.get(key_expr)
        if pub is None:
            z = self._zenoh
            # BLOCK: the worker thread, not the loop, waits when the network is congested; the bounded
            # queue in front of it is where samples are dropped (and counted).
            pub = self.session.declare_publisher(key_expr, encoding=z.Encoding.APPLICATION_JSON,
                                                 congestion_control=z.CongestionControl.BLOCK)
            self._publishers[key_expr] = pub
        pub.put(json.dumps(sample, allow_nan=True))
        self.published += 1

    def close(self) -> None:
        for obj in [*self._queryables, *self._tokens, *self._publishers.values()]:
            try:
                obj.undeclare()
            except Exception:
                pass
        self.session.close()


class _Decimator:
    """Sim-time decimation: due once per 1/rate seconds of the sample clock (the pose time stamps)."""

    def __init__(self, rate_hz: float):
        self.rate = rate_hz
        self.last = -1

    def due(self, t: float) -> bool:
        n = int(t * self.rate + 1e-6)
        if n > self.last:
            self.last = n
            return True
        return False


class CompanionTelemetry:
    """Tap of the companion's loop that publishes qfc/<vehicle>/{state,...,loop} (keys.py).

    ``companion`` (a qfc.loop.Companion, optional) provides loop health, wire counters and the armed state;
    with a supervisor in the stack, /mode reports its mode and /supervisor its decisions.
    """

    def __init__(self, stack, cfg: TelemetryConfig, settings: SessionSettings, vehicles: list[str] | None = None,
                 companion=None, sink: ZenohSink | None = None):
        self.stack = stack
        self.cfg = cfg
        self.vehicles = [keys.check_vehicle(v) for v in (vehicles or [cfg.vehicle])]
        if len(self.vehicles) != stack.n:
            raise ValueError(f"{len(self.vehicles)} vehicle names for {stack.n} vehicles")
        self.companion = companion
        self.sink = sink or ZenohSink(settings)
        self.queue = BackgroundQueue(self._publish, cfg.queue_length, poll_s=0.01, name="qfc-telemetry-companion")
        self.state_clock = _Decimator(cfg.state_rate_hz)
        self.health_clock = _Decimator(cfg.health_rate_hz)
        self._getters = [g for *_, g in _LAYOUT]
        self._fd_getters = [g for *_, g in _FD_LAYOUT]
        self.state_seq = 0
        self.health_seq = 0
        self.mode_seq = 0
        self.mode = ("disarmed", "waiting for the first pose", None)
        self.last_t: float | None = None
        self.diagnoser_name = getattr(stack, "modules", {}).get("diagnoser")
        self.thresholds = self._thresholds()
        for v in self.vehicles:
            self.sink.declare_alive(keys.alive_key(v))
            self.sink.declare_queryable(keys.status_key(v), self.status)
        if companion is not None:
            companion.taps.append(self)

    # ------------------------------------------------------------------ loop thread
    def __call__(self, record) -> None:
        t = record.measurement.t
        self.last_t = t
        if self.state_clock.due(t):
            fields = [g(record).tolist() for g in self._getters]
            d = record.diagnosis
            fd = [g(d).tolist() for g in self._fd_getters] if d is not None else None
            sup = None
            if record.decision is not None:
                f = record.fault_estimate
                sup = ([g(record).tolist() for *_, g in _SUPERVISOR_LAYOUT],
                       None if f is None else [g(f).tolist() for *_, g in _FAST_LAYOUT])
            self.queue.put(("state", t, time.time(), self.state_seq, fields, fd, sup))
            self.state_seq += 1
            mode = self._current_mode(t)
            if mode[:2] != self.mode[:2]:
                self.mode = mode
                self.queue.put(("mode", t, time.time(), self.mode_seq, mode))
                self.mode_seq += 1
        if self.health_clock.due(t):
            wall = time.time()
            self.queue.put(("mode", t, wall, self.mode_seq, self.mode))
            self.mode_seq += 1
            self.queue.put(("loop", t, wall, self.health_seq, None))
            self.health_seq += 1

    def _current_mode(self, t: float) -> tuple[str, str, float | None]:
        mode, reason = current_mode(self.stack, self.companion)
        return (mode, reason, t)

    # ------------------------------------------------------------------ worker thread
    def _thresholds(self) -> list[list[float]] | None:
        # The detection threshold of (40): the diagnoser's ``thresholds``, else its ``D`` (qfc/diagnosers).
        diagnoser = getattr(self.stack, "diagnoser", None)
        th = getattr(diagnoser, "thresholds", getattr(diagnoser, "D", None))
        if th is None:
            return None
        try:
            return np.broadcast_to(np.asarray(th, dtype=float), (self.stack.n, 4)).tolist()
        except ValueError:
            return None

    def _publish(self, batch: list[tuple]) -> None:
        for item in batch:
            kind, t, wall = item[0], item[1], item[2]
            for i, v in enumerate(self.vehicles):
                common = {"t": t, "wall": wall, "seq": item[3], "vehicle": v}
                if kind == "state":
                    out: dict[str, dict[str, Any]] = {}
                    unpack_fields(item[4], _LAYOUT, i, out)
                    out["thrust"]["t_max"] = float(self.stack.p.T_max)
                    if item[5] is not None:
                        unpack_fields(item[5], _FD_LAYOUT, i, out)
                        out["residuals"]["thresholds"] = self.thresholds[i] if self.thresholds else None
                    if item[6] is not None:
                        self._supervisor_fields(item[6], i, out)
                    for name, fields in out.items():
                        self.sink.put(keys.key(v, name), {**common, **fields})
                elif kind == "mode":
                    mode, reason, since = item[4]
                    armed = self.companion.armed if self.companion is not None else True
                    self.sink.put(keys.key(v, "mode"), {**common, "mode": mode, "armed": armed, "reason": reason,
                                                     "since": since, "diagnoser": self.diagnoser_name})
                elif kind == "loop":
                    self.sink.put(keys.key(v, "loop"), {**common, **self.loop_health()})

    @staticmethod
    def _supervisor_fields(sup: tuple, i: int, out: dict[str, dict[str, Any]]) -> None:
        decision, fast = sup
        unpack_fields(decision, _SUPERVISOR_LAYOUT, i, out)
        s = out["supervisor"]
        s["mode"] = MODES[int(s["mode"])]
        s["failed_rotor"] = int(s["failed_rotor"])
        s["margins"] = [None if not np.isfinite(m) else m for m in s["margins"]]
        if fast is None:
            s.update(fast_loe=None, fast_suspected=None, fast_statistic=None)
        else:
            unpack_fields(fast, _FAST_LAYOUT, i, out)

    def loop_health(self) -> dict[str, Any]:
        c = self.companion
        out: dict[str, Any] = {"saturated_ticks": int(self.stack.saturated_ticks),
                               "nonfinite_outputs": int(self.stack.nonfinite_outputs),
                               "telemetry": self.queue.counters()}
        if c is not None:
            lat = c.stats.latencies.recent() * 1e6
            out.update(ticks=c.stats.ticks, missed_deadlines=c.stats.missed, skipped_poses=c.stats.skipped_poses,
                       latency_us={"last": float(lat[-1]) if len(lat) else None,
                                   "median": float(np.median(lat)) if len(lat) else None,
                                   "p99": float(np.percentile(lat, 99)) if len(lat) else None,
                                   "max": float(lat.max()) if len(lat) else None,
                                   "window": int(len(lat)), "deadline": c.stats.period * 1e6},
                       wire=dict(c.endpoint.counters))
        else:
            out.update(ticks=self.state_seq, missed_deadlines=0, skipped_poses=0, latency_us={}, wire={})
        return out

    def status(self) -> dict[str, Any]:
        """Answer of the queryable qfc/<vehicle>/status."""
        mode, reason, since = self.mode
        return {"vehicles": self.vehicles, "t": self.last_t, "wall": time.time(),
                "config_source": getattr(self.stack, "source", None), "config": getattr(self.stack, "config", None),
                "modules": dict(getattr(self.stack, "modules", {})),
                "mode": {"mode": mode, "reason": reason, "since": since},
                "rates_hz": {"state": self.cfg.state_rate_hz, "health": self.cfg.health_rate_hz},
                "keys": [*keys.COMPANION_KEYS, *(keys.DIAGNOSER_KEYS if self.diagnoser_name else ()),
                         *(keys.SUPERVISOR_KEYS if getattr(self.stack, "supervisor", None) is not None else ())],
                "counters": {**self.loop_health(), "published": self.sink.published}}

    def summary(self) -> str:
        q = self.queue.counters()
        return (f"telemetry: {self.state_seq} state ticks, {self.health_seq} health ticks, {self.mode_seq} mode "
                f"samples; queued={q['queued']} dropped={q['dropped']} sink_errors={q['sink_errors']} "
                f"published={self.sink.published}")

    def close(self) -> None:
        if self.companion is not None and self in self.companion.taps:
            self.companion.taps.remove(self)
        self.queue.close()
        self.sink.close()


class PlantTelemetry:
    """The plant's ground truth on qfc/<vehicle>/truth (sitl.truthlog.COLUMNS, named), at the state rate."""

    def __init__(self, cfg: TelemetryConfig, settings: SessionSettings, vehicle: str | None = None,
                 sink: ZenohSink | None = None):
        self.vehicle = keys.check_vehicle(vehicle or cfg.vehicle)
        self.key = keys.key(self.vehicle, "truth")
        self.sink = sink or ZenohSink(settings)
        self.sink.declare_alive(keys.plant_alive_key(self.vehicle))
        self.queue = BackgroundQueue(self._publish, cfg.queue_length, poll_s=0.01, name="qfc-telemetry-plant")
        self.clock = _Decimator(cfg.state_rate_hz)
        self.seq = 0

    def after_step(self, plant) -> None:
        """Hook for sitl.server.PlantServer.after_step: called with the Plant after each step."""
        if self.clock.due(plant.t):
            self.queue.put((plant.t, time.time(), self.seq, plant.truth_row().tolist()))
            self.seq += 1

    def _publish(self, batch: list[tuple]) -> None:
        for t, wall, seq, row in batch:
            sample: dict[str, Any] = {"t": t, "wall": wall, "seq": seq, "vehicle": self.vehicle}
            for name, a, b in _TRUTH_FIELDS:
                sample[name] = row[a:b]
            sample["on_ground"] = bool(row[31])
            self.sink.put(self.key, sample)

    def summary(self) -> str:
        q = self.queue.counters()
        return (f"telemetry: {self.seq} truth samples; queued={q['queued']} dropped={q['dropped']} "
                f"sink_errors={q['sink_errors']} published={self.sink.published}")

    def close(self) -> None:
        self.queue.close()
        self.sink.close()
