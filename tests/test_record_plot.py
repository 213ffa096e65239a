"""`qfc record` holds every sample the companion and the plant published (checked against their own
counts), and `qfc plot` turns the recording into PNGs. (The 60 s, 100 Hz acceptance run is
tools/record_acceptance.py; this is its short twin.)"""

from __future__ import annotations

import re

from qfc.ground.record import read_recording
from qfc.procs import Child
from tests.ground_support import tcp_endpoint

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_record_holds_every_sample_and_plot_makes_pngs(children, plant, tmp_path):
    endpoint = tcp_endpoint()
    out = tmp_path / "flight.mcap"
    rec = Child(["record", str(out), "--vehicle", "rec", "--zenoh-listen", endpoint, "--until-lost", "--wait", "30"],
                echo=False)
    children.append(rec)
    rec.wait_for(re.compile(r"\[record\] recording"), 20)
    zenoh_args = ["--telemetry", "--vehicle", "rec", "--zenoh-connect", endpoint]
    sitl, port = plant("--scenario", "helix47_gusts", "--duration", "6", "--log", str(tmp_path / "truth.csv"),
                       *zenoh_args)
    fly = Child(["fly", "--scenario", "helix47_gusts", "--config", "baseline",
                 "--duration", "6", "--plant", f"127.0.0.1:{port}",
                 *zenoh_args, "--zenoh-listen", "tcp/127.0.0.1:0"], echo=False)
    children.append(fly)
    assert fly.wait(90) == 0, fly.output
    assert sitl.wait(30) == 0, sitl.output
    assert rec.wait(30) == 0, rec.output

    published = re.search(r"telemetry: (\d+) state ticks, (\d+) health ticks, (\d+) mode samples; queued=\d+ "
                          r"dropped=(\d+)", fly.output)
    truth_published = re.search(r"telemetry: (\d+) truth samples; queued=\d+ dropped=(\d+)", sitl.output)
    assert published and truth_published, (fly.output[-800:], sitl.output[-800:])
    n_state, n_health, n_mode, dropped = map(int, published.groups())
    n_truth, truth_dropped = map(int, truth_published.groups())
    assert n_state == 600 and dropped == 0 and truth_dropped == 0  # 6 s at 100 Hz of sim time

    samples, meta = read_recording(out)
    for name in ("state", "reference", "estimate", "thrust"):
        assert [s["seq"] for s in samples[name]] == list(range(n_state)), name
    assert [s["seq"] for s in samples["loop"]] == list(range(n_health))
    assert [s["seq"] for s in samples["mode"]] == list(range(n_mode))
    assert [s["seq"] for s in samples["truth"]] == list(range(n_truth))
    assert all(s["gaps"] == 0 for s in meta["summary"].values())
    assert [e["alive"] for e in samples["liveliness"] if e["token"] == "alive"] == [True, False]

    pngs = tmp_path / "plots"
    plot = Child(["plot", str(out), "--out", str(pngs), "--t0", "3"], echo=False)
    children.append(plot)
    assert plot.wait(60) == 0, plot.output
    assert "RMS index (21)" in plot.output and "no diagnoser" in plot.output
    for name in ("positions", "trajectory", "angles", "thrusts", "rms"):
        data = (pngs / f"{name}.png").read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 20_000, name
