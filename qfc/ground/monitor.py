"""``qfc monitor``: a live terminal dashboard of one vehicle's zenoh telemetry (rich).

Zenoh's threads only store the newest sample of each key and its arrival time (:class:`MonitorState`);
the screen is redrawn at ``refresh_hz`` from that, so the input rate (100 Hz per key and more) does not slow
the screen and the screen does not slow the input. "VEHICLE LOST" shows when the companion's liveliness
token qfc/<vehicle>/alive goes away.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from qfc.ground.link import GroundLink
from qfc.ground.session import SessionSettings

RATE_WINDOW_S = 2.0
CHANNELS = ("z", "phi", "theta", "psi")  # residual channels of (38)


class MonitorState:
    """What the dashboard knows: newest sample per key, arrival times (rates), liveliness, status."""

    def __init__(self, vehicle: str):
        self.vehicle = vehicle
        self.latest: dict[str, dict[str, Any]] = {}
        self.arrivals: dict[str, deque[float]] = {}
        self.counts: dict[str, int] = {}
        self.alive: bool | None = None  # None: never seen
        self.alive_since: float | None = None
        self.lost_at: float | None = None
        self.plant_alive: bool | None = None
        self.status: dict[str, Any] | None = None
        self._lock = threading.Lock()

    def on_sample(self, name: str, data: dict[str, Any], wall: float) -> None:
        with self._lock:
            self.latest[name] = data
            self.counts[name] = self.counts.get(name, 0) + 1
            q = self.arrivals.setdefault(name, deque())
            q.append(wall)
            while q and wall - q[0] > RATE_WINDOW_S:
                q.popleft()

    def on_alive(self, name: str, alive: bool, wall: float) -> None:
        with self._lock:
            if name == "alive":
                self.alive = alive
                if alive:
                    self.alive_since, self.lost_at = wall, None
                else:
                    self.lost_at = wall
            elif name == "plant/alive":
                self.plant_alive = alive

    def rate(self, name: str, now: float) -> float:
        q = self.arrivals.get(name)
        if not q:
            return 0.0
        recent = [w for w in q if now - w <= RATE_WINDOW_S]
        return len(recent) / RATE_WINDOW_S

    def snapshot(self) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
        with self._lock:
            return dict(self.latest), dict(self.counts)


def _f(v: Any, fmt: str = "{:+.3f}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return fmt.format(v)


def _bar(fraction: float, width: int = 24) -> str:
    fraction = min(max(fraction, 0.0), 1.0)
    full = int(round(fraction * width))
    return "█" * full + "·" * (width - full)


def render(state: MonitorState, now: float | None = None) -> Group:
    now = time.time() if now is None else now
    latest, counts = state.snapshot()
    st, ref, est = latest.get("state", {}), latest.get("reference", {}), latest.get("estimate", {})

    if state.alive is False:
        link = Text(f"VEHICLE LOST ({now - (state.lost_at or now):.1f} s ago): liveliness token gone",
                    style="bold white on red")
    elif state.alive:
        link = Text("LINK ALIVE", style="bold green")
    else:
        link = Text(f"WAITING for qfc/{state.vehicle}/alive", style="bold yellow")
    plant = {True: "plant alive", False: "plant gone", None: "plant not seen"}[state.plant_alive]
    header = Text.assemble(f"qfc monitor  vehicle {state.vehicle}  ", link,
                           f"  t={_f(st.get('t'), '{:.2f}')} s  {plant}")

    pos = Table("axis", "measured", "reference", "error mm", "estimate", title="Position (m)", expand=True)
    for k, axis in enumerate("xyz"):
        p, r = (st.get("position") or [None] * 3)[k], (ref.get("position") or [None] * 3)[k]
        err = (p - r) * 1e3 if p is not None and r is not None else None
        pos.add_row(axis, _f(p), _f(r), _f(err, "{:+.1f}"), _f((est.get("position") or [None] * 3)[k]))

    att = Table("angle", "measured deg", "reference deg", "rate deg/s", title="Attitude", expand=True)
    for k, name in enumerate(("phi", "theta", "psi")):
        a = (st.get("attitude") or [None] * 3)[k]
        r = (ref.get("attitude") or [None] * 3)[k]
        w = (est.get("rates") or [None] * 3)[k]
        att.add_row(name, _f(a and math.degrees(a), "{:+.2f}"), _f(r and math.degrees(r), "{:+.2f}"),
                    _f(w and math.degrees(w), "{:+.1f}"))

    th = latest.get("thrust", {})
    thrust = Table("rotor", "thrust", "N", title="Thrust (T / T_max)" + ("  SATURATED" if th.get("saturated")
                                                                       else ""), expand=True)
    t_max = th.get("t_max") or 1.0
    for i, T in enumerate(th.get("thrust") or [None] * 4, start=1):
        thrust.add_row(f"T{i}", _bar((T or 0.0) / t_max), _f(T, "{:.2f}"))

    mode = latest.get("mode", {})
    fd_panel: Any
    if "fd" in latest or "residuals" in latest:
        fd, res = latest.get("fd", {}), latest.get("residuals", {})
        thresholds = res.get("thresholds") or [None] * 4
        tab = Table("ch", "residual", "mu", "threshold D", "over", "rotor", "alarm", "LOE est",
                    title="Fault diagnosis" + ("  DETECTED" if fd.get("detected") else ""), expand=True)
        for k in range(4):
            mu = (res.get("filtered") or [None] * 4)[k]
            d = thresholds[k]
            over = "YES" if mu is not None and d is not None and abs(mu) > d else ""
            alarm = (fd.get("alarms") or [False] * 4)[k]
            tab.add_row(CHANNELS[k], _f((res.get("residuals") or [None] * 4)[k]), _f(mu), _f(d), over,
                        str(k + 1), Text("ALARM", style="bold red") if alarm else Text("ok", style="green"),
                        _f((fd.get("loe_estimate") or [None] * 4)[k], "{:.2f}"))
        fd_panel = tab
    else:
        modules = (state.status or {}).get("modules", {})
        why = "no diagnoser" if mode or state.status else "no diagnoser data yet"
        name = modules.get("diagnoser") or mode.get("diagnoser")
        if name:
            why = f"diagnoser {name}: no /fd samples yet"
        fd_panel = Panel(Text(why, style="dim"), title="Fault diagnosis")

    mode_text = Text.assemble(("mode ", "bold"), (str(mode.get("mode", "-")), "bold cyan"),
                              f"  armed={mode.get('armed', '-')}  since t={_f(mode.get('since'), '{:.2f}')} s\n",
                              f"reason: {mode.get('reason', '-')}")
    sup = latest.get("supervisor")
    if sup:
        margins = sup.get("margins") or [None] * 3
        failed = sup.get("failed_rotor") or 0
        fast = [i + 1 for i, s in enumerate(sup.get("fast_suspected") or []) if s]
        mode_text.append(
            f"\nrotor given up: {failed or 'none'}  accommodated LOE "
            + " ".join(_f(x, "{:.2f}") for x in sup.get("loe") or [None] * 4)
            + f"\nmargins (69) {_f(margins[0], '{:+.2f}')} rad/s^2  (71) {_f(margins[1], '{:.1f}')} / "
            f"{_f(margins[2], '{:.1f}')} rad/s\nfast estimate: "
            + (", ".join(f"rotor {r} {_f((sup.get('fast_loe') or [None] * 4)[r - 1], '{:.2f}')}" for r in fast)
               if fast else "no suspicion"),
            style="bold red" if failed else None)

    loop = latest.get("loop", {})
    lat = loop.get("latency_us") or {}
    tele = loop.get("telemetry") or {}
    wire = loop.get("wire") or {}
    loop_text = Text(
        f"latency us  last {_f(lat.get('last'), '{:.0f}')}  median {_f(lat.get('median'), '{:.0f}')}  "
        f"p99 {_f(lat.get('p99'), '{:.0f}')}  deadline {_f(lat.get('deadline'), '{:.0f}')}\n"
        f"missed deadlines {loop.get('missed_deadlines', '-')}  skipped poses {loop.get('skipped_poses', '-')}  "
        f"ticks {loop.get('ticks', '-')}  saturated {loop.get('saturated_ticks', '-')}\n"
        f"telemetry dropped {tele.get('dropped', '-')}  wire received {wire.get('received', '-')}")

    keys = Table("key", "Hz", "samples", title="Keys (rate over 2 s)", expand=True)
    for name in ("state", "reference", "estimate", "thrust", "residuals", "fd", "supervisor", "mode", "loop", "truth"):
        if name in counts:
            keys.add_row(name, f"{state.rate(name, now):.0f}", str(counts[name]))

    top = Table.grid(expand=True)
    top.add_column(ratio=1)
    top.add_column(ratio=1)
    top.add_row(pos, att)
    top.add_row(thrust, fd_panel)
    bottom = Table.grid(expand=True)
    bottom.add_column(ratio=1)
    bottom.add_column(ratio=1)
    bottom.add_column(ratio=1)
    bottom.add_row(Panel(mode_text, title="Mode"), Panel(loop_text, title="Loop"), keys)
    return Group(header, top, bottom)


def run_monitor(settings: SessionSettings, vehicle: str, refresh_hz: float = 10.0,
                duration: float | None = None, console: Console | None = None) -> int:
    state = MonitorState(vehicle)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    link = GroundLink(settings, vehicle, state.on_sample, state.on_alive)
    console = console or Console()
    start = time.monotonic()
    next_status = 0.0
    try:
        with Live(render(state), console=console, screen=console.is_terminal, auto_refresh=False) as live:
            while not stop.is_set():
                now = time.monotonic()
                if duration is not None and now - start >= duration:
                    break
                if state.alive and now >= next_status:  # modules, diagnoser: once, then every 5 s
                    state.status = link.query_status(timeout=0.5) or state.status
                    next_status = now + 5.0
                live.update(render(state), refresh=True)
                stop.wait(1.0 / refresh_hz)
    finally:
        link.close()
        for s, h in old.items():
            signal.signal(s, h)
    return 0
