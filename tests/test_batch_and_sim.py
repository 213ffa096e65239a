"""The same code for one vehicle and for many: a FlightStack over N vehicles gives, row by row, what N
single-vehicle stacks give. And the in-process flight (qfc/sim.py, used for tuning and campaigns) is the
two-process UDP flight: same seed, same truth."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.loop import FlightStack, companion_config
from qfc.messages import Measurement
from qfc.sim import simulate

VARIANTS = {
    "default": {},
    "baseline": {"companion": "baseline"},
    "ntsmc+differentiator": {
        "companion": "baseline",
        "trajectory": {"type": "helix47"},
        "position_controller": {"reference_derivatives": "differentiator"},
        "attitude_controller": {"type": "ntsmc", "gain_set": 1, "zeta": [0.3, 0.3, 0.003]},
    },
    "sta": {"companion": "baseline",
            "attitude_controller": {"type": "sta", "zeta": [0.3, 0.3, 0.003], "k1": [2.0, 2.0, 1.0]}},
}


def variant_config(variant: str):
    overrides = dict(VARIANTS[variant])
    return companion_config(overrides.pop("companion", "default"), overrides)


def measurement(t: float, n: int) -> Measurement:
    """Poses of n vehicles near hover, each moving differently."""
    i = np.arange(n)[:, None]
    position = np.hstack([0.1 * i * np.sin(t + i), 0.05 * np.cos(2 * t + i), 0.7 + 0.02 * np.sin(3 * t + i)])
    eta1 = np.hstack([0.02 * np.sin(5 * t + i), -0.03 * np.cos(4 * t + 0 * i), 0.1 * i + 0.01 * t])
    return Measurement(t, position, eta1)


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_vehicles_of_a_batch_do_not_interact(params, variant):
    """Rows are independent, exactly: vehicle 3 flies vehicle 0's poses and gets vehicle 0's thrusts bit for
    bit; changing vehicle 2's poses changes no other row by a single bit."""
    cfg, source = variant_config(variant)
    a, b = FlightStack(cfg, source, params, 4), FlightStack(cfg, source, params, 4)
    for k in range(600):
        t = 0.002 * k
        m = measurement(t, 3)
        pa, ea = np.vstack([m.position, m.position[:1]]), np.vstack([m.eta1, m.eta1[:1]])
        pb, eb = pa.copy(), ea.copy()
        pb[2] += 0.05 * np.sin(7 * t)
        eb[2, 0] += 0.01
        ta = a.step(Measurement(t, pa, ea)).rotors.thrust
        tb = b.step(Measurement(t, pb, eb)).rotors.thrust
        np.testing.assert_array_equal(ta[3], ta[0])
        np.testing.assert_array_equal(tb[[0, 1, 3]], ta[[0, 1, 3]])
    assert np.ptp(ta[:3, 0]) > 1e-3 and np.abs(ta[2] - tb[2]).max() > 1e-3  # the vehicles really differ


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_batch_of_vehicles_equals_single_vehicles(params, variant):
    """Row i of an N-vehicle stack is what a one-vehicle stack computes, to the last bits of the BLAS kernels
    (which differ with the batch size). Over longer runs the sign() terms of the sliding-mode laws amplify
    such last-bit differences (0.1 N after 2000 ticks), so the comparison covers the first 200 ticks."""
    cfg, source = variant_config(variant)
    n = 3
    batch = FlightStack(cfg, source, params, n)
    singles = [FlightStack(cfg, source, params, 1) for _ in range(n)]
    for k in range(200):
        t = 0.002 * k
        meas = measurement(t, n)
        out = batch.step(meas)
        for i, single in enumerate(singles):
            one = single.step(Measurement(t, meas.position[i:i + 1], meas.eta1[i:i + 1]))
            np.testing.assert_allclose(out.rotors.thrust[i], one.rotors.thrust[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(out.estimate.xi3[i], one.estimate.xi3[0], rtol=0, atol=1e-9)
            np.testing.assert_allclose(out.estimate.eta2[i], one.estimate.eta2[0], rtol=0, atol=1e-9)
    assert out.rotors.thrust.shape == (n, 4)
    assert np.ptp(out.rotors.thrust, axis=0).max() > 1e-3  # the vehicles really differ (rotor 1 may sit at 0 in all)


@pytest.mark.parametrize("scenario, duration", [("helix47_gusts", 20.0), ("hover", 12.0)])
def test_in_process_flight_is_the_udp_flight(flights, scenario, duration):
    udp, *_ = flights.fly(scenario, duration)
    inproc, _ = simulate(scenario, duration=4.0)
    n = len(inproc["t"])
    assert n == 2000
    for column in ("x", "y", "z", "phi", "theta", "psi", "T_cmd1", "T_cmd4", "T_del2", "d_x"):
        # The truth log is written with 9 significant digits.
        np.testing.assert_allclose(inproc[column], udp[column][:n], rtol=1e-8, atol=1e-9, err_msg=column)
