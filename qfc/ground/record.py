"""``qfc record``: every telemetry sample of a vehicle into an MCAP file (Foxglove Studio reads it).

One channel per key expression (topic ``qfc/<vehicle>/<key>``, message encoding ``json``, schema encoding
``jsonschema`` from qfc/ground/keys.py); log_time = when the recorder received the sample, publish_time =
the sample's ``wall``, sequence = its ``seq``. Liveliness changes go on the channel ``qfc/<vehicle>/liveliness``
({"token", "alive", "wall"}). The summary (per key: samples, first/last seq, sequence gaps) is printed at the
end and stored as MCAP metadata ``qfc.record``. A sequence gap is a sample the publisher numbered but the
recording does not hold (dropped in the publisher's queue or lost on the way).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path
from typing import Any

from qfc.ground import keys
from qfc.ground.link import GroundLink
from qfc.ground.session import SessionSettings

LIVELINESS_SCHEMA = {"type": "object", "properties": {"token": {"type": "string"}, "alive": {"type": "boolean"},
                                                      "wall": {"type": "number"}}}


class KeyTally:
    """Samples, first/last seq and gaps of one key."""

    def __init__(self) -> None:
        self.samples = 0
        self.first_seq: int | None = None
        self.last_seq: int | None = None
        self.gaps = 0  # numbered samples missing between first and last
        self.out_of_order = 0
        self.first_t: float | None = None
        self.last_t: float | None = None

    def add(self, seq: int | None, t: float | None) -> None:
        self.samples += 1
        if t is not None:
            self.first_t = t if self.first_t is None else self.first_t
            self.last_t = t
        if seq is None:
            return
        if self.last_seq is None:
            self.first_seq = seq
        elif seq > self.last_seq + 1:
            self.gaps += seq - self.last_seq - 1
        elif seq <= self.last_seq:
            self.out_of_order += 1
        self.last_seq = seq if self.last_seq is None else max(self.last_seq, seq)

    def as_dict(self) -> dict[str, Any]:
        return {"samples": self.samples, "first_seq": self.first_seq, "last_seq": self.last_seq, "gaps": self.gaps,
                "out_of_order": self.out_of_order, "first_t": self.first_t, "last_t": self.last_t}


class McapRecorder:
    """Thread-safe sink for GroundLink callbacks that writes an MCAP file."""

    def __init__(self, path: str | Path, vehicle: str):
        from mcap.writer import Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.vehicle = vehicle
        self._file = self.path.open("wb")
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="qfc record")
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self.tally: dict[str, KeyTally] = {}
        self.liveliness: list[tuple[str, bool, float]] = []
        self.closed = False

    def _channel(self, name: str, schema: dict[str, Any]) -> int:
        cid = self._channels.get(name)
        if cid is None:
            sid = self._writer.register_schema(name=schema.get("title", f"qfc/{name}"), encoding="jsonschema",
                                               data=json.dumps(schema).encode())
            cid = self._writer.register_channel(topic=keys.key(self.vehicle, name), message_encoding="json",
                                                schema_id=sid)
            self._channels[name] = cid
        return cid

    def on_sample(self, name: str, data: dict[str, Any], wall: float) -> None:
        schema = keys.schema(name) if name in keys.FIELDS else {"title": f"qfc/{name}", "type": "object"}
        seq = data.get("seq")
        with self._lock:
            if self.closed:
                return
            self._writer.add_message(self._channel(name, schema), log_time=int(wall * 1e9),
                                     data=json.dumps(data).encode(),
                                     publish_time=int(float(data.get("wall", wall)) * 1e9),
                                     sequence=int(seq) if isinstance(seq, int) and seq >= 0 else 0)
            self.tally.setdefault(name, KeyTally()).add(seq if isinstance(seq, int) else None, data.get("t"))

    def on_alive(self, name: str, alive: bool, wall: float) -> None:
        with self._lock:
            if self.closed:
                return
            self.liveliness.append((name, alive, wall))
            cid = self._channel("liveliness", {"title": "qfc/liveliness", **LIVELINESS_SCHEMA})
            self._writer.add_message(cid, log_time=int(wall * 1e9),
                                     data=json.dumps({"token": name, "alive": alive, "wall": wall}).encode(),
                                     publish_time=int(wall * 1e9))

    def summary(self) -> dict[str, dict[str, Any]]:
        return {name: t.as_dict() for name, t in sorted(self.tally.items())}

    def close(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            if not self.closed:
                self.closed = True
                summary = self.summary()
                self._writer.add_metadata("qfc.record", {"vehicle": self.vehicle, "summary": json.dumps(summary)})
                self._writer.finish()
                self._file.close()
        return self.summary()


def format_summary(summary: dict[str, dict[str, Any]]) -> str:
    lines = [f"{'key':<12}{'samples':>9}{'first_seq':>11}{'last_seq':>10}{'gaps':>7}{'sim span s':>12}{'Hz':>8}"]
    for name, s in summary.items():
        span = (s["last_t"] - s["first_t"]) if s["first_t"] is not None and s["last_t"] is not None else None
        hz = (s["samples"] - 1) / span if span else None
        lines.append(f"{name:<12}{s['samples']:>9}{s['first_seq'] if s['first_seq'] is not None else '-':>11}"
                     f"{s['last_seq'] if s['last_seq'] is not None else '-':>10}{s['gaps']:>7}"
                     f"{span if span is not None else float('nan'):>12.2f}{hz if hz else float('nan'):>8.1f}")
    return "\n".join(lines)


def run_record(settings: SessionSettings, vehicle: str, out: Path, duration: float | None = None,
               until_lost: bool = False, wait: float = 30.0) -> int:
    stop = threading.Event()
    seen = threading.Event()
    lost_at: list[float] = []

    def on_signal(signum, frame):
        stop.set()

    recorder = McapRecorder(out, vehicle)

    def on_alive(name: str, alive: bool, wall: float) -> None:
        recorder.on_alive(name, alive, wall)
        if name == "alive":
            if alive:
                seen.set()
            else:
                lost_at.append(time.monotonic())

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    link = None
    try:
        link = GroundLink(settings, vehicle, recorder.on_sample, on_alive)
        print(f"[record] recording qfc/{vehicle}/** to {out} ({settings.mode}, listen={settings.listen}, "
              f"connect={settings.connect})", flush=True)
        start = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            if duration is not None and now - start >= duration:
                break
            if until_lost:
                if lost_at and now - lost_at[-1] >= 0.5:
                    print("[record] the companion's liveliness token went away", flush=True)
                    break
                if not seen.is_set() and now - start > wait:
                    print(f"[record] no companion (qfc/{vehicle}/alive) within {wait:g} s", flush=True)
                    rc = 2
                    break
            stop.wait(0.05)
    finally:
        if link is not None:
            link.close()
        summary = recorder.close()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"[record] {out}: {sum(s['samples'] for s in summary.values())} samples", flush=True)
    print(format_summary(summary), flush=True)
    return rc


def read_recording(path: str | Path) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    """Samples per key name (in recorded order) and the qfc.record metadata (summary) of an MCAP file."""
    from mcap.reader import make_reader

    samples: dict[str, list[dict[str, Any]]] = {}
    meta: dict[str, Any] = {}
    with Path(path).open("rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            samples.setdefault(keys.name_of(channel.topic), []).append(json.loads(message.data))
        for record in reader.iter_metadata():
            if record.name == "qfc.record":
                meta = {"vehicle": record.metadata.get("vehicle"),
                        "summary": json.loads(record.metadata.get("summary", "{}"))}
    return samples, meta
