"""Batch flights (qfc/studies/batch.py): N vehicles with their own seeds in one plant and one companion stack.

Row i of a batch flight is the single in-process flight of seed i (qfc.sim.simulate, every message packed and
parsed): bit for bit for N = 1; for N > 1 to float tolerance over the first ticks and statistically over whole
flights (the vectorized kernels' last bits differ with N and the sliding-mode laws amplify them). The pieces
that make it so: per-vehicle random streams drawn in blocks (sitl/noise.py) and the codec's quantization
without the codec (qfc.wire.mavlink.quantized_pose, quantized_thrust).
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.diagnosers.abrupt import AbruptChangeEstimator
from qfc.sim import simulate
from qfc.studies.batch import fly_batch
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.noise import NormalStreams
from tests.support import run_qfc

AXES = ("x", "y", "z", "phi", "theta", "psi")


@pytest.mark.parametrize("scenario", ["hover", "helix47_gusts", "ftc_nominal"])
def test_one_vehicle_batch_is_the_single_flight_bit_for_bit(scenario):
    batch = fly_batch(scenario, [3], duration=1.0).vehicle(0)
    single, _ = simulate(scenario, duration=1.0, seed=3)
    for name, column in single.items():
        assert np.array_equal(batch[name], column), name


def test_row_i_of_a_batch_is_the_flight_of_seed_i():
    """Seeds 1, 2, 5 of the gusty helix: the first 200 ticks to 1e-9 (bit for bit on this machine), the whole
    4 s flight statistically (RMS per axis within 2 %); the vehicles really differ (gusts, noise)."""
    seeds = [1, 2, 5]
    batch = fly_batch("helix47_gusts", seeds, duration=4.0)
    for i, seed in enumerate(seeds):
        single, _ = simulate("helix47_gusts", duration=4.0, seed=seed)
        mine = batch.vehicle(i)
        for axis in AXES:
            np.testing.assert_allclose(mine[axis][:200], single[axis][:200], rtol=0, atol=1e-9)
            rms = np.sqrt(np.mean(single[axis] ** 2))
            assert np.sqrt(np.mean(mine[axis] ** 2)) == pytest.approx(rms, rel=0.02), (seed, axis)
    assert np.abs(batch.truth["x"][:, 0] - batch.truth["x"][:, 1]).max() > 1e-4


def test_a_vehicle_does_not_depend_on_the_others_in_its_batch():
    a = fly_batch("helix47_gusts", [1, 2], duration=1.0)
    b = fly_batch("helix47_gusts", [1, 7], duration=1.0)
    for axis in AXES:
        np.testing.assert_allclose(a.truth[axis][:, 0], b.truth[axis][:, 0], rtol=0, atol=1e-9)
    assert np.abs(a.truth["y"][:, 1] - b.truth["y"][:, 1]).max() > 1e-5


def test_streams_in_blocks_are_the_generators_numbers():
    streams = NormalStreams([4, 9], 2, 6, block=7)
    drawn = np.stack([streams.draw() for _ in range(20)], axis=1)  # (2, 20, 6)
    for i, seed in enumerate([4, 9]):
        g = np.random.default_rng([seed, 2])
        expected = np.concatenate([np.concatenate([g.standard_normal(3), g.standard_normal(3)]) for _ in range(20)])
        assert np.array_equal(drawn[i].ravel(), expected)


def test_quantized_pose_and_thrust_are_what_the_codec_gives():
    rng = np.random.default_rng(0)
    position = rng.uniform(-2, 2, (50, 3))
    eta1 = rng.uniform(-1.2, 1.2, (50, 3))
    p_q, e_q = wire.quantized_pose(position, eta1)
    packer, parser = mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID), mavlink2.MAVLink(None)
    for i in range(50):
        pose = wire.decode_pose(parser.parse_buffer(wire.pose_message(0, position[i], eta1[i]).pack(packer))[0])
        assert np.array_equal(pose.position, p_q[i]) and np.array_equal(pose.eta1, e_q[i])
    thrust = rng.uniform(-1.0, 12.0, (50, 4))
    sent = np.array([list(parser.parse_buffer(wire.actuator_message(
        0, np.clip(t / 10.0, 0.0, 1.0), True, True).pack(packer))[0].controls[:4]) for t in thrust]) * 10.0
    assert np.array_equal(wire.quantized_thrust(thrust, 10.0), sent)


def test_the_fast_estimators_running_baseline_is_the_windowed_mean(params):
    """The baseline delta_bar as a running sum (one Python loop per vehicle was the batch's slowest part) equals
    the mean over its window, with samples skipped (not calm) and histories restarted (lift-off)."""
    est = AbruptChangeEstimator(params, 5, 0.002, baseline_delay=0.01, baseline_window=0.02)
    rng = np.random.default_rng(1)
    history: list[list[np.ndarray]] = [[] for _ in range(5)]
    size = est._delay + est._window
    for _ in range(400):
        if rng.random() < 0.02:
            restart = rng.random(5) < 0.5
            est._forget(restart)
            for r in np.flatnonzero(restart):
                history[r] = []
        delta = 5.0 * rng.standard_normal((5, 4))
        calm = rng.random(5) < 0.8
        est._remember(delta, calm)
        for r in np.flatnonzero(calm):
            history[r] = (history[r] + [delta[r]])[-size:]
            m = min(max(1, len(history[r]) - est._delay), est._window)
            np.testing.assert_allclose(est.baseline[r], np.mean(history[r][:m], axis=0), rtol=0, atol=1e-12)


def test_qfc_bench_batch_prints_its_table():
    out = run_qfc(["bench", "batch", "--scenario", "hover", "--sizes", "1", "3", "--duration", "0.1", "--threads",
                   "1", "2", "--processes", "2"], timeout=120)
    assert out.returncode == 0, out.stderr
    rows = [ln.split() for ln in out.stdout.splitlines() if ln.strip() and ln.split()[0] in ("1", "3")]
    # N, parts (count, thr | procs), steps, wall s, ms/step, us/vehicle-step, vehicle-steps/s, per CPU s, x real time
    assert [tuple(r[:3]) for r in rows] == [("1", "1", "thr"), ("3", "1", "thr"), ("3", "2", "thr"),
                                            ("3", "2", "procs")]  # no more parts than vehicles
    assert all(int(r[3]) == 50 for r in rows)
    assert all(float(r[7].replace(",", "")) > 0 and float(r[8].replace(",", "")) > 0 for r in rows)
