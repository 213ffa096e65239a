"""The companion's and the plant's telemetry publishers (keys and fields: qfc/ground/keys.py, README).

The control loop calls :class:`CompanionTelemetry` as a tap with each TickRecord. On most ticks it only
compares the sim time with the next decimation instant; on a state tick it copies the tick's arrays (the
observer's estimate is a view of its state, so it must be copied before the next tick) and hands them over
without waiting. Where they go is ``[telemetry] publisher``:

- ``"process"`` (the default): one flat float64 row for all vehicles goes down a non-blocking pipe to the
  publisher's own process (qfc/ground/process.py, qfc/ground/worker.py), which owns the zenoh session,
  encodes JSON and puts: nothing of it holds the loop's GIL.
- ``"thread"``: the arrays' ``tolist()`` go into a :class:`BackgroundQueue`, whose thread in the loop's process
  encodes and puts (it holds the GIL while it does: the loop thread waits for it, up to the switch interval).

Both put the same samples (the functions below build them for both). The loop never waits for zenoh.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from qfc.ground import keys
from qfc.ground.mode import current_mode
from qfc.ground.queue import BackgroundQueue
from qfc.ground.session import SessionSettings, TelemetryConfig, open_session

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
_F64 = np.dtype(np.float64)  # an array whose dtype is this one goes into a row as it is
_BOOL_FIELDS = {("thrust", "saturated"), ("fd", "detected"), ("fd", "alarms"), ("supervisor", "fast_suspected")}
_TRUTH_FIELDS = [("position", 1, 4), ("velocity", 4, 7), ("attitude", 7, 10), ("rates", 10, 13),
                 ("thrust_cmd", 13, 17), ("thrust_delivered", 17, 21), ("loe", 21, 25), ("d_xi", 25, 28),
                 ("d_eta", 28, 31)]


def unpack_fields(fields: list[Any], layout: Sequence[tuple], i: int, into: dict[str, dict[str, Any]]) -> None:
    """Vehicle i's values of one tick's ``[getter(record).tolist() for each layout entry]`` ->
    {key: {field: value}} (width-1 fields as scalars, boolean fields as bools). (The thread's path.)"""
    for entry, values in zip(layout, fields, strict=True):
        key, fieldname = entry[0], entry[1]
        v: Any = values[i]
        if (key, fieldname) in _BOOL_FIELDS:
            v = bool(v) if not isinstance(v, list) else [bool(x) for x in v]
        into.setdefault(key, {})[fieldname] = v


def unpack_row(row: Sequence[float], layout: Sequence[tuple], into: dict[str, dict[str, Any]], n: int = 1,
               i: int = 0) -> None:
    """Vehicle i's values of a flat field-major row of n vehicles (each layout field's n x ``width`` values in
    turn) -> {key: {field: value}}, as :func:`unpack_fields` gives them. (The process's path.)"""
    off = 0
    for entry in layout:
        key, fieldname, width = entry[0], entry[1], entry[2]
        a = off + i * width
        v: Any = row[a] if width == 1 else list(row[a:a + width])
        if (key, fieldname) in _BOOL_FIELDS:
            v = bool(v) if width == 1 else [bool(x) for x in v]
        into.setdefault(key, {})[fieldname] = v
        off += n * width


def finish_state(out: dict[str, dict[str, Any]], t_max: float, thresholds: list[float] | None, has_fd: bool,
                 has_supervisor: bool, has_fast: bool, modes: Sequence[str]) -> None:
    """What a state tick's samples add to the unpacked fields: T_max, the thresholds D (40), the supervisor's
    mode by name, its failed rotor as an integer, non-finite margins as null, null fast-estimator fields."""
    out["thrust"]["t_max"] = t_max
    if has_fd:
        out["residuals"]["thresholds"] = thresholds
    if has_supervisor:
        s = out["supervisor"]
        s["mode"] = modes[int(s["mode"])]
        s["failed_rotor"] = int(s["failed_rotor"])
        s["margins"] = [None if not math.isfinite(m) else m for m in s["margins"]]
        if not has_fast:
            s.update(fast_loe=None, fast_suspected=None, fast_statistic=None)


def recent_latencies(record) -> tuple[bytes, int]:
    """A qfc.timing.LatencyRecord's recent latencies as cheaply as the loop thread can take them: its ring of the
    last ``RECENT`` as it lies and how many were added (0.3 us; ``recent()``, which puts them in order, takes
    12 us on a slow machine, on every health tick); :func:`in_order` orders them on the publisher's side. A
    record without that ring gives ``recent()`` (count -1: in order already)."""
    ring = getattr(record, "_ring", None)
    if isinstance(ring, np.ndarray) and ring.dtype == np.float64 and len(ring) == getattr(record, "RECENT", -1):
        return ring.tobytes(), int(record.n)
    return np.asarray(record.recent(), dtype=np.float64).tobytes(), -1


def in_order(ring: bytes, n: int) -> np.ndarray:
    """The recent latencies (s), oldest first, from :func:`recent_latencies` (as LatencyRecord.recent)."""
    values = np.frombuffer(ring, dtype=np.float64)
    if n < 0:
        return values
    if n < len(values):
        return values[:n]
    return np.roll(values, -(n % len(values)))


def finish_health(base: dict[str, Any], latencies_us: np.ndarray | None, deadline_us: float | None) -> dict[str, Any]:
    """The ``loop`` key's fields: ``base`` with ``latency_us`` (last, median, p99, max of the recent latencies)."""
    out = dict(base)
    if deadline_us is not None:
        lat = latencies_us if latencies_us is not None else np.zeros(0)
        n = len(lat)
        out["latency_us"] = {"last": float(lat[-1]) if n else None, "median": float(np.median(lat)) if n else None,
                             "p99": float(np.percentile(lat, 99)) if n else None,
                             "max": float(lat.max()) if n else None, "window": int(n), "deadline": deadline_us}
    return out


def status_answer(static: dict[str, Any], t: float | None, mode: tuple[str, str, float | None],
                  counters: dict[str, Any]) -> dict[str, Any]:
    """The status queryable's answer from its static part (:meth:`CompanionTelemetry.status_static`)."""
    name, reason, since = mode
    return {"vehicles": static["vehicles"], "t": t, "wall": time.time(), "config_source": static["config_source"],
            "config": static["config"], "modules": static["modules"],
            "mode": {"mode": name, "reason": reason, "since": since}, "rates_hz": static["rates_hz"],
            "keys": static["keys"], "counters": counters}


def truth_sample(common: dict[str, Any], row: list[float]) -> dict[str, Any]:
    """qfc/<vehicle>/truth from sitl's truth row (sitl.truthlog.COLUMNS)."""
    sample = dict(common)
    for name, a, b in _TRUTH_FIELDS:
        sample[name] = row[a:b]
    sample["on_ground"] = bool(row[31])
    return sample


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
    with a supervisor in the stack, /mode reports its mode and /supervisor its decisions. ``cfg.publisher``
    chooses where the samples are encoded and put (the module's docstring); a ``sink`` given (tests) is always
    fed by the thread. ``queue`` is the hand-off (its counters are the ``loop`` key's ``telemetry``), ``sink``
    what puts (``published``); with the process, ``worker`` is both (qfc.ground.process.PublisherProcess).
    """

    def __init__(self, stack, cfg: TelemetryConfig, settings: SessionSettings, vehicles: list[str] | None = None,
                 companion=None, sink: ZenohSink | None = None):
        from qfc.supervisor.modes import MODES  # here: the worker process imports this module, not the stack

        self.stack = stack
        self.cfg = cfg
        self.vehicles = [keys.check_vehicle(v) for v in (vehicles or [cfg.vehicle])]
        if len(self.vehicles) != stack.n:
            raise ValueError(f"{len(self.vehicles)} vehicle names for {stack.n} vehicles")
        self.companion = companion
        self.modes = MODES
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
        self.process = sink is None and getattr(cfg, "publisher", "thread") == "process"
        self.worker = None
        self._row_error = False
        if self.process:
            from qfc.ground import process

            self._proc = process
            self._rows = self._row_layouts()
            init = {"role": "companion", "settings": asdict(settings), "vehicles": self.vehicles,
                    "layouts": {flags: [e[:3] for e in layout] for flags, (layout, _, _) in self._rows.items()},
                    "t_max": float(stack.p.T_max), "thresholds": self.thresholds, "diagnoser": self.diagnoser_name,
                    "modes": list(MODES), "t": None, "mode": self.mode,
                    # as the thread's queryable would encode it (and picklable whatever the config holds)
                    "static": json.loads(json.dumps(self.status_static(), default=str)),
                    "health": self._health_parts()}
            self.worker = process.PublisherProcess(init, cfg.queue_length, name="qfc-telemetry-companion")
            self.queue = self.sink = self.worker
        else:
            self.sink = sink or ZenohSink(settings)
            self.queue = BackgroundQueue(self._publish, cfg.queue_length, poll_s=0.01,
                                         name="qfc-telemetry-companion")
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
            if self.process:
                self._hand_row(record, t)
            else:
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
                self._hand_mode(t, time.time())
        if self.health_clock.due(t):
            wall = time.time()
            self._hand_mode(t, wall)
            if self.process:
                self.queue.put(self._proc.pickled(self._proc.LOOP, (t, wall, self.health_seq, *self._health_parts())))
            else:
                self.queue.put(("loop", t, wall, self.health_seq, None))
            self.health_seq += 1
        if self.process and self.worker.pending:
            self.worker.flush()  # one write (writev) for what this tick handed over

    def _hand_mode(self, t: float, wall: float) -> None:
        if self.process:
            armed = self.companion.armed if self.companion is not None else True
            self.queue.put(self._proc.pickled(self._proc.MODE, (t, wall, self.mode_seq, self.mode, armed)))
        else:
            self.queue.put(("mode", t, wall, self.mode_seq, self.mode))
        self.mode_seq += 1

    def _hand_row(self, record, t: float) -> None:
        """The process's hand-off of a state tick: one frame. The row is field-major: each field's (N, width)
        values in turn, as float64 bytes (a float64 array's as they are; any other dtype cast: bools and
        integers as 0/1 and small integers). About 17 us for the 32 fields of the default companion on a slow
        machine, against 14 us for the thread's ``tolist()`` (``np.asarray(a, np.float64)`` took 27 us)."""
        p = self._proc
        flags = ((p.HAS_FD if record.diagnosis is not None else 0)
                 | (p.HAS_SUPERVISOR if record.decision is not None else 0)
                 | (p.HAS_FAST if record.decision is not None and record.fault_estimate is not None else 0))
        _, getters, width = self._rows[flags]
        parts: list[bytes] = []
        add = parts.append
        try:
            for g in getters:
                a = g(record)
                add((a if a.dtype is _F64 else np.asarray(a, _F64)).tobytes())
            row = b"".join(parts)
            if len(row) != 8 * width * self.stack.n:
                raise ValueError(f"a state row of {len(row) // 8} values, the layout has {width} x {self.stack.n}")
        except (ValueError, TypeError, AttributeError) as exc:  # never into the loop: counted, said once
            self.queue.queued += 1
            self.queue.dropped += 1
            if not self._row_error:
                self._row_error = True
                print(f"[telemetry] a state row was not sent: {exc!r}", file=sys.stderr, flush=True)
            return
        self.queue.put(p.row_frame(p.STATE, t, time.time(), self.state_seq, flags, row))

    def _row_layouts(self) -> dict[int, tuple[list[tuple], list[Callable[[Any], Any]], int]]:
        """Per combination of the optional parts (process.HAS_*): the row's layout, its getters over the
        TickRecord and its width per vehicle."""
        p = self._proc
        fd = [(*e[:3], lambda r, g=e[3]: g(r.diagnosis)) for e in _FD_LAYOUT]
        fast = [(*e[:3], lambda r, g=e[3]: g(r.fault_estimate)) for e in _FAST_LAYOUT]
        rows = {}
        for flags in range(8):
            if flags & p.HAS_FAST and not flags & p.HAS_SUPERVISOR:
                continue
            layout = [*_LAYOUT, *(fd if flags & p.HAS_FD else ()),
                      *(_SUPERVISOR_LAYOUT if flags & p.HAS_SUPERVISOR else ()), *(fast if flags & p.HAS_FAST else ())]
            rows[flags] = (layout, [e[3] for e in layout], sum(e[2] for e in layout))
        return rows

    def _current_mode(self, t: float) -> tuple[str, str, float | None]:
        mode, reason = current_mode(self.stack, self.companion)
        return (mode, reason, t)

    def _health_parts(self) -> tuple[dict[str, Any], tuple[bytes, int] | None, float | None]:
        """The ``loop`` key's fields but the latency summary, the recent latencies (:func:`recent_latencies`)
        and the deadline (us): cheap enough for the loop thread (the percentiles are left to the publisher)."""
        c = self.companion
        out: dict[str, Any] = {"saturated_ticks": int(self.stack.saturated_ticks),
                               "nonfinite_outputs": int(self.stack.nonfinite_outputs),
                               "telemetry": self.queue.counters() if hasattr(self, "queue") else {}}
        if c is None:
            out.update(ticks=self.state_seq, missed_deadlines=0, skipped_poses=0, latency_us={}, wire={})
            return out, None, None
        out.update(ticks=c.stats.ticks, missed_deadlines=c.stats.missed, skipped_poses=c.stats.skipped_poses,
                   latency_us=None, wire=dict(c.endpoint.counters))
        return out, recent_latencies(c.stats.latencies), c.stats.period * 1e6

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
                    if item[5] is not None:
                        unpack_fields(item[5], _FD_LAYOUT, i, out)
                    sup, fast = item[6] if item[6] is not None else (None, None)
                    if sup is not None:
                        unpack_fields(sup, _SUPERVISOR_LAYOUT, i, out)
                    if fast is not None:
                        unpack_fields(fast, _FAST_LAYOUT, i, out)
                    finish_state(out, float(self.stack.p.T_max), self.thresholds[i] if self.thresholds else None,
                                 item[5] is not None, sup is not None, fast is not None, self.modes)
                    for name, fields in out.items():
                        self.sink.put(keys.key(v, name), {**common, **fields})
                elif kind == "mode":
                    mode, reason, since = item[4]
                    armed = self.companion.armed if self.companion is not None else True
                    self.sink.put(keys.key(v, "mode"), {**common, "mode": mode, "armed": armed, "reason": reason,
                                                     "since": since, "diagnoser": self.diagnoser_name})
                elif kind == "loop":
                    self.sink.put(keys.key(v, "loop"), {**common, **self.loop_health()})

    def loop_health(self) -> dict[str, Any]:
        """The ``loop`` key's fields now (the hand-off's counters as this process sees them)."""
        base, latencies, deadline = self._health_parts()
        return finish_health(base, None if latencies is None else in_order(*latencies) * 1e6, deadline)

    def status_static(self) -> dict[str, Any]:
        """The parts of the status answer that do not change in a flight."""
        return {"vehicles": self.vehicles, "config_source": getattr(self.stack, "source", None),
                "config": getattr(self.stack, "config", None), "modules": dict(getattr(self.stack, "modules", {})),
                "rates_hz": {"state": self.cfg.state_rate_hz, "health": self.cfg.health_rate_hz},
                "keys": [*keys.COMPANION_KEYS, *(keys.DIAGNOSER_KEYS if self.diagnoser_name else ()),
                         *(keys.SUPERVISOR_KEYS if getattr(self.stack, "supervisor", None) is not None else ())]}

    def status(self) -> dict[str, Any]:
        """Answer of the queryable qfc/<vehicle>/status (with the process, the worker answers the queryable from
        what the loop last sent it; this is the same answer from here)."""
        return status_answer(self.status_static(), self.last_t, self.mode,
                             {**self.loop_health(), "published": self.sink.published})

    def summary(self) -> str:
        q = self.queue.counters()
        return (f"telemetry: {self.state_seq} state ticks, {self.health_seq} health ticks, {self.mode_seq} mode "
                f"samples; queued={q['queued']} dropped={q['dropped']} sink_errors={q['sink_errors']} "
                f"published={self.sink.published}")

    def close(self) -> None:
        if self.companion is not None and self in self.companion.taps:
            self.companion.taps.remove(self)
        self.queue.close()
        if self.sink is not self.queue:
            self.sink.close()


class PlantTelemetry:
    """The plant's ground truth on qfc/<vehicle>/truth (sitl.truthlog.COLUMNS, named), at the state rate;
    published by its own process or a thread as ``cfg.publisher`` says (a ``sink`` given: the thread)."""

    def __init__(self, cfg: TelemetryConfig, settings: SessionSettings, vehicle: str | None = None,
                 sink: ZenohSink | None = None):
        self.vehicle = keys.check_vehicle(vehicle or cfg.vehicle)
        self.key = keys.key(self.vehicle, "truth")
        self.process = sink is None and getattr(cfg, "publisher", "thread") == "process"
        self.worker = None
        if self.process:
            from qfc.ground import process

            self._proc = process
            self.worker = process.PublisherProcess({"role": "plant", "settings": asdict(settings),
                                                    "vehicle": self.vehicle}, cfg.queue_length,
                                                   name="qfc-telemetry-plant")
            self.queue = self.sink = self.worker
        else:
            self.sink = sink or ZenohSink(settings)
            self.sink.declare_alive(keys.plant_alive_key(self.vehicle))
            self.queue = BackgroundQueue(self._publish, cfg.queue_length, poll_s=0.01, name="qfc-telemetry-plant")
        self.clock = _Decimator(cfg.state_rate_hz)
        self.seq = 0

    def after_step(self, plant) -> None:
        """Hook for sitl.server.PlantServer.after_step: called with the Plant after each step."""
        if self.clock.due(plant.t):
            if self.process:
                p = self._proc
                row = np.asarray(plant.truth_row(), dtype=np.float64)
                self.queue.put(p.row_frame(p.TRUTH, plant.t, time.time(), self.seq, 0, row.tobytes()))
                self.worker.flush()
            else:
                self.queue.put((plant.t, time.time(), self.seq, plant.truth_row().tolist()))
            self.seq += 1

    def _publish(self, batch: list[tuple]) -> None:
        for t, wall, seq, row in batch:
            self.sink.put(self.key, truth_sample({"t": t, "wall": wall, "seq": seq, "vehicle": self.vehicle}, row))

    def summary(self) -> str:
        q = self.queue.counters()
        return (f"telemetry: {self.seq} truth samples; queued={q['queued']} dropped={q['dropped']} "
                f"sink_errors={q['sink_errors']} published={self.sink.published}")

    def close(self) -> None:
        self.queue.close()
        if self.sink is not self.queue:
            self.sink.close()
