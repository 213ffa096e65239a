"""Record, calibrate and compare: the sequential diagnoser (qfc.diagnosers.sequential) against the thesis's
(qfc.diagnosers.fd, ``reduced_ftsmo``) on the same flights (issue 12, docs/fd_sharp.md).

The fdsharp_* scenarios fly the baseline companion (nothing acts on a diagnosis), so what a diagnoser sees of a
seeded flight does not depend on which diagnoser it is: ``record`` flies each seed once and keeps the diagnoser
inputs (pose from the wire, commanded thrusts) and the plant's truth; ``compare`` replays both diagnosers on them
(the thesis's with the settings and bounds of ``fd_nominal``, its calibrated reference) and scores both with
qfc.studies.fd_report.score_flight and identification_table, the scoring of ``qfc report fd``.

    python3 -m qfc.studies.fd_sequential record fdsharp_sequence --seeds 5 --out runs/fdsharp/sequence
    python3 -m qfc.studies.fd_sequential calibrate runs/fdsharp/cal47 runs/fdsharp/cal73 runs/fdsharp/calto
    python3 -m qfc.studies.fd_sequential compare runs/fdsharp/sequence [--set threshold=80]
    python3 -m qfc.studies.fd_sequential tradeoff --fault-free runs/fdsharp2/cal_* --faults runs/fdsharp2/calfault10 \
        --thresholds 0.1 0.5 2

``record`` flies all seeds in one batch flight (qfc.studies.batch, the engine of ``qfc campaign``; ``--single``: one
in-process flight per seed); the replays are batched over the vehicle axis.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from qfc.argtypes import vehicle_list
from qfc.config import Section
from qfc.diagnosers.sequential import SequentialDiagnoser, read_settings
from qfc.messages import Measurement
from qfc.metrics import LOST_TILT_DEG, first_tilt_past, windows
from qfc.scenario import Scenario, load_scenario
from qfc.studies.fd_flights import Flight, companion_of, recorded_ticks, replay_flight
from qfc.studies.fd_report import identification_table, score_flight

TRUTH_KEYS = ("phi", "theta", "T_cmd1", "T_cmd2", "T_cmd3", "T_cmd4", "z", "on_ground")
THESIS_SCENARIO = "fd_nominal"  # the thesis diagnoser's settings and bounds (helix47_gusts) come from here
THESIS_HELP = ("the scenario whose [diagnoser] and bounds the thesis's diagnoser replays with (default fd_nominal; "
               "fd_nominal_lab for recordings of the lab profile)")



# --- calibration -------------------------------------------------------------------------------------------


def replay(diag: SequentialDiagnoser, inputs: np.ndarray, bandwidth: float, dt: float,
           record: bool = True) -> dict[str, np.ndarray]:
    """Run ``diag`` (one vehicle) over recorded diagnoser inputs (rows t, position (3), eta1 (3), commanded
    thrust (4); the companion's rotor model gives the expected thrust: qfc.studies.fd_flights.recorded_ticks), as
    tools/fd_tune.py records them."""
    n = len(inputs)
    out = {k: np.zeros((n, 4)) for k in ("e", "S", "x", "var", "loe", "interval", "gamma")}
    out["alarms"] = np.zeros((n, 4), dtype=bool)
    out["detected"] = np.zeros(n, dtype=bool)
    out["active"] = np.zeros(n, dtype=bool)
    for k, (meas, thrust) in enumerate(recorded_ticks(inputs, bandwidth, dt)):
        d = diag.step(meas, None, thrust, dt)
        if record:
            out["e"][k] = d.filtered[0]
            out["S"][k] = diag.statistic[0]
            out["x"][k] = diag.x_last[0]
            out["var"][k] = diag.var_last[0]
            out["loe"][k] = d.loe_estimate[0]
            out["interval"][k] = d.loe_interval[0]
            out["gamma"][k] = diag.gamma[0]
            out["alarms"][k] = d.alarms[0]
            out["detected"][k] = d.detected[0]
            out["active"][k] = diag.active[0]
    return out


def replay_batch(diag: Any, recs: list[dict[str, Any]]) -> list[dict[str, np.ndarray]]:
    """Run one N-vehicle diagnoser ``diag`` (N = len(recs); the thesis's or the sequential) over N recordings at
    once, vehicle j on recording j (:func:`replay`'s columns, per recording; a shorter recording is padded with
    its last row, which is cut off again). The diagnosers are vectorised over the vehicle axis, so this is the
    replay of each recording alone up to the last bits of the batched kernels (einsum, solve).

    A recording whose ticks are not evenly spaced (``gaps``: a link that drops frames, a tick per delivered pose)
    is replayed alone, as the loop steps it (qfc.loop.tick_step: the time since the last tick, clamped, and a
    reacquire after a longer gap); the companion's rotor model steps one period per tick either way."""
    from qfc.actuators import RotorModel
    from qfc.loop import reacquire_samples, tick_step

    dt, bandwidth = recs[0]["dt"], recs[0]["bandwidth"]
    if any(r["dt"] != dt or r["bandwidth"] != bandwidth for r in recs):
        raise ValueError("replay_batch: the recordings have different periods or rotor models")
    gaps = any(r["gaps"] for r in recs)
    if gaps and len(recs) > 1:
        raise ValueError("replay_batch: a recording with gaps in its ticks is replayed alone")
    lengths = [len(r["inputs"]) for r in recs]
    K, N = max(lengths), len(recs)
    inp = np.empty((K, N, recs[0]["inputs"].shape[1]))
    for j, r in enumerate(recs):
        a = r["inputs"]
        inp[: len(a), j], inp[len(a):, j] = a, a[-1]
    model = RotorModel(N, bandwidth)
    seq = isinstance(diag, SequentialDiagnoser)
    names = ("residuals", "filtered", "fault_estimate", "loe_estimate") + (("S", "x", "var", "interval") if seq
                                                                            else ())
    out = {k: np.zeros((K, N, 4), dtype=np.float32 if k in ("residuals", "filtered", "S", "x", "var")
                       else float) for k in names}
    out["alarms"] = np.zeros((K, N, 4), dtype=bool)
    out["detected"] = np.zeros((K, N), dtype=bool)
    out["active"] = np.zeros((K, N), dtype=bool)
    last_t: float | None = None
    for k in range(K):
        row = inp[k]
        t, step = float(row[0, 0]), dt
        if gaps:
            step, long_gap = tick_step(last_t, t, dt)
            if long_gap and hasattr(diag, "reacquire"):
                diag.reacquire(reacquire_samples(dt))
            last_t = t
        d = diag.step(Measurement(t, row[:, 1:4], row[:, 4:7]), None, model.thrust.copy(), step)
        model.step(row[:, 7:11], dt)
        out["residuals"][k], out["filtered"][k] = d.residuals, d.filtered
        out["fault_estimate"][k], out["loe_estimate"][k] = d.fault_estimate, d.loe_estimate
        out["alarms"][k], out["detected"][k] = d.alarms, d.detected
        if seq:
            out["S"][k], out["x"][k], out["var"][k] = diag.statistic, diag.x_last, diag.var_last
            out["interval"][k], out["active"][k] = d.loe_interval, diag.active
    return [{key: arr[: lengths[j], j] for key, arr in out.items()} for j in range(N)]


def _batches(recs: list[dict[str, Any]], size: int = 25) -> list[list[dict[str, Any]]]:
    return [recs[i: i + size] for i in range(0, len(recs), size)]


def _replay_all(recs: list[dict[str, Any]], build: Any, size: int = 25) -> list[dict[str, np.ndarray]]:
    """:func:`replay_batch` of the diagnoser ``build(n, dt)`` over ``recs``, in their order: the evenly spaced
    ones ``size`` at a time, each one with gaps alone."""
    outs: list[dict[str, np.ndarray]] = []
    for group in _batches([r for r in recs if not r["gaps"]], size):
        outs += replay_batch(build(len(group), group[0]["dt"]), group)
    even = iter(outs)
    return [replay_batch(build(1, r["dt"]), [r])[0] if r["gaps"] else next(even) for r in recs]


def replay_sequential_batch(recs: list[dict[str, Any]], settings: dict[str, Any],
                            size: int = 25) -> list[dict[str, np.ndarray]]:
    """:func:`replay_batch` of the sequential diagnoser with ``settings``, ``size`` recordings at a time."""
    from qfc.model import load_vehicle

    return _replay_all(recs, lambda n, dt: SequentialDiagnoser(load_vehicle(), n, dt, settings), size)


def calibrate(recordings: list[dict[str, Any]], settings: dict[str, Any], margin: float = 0.5,
              jobs: int = 1) -> dict[str, Any]:
    """sigma, threshold, release_threshold and correlation from fault-free recorded flights (module docstring).

    Two passes (batched replays): the spread s_c of e = chi3 - b over the active ticks (b with the given
    settings), then with it the largest CUSUM sums and the correlation factor c = var(0.5 s means of x_i) /
    mean(sigma_i^2 / n). The sums scale as 1 / c exactly (the CUSUM recursion is positively homogeneous), so the
    thresholds are set for the calibrated c: threshold = release_threshold = (1 + margin) x max S_i x c_used / c."""
    del jobs  # one process: the replays are batched over the vehicle axis instead
    st = dict(settings)
    st["threshold"] = st["release_threshold"] = 1e30
    outs = replay_sequential_batch(recordings, st)
    sq, cnt = np.zeros(4), 0
    for o in outs:
        e = o["filtered"][o["active"]].astype(float)
        sq += (e * e).sum(axis=0)
        cnt += len(e)
    sigma = np.sqrt(sq / max(cnt, 1))
    st["sigma"] = sigma.tolist()
    peaks, ratios = [], []
    outs = replay_sequential_batch(recordings, st)
    for rec, o in zip(recordings, outs, strict=True):
        a = o["active"]
        peaks.append(o["S"][a].max(axis=0) if a.any() else np.zeros(4))
        x = o["x"][a].astype(float)
        m = max(1, int(round(0.5 / rec["dt"])))
        if len(x) < 4 * m:  # a flight lost at take-off: (almost) nothing tested
            continue
        blocks = x[: (len(x) // m) * m].reshape(-1, m, 4).mean(axis=1)
        ratios.append(blocks.var(axis=0) / (o["var"][a].astype(float).mean(axis=0) / m))
    c_used = float(st["correlation"])
    c = float(np.max(np.mean(np.array(ratios), axis=0)))
    peak = np.max(np.array(peaks), axis=0) * c_used / c
    h = float((1.0 + margin) * peak.max())
    per_flight = [[float(x) * c_used / c for x in pk] for pk in peaks]
    return {"sigma": [float(s) for s in sigma], "threshold": h, "release_threshold": h, "correlation": c,
            "peaks": [float(x) for x in peak], "per_flight_peaks": per_flight,
            "flights": [f"{r['meta']['scenario']}:{r['meta']['seed']}" for r in recordings]}


def _recorded_flight(scenario: str) -> tuple[Scenario, dict[str, Any]]:
    """The scenario and companion overrides a recording flies: the scenario's flight (the baseline's laws, nothing
    acts on a diagnosis) with the cheap residual monitor in the loop instead of its diagnoser, whose table (its
    settings, for the replays) is left out: the diagnosers are replayed on the recorded inputs."""
    scn = load_scenario(scenario)
    flown = replace(scn, companion_overrides={k: v for k, v in scn.companion_overrides.items() if k != "diagnoser"})
    overrides = {k: v for k, v in companion_of(scenario).items() if k != "diagnoser"}
    overrides["diagnoser"] = {"type": "residuals"}
    return flown, overrides


def record_one(scenario: str, seed: int, out: Path, vehicle: int | None = None, duration: float | None = None) -> str:
    """One in-process flight (qfc.sim.simulate) of ``seed`` (on drawn vehicle ``vehicle``, the plant's
    [plant] vehicle_draw, where given): a row per companion tick, so over a link that drops frames the rows are
    the delivered poses (the truth is taken at their times)."""
    from qfc.sim import simulate

    rows: list[np.ndarray] = []

    def tap(record, plant) -> None:
        m = record.measurement
        rows.append(np.concatenate([[m.t], m.position[0], m.eta1[0], record.rotors.thrust[0]]))

    flown, overrides = _recorded_flight(scenario)
    plant = None if vehicle is None else {"plant": {"vehicle_draw": int(vehicle)}}
    truth, stack = simulate(flown, overrides, plant, duration, seed=seed, on_tick=tap, companion="baseline")
    data = np.array(rows)
    at = np.clip(np.searchsorted(truth["t"], data[:, 0] - 1e-9), 0, len(truth["t"]) - 1)  # the truth at the ticks
    gamma = np.stack([truth[f"gamma{i}"][at] for i in range(1, 5)], axis=1)
    tilt = float(np.degrees(np.max(np.maximum(np.abs(truth["phi"]), np.abs(truth["theta"])))))
    meta = {"scenario": scenario, "seed": seed, "dt": stack.dt_nominal, "max_tilt_deg": tilt,
            "rotor_bandwidth": stack.rotor_model.bandwidth, "vehicle": vehicle,
            "date": time.strftime("%Y-%m-%d %H:%M:%S UTC")}
    path = out / f"seed{seed}.npz"
    np.savez_compressed(path, inputs=data, gamma=gamma, meta=json.dumps(meta),
                        **{f"truth_{k}": truth[k][at] for k in TRUTH_KEYS if k in truth})
    return f"{path} (max tilt {tilt:.1f} deg)"


def record_batch(scenario: str, seeds: list[int], out: Path, duration: float | None = None) -> list[str]:
    """:func:`record_one` for many seeds in one batch flight (qfc.studies.batch.fly_batch, the engine of
    ``qfc campaign``): the same flight of each seed to the last bits of the vectorised kernels, at a fraction of
    the cost; the same files (``seed<N>.npz``)."""
    from qfc.studies.batch import fly_batch

    rows: list[np.ndarray] = []
    gammas: list[np.ndarray] = []
    states: list[np.ndarray] = []

    def tap(record, plant) -> None:
        m = record.measurement
        t = np.full((m.position.shape[0], 1), m.t)
        rows.append(np.concatenate([t, m.position, m.eta1, record.rotors.thrust], axis=1))
        gammas.append(plant.gamma.copy())
        s = plant.state
        states.append(np.stack([s[:, 6], s[:, 7], s[:, 2]], axis=1))

    flown, overrides = _recorded_flight(scenario)
    flight = fly_batch(flown, seeds, duration, "baseline", overrides, keep_truth=False, on_tick=tap)
    data, gamma, state = np.stack(rows, axis=1), np.stack(gammas, axis=1), np.stack(states, axis=1)
    lines = []
    for j, seed in enumerate(seeds):
        tilt = float(np.degrees(np.max(np.maximum(np.abs(state[j, :, 0]), np.abs(state[j, :, 1])))))
        meta = {"scenario": scenario, "seed": int(seed), "dt": flight.stack.dt_nominal, "max_tilt_deg": tilt,
                "rotor_bandwidth": flight.stack.rotor_model.bandwidth, "batch": len(seeds),
                "date": time.strftime("%Y-%m-%d %H:%M:%S UTC")}
        path = out / f"seed{seed}.npz"
        np.savez_compressed(path, inputs=data[j], gamma=gamma[j], meta=json.dumps(meta), truth_phi=state[j, :, 0],
                            truth_theta=state[j, :, 1], truth_z=state[j, :, 2])
        lines.append(f"{path} (max tilt {tilt:.1f} deg)")
    return lines


def load(folder: Path) -> list[dict[str, Any]]:
    out = []
    for p in sorted(folder.glob("seed*.npz"), key=lambda p: int(p.stem[4:])):
        z = np.load(p)
        meta = json.loads(str(z["meta"]))
        truth = {k: z[f"truth_{k}"] for k in TRUTH_KEYS if f"truth_{k}" in z}
        inputs, gamma = z["inputs"], z["gamma"]
        # A lost vehicle (|roll| or |pitch| past LOST_TILT_DEG) is scored up to the loss only.
        n = first_tilt_past(truth["phi"], truth["theta"], LOST_TILT_DEG)
        meta["lost_at"] = None if n is None else float(inputs[n, 0])
        if n is not None:
            inputs, gamma, truth = inputs[:n], gamma[:n], {k: v[:n] for k, v in truth.items()}
        # Ticks not evenly spaced (a link that drops frames): replayed one by one with the loop's gap rules.
        gaps = bool(len(inputs) > 1 and np.max(np.diff(inputs[:, 0])) > 1.5 * meta["dt"])
        out.append({"inputs": inputs, "gamma": gamma, "meta": meta, "dt": meta["dt"],
                    "bandwidth": meta["rotor_bandwidth"], "truth": truth, "gaps": gaps})
    return out


def sequential_settings(scenario: str, sets: dict[str, Any] | None = None) -> dict[str, Any]:
    table = dict(companion_of(scenario)["diagnoser"])
    table.update(sets or {})
    return read_settings(Section(table, scenario, ("diagnoser",)))


def replay_sequential(rec: dict[str, Any], settings: dict[str, Any]) -> Flight:
    from qfc.model import load_vehicle

    start = time.perf_counter()
    d = SequentialDiagnoser(load_vehicle(), 1, rec["dt"], settings)
    o = replay(d, rec["inputs"], rec["bandwidth"], rec["dt"])
    T = np.zeros_like(o["loe"])
    f = Flight(rec["meta"]["seed"], rec["inputs"][:, 0], o["e"], o["e"], o["detected"], o["alarms"], T, o["loe"],
               rec["gamma"], rec["truth"], time.perf_counter() - start)
    f.interval = o["interval"]  # type: ignore[attr-defined]
    return f


def replay_thesis(rec: dict[str, Any]) -> Flight:
    from qfc.diagnosers.bounds import load_calibration
    from qfc.diagnosers.fd import FaultDiagnoser
    from qfc.diagnosers.fd import read_settings as fd_settings
    from qfc.model import load_vehicle

    table = companion_of(THESIS_SCENARIO)["diagnoser"]
    settings = fd_settings(Section(table, THESIS_SCENARIO, ("diagnoser",)))
    cal = load_calibration(table["bounds"], THESIS_SCENARIO)
    dt = rec["dt"]
    diag = FaultDiagnoser(load_vehicle(), 1, dt, settings, cal)
    return replay_flight(diag, rec["inputs"], rec["bandwidth"], dt, rec["meta"]["seed"], rec["gamma"], rec["truth"])


def _as_flight(rec: dict[str, Any], o: dict[str, np.ndarray]) -> Flight:
    f = Flight(rec["meta"]["seed"], rec["inputs"][:, 0], o["residuals"], o["filtered"], o["detected"], o["alarms"],
               o["fault_estimate"], o["loe_estimate"], rec["gamma"], rec["truth"], 0.0,
               vehicle=rec["meta"].get("vehicle"), lost_at=rec["meta"].get("lost_at"))
    if "interval" in o:
        f.interval = o["interval"]  # type: ignore[attr-defined]
    return f


def sequential_flights(recs: list[dict[str, Any]], settings: dict[str, Any]) -> list[Flight]:
    """The sequential diagnoser replayed (batched) on ``recs``, as Flights for score_flight."""
    return [_as_flight(r, o) for r, o in zip(recs, replay_sequential_batch(recs, settings), strict=True)]


def thesis_flights(recs: list[dict[str, Any]], size: int = 25, scenario: str = THESIS_SCENARIO) -> list[Flight]:
    """The thesis's diagnoser (the settings and bounds of ``scenario``, fd_nominal's by default) replayed
    (batched) on ``recs``."""
    from qfc.diagnosers.bounds import load_calibration
    from qfc.diagnosers.fd import FaultDiagnoser
    from qfc.diagnosers.fd import read_settings as fd_settings
    from qfc.model import load_vehicle

    table = companion_of(scenario)["diagnoser"]
    settings = fd_settings(Section(table, scenario, ("diagnoser",)))
    cal = load_calibration(table["bounds"], scenario)
    outs = _replay_all(recs, lambda n, dt: FaultDiagnoser(load_vehicle(), n, dt, settings, cal), size)
    return [_as_flight(r, o) for r, o in zip(recs, outs, strict=True)]


def onset_metrics(f: Flight) -> list[dict[str, Any]]:
    """Per fault window: detection and isolation delay, wrong-rotor alarms raised in it, time until gamma_hat is
    within 20 % of the truth (first entry, and from when it stays), mean |gamma_hat - gamma| / gamma over the
    window from the isolation on and over the whole window, release delay."""
    sc = score_flight(f)
    t = f.t
    out = []
    for o in sc["onsets"]:
        i = o["rotor"] - 1
        start = o["at"]
        end = next((e["at"] for e in sc["ends"] if e["rotor"] == o["rotor"] and e["at"] > start), None)
        stop = end if end is not None else float(t[-1])
        m = (t >= start) & (t < stop)
        g = f.gamma[m, i]
        gh = f.loe_estimate[m, i]
        within = np.abs(gh - g) <= 0.2 * g
        first = float(t[m][np.argmax(within)] - start) if within.any() else None
        stays = None
        if within.any() and within[-1]:
            outside = np.flatnonzero(~within)
            stays = float(t[m][outside[-1] + 1] - start) if outside.size else 0.0
        err_all = float(np.mean(np.abs(gh - g) / g))
        iso = o["isolate"]
        after = m & (t >= start + (iso if iso is not None else np.inf))
        err_iso = float(np.mean(np.abs(f.loe_estimate[after, i] - f.gamma[after, i]) / f.gamma[after, i])) \
            if after.any() else None
        bias = float(np.mean(f.loe_estimate[after, i] - f.gamma[after, i])) if after.any() else None
        wrong = []
        for j in range(4):
            if j == i or np.any(f.gamma[m, j] > 0):
                continue
            a = f.alarms[:, j]
            rise = np.flatnonzero(~a[:-1] & a[1:]) + 1
            wrong += [float(t[k]) for k in rise if start <= t[k] < stop]
        release = next((e["off"] for e in sc["ends"] if e["rotor"] == o["rotor"] and e["at"] == end), None)
        out.append({"rotor": o["rotor"], "at": start, "gamma": o["gamma"], "detect": o["detect"],
                    "detect_was_on": o["detect_was_on"], "isolate": iso, "wrong": wrong, "within20": first,
                    "stays20": stays, "err_all": err_all, "err_iso": err_iso, "bias": bias,
                    "end": end, "release": release})
    return out


def _s(x: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def compare(folder: Path, sets: dict[str, Any], jobs: int = 1, full: bool = False,
            thesis_scenario: str = THESIS_SCENARIO) -> int:
    recs = load(folder)
    scenario = recs[0]["meta"]["scenario"]
    settings = sequential_settings(scenario, sets)
    lost = [f"seed {r['meta']['seed']} at {r['meta']['lost_at']:.2f} s" for r in recs if r["meta"]["lost_at"]]
    print(f"compare on {folder}: scenario {scenario}, {len(recs)} flights (seeds "
          f"{', '.join(str(r['meta']['seed']) for r in recs)}); lost (scored up to the loss): "
          f"{', '.join(lost) or 'none'}", flush=True)
    seq, thesis = sequential_flights(recs, settings), thesis_flights(recs, scenario=thesis_scenario)
    rows: dict[str, list[dict[str, Any]]] = {}
    for name, flights in (("thesis", thesis), ("sequential", seq)):
        per = [onset_metrics(f) for f in flights]
        rows[name] = [dict(r, seed=f.seed) for f, rs in zip(flights, per, strict=True) for r in rs]
        scores = [score_flight(f) for f in flights]
        rows[name + "_fa"] = [{"false_alarms": len(s["false_alarms"]), "false_det": len(s["false_detections"]),
                               "dropouts": len(s["dropouts"]), "fa_list": s["false_alarms"],
                               "wrong": len(s["wrong_rotor"]), "wrong_list": s["wrong_rotor"],
                               "lost_at": s["lost_at"], "seed": f.seed} for f, s in zip(flights, scores, strict=True)]
        if full:
            print(f"\n== {name}: per onset")
            print(f"{'seed':>6}{'rotor':>6}{'onset':>7}{'gamma':>6}{'detect':>8}{'isolate':>8}{'wrong':>6}"
                  f"{'in20%':>7}{'stay20':>7}{'err%':>7}{'errI%':>7}{'bias':>8}{'release':>8}")
            for r in rows[name]:
                det = "on" if r["detect_was_on"] else _s(r["detect"])
                print(f"{r['seed']:>6}{r['rotor']:>6}{r['at']:>7.1f}{r['gamma']:>6.2f}{det:>8}{_s(r['isolate']):>8}"
                      f"{len(r['wrong']):>6}{_s(r['within20']):>7}{_s(r['stays20']):>7}"
                      f"{100 * r['err_all']:>7.1f}"
                      f"{_s(None if r['err_iso'] is None else 100 * r['err_iso'], '{:.1f}'):>7}"
                      f"{_s(r['bias'], '{:+.4f}'):>8}{_s(r['release']):>8}")
        rows[name + "_table7"] = identification_table(flights)
    summary(rows)
    return 0


def _stat(xs: list[float | None]) -> str:
    ok = [x for x in xs if x is not None]
    if not ok:
        return f"-/{len(xs)}"
    miss = len(xs) - len(ok)
    return f"{np.mean(ok):.3f}/{np.max(ok):.3f}" + (f" ({miss} miss)" if miss else "")


def summary(rows: dict[str, list[dict[str, Any]]]) -> None:
    """Per fault of the scenario, both diagnosers: mean/max over seeds."""
    print("\nPer fault (mean/max over seeds, s; err%: mean |gamma_hat - gamma| / gamma over the fault window; "
          "Tab7%: Table 7's Mean-e% (RMS index (48), 1 s); wrong: wrong-rotor alarms in the window)")
    print(f"{'fault':<16}{'diagnoser':<11}{'detect':>18}{'isolate':>18}{'wrong':>6}{'in 20 %':>18}{'err%':>7}"
          f"{'Tab7%':>7}{'bias':>8}{'release':>18}")
    keys = sorted({(r["rotor"], r["at"], r["gamma"]) for r in rows["thesis"]}, key=lambda k: (k[1], k[0]))
    for rotor, at, gamma in keys:
        for name in ("thesis", "sequential"):
            rs = [r for r in rows[name] if r["rotor"] == rotor and r["at"] == at]
            t7 = [x for x in rows[name + "_table7"] if x["rotor"] == rotor and abs(float(x["window"][1:].split(",")[0])
                                                                                  - at) < 0.6]
            det = [None if r["detect_was_on"] else r["detect"] for r in rs]
            print(f"{f'r{rotor} {100 * gamma:.0f}% @{at:.0f}s':<16}{name:<11}{_stat(det):>18}"
                  f"{_stat([r['isolate'] for r in rs]):>18}{sum(len(r['wrong']) for r in rs):>6} "
                  f"{_stat([r['within20'] for r in rs]):>18}{100 * np.mean([r['err_all'] for r in rs]):>7.1f}"
                  f"{(t7[0]['percent'] if t7 else float('nan')):>7.1f}"
                  f"{np.mean([r['bias'] for r in rs if r['bias'] is not None] or [np.nan]):>+8.4f} "
                  f"{_stat([r['release'] for r in rs]) if any(r['end'] is not None for r in rs) else '-':>18}")
    for name in ("thesis", "sequential"):
        fa = rows[name + "_fa"]
        for key, what in (("fa_list", "false alarms"), ("wrong_list", "wrong-rotor alarms")):
            listed = [f"seed {x_['seed']} r{r} {x:.2f}s" for x_ in fa for r, x in x_[key]]
            if listed:
                print(f"  {name}: {what} at " + ", ".join(listed[:20]))
        lost = [f"seed {x['seed']} at {x['lost_at']:.2f} s" for x in fa if x["lost_at"] is not None]
        print(f"  {name}: false alarms (A_i rising in fault-free time) {sum(x['false_alarms'] for x in fa)}, "
              f"wrong-rotor alarms (a healthy rotor while another is faulty) {sum(x['wrong'] for x in fa)}, "
              f"false detections {sum(x['false_det'] for x in fa)}, dropouts {sum(x['dropouts'] for x in fa)}; "
              f"lost {len(lost)} ({', '.join(lost) or 'none'}; scored up to the loss)")


def false_alarms(folder: Path, sets: dict[str, Any], jobs: int = 1, thesis_scenario: str = THESIS_SCENARIO) -> int:
    """Fault-free recordings: false alarms and detections of both diagnosers, and the largest CUSUM sum."""
    recs = load(folder)
    settings = sequential_settings(recs[0]["meta"]["scenario"], sets)
    seq, thesis = sequential_flights(recs, settings), thesis_flights(recs, scenario=thesis_scenario)
    for name, flights in (("thesis", thesis), ("sequential", seq)):
        sc = [score_flight(f) for f in flights]
        first = [f"seed {f.seed} r{r} {x:.1f}s" for f, s in zip(flights, sc, strict=True) for r, x in s["false_alarms"]]
        print(f"{name}: {len(flights)} flights, false alarms {sum(len(s['false_alarms']) for s in sc)} "
              f"({', '.join(first[:12])}), false detections {sum(len(s['false_detections']) for s in sc)}")
    return 0


def tradeoff(fault_free: list[Path], faulty: list[Path], thresholds: list[float], sets: dict[str, Any]) -> int:
    """The trade-off curve (issue 12) of the sequential diagnoser over its threshold h (= release threshold):
    per h, the fault-free flights (recordings ``fault_free``) whose largest CUSUM sum exceeds h, i.e. with at
    least one false alarm (one replay with h = infinity: before any alarm the sums do not depend on h but for
    the baseline's freeze at h / 2), and the detection delay of every onset of the fault recordings ``faulty``
    (a replay per h). A markdown table."""
    ff = [rec for folder in fault_free for rec in load(folder)]
    st = sequential_settings(ff[0]["meta"]["scenario"], dict(sets, threshold=1e30, release_threshold=1e30))
    peaks = np.array([float(o["S"][o["active"]].max()) if o["active"].any() else 0.0
                      for o in replay_sequential_batch(ff, st)])
    faults = {folder.name: load(folder) for folder in faulty}
    print(f"fault-free: {len(ff)} flights of {', '.join(str(f) for f in fault_free)}; largest sum {peaks.max():.3f}")
    print(f"| h | flights with a false alarm (of {len(ff)}) | "
          + " | ".join(f"detect {name} mean/max (s)" for name in faults) + " |")
    print("|---|---|" + "---|" * len(faults))
    for h in thresholds:
        cells = []
        for recs in faults.values():
            hs = sequential_settings(recs[0]["meta"]["scenario"], dict(sets, threshold=h, release_threshold=h))
            ms = [m for f in sequential_flights(recs, hs) for m in onset_metrics(f) if not m["detect_was_on"]]
            d = [m["detect"] for m in ms if m["detect"] is not None]
            cells.append((f"{np.mean(d):.3f}/{np.max(d):.3f}" if d else "-")
                         + (f" ({len(ms) - len(d)} missed)" if len(d) < len(ms) else ""))
        print(f"| {h:g} | {int((peaks > h).sum())} | " + " | ".join(cells) + " |", flush=True)
    return 0


def parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, _, value = item.partition("=")
        out[key] = json.loads(value)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m qfc.studies.fd_sequential", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("scenario")
    r.add_argument("--seeds", type=int, default=5)
    r.add_argument("--seed0", type=int, default=1)
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--jobs", type=int, default=1)
    r.add_argument("--single", action="store_true", help="one in-process flight per seed (qfc.sim.simulate) "
                   "instead of one batch flight of all seeds")
    r.add_argument("--duration", type=float, default=None)
    r.add_argument("--vehicles", type=vehicle_list, default=None,
                   help="drawn vehicles ([plant] vehicle_draw), e.g. 1-10 or 3,5: one in-process flight per vehicle, "
                   "seeds --seed0 on (--seeds is ignored)")
    c = sub.add_parser("calibrate")
    c.add_argument("folders", type=Path, nargs="+")
    c.add_argument("--margin", type=float, default=0.5)
    c.add_argument("--set", nargs="*", default=[])
    c.add_argument("--out", type=Path, default=None, help="also write the result (JSON) here")
    m = sub.add_parser("compare")
    m.add_argument("folder", type=Path)
    m.add_argument("--set", nargs="*", default=[])
    m.add_argument("--jobs", type=int, default=1)
    m.add_argument("--full", action="store_true")
    m.add_argument("--thesis", default=THESIS_SCENARIO, help=THESIS_HELP)
    f = sub.add_parser("false-alarms")
    f.add_argument("folder", type=Path)
    f.add_argument("--set", nargs="*", default=[])
    f.add_argument("--jobs", type=int, default=1)
    f.add_argument("--thesis", default=THESIS_SCENARIO, help=THESIS_HELP)
    o = sub.add_parser("tradeoff")
    o.add_argument("--fault-free", type=Path, nargs="+", required=True)
    o.add_argument("--faults", type=Path, nargs="*", default=[])
    o.add_argument("--thresholds", type=float, nargs="+", required=True)
    o.add_argument("--set", nargs="*", default=[])
    a = ap.parse_args(argv)
    if a.cmd == "record":
        a.out.mkdir(parents=True, exist_ok=True)
        vehicles: list[int | None] = list(a.vehicles) if a.vehicles else [None] * a.seeds
        seeds = list(range(a.seed0, a.seed0 + len(vehicles)))
        print(f"recording {a.scenario}, seeds {seeds[0]}..{seeds[-1]}"
              + (f", vehicles {', '.join(map(str, a.vehicles))}" if a.vehicles else "") + f" -> {a.out}", flush=True)
        if not a.single and not a.vehicles:
            for line in record_batch(a.scenario, seeds, a.out, a.duration):
                print(f"  {line}", flush=True)
            return 0
        with ProcessPoolExecutor(max_workers=max(1, a.jobs)) as pool:
            for line in pool.map(record_one, [a.scenario] * len(seeds), seeds, [a.out] * len(seeds), vehicles,
                                 [a.duration] * len(seeds)):
                print(f"  {line}", flush=True)
        return 0
    if a.cmd == "calibrate":
        recs = [rec for folder in a.folders for rec in load(folder)]
        if any(np.any(rec["gamma"] > 0) for rec in recs):
            print("calibration needs fault-free recordings", file=sys.stderr)
            return 2
        settings = sequential_settings(recs[0]["meta"]["scenario"], parse_sets(a.set))
        res = calibrate(recs, settings, a.margin)
        print(json.dumps(res, indent=1))
        if a.out:
            a.out.parent.mkdir(parents=True, exist_ok=True)
            a.out.write_text(json.dumps(res, indent=1))
        return 0
    if a.cmd == "compare":
        return compare(a.folder, parse_sets(a.set), a.jobs, a.full, a.thesis)
    if a.cmd == "tradeoff":
        return tradeoff(a.fault_free, a.faults, a.thresholds, parse_sets(a.set))
    return false_alarms(a.folder, parse_sets(a.set), a.jobs, a.thesis)


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["record_one", "record_batch", "replay_batch", "calibrate", "load", "compare", "onset_metrics", "windows"]
