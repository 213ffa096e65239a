"""``qfc report fd SCENARIO``: the diagnoser scored against the plant's truth over seeded flights.

Per fault onset: detection delay (the flag (40) rising, if it was down) and isolation delay (A_i rising);
per fault end: the delay of A_i falling. Alarm on/off times per rotor against the truth windows, false
alarms (A_i rising while gamma_i = 0), dropouts (A_i falling while gamma_i > 0), false detections. The RMS
index (48) of e_i = gamma_i - gamma_hat_i with DeltaT = 1 s, averaged sample-wise over the seeds as (20),
its min and mean over the rotor's fault window and the mean percentage error mean(e_RMS) / gamma_i
(Table 7 prints 0.018 / 0.2 = 9 % and 0.021 / 0.3 = 7 %). Saves Figs 13-18 as PNG.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from qfc.diagnosers.bounds import Calibration, load_calibration
from qfc.diagnosers.isolation import identification_matrix
from qfc.diagnosers.reduced_ftsmo import CHANNELS
from qfc.metrics import LOST_TILT_DEG, falling, first_after, first_tilt_past, rising, rms_index, windows
from qfc.model import load_vehicle, mixer_matrix
from qfc.scenario import load_scenario
from qfc.studies.fd_flights import (
    Flight,
    diagnoser_settings,
    flight_plan,
    fly_seeds,
    is_sequential,
    trim_text,
    vehicles_text,
)


def lost_at(f: Flight, tilt_deg: float = LOST_TILT_DEG) -> float | None:
    """When the flight's vehicle was lost (|roll| or |pitch| past ``tilt_deg``, qfc.studies.flights.lost): from
    the truth's phi and theta at the ticks where the flight keeps them, else the flight's own ``lost_at`` (a
    recording cut at the loss); None: not lost (or no way to tell, as for qfc campaign's change-tick flights)."""
    if "phi" in f.truth and "theta" in f.truth:
        n = len(f.t)
        k = first_tilt_past(f.truth["phi"][:n], f.truth["theta"][:n], tilt_deg)
        if k is not None:
            return float(f.t[k])
    return f.lost_at


def _event_time(t: float) -> float:
    """A fault's onset or end as the summary groups it over flights: to 0.1 s. Over a link that drops frames each
    flight first sees it at its own first tick after it (60.000 s in one flight, 60.004 s in the next): one fault,
    one summary line."""
    return round(t, 1)


def score_flight(f: Flight, tilt_deg: float = LOST_TILT_DEG) -> dict:
    """Events of one flight: onsets with delays, ends with delays, false alarms, wrong-rotor alarms, dropouts,
    false detections, and the loss of the vehicle.

    - false alarm: A_i rising in fault-free time (every gamma_j = 0);
    - wrong-rotor alarm: A_i rising on a healthy rotor (gamma_i = 0) while another rotor is faulty;
    - a lost vehicle (:func:`lost_at`) is scored up to the loss and reported as lost (``lost_at``): what a
      tumbling vehicle's residuals raise after it is no diagnosis to score."""
    lost = lost_at(f, tilt_deg)
    k_end = len(f.t) if lost is None else int(np.searchsorted(f.t, lost))
    t, gamma, alarms, detected = f.t[:k_end], f.gamma[:k_end], f.alarms[:k_end], f.detected[:k_end]
    onsets, ends = [], []
    false_alarms, wrong_rotor, dropouts = [], [], []
    healthy = np.all(gamma == 0, axis=1)
    for i in range(4):
        faulty = gamma[:, i] > 0
        for start, end in windows(t, faulty):
            k0 = np.searchsorted(t, start)
            det_was_on = bool(detected[k0 - 1]) if k0 > 0 else False
            t_det = None if det_was_on else first_after(t, detected, start)
            t_iso = first_after(t, alarms[:, i], start)
            if end is not None and t_iso is not None and t_iso >= end:
                t_iso = None
            onsets.append({"rotor": i + 1, "at": start, "gamma": float(gamma[k0, i]),
                           "detect": None if t_det is None else t_det - start, "detect_was_on": det_was_on,
                           "isolate": None if t_iso is None else t_iso - start})
            if end is not None:
                t_off = first_after(t, alarms[:, i], end, value=False)
                ends.append({"rotor": i + 1, "at": end, "off": None if t_off is None else t_off - end})
        on_edges = rising(t, alarms[:, i])
        k_on = np.searchsorted(t, on_edges)
        false_alarms += [(i + 1, float(x)) for x, k in zip(on_edges, k_on, strict=True) if healthy[k]]
        wrong_rotor += [(i + 1, float(x)) for x, k in zip(on_edges, k_on, strict=True)
                        if not faulty[k] and not healthy[k]]
        off_edges = falling(t, alarms[:, i])
        k_off = np.searchsorted(t, off_edges)
        dropouts += [(i + 1, float(x)) for x, k in zip(off_edges, k_off, strict=True) if faulty[k]]
    det_edges = rising(t, detected)
    false_det = [float(x) for x in det_edges if healthy[np.searchsorted(t, x)]]
    return {"onsets": onsets, "ends": ends, "false_alarms": sorted(false_alarms, key=lambda e: e[1]),
            "wrong_rotor": sorted(wrong_rotor, key=lambda e: e[1]), "dropouts": dropouts,
            "false_detections": false_det, "lost_at": lost,
            "alarm_windows": [windows(t, alarms[:, i]) for i in range(4)],
            "truth_windows": [windows(t, gamma[:, i] > 0) for i in range(4)]}


def _s(x: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def _windows_text(ws: list[tuple[float, float | None]]) -> str:
    return " ".join(f"[{a:.2f},{'end' if b is None else f'{b:.2f}'})" for a, b in ws) or "none"


def detectability(f: Flight, D: np.ndarray) -> list[dict]:
    """(39) for each fault window: ||f|| against 2 ||M^-1 zeta^-1 D||, and max_n |zeta M f|_n / D_n."""
    p = load_vehicle()
    M = mixer_matrix(p)
    out = []
    for i in range(4):
        for start, end in windows(f.t, f.gamma[:, i] > 0):
            m = (f.t >= start) & (f.t < (end if end is not None else np.inf))
            T = np.stack([f.truth[f"T_cmd{j}"][: len(f.t)][m] for j in range(1, 5)], axis=1)
            fault = f.gamma[m] * T
            cc = np.cos(f.truth["phi"][: len(f.t)][m]) * np.cos(f.truth["theta"][: len(f.t)][m])
            bound = 2.0 * np.linalg.norm(np.einsum("nij,j->ni", identification_matrix(p, cc), D), axis=1)
            zeta = np.stack([cc / p.mass] + [np.full_like(cc, j) for j in p.J_inv], axis=1)
            effect = np.abs(zeta * (fault @ M.T)) / D
            out.append({"rotor": i + 1, "at": start, "f": float(np.mean(np.linalg.norm(fault, axis=1))),
                        "bound39": float(np.mean(bound)), "ratio": float(np.mean(effect.max(axis=1)))})
    return out


def report_fd(scenario: str, seeds: list[int], duration: float | None = None, jobs: int = 1,
              out: Path | bool | None = True, vehicles: list[int] | None = None, companion: str | None = None) -> int:
    """Fly and score ``scenario``: the seeds ``seeds``, or with ``vehicles`` (drawn vehicles, the plant's
    [plant] vehicle_draw) len(seeds) seeds per vehicle, every flight its own seed from seeds[0] on; with the
    companion config ``companion`` (default: the scenario's; one with a supervisor acts on the diagnosis)."""
    scn = load_scenario(scenario)
    settings, bounds_name = diagnoser_settings(scenario, companion)
    cal = None if is_sequential(settings) else load_calibration(bounds_name, f"{scn.source} [diagnoser]")
    draws = None
    if vehicles:
        seeds, draws = flight_plan(vehicles, len(seeds), seeds[0])
    on = "" if draws is None else f" on drawn vehicles {vehicles_text(vehicles or [])}"
    flown = f", companion {companion}" if companion else ""
    print(f"qfc report fd: {scn.name} ({scn.description})\n  {len(seeds)} flights{on}, seeds {seeds[0]}..{seeds[-1]}, "
          f"{duration or scn.duration:g} s, profile {scn.profile}{flown}\n{settings_text(settings, cal)}", flush=True)
    cal_vehicles = sorted(set(cal.provenance.get("vehicles", []))) if cal is not None else []
    if cal_vehicles or draws is not None:
        shared = sorted(set(cal_vehicles) & set(draws or []))
        calibrated = f"vehicles {vehicles_text(cal_vehicles)}" if cal_vehicles else "no drawn vehicle"
        profile = cal.provenance.get("profile") if cal is not None else None
        print(f"  bounds calibrated on {calibrated} (profile {profile or '?'}); tested on "
              f"{'vehicles ' + vehicles_text(sorted(set(draws))) if draws else 'the scenario vehicle'}; shared: "
              f"{vehicles_text(shared) if shared else 'none'}", flush=True)
    flights = fly_seeds(scenario, seeds, None, jobs, duration, vehicles=draws, companion=companion)
    return report_flights(scn.name, flights, settings, cal, out)


def settings_text(settings: dict, cal: Calibration | None) -> str:
    """The diagnoser settings and bounds a report was made with, as two indented lines (the ``sequential``
    diagnoser, without bounds: its CUSUM settings)."""
    if is_sequential(settings):
        return (f"  sequential diagnoser (CUSUM/GLR, qfc/diagnosers/sequential.py): threshold "
                f"{settings['threshold']:g}, release {settings['release_threshold']:g}, design LOE "
                f"{settings['design_loe']:g}, sigma "
                f"{[round(x, 5) for x in settings['sigma']]}\n  correlation {settings['correlation']:g}, residual "
                f"dead time {settings.get('residual_delay', 0.0):g} s, lag {settings['residual_lag']:g} s, "
                f"identification time {settings['identification_time']:g} s, settle {settings['settle_time']:g} s")
    if cal is None:
        raise ValueError("settings_text: the thesis's diagnoser needs its bounds")
    trim = ""
    if settings.get("trim"):
        trim = (f"\n  trim learnt {settings['trim_start']:g}-{settings['trim_end']:g} s (|g_i| <= "
                f"{settings['trim_limit']:g}), common-loss tracker {settings['drift_time']:g} s; armed from "
                f"{max(settings['start_time'], settings['trim_end'] + settings['window']):g} s")
    return (f"  bounds {cal.provenance['source']} (margin {cal.margin:g}); window {settings['window']:g} s, "
            f"persistence {settings['persistence']} samples, start {settings['start_time']:g} s\n"
            f"  delta {settings['delta']}, isolation test {settings['isolation_test']}, trend horizon "
            f"{settings['trend_horizon']:g} s, model uncertainty {settings['model_uncertainty']:g}{trim}")


def report_flights(name: str, flights: list[Flight], settings: dict, cal: Calibration | None,
                   out: Path | bool | None = True) -> int:
    """The tables (and figures) of ``qfc report fd`` for flights already flown (or replayed); ``cal`` None for a
    diagnoser without bounds (``sequential``: no detectability (39), no bounds in Fig. 13)."""
    scores = [score_flight(f) for f in flights]
    lost = [(f, sc["lost_at"]) for f, sc in zip(flights, scores, strict=True) if sc["lost_at"] is not None]
    if lost:
        print(f"\nLost vehicles (|roll| or |pitch| > {LOST_TILT_DEG:g} deg), scored up to the loss: "
              + ", ".join(f"seed {f.label} at {x:.2f} s" for f, x in lost))

    print("\nFault onsets: delay after onset (s) of the detection flag (40) rising ('on' = already up) and of "
          "the rotor's alarm A_i")
    print(f"{'seed':>9}{'rotor':>6}{'onset':>8}{'gamma':>7}{'detect':>9}{'isolate':>9}")
    iso_delays: dict[tuple[int, float], list[float | None]] = {}
    for f, sc in zip(flights, scores, strict=True):
        for o in sc["onsets"]:
            det = "on" if o["detect_was_on"] else _s(o["detect"])
            print(f"{f.label:>9}{o['rotor']:>6}{o['at']:>8.2f}{o['gamma']:>7.2f}{det:>9}{_s(o['isolate']):>9}")
            iso_delays.setdefault((o["rotor"], _event_time(o["at"])), []).append(o["isolate"])
    ends: dict[tuple[int, float], list[float | None]] = {}
    if any(sc["ends"] for sc in scores):
        print("\nFault ends: delay (s) of A_i falling after the fault ends")
        print(f"{'seed':>9}{'rotor':>6}{'end':>8}{'A_i off':>9}")
        for f, sc in zip(flights, scores, strict=True):
            for e in sc["ends"]:
                print(f"{f.label:>9}{e['rotor']:>6}{e['at']:>8.2f}{_s(e['off']):>9}")
                ends.setdefault((e["rotor"], _event_time(e["at"])), []).append(e["off"])

    print("\nAlarm windows per rotor [on, off) against the truth")
    for f, sc in zip(flights, scores, strict=True):
        for i in range(4):
            if sc["alarm_windows"][i] or sc["truth_windows"][i]:
                print(f"  seed {f.label:>8} rotor {i + 1}: truth {_windows_text(sc['truth_windows'][i]):<28} "
                      f"alarm {_windows_text(sc['alarm_windows'][i])}")
    n_false = sum(len(sc["false_alarms"]) for sc in scores)
    n_wrong = sum(len(sc["wrong_rotor"]) for sc in scores)
    n_drop = sum(len(sc["dropouts"]) for sc in scores)
    n_fdet = sum(len(sc["false_detections"]) for sc in scores)
    print(f"\nFalse alarms (A_i rising in fault-free time, every gamma_j = 0): {n_false} over {len(flights)} flights"
          + (": " + ", ".join(f"seed {f.label} rotor {r} at {x:.2f} s" for f, sc in zip(flights, scores, strict=True)
                              for r, x in sc["false_alarms"]) if n_false else ""))
    print(f"Wrong-rotor alarms (A_i rising on a healthy rotor while another is faulty): {n_wrong}"
          + (": " + ", ".join(f"seed {f.label} rotor {r} at {x:.2f} s" for f, sc in zip(flights, scores, strict=True)
                              for r, x in sc["wrong_rotor"]) if n_wrong else ""))
    print(f"Dropouts (A_i falling while gamma_i > 0): {n_drop}"
          + (": " + ", ".join(f"seed {f.label} rotor {r} at {x:.2f} s" for f, sc in zip(flights, scores, strict=True)
                              for r, x in sc["dropouts"]) if n_drop else ""))
    print(f"False detections (flag (40) rising with every gamma_i = 0): {n_fdet}"
          + (": " + ", ".join(f"seed {f.label} at {x:.2f} s" for f, sc in zip(flights, scores, strict=True)
                              for x in sc["false_detections"]) if n_fdet else ""))

    trims = [f for f in flights if f.trim]
    if trims:
        print("\nTrim learnt in flight (apparent LOE g_i per rotor, fit over the trim window), and the common loss "
              "tracked at the end (battery sag)")
        for f in trims:
            print(f"  seed {f.label:>8}: {trim_text(f.trim)}")
        n_out = sum(bool(f.trim["out_of_range"]) for f in trims)
        print(f"  trims outside +-{trims[0].trim['limit']:g} (a fault present from the start): {n_out} of {len(trims)}")

    det = detectability(flights[0], cal.bounds.D) if cal is not None else []
    if det:
        print(f"\nDetectability (39) (seed {flights[0].label}, means over each fault window): ||f|| vs "
              "2||M^-1 zeta^-1 D||, and max_n |(zeta M f)_n| / D_n (> 1: the fault alone leaves the bounds)")
        for d in det:
            print(f"  rotor {d['rotor']} from {d['at']:.2f} s: ||f|| = {d['f']:.3f} N, (39) bound {d['bound39']:.3f} N "
                  f"({'holds' if d['f'] > d['bound39'] else 'fails'}); channel ratio {d['ratio']:.2f}")

    table = identification_table(flights)
    if table:
        print("\nIdentification: RMS index (48) of gamma_i - gamma_hat_i, DeltaT = 1 s, averaged over seeds "
              "(20); over each fault window (Table 7); err%: the mean of |gamma_hat_i - gamma_i| / gamma_i over "
              "the window's ticks, averaged over seeds")
        print(f"{'LOE':<8}{'window':>16}{'gamma':>7}{'Mean-eRMS':>11}{'Mean-e%':>9}{'err%':>7}{'min-eRMS':>10}"
              f"{'seed means':>30}")
        for row in table:
            seeds_txt = " ".join(f"{x:.3f}" for x in row["per_seed"])
            print(f"{'gamma' + str(row['rotor']):<8}{row['window']:>16}{row['gamma']:>7.2f}{row['mean']:>11.4f}"
                  f"{row['percent']:>8.1f}%{row['err_percent']:>6.1f}%{row['min']:>10.4f}  {seeds_txt}")

    # Summary against the acceptance of the thesis experiment.
    print("\nSummary")
    for (rotor, at), ds in sorted(iso_delays.items(), key=lambda x: x[0][1]):
        ok = [d for d in ds if d is not None]
        print(f"  onset rotor {rotor} at {at:.2f} s: isolated in {len(ok)}/{len(ds)} flights"
              + (f", delay mean {np.mean(ok):.3f} s, max {np.max(ok):.3f} s" if ok else ""))
    for (rotor, at), ds in sorted(ends.items(), key=lambda x: x[0][1]):
        ok = [d for d in ds if d is not None]
        print(f"  end rotor {rotor} at {at:.2f} s: alarm off in {len(ok)}/{len(ds)} flights"
              + (f", delay mean {np.mean(ok):.3f} s, max {np.max(ok):.3f} s" if ok else ""))
    print(f"  lost {len(lost)} of {len(flights)}, false alarms {n_false}, wrong-rotor alarms {n_wrong}, dropouts "
          f"{n_drop}, false detections {n_fdet}; "
          f"wall {sum(f.wall for f in flights):.0f} s for {len(flights)} flights")

    if out:
        folder = out if isinstance(out, Path) else Path("runs") / f"fd-{name}-{time.strftime('%Y%m%d-%H%M%S')}"
        from qfc.studies.fd_figures import save_figures

        paths = save_figures(flights, cal, folder, name)
        print(f"\nfigures: {', '.join(str(p) for p in paths)}")
    return 0


def identification_table(flights: list[Flight]) -> list[dict]:
    """Table 7's rows. Each flight's e_RMS (48) is taken on its own ticks and then read on the reference flight's
    (the longest; a link that drops frames gives every flight other ticks; (20) averages at equal times). A lost
    vehicle (:func:`lost_at`) counts up to its loss only: the mean over seeds at each time is over the flights
    still flying then."""
    ref = max(flights, key=lambda f: float(f.t[-1]) if lost_at(f) is None else lost_at(f))
    t = ref.t
    ends = [float(f.t[-1]) if lost_at(f) is None else lost_at(f) for f in flights]
    alive_end = min((float(f.t[-1]) for f in flights if lost_at(f) is None), default=float(t[-1]))
    n = int(np.searchsorted(t, alive_end, side="right"))
    rows = []
    for i in range(4):
        for start, end in windows(t[:n], ref.gamma[:n, i] > 0):
            m = (t[:n] >= start) & (t[:n] < (end if end is not None else np.inf))
            e_rms = np.array([np.where(t[:n] < stop, np.interp(t[:n], f.t, rms_index(
                f.t, f.gamma[:, i] - f.loe_estimate[:, i], 1.0)), np.nan)
                for f, stop in zip(flights, ends, strict=True)])
            flying = ~np.all(np.isnan(e_rms[:, m]), axis=0)
            if not flying.any():
                continue
            mean_curve = np.nanmean(e_rms[:, m][:, flying], axis=0)
            gamma = float(np.median(ref.gamma[:n, i][m]))
            relative = []  # each flight's mean |gamma_hat - gamma| / gamma over its own ticks of the window
            for f, stop in zip(flights, ends, strict=True):
                k = (f.t >= start) & (f.t < min(end if end is not None else np.inf, stop)) & (f.gamma[:, i] > 0)
                if k.any():
                    relative.append(float(np.mean(np.abs(f.loe_estimate[k, i] - f.gamma[k, i]) / f.gamma[k, i])))
            rows.append({"rotor": i + 1, "window": f"[{start:.0f},{'end' if end is None else f'{end:.0f}'})",
                         "gamma": gamma, "mean": float(mean_curve.mean()), "min": float(mean_curve.min()),
                         "percent": 100.0 * float(mean_curve.mean()) / gamma,
                         "err_percent": 100.0 * float(np.mean(relative)) if relative else float("nan"),
                         "per_seed": [float(np.nanmean(e[m])) if not np.all(np.isnan(e[m])) else float("nan")
                                      for e in e_rms]})
    return rows


__all__ = ["report_fd", "report_flights", "settings_text", "score_flight", "lost_at", "windows", "CHANNELS",
           "LOST_TILT_DEG"]
