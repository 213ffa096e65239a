"""A configuration warning is printed once per process, however many stacks (a campaign's batches) are built."""

from __future__ import annotations

from qfc import loop
from qfc.loop import FlightStack
from qfc.model import load_vehicle
from qfc.studies.fd_flights import companion_of


def test_the_same_warning_is_printed_once(capsys):
    cfg = companion_of("fd_nominal")
    cfg["position_controller"] = dict(cfg["position_controller"], kp=[4.5, 4.5, 12.0])
    first = FlightStack(cfg, "fd_nominal", load_vehicle(), quiet=True)
    assert first.warnings and not loop._WARNED  # quiet: nothing printed
    stacks = [FlightStack(cfg, "fd_nominal", load_vehicle()) for _ in range(3)]
    assert all(s.warnings == first.warnings for s in stacks)  # each stack still knows it
    err = capsys.readouterr().err
    assert err.count("qfc: warning:") == 1 and "position_controller.kp" in err
