"""The fast CI subset of tools/fuzz_links.py: a signed lockstep hover of the real plant and companion, a few
thousand mixed attack datagrams at each of their three ports (plant, pose socket, GCS view), against the
undisturbed flight of the same seed.

Asserted: neither process crashes; every thrust command in the truth log is finite and in [0, T_max]; the truth
log is bit-identical to the undisturbed flight's (lockstep is deterministic, so not one datagram changed the
vehicle's state); every datagram sent to the plant and to the pose socket is accounted for by a drop reason of
the receiver's wire counters (or the kernel's receive-queue drops), none of them accepted.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from qfc.wire.mavlink import mavlink2
from tests.support import run_qfc
from tools.fuzz_links import (
    TARGETS,
    WIRE_REASONS,
    FlightOptions,
    FlightResult,
    Forge,
    delta,
    divergence,
    fly,
    plan,
    thrust_check,
    tracking_rms,
)

COUNT = 3000  # datagrams per port
DURATION = 6.0  # sim s: take-off and hover; the attack from 2 s to 5 s


@pytest.fixture(scope="module")
def flights(tmp_path_factory) -> tuple[FlightResult, FlightResult]:
    """The undisturbed and the attacked signed flight (same seed), each stopped whatever happens."""
    folder: Path = tmp_path_factory.mktemp("fuzz")
    key = folder / "fuzz.key"
    made = run_qfc(["keygen", str(key)])
    assert made.returncode == 0, made.stderr
    opts = FlightOptions(folder, duration=DURATION, seed=3)
    clean = fly(opts, key, None, 0, "clean")
    attacked = fly(opts, key, "mixed", COUNT, "mixed")
    return clean, attacked


def test_the_plan_is_reproducible_by_seed() -> None:
    def datagrams(seed: int) -> list[bytes]:
        cases = plan("mixed", 200, seed)
        return [c.data(123_456_000) if callable(c.data) else c.data for t in TARGETS for c in cases[t]
                if not c.replay]

    a, b, c = datagrams(5), datagrams(5), datagrams(6)
    # Packets signed with a wrong key carry the wall clock in their signing timestamp: compare the unsigned ones.
    unsigned = [i for i, d in enumerate(a) if len(d) > 2 and d[0] == 0xFD and not d[2] & 1]
    assert len(unsigned) > 100
    assert [a[i] for i in unsigned] == [b[i] for i in unsigned]
    assert [a[i] for i in unsigned] != [c[i] for i in unsigned if i < len(c)]


def test_forge_builds_what_it_says() -> None:
    forge = Forge(np.random.default_rng(0))
    unknown = forge.unknown_id("plant").data
    assert isinstance(unknown, bytes) and unknown[0] == 0xFD
    msgid = unknown[7] | unknown[8] << 8 | unknown[9] << 16
    assert msgid not in mavlink2.mavlink_map
    big = [forge.oversized("pose").data for _ in range(50)]
    assert any(len(d) > 2048 for d in big)


def test_no_crash_and_thrust_in_range(flights, params) -> None:
    clean, attacked = flights
    assert (clean.plant_rc, clean.fly_rc) == (0, 0), "\n".join(clean.plant_lines[-5:] + clean.fly_lines[-5:])
    assert (attacked.plant_rc, attacked.fly_rc) == (0, 0), \
        "\n".join(attacked.plant_lines[-8:] + attacked.fly_lines[-8:])
    nonfinite, out_of_range = thrust_check(attacked.truth, params.T_max)
    assert nonfinite == 0 and out_of_range == 0
    assert attacked.truth["t"][-1] >= DURATION - 0.01


def test_the_attack_changed_nothing(flights) -> None:
    clean, attacked = flights
    assert sum(attacked.sent.values()) >= 2 * COUNT  # the replay cases need a capture (root); the others go
    lo, hi = attacked.attack_window
    assert math.isfinite(lo) and hi - lo > 1.0  # the attack ran while the vehicle flew
    first = divergence(attacked.truth, clean.truth)
    assert first is None, f"the attacked flight left the undisturbed one at t={first:.3f} s"
    assert tracking_rms(attacked.truth, (lo, hi)) == tracking_rms(clean.truth, (lo, hi))


@pytest.mark.parametrize("port", ["plant", "pose"])
def test_every_datagram_is_counted_by_reason(flights, port) -> None:
    clean, attacked = flights
    if port == "plant":
        after, before = attacked.plant_counters(), clean.plant_counters()
    else:
        after, before = attacked.fly_counters(), clean.fly_counters()
    d = delta(after, before)
    dropped = sum(d.get(k, 0) for k in WIRE_REASONS)
    sent = attacked.sent[port]
    assert sent > 0
    assert dropped + attacked.kernel_drops[port] == sent, (port, sent, attacked.kernel_drops[port], d)
    # What the attack added to the accepted frames: nothing but the peers' HEARTBEATs (one a wall second) of a
    # flight that took longer.
    assert abs(d.get("received", 0)) <= 2 + math.ceil(abs(attacked.wall - clean.wall)), d
    assert d.get("gate_accepted", 0) == 0, d
    # Nothing of the attack got past signing: no refusal after decoding, no pose of the gate's.
    for reason in ("unbound_sender", "nonfinite", "out_of_range", "future", "time_backwards"):
        assert d.get(reason, 0) == 0, d
