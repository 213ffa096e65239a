"""The plant's lockstep sends poses ahead when the mocap delay fixes them already; the flight must be the same,
bit for bit, as with strict alternation."""

from __future__ import annotations

import filecmp

from qfc.procs import fly_pair


def test_poses_sent_ahead_give_the_same_flight_as_strict_lockstep(tmp_path):
    common = ["--scenario", "helix47_gusts", "--duration", "4"]
    logs = {}
    for mode, extra in (("ahead", []), ("strict", ["--strict-lockstep"])):
        logs[mode] = tmp_path / f"{mode}.csv"
        plant, fly, _ = fly_pair([*common, *extra], common, logs[mode], echo=False)
        assert plant.proc.returncode == 0 and fly.proc.returncode == 0, plant.output + fly.output
        assert "stopped" not in plant.output
    assert logs["ahead"].stat().st_size > 0
    assert filecmp.cmp(logs["ahead"], logs["strict"], shallow=False)
