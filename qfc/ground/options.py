"""Command-line side of the ground station: the telemetry/GCS options of ``qfc fly`` / ``qfc sitl`` and the
verbs ``qfc monitor``, ``qfc record``, ``qfc plot``, ``qfc router`` (qfc/cli.py calls in here).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from qfc.config import parse_address
from qfc.ground.router import DEFAULT_ROUTER_ENDPOINT
from qfc.ground.session import DEFAULT_COMPANION_ENDPOINT, MODES, SessionSettings, TelemetryConfig


def _zenoh_options(p: argparse.ArgumentParser, listen: bool = True) -> None:
    p.add_argument("--telemetry-config", metavar="NAME|FILE", default="default",
                   help="telemetry config in configs/telemetry/ (default: default): vehicle, rates, endpoints")
    p.add_argument("--vehicle", help="vehicle name in the keys qfc/<vehicle>/... (default: the config's, qball2)")
    p.add_argument("--zenoh-mode", choices=MODES, help="zenoh session mode (default: the config's, peer)")
    p.add_argument("--zenoh-connect", "--connect", metavar="ENDPOINT", action="append", dest="zenoh_connect",
                   help="zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable; replaces the "
                        "config's)")
    if listen:
        p.add_argument("--zenoh-listen", metavar="ENDPOINT", action="append",
                       help="zenoh endpoint to listen on (repeatable; replaces the config's)")


def add_telemetry_options(p: argparse.ArgumentParser, role: str) -> None:
    """--telemetry and the zenoh options on ``qfc fly`` (role companion) or ``qfc sitl`` (role plant)."""
    g = p.add_argument_group("telemetry (zenoh; README \"Telemetry\")")
    what = "the loop's state, references, thrusts, mode and health" if role == "companion" else "the ground truth"
    g.add_argument("--telemetry", action=argparse.BooleanOptionalAction, default=False,
                   help=f"publish {what} on zenoh under qfc/<vehicle>/ (default off; embedded peer on loopback: "
                        f"the companion listens on {DEFAULT_COMPANION_ENDPOINT})")
    _zenoh_options(g)
    if role == "companion":
        g.add_argument("--gcs-port", type=int, metavar="PORT",
                       help="serve a MAVLink GCS view on this UDP port of 127.0.0.1 (0 = any free one; default "
                            "off): HEARTBEAT, SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED, STATUSTEXT")
        g.add_argument("--gcs-target", type=parse_address, action="append", metavar="HOST:PORT",
                       help="also push the GCS view to this address (e.g. QGroundControl on 127.0.0.1:14550)")
        g.add_argument("--gcs-rate", type=float, default=20.0, help="ATTITUDE/LOCAL_POSITION_NED rate (Hz)")


def settings_from(args, role: str) -> tuple[TelemetryConfig, SessionSettings]:
    cfg = TelemetryConfig.load(args.telemetry_config)
    if args.vehicle:
        from qfc.config import ConfigError
        from qfc.ground.keys import check_vehicle

        try:
            cfg.vehicle = check_vehicle(args.vehicle)
        except ValueError as exc:
            raise ConfigError(f"--vehicle: {exc}") from None
    return cfg, cfg.session(role, mode=args.zenoh_mode, listen=getattr(args, "zenoh_listen", None),
                            connect=args.zenoh_connect)


def attach_companion_telemetry(args, stack, companion) -> list[Callable[[], None]]:
    """Zenoh publisher and GCS view as asked on the command line; returns their closers."""
    closers: list[Callable[[], None]] = []
    try:
        if args.telemetry:
            from qfc.ground.publisher import CompanionTelemetry

            cfg, settings = settings_from(args, "companion")
            tele = CompanionTelemetry(stack, cfg, settings, companion=companion)
            closers.append(lambda: (tele.close(), print(f"[fly] {tele.summary()}", flush=True)))
            print(f"[fly] telemetry on zenoh ({settings.mode}, listen={settings.listen}, "
                  f"connect={settings.connect}) under qfc/{cfg.vehicle}/", flush=True)
        if args.gcs_port is not None:
            from qfc.ground.gcs import GcsView

            gcs = GcsView(stack, args.gcs_port, targets=args.gcs_target, companion=companion, rate_hz=args.gcs_rate)
            closers.append(lambda: (gcs.close(), print(f"[fly] {gcs.summary()}", flush=True)))
            print(f"[fly] GCS view on udp {gcs.address[0]}:{gcs.address[1]}", flush=True)
    except BaseException:
        close_all(closers)
        companion.endpoint.close()  # the companion will not run: give its UDP port back
        raise
    return closers


def attach_plant_telemetry(args, server) -> list[Callable[[], None]]:
    if not args.telemetry:
        return []
    from qfc.ground.publisher import PlantTelemetry

    cfg, settings = settings_from(args, "plant")
    try:
        tele = PlantTelemetry(cfg, settings)
    except BaseException:
        server.endpoint.close()
        server.log.close()
        raise
    server.after_step = tele.after_step
    print(f"[sitl] telemetry on zenoh ({settings.mode}, listen={settings.listen}, connect={settings.connect}) "
          f"under qfc/{cfg.vehicle}/truth", flush=True)
    return [lambda: (tele.close(), print(f"[sitl] {tele.summary()}", flush=True))]


def close_all(closers: list[Callable[[], None]]) -> None:
    for close in reversed(closers):
        try:
            close()
        except Exception as exc:
            print(f"[telemetry] close failed: {exc!r}", flush=True)


# ---------------------------------------------------------------------- ground verbs
def add_ground_verbs(sub) -> None:
    """The parsers of monitor, record, plot and router; each sets ``ground_handler`` (qfc/cli.py main)."""
    p = sub.add_parser("monitor", help="live terminal dashboard of a vehicle's telemetry", description=(
        "Subscribe to qfc/<vehicle>/** on zenoh and show position and reference, attitude, thrust bars, "
        "residuals against thresholds, rotor alarms and LOE estimates, mode and its reason, loop latency and "
        "missed deadlines; 'VEHICLE LOST' when the companion's liveliness token goes away. Ctrl-C quits."))
    _zenoh_options(p)
    p.add_argument("--refresh", type=float, default=10.0, help="screen refreshes per second (default 10)")
    p.add_argument("--duration", type=float, help="quit after this many seconds (default: run until Ctrl-C)")
    p.set_defaults(ground_handler=cmd_monitor)

    p = sub.add_parser("record", help="record a vehicle's telemetry into an MCAP file", description=(
        "Subscribe to qfc/<vehicle>/** and write every sample into an MCAP file (one JSON-schema channel per "
        "key, readable by Foxglove Studio). Stops on Ctrl-C/SIGTERM, after --duration, or with --until-lost when "
        "the companion's liveliness token goes away; prints per-key counts and sequence gaps."))
    _zenoh_options(p)
    p.add_argument("out", type=Path, help="MCAP file to write")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--until-lost", action="store_true",
                   help="stop 0.5 s after the companion's liveliness token goes away")
    p.add_argument("--wait", type=float, default=30.0,
                   help="with --until-lost: give up if no companion appears within this many seconds")
    p.set_defaults(ground_handler=cmd_record)

    p = sub.add_parser("plot", help="thesis-style PNG figures from an MCAP recording", description=(
        "Read a `qfc record` MCAP file and write PNGs: positions vs references, angles, thrusts, residuals and "
        "alarms (when a diagnoser published them), and the RMS index (21) with its table printed."))
    p.add_argument("recording", type=Path, help="MCAP file from `qfc record`")
    p.add_argument("--out", type=Path, help="folder for the PNGs (default: next to the recording, <name>-plots)")
    p.add_argument("--t0", type=float, default=5.0, help="start of the RMS table (take-off time, default 5 s)")
    p.set_defaults(ground_handler=cmd_plot)

    p = sub.add_parser("router", help="a zenoh router for ground stations on other machines", description=(
        "Open an eclipse-zenoh session in router mode (zenohd is not on PyPI; a real zenohd works the same). "
        "Then run the companion, the plant and the ground tools with --zenoh-mode client --zenoh-connect "
        "ENDPOINT."))
    p.add_argument("--listen", metavar="ENDPOINT", action="append",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_ENDPOINT})")
    p.add_argument("--connect", metavar="ENDPOINT", action="append", help="other routers to connect to")
    p.add_argument("--duration", type=float, help="close after this many seconds (default: until Ctrl-C)")
    p.set_defaults(ground_handler=cmd_router)


def cmd_monitor(args) -> int:
    from qfc.ground.monitor import run_monitor

    cfg, settings = settings_from(args, "ground")
    return run_monitor(settings, cfg.vehicle, refresh_hz=args.refresh, duration=args.duration)


def cmd_record(args) -> int:
    from qfc.ground.record import run_record

    cfg, settings = settings_from(args, "ground")
    return run_record(settings, cfg.vehicle, args.out, duration=args.duration, until_lost=args.until_lost,
                      wait=args.wait)


def cmd_plot(args) -> int:
    from qfc.ground.plot import run_plot

    return run_plot(args.recording, args.out, t0=args.t0)


def cmd_router(args) -> int:
    from qfc.ground.router import run_router

    return run_router(args.listen or [DEFAULT_ROUTER_ENDPOINT], args.connect, args.duration)
