"""``qfc campaign`` (qfc/studies/campaign.py): the tiny campaign (configs/campaigns/tiny.toml: 2 seeds x {no
fault, 30 % LOE of rotor 1 at 5.5 s}, 7 s flights, batch flights of 2) against the same flights flown one by one
through qfc.sim.simulate and scored from their truth logs as ``qfc report fd`` and qfc.metrics score them; the same
campaign on a local Dask cluster (127.0.0.1) gives the same table; spec errors are one clear line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qfc.config import CONFIG_DIR
from qfc.studies.campaign import (
    CampaignError,
    chunks,
    load_campaign,
    plan,
    read_table,
    run_campaign,
    write_table,
)

TINY = CONFIG_DIR / "campaigns" / "tiny.toml"


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> tuple:
    """The tiny campaign flown in 2 local processes; its result and its CSV."""
    out = tmp_path_factory.mktemp("campaign") / "local.csv"
    spec = load_campaign(TINY)
    return spec, run_campaign(spec, jobs=2, out=out, show_progress=False), out


def test_plan_and_chunks() -> None:
    spec = load_campaign(TINY)
    flights = plan(spec)
    assert [(f.index, f.seed, dict(f.params)["fault_loe"]) for f in flights] == [
        (0, 1, 0.0), (1, 2, 0.0), (2, 1, 0.3), (3, 2, 0.3)]
    assert flights[0].plant_overrides["faults"] == []
    assert flights[2].plant_overrides["faults"] == [{"rotor": 1, "loe": 0.3, "at": 5.5}]
    # one batch flight per group of overrides, cut at the batch size; the chunking never depends on the jobs
    assert [[f.index for f in c.flights] for c in chunks(spec, flights)] == [[0, 1], [2, 3]]
    assert [[f.index for f in c.flights] for c in chunks(spec, flights, batch=1)] == [[0], [1], [2], [3]]


def test_rows_match_single_flights(local) -> None:
    """Each row equals the single flight of its seed, flown through the wire codec (qfc.studies.fd_flights.fly,
    qfc report fd's own flights) and scored from the full series: RMS (qfc.metrics.index_table), peak error,
    tilt (qfc.studies.flights.lost's), and every fault-diagnosis score (qfc.studies.fd_report.score_flight)."""
    from qfc.config import Section
    from qfc.loop import companion_config
    from qfc.metrics import index_table, tracking_errors
    from qfc.registry import build
    from qfc.scenario import load_scenario
    from qfc.studies.fd_flights import fly
    from qfc.studies.fd_report import score_flight

    spec, result, _ = local
    assert [r["flight"] for r in result.rows] == [0, 1, 2, 3]
    scn = load_scenario("fd_nominal")
    cfg, src = companion_config(scn.companion, scn.companion_overrides)
    trajectory = build("trajectory", Section(cfg, src).sub("trajectory"), 1)
    flights = plan(spec)
    isolated = 0
    for row, fp in zip(result.rows, flights, strict=True):
        f = fly("fd_nominal", fp.seed, None, spec.duration, fp.plant_overrides)
        table = index_table(f.truth["t"], tracking_errors(f.truth, trajectory), t0=spec.rms_from)
        for axis in ("x", "y", "z", "psi"):
            assert row[f"rms_{axis}"] == pytest.approx(table[axis]["rms"], rel=1e-6), (row["flight"], axis)
        m = f.truth["t"] >= spec.rms_from
        xi = tracking_errors(f.truth, trajectory)["xi"][m]
        assert row["peak_error_m"] == pytest.approx(float(xi.max()), rel=1e-6)
        tilt = np.rad2deg(np.maximum(np.abs(f.truth["phi"]), np.abs(f.truth["theta"]))).max()
        assert row["max_tilt_deg"] == pytest.approx(float(tilt), rel=1e-6)
        assert row["lost"] is bool(tilt > spec.lost_tilt_deg)
        sc = score_flight(f)
        assert row["faults"] == len(sc["onsets"]) == (1 if dict(fp.params)["fault_loe"] > 0 else 0)
        assert row["false_alarms"] == len(sc["false_alarms"])
        assert row["false_detections"] == len(sc["false_detections"])
        assert row["dropouts"] == len(sc["dropouts"])
        healthy_alarm = f.alarms & (f.gamma == 0)
        assert row["false_alarm_s"] == pytest.approx(healthy_alarm.sum() * 0.002, abs=1e-9)
        if sc["onsets"]:
            o = sc["onsets"][0]
            for key, col in (("detect", "detect_s"), ("isolate", "isolate_s")):
                assert (row[col] is None) == (o[key] is None)
                if o[key] is not None:
                    assert row[col] == pytest.approx(o[key], abs=1e-9)
            isolated += row["isolated"]
        assert row["final_mode"] == "none"  # the baseline companion has no supervisor
    assert isolated == 2  # a 30 % loss is isolated in both faulty flights: the scores are not vacuous


def test_table_roundtrip_and_cli(local, tmp_path) -> None:
    """The CSV holds every row exactly (floats as repr); the CLI writes the same table."""
    spec, result, out = local
    rows = read_table(out)
    assert [float(r["rms_x"]) for r in rows] == [r["rms_x"] for r in result.rows]
    again = tmp_path / "again.csv"
    write_table(result, again)
    assert again.read_bytes() == out.read_bytes()
    cli = tmp_path / "cli.csv"
    proc = subprocess.run([sys.executable, "-m", "qfc", "campaign", str(TINY), "--jobs", "1", "--limit", "2",
                           "--out", str(cli)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "flights 2, lost 0" in proc.stdout and "false alarms" in proc.stdout
    # the first two flights are one batch flight in both runs: the same rows, bit for bit
    assert cli.read_text().splitlines() == out.read_text().splitlines()[:3]


def test_vehicle_draws_share_a_batch_flight(tmp_path: Path) -> None:
    """A vehicle_draw axis does not split the batch: one batch flight with a draw per vehicle, each row the single
    flight of its seed and draw (qfc.sim.simulate with [plant] vehicle_draw)."""
    from qfc.config import Section
    from qfc.loop import companion_config
    from qfc.metrics import index_table, tracking_errors
    from qfc.registry import build
    from qfc.scenario import load_scenario
    from qfc.sim import simulate

    path = tmp_path / "draws.toml"
    path.write_text("[campaign]\nscenario = \"fd_nominal\"\nduration = 1.5\nrms_from = 0.5\n[seeds]\n"
                    "list = [4]\n[sweep]\nvehicle_draw = [0, 3]\n")
    spec = load_campaign(path)
    assert len(chunks(spec, plan(spec))) == 1
    rows = run_campaign(spec, jobs=1, show_progress=False).rows
    assert [r["vehicle_draw"] for r in rows] == [0, 3] and "vehicle_draw" not in spec.plant_overrides
    scn = load_scenario("fd_nominal")
    trajectory = build("trajectory", Section(*companion_config(scn.companion, scn.companion_overrides))
                       .sub("trajectory"), 1)
    for row in rows:
        truth, _ = simulate("fd_nominal", None, {"plant": {"vehicle_draw": row["vehicle_draw"]}},
                            duration=spec.duration, seed=4)
        table = index_table(truth["t"], tracking_errors(truth, trajectory), t0=spec.rms_from)
        for axis in ("x", "y", "z", "psi"):
            assert row[f"rms_{axis}"] == pytest.approx(table[axis]["rms"], rel=1e-6), (row["vehicle_draw"], axis)
    assert rows[0]["rms_z"] != pytest.approx(rows[1]["rms_z"], rel=1e-3)  # the drawn body flies differently


def test_supervisor_outcome_matches_single_flight(tmp_path: Path) -> None:
    """With the default (fault-tolerant) companion and rotor 2 failing at 5.5 s, the row's final mode and rotor
    given up are those of the single flight of the same seed (qfc.studies.flights.fly)."""
    from qfc.studies.flights import FlightSpec, fly, lost
    from qfc.supervisor.modes import MODES

    path = tmp_path / "ftc.toml"
    path.write_text("[campaign]\nscenario = \"fd_nominal\"\ncompanion = \"default\"\nduration = 6.5\n"
                    "rms_from = 1.0\n[seeds]\nlist = [3]\n[sweep]\nfault_rotor = [2]\nfault_loe = [1.0]\n"
                    "fault_at = [5.5]\n")
    spec = load_campaign(path)
    row = run_campaign(spec, jobs=1, show_progress=False).rows[0]
    single = fly(FlightSpec("fd_nominal", 3, "default", {}, plan(spec)[0].plant_overrides, spec.duration))
    assert row["rotor_given_up"] == 2 == int(single.failed_rotor.max())
    assert row["final_mode"] == MODES[int(single.mode[-1])] != "nominal"
    assert row["lost"] is lost(single)


@pytest.fixture
def dask_cluster():
    """A local Dask cluster of 2 worker processes on 127.0.0.1, closed afterwards."""
    distributed = pytest.importorskip("distributed")
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=None, protocol="tcp")
    try:
        yield cluster
    finally:
        cluster.close()


def test_dask_cluster_same_table(local, dask_cluster, tmp_path) -> None:
    spec, result, out = local
    remote = tmp_path / "dask.csv"
    on_dask = run_campaign(spec, cluster=dask_cluster.scheduler_address, out=remote, show_progress=False)
    assert on_dask.where.startswith("Dask cluster tcp://127.0.0.1:")
    assert remote.read_bytes() == out.read_bytes()


@pytest.mark.parametrize(("text", "expected"), [
    ("[campaign]\nscenario = \"fd_nominal\"\nbogus = 1\n[seeds]\ncount = 1\n", "bogus"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\nwind = [1, 2]\n", "wind: unknown axis"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\nfault_rotor = [5]\nfault_loe = [0.1]\n",
     "fault_rotor: a rotor is 1..4"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\nfault_loe = [0.1]\n",
     "needs both fault_rotor and fault_loe"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\nvehicle_draw = []\n", "non-empty array"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\n\"plant.nosuch.x\" = [1]\n",
     "unknown axis"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\nfirst = 1\n", "count"),
    ("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[extra]\n", "[extra]: unknown table"),
])
def test_spec_errors(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(CampaignError) as info:
        load_campaign(path)
    message = str(info.value)
    assert expected in message and "\n" not in message and str(path) in message


def test_override_error_before_flying(tmp_path: Path) -> None:
    """A sweep value the companion refuses fails before any flight, naming the flight and the value."""
    path = tmp_path / "gain.toml"
    path.write_text("[campaign]\nscenario = \"fd_nominal\"\nduration = 1.0\nrms_from = 0.5\n[seeds]\ncount = 1\n"
                    "[sweep]\n\"companion.diagnoser.start_time\" = [0.5]\n")
    spec = load_campaign(path)
    with pytest.raises(CampaignError, match=r"flight 0 \(companion.diagnoser.start_time = 0.5\).*start_time"):
        run_campaign(spec, jobs=1, show_progress=False)


def test_cli_user_errors(tmp_path: Path) -> None:
    """One line naming the option (or the spec key), exit 2, no traceback."""
    for args, needle in ((["--cluster", "nonsense"], "--cluster"), (["--jobs", "0"], "--jobs"),
                         (["--out", str(tmp_path / "t.parquet"), "--limit", "1"], "--out")):
        proc = subprocess.run([sys.executable, "-m", "qfc", "campaign", str(TINY), *args], capture_output=True,
                              text=True, timeout=120)
        if needle == "--out" and proc.returncode == 0:  # pyarrow installed: a parquet table is allowed
            continue
        assert proc.returncode == 2, (args, proc.stderr)
        assert needle in proc.stderr and "Traceback" not in proc.stderr and len(proc.stderr.splitlines()) == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[campaign]\nscenario = \"fd_nominal\"\n[seeds]\ncount = 1\n[sweep]\nwind = [1]\n")
    proc = subprocess.run([sys.executable, "-m", "qfc", "campaign", str(bad)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "wind: unknown axis" in proc.stderr and "Traceback" not in proc.stderr


def test_cluster_without_dask(monkeypatch) -> None:
    """Without dask installed, --cluster is one line saying how to install it."""
    from qfc.argtypes import OptionError
    from qfc.studies.campaign import cluster_client

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(OptionError, match=r"--cluster: needs Dask distributed.*qfc\[cluster\]"):
        cluster_client("tcp://127.0.0.1:1")


def test_a_lost_vehicle_is_scored_up_to_its_loss(tmp_path: Path) -> None:
    """The baseline (no fault tolerance) with rotor 1 off at 5.5 s tumbles: the row says when it was lost, and the
    alarms its residuals raise while it tumbles are neither false nor wrong-rotor alarms (scored up to the loss),
    while the same flight scored whole would count them."""
    from qfc.studies.fd_flights import fly
    from qfc.studies.fd_report import score_flight

    path = tmp_path / "lost.toml"
    path.write_text("[campaign]\nscenario = \"fd_nominal\"\ncompanion = \"baseline\"\nduration = 9.0\n"
                    "rms_from = 1.0\n[seeds]\nlist = [3]\n[sweep]\nfault_rotor = [1]\nfault_loe = [1.0]\n"
                    "fault_at = [5.5]\n")
    spec = load_campaign(path)
    row = run_campaign(spec, jobs=1, show_progress=False).rows[0]
    assert row["lost"] and 5.5 < row["lost_at_s"] < 7.0, row
    assert row["false_alarms"] == 0 and row["wrong_rotor_alarms"] == 0
    flight = fly(spec.scenario, 3, None, spec.duration, plan(spec)[0].plant_overrides)
    whole = score_flight(flight, tilt_deg=1e9)  # never lost: every alarm of the tumble is scored
    assert whole["wrong_rotor"] or whole["false_alarms"]
