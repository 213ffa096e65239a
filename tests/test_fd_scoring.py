"""Scoring of fault diagnosis (qfc.studies.fd_report.score_flight, issue 12): false alarms in fault-free time apart
from wrong-rotor alarms, a lost vehicle scored as lost up to the loss; ``qfc report fd`` on a scenario whose
diagnoser is the sequential one; the batch recorder and replayer of qfc.studies.fd_sequential."""

from __future__ import annotations

import numpy as np

from qfc.cli import main
from qfc.studies.fd_flights import Flight
from qfc.studies.fd_report import lost_at, score_flight

DT = 0.01


def _flight(seconds: float = 8.0) -> Flight:
    t = np.arange(int(round(seconds / DT))) * DT
    n = len(t)
    z4 = np.zeros((n, 4))
    return Flight(1, t, z4.copy(), z4.copy(), np.zeros(n, dtype=bool), np.zeros((n, 4), dtype=bool), z4.copy(),
                  z4.copy(), z4.copy(), {"phi": np.zeros(n), "theta": np.zeros(n)}, 0.0)


def _on(f: Flight, rotor: int, a: float, b: float) -> None:
    m = (f.t >= a) & (f.t < b)
    f.alarms[m, rotor - 1] = True
    f.detected |= m


def test_wrong_rotor_alarms_apart_from_false_alarms_and_nothing_after_a_loss():
    f = _flight()
    f.gamma[(f.t >= 1.0) & (f.t < 3.0), 0] = 0.2
    _on(f, 1, 1.1, 3.2)  # the right rotor, released 0.2 s after the end
    _on(f, 2, 1.5, 1.7)  # a healthy rotor while rotor 1 is faulty: wrong rotor
    _on(f, 3, 4.0, 4.1)  # fault-free time: a false alarm (and a false detection)
    f.truth["theta"][f.t >= 6.0] = np.radians(75.0)  # tumbles at 6 s
    _on(f, 4, 6.5, 7.0)  # after the loss: not scored
    sc = score_flight(f)
    assert sc["lost_at"] == lost_at(f) and abs(sc["lost_at"] - 6.0) < 1e-9
    assert sc["wrong_rotor"] == [(2, 1.5)]
    assert [(r, round(x, 6)) for r, x in sc["false_alarms"]] == [(3, 4.0)]
    assert [round(x, 6) for x in sc["false_detections"]] == [4.0]
    assert len(sc["onsets"]) == 1 and abs(sc["onsets"][0]["isolate"] - 0.1) < 1e-9
    assert abs(sc["ends"][0]["off"] - 0.2) < 1e-9
    assert all(b is None or b <= 6.0 for ws in sc["alarm_windows"] for _, b in ws)


def test_a_vehicle_that_stays_level_is_not_lost_and_a_cut_recording_keeps_its_loss():
    f = _flight()
    f.truth["phi"][:] = np.radians(59.0)
    assert score_flight(f)["lost_at"] is None
    g = _flight()
    g.truth = {}
    g.lost_at = 5.0  # a recording cut at its loss (qfc.studies.fd_sequential.load)
    assert score_flight(g)["lost_at"] == 5.0


def test_report_fd_flies_and_scores_a_sequential_scenario(tmp_path, capsys):
    assert main(["report", "fd", "fdsharp_thesis", "--seeds", "1", "--seed0", "31", "--duration", "16.5",
                 "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "sequential diagnoser (CUSUM/GLR" in text
    assert "onset rotor 1 at 15.00 s: isolated in 1/1 flights" in text
    assert "wrong-rotor alarms 0" in text and "false alarms 0" in text and "lost 0 of 1" in text
    assert (tmp_path / "fig15_isolation.png").stat().st_size > 10_000


def test_batch_recording_replays_like_the_single_replay(tmp_path):
    from qfc.studies import fd_sequential as fs

    lines = fs.record_batch("fdsharp_hover", [41, 42], tmp_path, duration=4.0)
    assert len(lines) == 2 and (tmp_path / "seed42.npz").exists()
    recs = fs.load(tmp_path)
    assert [r["meta"]["seed"] for r in recs] == [41, 42] and len(recs[0]["inputs"]) == 2000
    assert not np.array_equal(recs[0]["inputs"][:, 1:4], recs[1]["inputs"][:, 1:4])  # two seeds, two flights
    st = fs.sequential_settings("fdsharp_hover")
    batch = fs.replay_sequential_batch(recs, st)
    for rec, o in zip(recs, batch, strict=True):
        from qfc.diagnosers.sequential import SequentialDiagnoser
        from qfc.model import load_vehicle

        one = fs.replay(SequentialDiagnoser(load_vehicle(), 1, rec["dt"], st), rec["inputs"], rec["bandwidth"],
                        rec["dt"])
        assert o["active"].any()  # airborne and armed within the 4 s
        assert np.allclose(o["filtered"], one["e"], atol=1e-5)
        assert np.allclose(o["S"], one["S"], atol=1e-5)


def test_tradeoff_table_counts_flights_over_each_threshold(tmp_path, capsys):
    from qfc.studies import fd_sequential as fs

    fs.record_batch("fdsharp_hover", [43, 44], tmp_path, duration=6.0)
    sets = {"design_loe": 0.002}  # a CUSUM tuned to a tiny loss: its sums grow on the noise of these short flights
    st = fs.sequential_settings("fdsharp_hover", dict(sets, threshold=1e30, release_threshold=1e30))
    peaks = [float(o["S"][o["active"]].max()) for o in fs.replay_sequential_batch(fs.load(tmp_path), st)]
    mid = float(np.mean(peaks))
    assert fs.tradeoff([tmp_path], [], [1e-12, mid, 1e9], sets) == 0
    rows = [line.split("|")[1:3] for line in capsys.readouterr().out.splitlines() if line.startswith("| ")
            and not line.startswith("| h ")]
    counts = [int(c) for _, c in rows]
    assert counts == [sum(p > h for p in peaks) for h in (1e-12, mid, 1e9)]
    assert counts[0] == 2 and counts[-1] == 0


def test_identification_table_counts_a_lost_vehicle_up_to_its_loss_only():
    from qfc.studies.fd_report import identification_table

    flights = []
    for k in range(2):
        f = _flight(10.0)
        f.gamma[f.t >= 2.0, 1] = 0.2
        f.loe_estimate[f.t >= 2.0, 1] = 0.2 + 0.01 * (k + 1)  # errors 0.01 and 0.02
        flights.append(f)
    flights[1].truth["phi"][flights[1].t >= 6.0] = np.radians(90.0)  # lost at 6 s
    flights[1].loe_estimate[flights[1].t >= 6.0, 1] = 0.0  # what a tumbling vehicle's diagnoser says: not scored
    (row,) = identification_table(flights)
    assert row["rotor"] == 2 and row["window"] == "[2,end)"
    assert abs(row["per_seed"][0] - 0.01) < 2e-3 and abs(row["per_seed"][1] - 0.02) < 2e-3
    assert 0.01 < row["mean"] < 0.02  # both seeds up to 6 s, the first alone after it
    assert abs(row["err_percent"] - 100 * (0.01 + 0.02) / 2 / 0.2) < 1e-9  # 5 % and 10 %, each up to its loss


def test_the_summary_groups_one_fault_seen_at_different_ticks(capsys):
    # Over a link that drops frames each flight first sees a fault's end at its own tick (3.000 s here, 3.004 s
    # there): one fault, one summary line over both flights.
    from qfc.studies.fd_report import report_flights

    flights = []
    for seed, first_tick in ((1, 0.0), (2, 0.004)):
        f = _flight()
        f.seed = seed
        f.t = f.t + first_tick
        f.gamma[(f.t >= 1.0) & (f.t < 3.0), 0] = 0.2
        _on(f, 1, 1.1, 3.2)
        flights.append(f)
    report_flights("synthetic", flights, {}, None, out=False)
    summary = capsys.readouterr().out.split("Summary")[-1]
    assert summary.count("end rotor 1") == 1 and "alarm off in 2/2 flights" in summary
    assert summary.count("onset rotor 1") == 1 and "isolated in 2/2 flights" in summary
