"""The companion's tick (qfc/loop.py Companion.tick), in this process: wire pose in -> unwrapped yaw ->
FlightStack -> thrust answer out, seen through ``Companion.taps``."""

from __future__ import annotations

import numpy as np

from qfc.loop import Companion, FlightStack, TickRecord, companion_config
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from tests.support import LOOPBACK


def wire_pose(t_usec: int, position, eta1) -> mavlink2.MAVLink_message:
    """The pose as the companion's socket would parse it from the plant's bytes."""
    data = wire.pose_message(t_usec, np.asarray(position, float), np.asarray(eta1, float)).pack(
        mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID, srcComponent=wire.PLANT_COMPID))
    return mavlink2.MAVLink(None).parse_buffer(data)[0]


def fly_yaw_wobble(params, mav_peer, psi_d: float) -> tuple[np.ndarray, list[TickRecord]]:
    """Hover poses at psi_d + 0.05 sin(2 pi t) through a real Companion's tick; returns the true yaw and the
    records its taps saw."""
    cfg, source = companion_config("default", {"trajectory": {"type": "hover", "position": [0.0, 0.0, 0.7],
                                                              "yaw": psi_d}})
    plant = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    companion = Companion(FlightStack(cfg, source, params), (LOOPBACK, plant.port), verbose=False)
    records: list[TickRecord] = []
    companion.taps.append(records.append)
    psi_true = psi_d + 0.05 * np.sin(2 * np.pi * np.arange(1000) * 0.002)
    try:
        for k, psi in enumerate(psi_true):
            companion.tick(wire_pose(2000 * k, [0.0, 0.0, 0.7], [0.0, 0.0, psi]), 0.0)
    finally:
        companion.endpoint.close()
    assert companion.endpoint.counters["time_backwards"] == 0 and len(records) == len(psi_true)
    return psi_true, records


def test_yaw_across_pi_is_unwrapped_before_the_controller(params, mav_peer):
    """Hovering at psi_d = pi while the measured yaw wobbles across the +-pi cut: the wire's psi jumps by 2 pi,
    the controller's does not, and it asks for the same yaw moments as for the same wobble around psi_d = 0."""
    psi_true, records = fly_yaw_wobble(params, mav_peer, np.pi)
    wrapped = np.array([wire.decode_pose(wire_pose(0, np.zeros(3), [0, 0, p])).eta1[2] for p in psi_true])
    assert wrapped.min() < -3.0 and wrapped.max() > 3.0  # the wire really crossed the cut
    seen = np.array([r.measurement.eta1[0, 2] for r in records])
    np.testing.assert_allclose(seen, psi_true, atol=1e-5)
    _, around_zero = fly_yaw_wobble(params, mav_peer, 0.0)
    yaw_moment = np.array([r.wrench.torque[0, 2] for r in records])
    reference = np.array([r.wrench.torque[0, 2] for r in around_zero])
    assert np.abs(reference).max() > 1e-3
    np.testing.assert_allclose(yaw_moment, reference, rtol=0, atol=1e-9)  # without unwrapping: 0.2 N m off


def test_loop_statistics_take_constant_memory():
    """The soak found the companion's RSS growing ~2 MiB/min: every latency was appended to a list. The record
    is a fixed histogram and a ring now; its quantiles are the exact ones to the 1 us bin."""
    from qfc.loop import LatencyRecord

    record = LatencyRecord()
    size = record.counts.nbytes + record._ring.nbytes
    values = np.random.default_rng(3).exponential(3e-4, 20_000)
    for v in values:
        record.add(float(v))
    assert record.counts.nbytes + record._ring.nbytes == size and len(record) == 20_000
    for q in (0.5, 0.99):
        assert abs(record.quantile(q) - np.quantile(values, q)) <= 1.5e-6
    assert record.max == values.max() and np.array_equal(record.recent(), values[-LatencyRecord.RECENT:])
    record.add(0.5)  # past the histogram: the overflow bin, the maximum exact
    assert record.max == 0.5 and record.quantile(1.0) == float("inf")
