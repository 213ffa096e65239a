"""``qfc``: the command line.

    qfc sitl     run the QBall2 plant (SITL) on a UDP port
    qfc fly      run the companion loop against a plant
    qfc demo     plant + companion as two processes, then the RMS table from the truth log
    qfc inject   inject or clear rotor faults in a running plant
    qfc land     tell a flying companion to land (MAV_CMD_NAV_LAND to its GCS port)
    qfc keygen   write a MAVLink 2 signing key file (--key PATH on sitl, fly, inject, land; or QFC_KEY)
    qfc modules  list the module names a config can choose
    qfc calibrate  fault-free flights -> the fault diagnoser's disturbance bounds (41), D (40)
    qfc report fd  fault diagnosis scored against the truth over seeded flights, Figs 13-18
    qfc campaign   a sweep of seeded batch flights (local processes or a Dask cluster) -> one row per flight
    qfc monitor  live dashboard of a vehicle's zenoh telemetry
    qfc record   record the telemetry into an MCAP file;  qfc plot  PNG figures from a recording
    qfc router   a zenoh router for ground stations on other machines
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from qfc.argtypes import (
    ADDRESS,
    COUNT,
    MAV_FLOAT,
    PORT,
    SECONDS,
    SEED,
    SIM_TIME,
    Number,
    OneLineParser,
    OptionError,
    check_numeric_options,
    print_error,
    vehicle_list,
)
from qfc.config import ConfigError

DEFAULT_PORT = 14560
KEY_ENV = "QFC_KEY"  # the key file used when no --key is given
DEFAULT_KEY_PATH = "~/.config/qfc/mavlink.key"  # where `qfc keygen` writes without a PATH or QFC_KEY
UNAUTHENTICATED = {
    "sitl": "any local process can fly the vehicle, take its pose stream and inject faults",
    "fly": "any local process can feed the companion poses, and land it through its GCS port",
    "inject": "sending unsigned; a plant with a key ignores it",
    "land": "sending unsigned; a companion with a key ignores it",
}


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="NAME|FILE",
                   help="scenario from configs/scenarios/ (or a path): profile, trajectory, disturbances, "
                        "faults, duration, seed")
    p.add_argument("--duration", type=SECONDS, help="flight length in s (overrides the scenario)")


def _add_key(p: argparse.ArgumentParser) -> None:
    """--key PATH / --no-key: MAVLink 2 signing of this process's links."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--key", type=Path, metavar="PATH",
                   help=f"sign every MAVLink frame with this key file (`qfc keygen`) and refuse unsigned ones "
                        f"(default: ${KEY_ENV} if set, else unsigned)")
    g.add_argument("--no-key", action="store_true", help=f"unsigned even if ${KEY_ENV} is set")


# Verbs whose sub-parsers live in modules that import the whole stack (scipy, the supervisor, cvxpy): built only
# when the command line names one of them, so that `qfc inject` on a flying machine does not spend 0.5 s of CPU
# importing what it never uses.
HEAVY_VERBS = {"report": "evaluation reports (sub-commands)", "synth": "synthesize controller gains",
               "bench": "speed benchmarks (sub-commands)"}


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``argv`` given and naming a verb other than HEAVY_VERBS those verbs get a
    placeholder (their help line only)."""
    from qfc.ground.options import add_ground_verbs, add_telemetry_options

    verb = next((a for a in argv if not a.startswith("-")), None) if argv is not None else None
    light = verb is not None and verb not in HEAVY_VERBS

    parser = OneLineParser(
        prog="qfc",
        description="Fault-tolerant flight-controller companion and SITL plant for the Quanser QBall2. "
                    "Poses and thrusts travel over MAVLink 2 on UDP.",
        epilog="Quick start: `qfc demo` flies the helix (47) in simulation and prints the RMS table.",
    )
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("sitl", help="run the QBall2 plant", description=(
        "Run the simulated QBall2. It streams ATT_POS_MOCAP (NED/FRD) to the companion that talks to it, "
        "takes HIL_ACTUATOR_CONTROLS, accepts fault injection (MAV_CMD_INJECT_FAILURE, PARAM_SET LOEi) and "
        "writes a ground-truth CSV log. Lockstep by default: the plant waits for the answer to each pose."))
    _add_scenario(p)
    p.add_argument("--profile", help="plant profile in configs/sitl/ (ideal, realistic); default: the "
                                     "scenario's, else realistic")
    p.add_argument("--seed", type=SEED, help="random seed (noise, gusts); the same seed gives the same flight")
    p.add_argument("--gusts", action=argparse.BooleanOptionalAction, default=None, help="lab-fan wind gusts")
    p.add_argument("--vehicle-draw", type=SEED, metavar="N",
                   help="fly drawn vehicle N (0 = the nominal one; the profile's spreads, docs/realism.md)")
    p.add_argument("--describe", action="store_true",
                   help="print the plant's settings and drawn vehicle, then exit without flying")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=PORT, default=DEFAULT_PORT,
                   help=f"UDP port to bind (default {DEFAULT_PORT}; 0 picks a free one)")
    p.add_argument("--log", type=Path, help="truth log CSV (default runs/truth-<time>.csv)")
    p.add_argument("--realtime", action="store_true", help="step on the wall clock instead of lockstep")
    p.add_argument("--strict-lockstep", action="store_true",
                   help="send each pose only after the previous step (by default, poses the mocap delay already "
                        "fixes go out ahead so that plant and companion compute at once; same flight either way)")
    p.add_argument("--idle-timeout", type=SECONDS, default=30.0,
                   help="give up after this many seconds without a companion (default 30)")
    p.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                   help="SCHED_FIFO priority of the plant's stepping thread (default: 10 with --realtime, 0 = "
                        "normal scheduling in lockstep); refused with a note without CAP_SYS_NICE")
    p.add_argument("--cpu", type=int, default=-1, help="pin the plant to this CPU (default -1 = any)")
    _add_key(p)
    add_telemetry_options(p, "plant")

    p = sub.add_parser("fly", help="run the companion loop", description=(
        "Run the flight-controller companion: pose in -> FT-SMO -> position PID -> attitude law -> "
        "inverse mixer -> per-rotor thrusts out. Modules are chosen by name in the companion config."))
    _add_scenario(p)
    p.add_argument("--config", help="companion config in configs/companion/ (default: the scenario's, "
                                    "else default)")
    p.add_argument("--trajectory", help="trajectory type, overriding the config (see `qfc modules`)")
    p.add_argument("--plant", type=ADDRESS, default=("127.0.0.1", DEFAULT_PORT),
                   help=f"plant address HOST:PORT (default 127.0.0.1:{DEFAULT_PORT}); poses are taken from it only")
    p.add_argument("--port", type=PORT, default=0, help="local UDP port (default: any free one)")
    p.add_argument("--realtime", action="store_true", help="real-time mode (the plant steps on the wall clock)")
    p.add_argument("--idle-timeout", type=SECONDS, default=5.0,
                   help="stop after this many seconds without a pose (default 5)")
    p.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                   help="SCHED_FIFO priority of a real-time loop (default: the config's [loop] priority, 10 "
                        "unless set; 0 = normal "
                        "scheduling); refused quietly without CAP_SYS_NICE")
    p.add_argument("--cpu", type=int, help="pin the loop to this CPU (default: the config's [loop] cpu, -1 = any)")
    p.add_argument("--stage-times", type=Path, metavar="FILE",
                   help="write the per-stage tick durations (median, p99, p99.9, max) as JSON at exit")
    _add_key(p)
    add_telemetry_options(p, "companion")

    p = sub.add_parser("demo", help="fly a scenario with plant and companion as two processes", description=(
        "Start `qfc sitl` and `qfc fly` as two processes on UDP loopback, fly the scenario (default: helix "
        "(47), realistic profile, wind gusts, 60 s, lockstep) and print the RMS index (21) table from the "
        "ground-truth log."))
    _add_scenario(p)
    p.add_argument("--realtime", action="store_true", help="fly on the wall clock instead of lockstep")
    p.add_argument("--seed", type=SEED, help="random seed (overrides the scenario)")
    p.add_argument("--out", type=Path, help="folder for the logs and the flight's signing key (default "
                                            "runs/demo-<time>)")

    p = sub.add_parser("inject", help="inject or clear rotor faults in a running plant", description=(
        "Talk to a running plant over MAVLink. `loe` sets a partial loss of effectiveness (PARAM_SET), "
        "`off` fails a whole rotor (MAV_CMD_INJECT_FAILURE), `clear` removes every fault. Prints what the "
        "plant acknowledged; exits 1 if it refused, 2 if nothing answered."))
    link = argparse.ArgumentParser(add_help=False)
    link.add_argument("--plant", type=ADDRESS, default=("127.0.0.1", DEFAULT_PORT),
                      help=f"plant address HOST:PORT (default 127.0.0.1:{DEFAULT_PORT})")
    link.add_argument("--timeout", type=SECONDS, default=2.0, help="seconds to wait for each answer (default 2)")
    _add_key(link)
    isub = p.add_subparsers(dest="fault", required=True, metavar="FAULT")
    q = isub.add_parser("loe", help="partial loss of effectiveness of one rotor", parents=[link])
    q.add_argument("--rotor", type=int, required=True, choices=(1, 2, 3, 4))
    q.add_argument("--value", type=MAV_FLOAT, required=True,
                   help="gamma in [0, 1] (0.2 = 20 %% loss); the plant checks the range")
    q.add_argument("--at", type=SIM_TIME, help="start at this sim time in s (default: now)")
    q.add_argument("--until", type=SIM_TIME, help="end at this sim time in s (default: never)")
    q = isub.add_parser("off", help="complete failure of one rotor", parents=[link])
    q.add_argument("--rotor", type=int, required=True, choices=(1, 2, 3, 4))
    q = isub.add_parser("clear", help="clear faults (all rotors, or --rotor N)", parents=[link])
    q.add_argument("--rotor", type=int, choices=(1, 2, 3, 4))

    p = sub.add_parser("land", help="tell a flying companion to land (MAV_CMD_NAV_LAND)", description=(
        "Send COMMAND_LONG MAV_CMD_NAV_LAND to a companion's MAVLink GCS port (`qfc fly --gcs-port N`), as "
        "QGroundControl or MAVProxy (`long MAV_CMD_NAV_LAND`) would. The supervisor flies the spiral-in "
        "landing from where the vehicle is and spins the rotors down at touchdown. Exits 0 if accepted, 1 if "
        "refused (the reason is printed), 2 if nothing answered."))
    p.add_argument("--gcs", type=ADDRESS, default=("127.0.0.1", 14551),
                   help="the companion's GCS port HOST:PORT (default 127.0.0.1:14551)")
    p.add_argument("--timeout", type=SECONDS, default=2.0, help="seconds to wait for the answer (default 2)")
    _add_key(p)

    p = sub.add_parser("keygen", help="write a MAVLink 2 signing key file", description=(
        "Write a new signing key: 32 random bytes as 64 hex characters, mode 0600. Give it to every process of "
        f"a flight with --key PATH (or export {KEY_ENV}=PATH): each then signs what it sends and refuses "
        "unsigned, wrongly signed and replayed frames. A ground station gets the same key with "
        "MAVProxy's `signing key $(cat PATH)`."))
    p.add_argument("path", nargs="?", type=Path, metavar="PATH",
                   help=f"key file to write (default: ${KEY_ENV} if set, else {DEFAULT_KEY_PATH})")
    p.add_argument("--force", action="store_true", help="replace an existing key file")

    p = sub.add_parser("calibrate", help="measure the fault diagnoser's disturbance bounds", description=(
        "Fly N fault-free seeded flights of a scenario (in-process, pose through the wire codec) with the "
        "diagnoser's residual generator, and write the disturbance bounds (41) and D (40) = (1 + margin) x "
        "the extremes of the test function mu(chi3) into a bounds file (default: the one the scenario's "
        "[diagnoser] bounds names, under configs/diagnoser/)."))
    p.add_argument("scenario", metavar="SCENARIO", nargs="+",
                   help="fault-free scenario with a [diagnoser] table; several (flying the same companion) give one "
                        "bounds file that covers them all")
    p.add_argument("--flights", type=COUNT, default=10, help="number of fault-free flights per scenario (default 10)")
    p.add_argument("--seed0", type=SEED, default=1001,
                   help="first seed (default 1001: apart from the evaluation seeds 1, 2, ...)")
    p.add_argument("--margin", type=Number(float, 0.0), default=0.5,
                   help="bounds = (1 + margin) x observed extremes (default 0.5)")
    p.add_argument("--out", type=Path, help="bounds file to write")
    p.add_argument("--duration", type=SECONDS, help="flight length in s (default: the scenario's)")
    p.add_argument("--jobs", type=COUNT, default=1, help="flights in parallel (default 1)")
    p.add_argument("--vehicles", type=vehicle_list, metavar="LIST",
                   help="drawn vehicles to calibrate over ([plant] vehicle_draw, e.g. 1-10 or 1,3,5-7): --flights "
                        "seeded flights of each, every flight its own seed; the bounds file records them")

    p = sub.add_parser("report", help="evaluation reports (sub-commands)", description=(
        "Fly scenarios and print evaluation tables. `fd`: fault diagnosis against the plant's truth."))
    rsub = p.add_subparsers(dest="report", required=True, metavar="REPORT")
    q = rsub.add_parser("fd", help="fault diagnosis: detection, isolation, identification", description=(
        "Fly SCENARIO for n seeds with the diagnoser and print: detection and isolation delay after each "
        "fault onset, alarm on/off times per rotor against the truth, false alarms, the RMS index (48) of "
        "gamma - gamma_hat with its mean percentage error (Table 7); save Figs 13-18 as PNG."))
    q.add_argument("scenario", metavar="SCENARIO", help="scenario with a [diagnoser] table")
    q.add_argument("--seeds", type=COUNT, default=5, help="number of seeded flights (default 5)")
    q.add_argument("--seed0", type=SEED, default=1, help="first seed (default 1)")
    q.add_argument("--duration", type=SECONDS, help="flight length in s (default: the scenario's)")
    q.add_argument("--jobs", type=COUNT, default=1, help="flights in parallel (default 1)")
    q.add_argument("--out", type=Path, help="folder for the PNG figures (default runs/fd-<scenario>-<time>)")
    q.add_argument("--no-plots", action="store_true", help="print the tables only")
    q.add_argument("--vehicles", type=vehicle_list, metavar="LIST",
                   help="drawn vehicles to fly ([plant] vehicle_draw, e.g. 11-30): --seeds flights of each, every "
                        "flight its own seed from --seed0 on")
    q.add_argument("--companion", metavar="CONFIG",
                   help="companion config to fly (configs/companion/NAME.toml or a path; default: the scenario's); "
                        "one with a [supervisor] acts on the diagnosis, e.g. sequential")
    p = sub.add_parser("campaign", help="a sweep of seeded batch flights -> one results row per flight",
                       description=(
        "Fly a campaign spec (configs/campaigns/, docs/campaigns.md): the Cartesian product of its sweep axes "
        "(vehicle draws, rotor faults, disturbance scales, gains) and its seeds, as batch flights of up to "
        "--batch vehicles on every core (or a Dask cluster), scored on the fly: RMS per axis, peak error, "
        "detection/isolation times, false alarms, the supervisor's outcome. Writes one row per flight (CSV) "
        "and prints a summary."))
    p.add_argument("spec", metavar="SPEC", help="campaign spec: a TOML file, or a name under configs/campaigns/")
    p.add_argument("--jobs", type=COUNT, help="local processes (default: every core)")
    p.add_argument("--batch", type=COUNT,
                   help="vehicles per batch flight (default: the spec's); the rows depend on it to the last bits")
    p.add_argument("--cluster", metavar="tcp://HOST:PORT",
                   help="run the batch flights on this Dask distributed scheduler (the `cluster` extra)")
    p.add_argument("--out", type=Path, help="results table, .csv (default runs/campaign-<name>-<time>.csv)")
    p.add_argument("--limit", type=COUNT, help="fly only the first N flights of the campaign")
    if light:
        for name, text in HEAVY_VERBS.items():
            if name != "report":
                sub.add_parser(name, help=text)
    else:
        from qfc.controllers.aem_synthesis import add_synth_parser
        from qfc.studies.bench import add_bench_parser
        from qfc.studies.compare import add_compare_parser
        from qfc.studies.fac import add_fac_parser
        from qfc.studies.ftc import add_ftc_parser

        add_compare_parser(rsub)
        add_fac_parser(rsub)
        add_ftc_parser(rsub)
        add_synth_parser(sub)
        add_bench_parser(sub)
    sub.add_parser("modules", help="list the module names configs can choose")
    add_ground_verbs(sub)
    check_numeric_options(parser)  # the verbs defined in other modules get the same checks
    return parser


def signing_key(args) -> bytes | None:
    """The signing secret of ``--key`` (else of $QFC_KEY; none with --no-key)."""
    from qfc.wire.signing import KeyFileError, read_key

    path, option = (args.key, "--key") if args.key is not None else (os.environ.get(KEY_ENV) or None, KEY_ENV)
    if args.no_key or path is None:
        return None
    try:
        return read_key(path)
    except KeyFileError as exc:
        raise OptionError(option, str(exc)) from None


def warn_if_unsigned(verb: str, key: bytes | None) -> None:
    """Without a key: one line on stderr saying that the link is unauthenticated and what that exposes."""
    if key is None:
        print(f"qfc {verb}: no signing key (--key PATH or {KEY_ENV}): the MAVLink link is unauthenticated; "
              f"{UNAUTHENTICATED[verb]}", file=sys.stderr, flush=True)


def bind_error_option(exc, port_option: str, host_option: str | None = None) -> OptionError:
    """A failed bind (wire.BindError) as a user error of the option to blame: the host when it is not an
    address of this machine, else the port (in use, not allowed)."""
    blame = host_option if host_option is not None and exc.host_problem else port_option
    return OptionError(blame, str(exc))


def cmd_sitl(args) -> int:
    from qfc.scenario import load_scenario
    from sitl.plant import plant_config
    from sitl.server import PlantServer

    overrides, profile, source = {}, args.profile or "realistic", ""
    duration, seed = 60.0, 1
    if args.scenario:
        scn = load_scenario(args.scenario)
        overrides, source = scn.plant_overrides, scn.source
        profile = args.profile or scn.profile
        duration, seed = scn.duration, scn.seed
    extra: dict = {"plant": {"duration": args.duration or duration,
                             "seed": args.seed if args.seed is not None else seed}}
    if args.gusts is not None:
        extra["disturbances"] = {"gusts": args.gusts}
    if args.vehicle_draw is not None:
        extra["plant"]["vehicle_draw"] = args.vehicle_draw
    from qfc.config import merge

    cfg = plant_config(profile, merge(overrides, extra), source)
    if args.describe:
        from sitl.plant import Plant

        print(Plant(cfg).describe())
        return 0
    log = args.log or Path("runs") / f"truth-{time.strftime('%Y%m%d-%H%M%S')}.csv"
    key = signing_key(args)
    from qfc.wire.mavlink import BindError

    try:
        server = PlantServer(cfg, args.port, log, lockstep=not args.realtime, host=args.host,
                             idle_timeout=args.idle_timeout, strict_lockstep=args.strict_lockstep, signing=key)
    except BindError as exc:
        raise bind_error_option(exc, "--port", "--host") from None
    except OSError as exc:
        raise OptionError("--log" if args.log else "--log (default runs/)",
                          f"cannot write {log}: {exc.strerror or exc}") from None
    warn_if_unsigned("sitl", key)
    from qfc.ground.options import attach_plant_telemetry, close_all

    closers = attach_plant_telemetry(args, server)
    from qfc.realtime import REALTIME_PRIORITY, LoopRuntime, LoopSettings

    priority = args.priority if args.priority is not None else REALTIME_PRIORITY if args.realtime else 0
    if priority or args.cpu >= 0:  # after the telemetry threads: only the stepping thread is real-time
        runtime = LoopRuntime(LoopSettings(gc="python", priority=priority, cpu=args.cpu))
        runtime.enter()
        print(f"[sitl] scheduling: {'; '.join(runtime.notes)}", flush=True)
    try:
        return server.run()
    finally:
        close_all(closers)


def cmd_fly(args) -> int:
    from qfc.loop import Companion, build_stack
    from qfc.wire.mavlink import BindError

    stack, duration = build_stack(args.scenario, args.config, args.trajectory)
    if args.priority is not None or args.cpu is not None:
        from dataclasses import replace

        ls = stack.loop_settings
        stack.loop_settings = replace(ls, priority=ls.priority if args.priority is None else args.priority,
                                      cpu=ls.cpu if args.cpu is None else args.cpu)
    key = signing_key(args)
    try:
        companion = Companion(stack, args.plant, lockstep=not args.realtime, bind=("127.0.0.1", args.port),
                              duration=args.duration or duration, idle_timeout=args.idle_timeout, signing=key,
                              stage_times=args.stage_times)
    except BindError as exc:
        raise bind_error_option(exc, "--port") from None
    from qfc.ground.options import attach_companion_telemetry, close_all

    try:
        closers = attach_companion_telemetry(args, stack, companion)  # the GCS view takes the companion's key
    except BindError as exc:  # (attach closed the companion's endpoint)
        raise bind_error_option(exc, "--gcs-port") from None
    warn_if_unsigned("fly", key)
    try:
        return companion.run()
    finally:
        close_all(closers)


def cmd_demo(args) -> int:
    from qfc.demo import run_demo

    return run_demo(args.scenario or "helix47_gusts", realtime=args.realtime, duration=args.duration,
                    seed=args.seed, out=args.out)


def cmd_inject(args) -> int:
    from qfc.inject import run_inject

    key = signing_key(args)
    warn_if_unsigned("inject", key)
    return run_inject(args, key)


def cmd_land(args) -> int:
    from qfc.inject import run_land

    key = signing_key(args)
    warn_if_unsigned("land", key)
    return run_land(args, key)


def cmd_keygen(args) -> int:
    from qfc.wire.signing import KeyFileError, write_key

    path = args.path or Path(os.environ.get(KEY_ENV) or DEFAULT_KEY_PATH).expanduser()
    try:
        write_key(path, force=args.force)
    except KeyFileError as exc:
        raise OptionError("PATH", str(exc)) from None
    print(f"qfc keygen: wrote a new signing key to {path} (mode 0600); give it to the plant, the companion and "
          f"the ground tools with --key {path} or export {KEY_ENV}={path}")
    return 0


def cmd_calibrate(args) -> int:
    from qfc.studies.fd_flights import calibrate

    return calibrate(args.scenario, args.flights, args.seed0, args.margin, args.out, args.jobs, args.duration,
                     args.vehicles)


def cmd_report(args) -> int:
    if args.report == "fd":
        from qfc.studies.fd_report import report_fd

        return report_fd(args.scenario, list(range(args.seed0, args.seed0 + args.seeds)), args.duration,
                         args.jobs, None if args.no_plots else args.out or True, args.vehicles, args.companion)
    if args.report == "compare":
        from qfc.studies.compare import run_compare

        return run_compare(args)
    if args.report == "fac":
        from qfc.studies.fac import run_report_fac

        return run_report_fac(args)
    if args.report == "ftc":
        from qfc.studies.ftc import run_report_ftc

        return run_report_ftc(args)
    raise SystemExit(f"qfc report: unknown report {args.report!r}")


def cmd_campaign(args) -> int:
    if args.cluster is not None:
        scheme, sep, rest = args.cluster.rpartition("://")
        host, _, port = rest.rpartition(":")
        if (sep and scheme not in ("tcp", "tls")) or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise OptionError("--cluster", f"expected tcp://HOST:PORT (a Dask scheduler), got {args.cluster!r}")
    from qfc.studies.campaign import run_cli

    cluster = None if args.cluster is None else (args.cluster if "://" in args.cluster else f"tcp://{args.cluster}")
    return run_cli(args.spec, args.jobs, args.batch, cluster, args.out, args.limit)


def cmd_synth(args) -> int:
    from qfc.controllers.aem_synthesis import run_synth

    return run_synth(args)


def cmd_bench(args) -> int:
    from qfc.studies.bench import run_bench

    return run_bench(args)


def cmd_modules(args) -> int:
    from qfc import registry

    for kind in registry.KINDS:
        print(f"{kind:<20} {', '.join(registry.names(kind))}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(argv).parse_args(argv)
    ground = getattr(args, "ground_handler", None)  # monitor, record, plot, router: qfc/ground/options.py
    handler = ground or {"sitl": cmd_sitl, "fly": cmd_fly, "demo": cmd_demo, "inject": cmd_inject, "land": cmd_land,
               "keygen": cmd_keygen, "modules": cmd_modules, "calibrate": cmd_calibrate, "report": cmd_report,
               "campaign": cmd_campaign, "synth": cmd_synth, "bench": cmd_bench}[args.verb]
    try:
        return handler(args)
    except ConfigError as exc:
        print(f"qfc {args.verb}: config error: {exc}", file=sys.stderr)
        return 2
    except OptionError as exc:
        return print_error(args.verb, exc)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
