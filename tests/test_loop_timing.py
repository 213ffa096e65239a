"""The loop's timing and its compiled kernels: stage times, what the loop asks of the OS, the warm-up, the GLR
kernel against a direct least-squares fit, and `qfc bench loop` end to end."""

from __future__ import annotations

import gc
import json
import time

import numpy as np
import pytest

from qfc.config import Section
from qfc.diagnosers.abrupt import HYPOTHESES, AbruptChangeEstimator
from qfc.loop import FlightStack, companion_config, warm_up
from qfc.model import load_vehicle, mixer_matrix
from qfc.realtime import LoopRuntime, LoopSettings
from qfc.timing import STAGES, TICK, StageTimes

from .support import run_qfc

P = load_vehicle()


def test_stage_times_split_a_tick_between_its_marks():
    st = StageTimes()
    st.mark("decode")  # outside a tick: ignored
    assert not any(len(r) for r in st.records.values())
    for _ in range(20):
        st.start()
        time.sleep(0.002)
        st.mark("decode")
        st.mark("gate")
        time.sleep(0.001)
        st.mark("observer")
        st.finish()
    table = st.table()
    assert set(table) == {"decode", "gate", "observer", TICK}
    assert all(row["ticks"] == 20 for row in table.values())
    assert table["decode"]["median_us"] >= 2000 and table["gate"]["median_us"] < 1000
    assert table["observer"]["median_us"] >= 1000
    whole = table[TICK]["median_us"]
    assert whole >= table["decode"]["median_us"] + table["observer"]["median_us"] - 2  # 1 us bins
    assert table["decode"]["max_us"] >= table["decode"]["p999_us"] - 1 >= table["decode"]["median_us"] - 1


def test_a_flight_stack_tick_marks_every_module_stage():
    cfg, source = companion_config("default")
    stack = FlightStack(cfg, source, P, quiet=True)
    from qfc.messages import Measurement

    for k in range(5):
        stack.stages.start()
        stack.step(Measurement(k * 0.002, np.zeros((1, 3)), np.zeros((1, 3))))
        stack.stages.finish()
    ran = set(stack.stages.table())
    wire_side = {"decode", "gate", "frames", "encode", "telemetry"}
    assert ran == (set(STAGES) - wire_side) | {TICK}


def test_loop_runtime_collects_between_ticks_and_restores_the_collector():
    assert gc.isenabled()
    runtime = LoopRuntime(LoopSettings())
    runtime.enter()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0
        junk = []
        for _ in range(5):  # cycles the interpreter would have collected by now
            for _ in range(3 * gc.get_threshold()[0]):
                a: list = []
                a.append(a)
                junk.append(a)
            junk.clear()
            runtime.between_ticks()
        assert runtime.collections[0] + runtime.collections[1] + runtime.collections[2] >= 5
    finally:
        runtime.exit()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_loop_runtime_falls_back_when_the_os_refuses(monkeypatch):
    def refuse(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr("os.sched_setscheduler", refuse)
    monkeypatch.setattr("os.sched_setaffinity", refuse)
    runtime = LoopRuntime(LoopSettings(gc="python", priority=50, cpu=0))
    runtime.enter()
    runtime.exit()
    assert any("priority 50 refused (Operation not permitted)" in n for n in runtime.notes)
    assert any("cpu 0 not available" in n for n in runtime.notes)
    with pytest.raises(Exception, match="priority"):
        LoopSettings.from_config(Section({"priority": 100}, "test.toml"))


def test_warm_up_runs_on_every_shipped_companion():
    for name in ("default", "baseline", "fac", "aem"):
        cfg, source = companion_config(name)
        warm_up(FlightStack(cfg, source, P, quiet=True))


def test_the_glr_kernel_is_the_weighted_least_squares_fit_of_each_hypothesis():
    """gamma_H of every hypothesis is the WLS solution of change = -S_H gamma_H (module docstring of
    qfc.diagnosers.abrupt, 3.), its statistic gamma_H . b_H (minus the pair margin), admissible only with every
    gamma > 0; the best is the highest admissible."""
    n = 400
    est = AbruptChangeEstimator(P, n, 0.002)
    rng = np.random.default_rng(3)
    zeta = np.column_stack([rng.uniform(0.5, 0.56, n), np.tile(P.J_inv, (n, 1))])
    thrust = rng.uniform(0.0, 9.0, (n, 4)) * (rng.random((n, 4)) > 0.1)
    change = rng.normal(0.0, [0.5, 5.0, 5.0, 0.3], (n, 4))
    best, stat, gammas = est._best_hypothesis(zeta, thrust, change)
    M = mixer_matrix(P)
    sqrt_w = np.sqrt(est.weights)
    for v in range(n):
        S = zeta[v][:, None] * M * thrust[v][None, :]
        scores = []
        for h, members in enumerate(HYPOTHESES):
            cols = list(members)
            A = sqrt_w[:, None] * S[:, cols]
            if np.linalg.matrix_rank(A) < len(cols):
                scores.append(-np.inf)
                continue
            g = np.linalg.lstsq(A, -sqrt_w * change[v], rcond=None)[0]
            np.testing.assert_allclose(gammas[v, h, cols], np.clip(g, 0.0, 1.0), rtol=1e-7, atol=1e-9)
            b = -(S[:, cols] * est.weights[:, None]).T @ change[v]
            score = g @ b - (est.pair_margin if len(cols) == 2 else 0.0)
            scores.append(score if np.all(g > 0) else -np.inf)
        scores = np.array(scores)
        if np.isfinite(scores).any():
            assert np.isclose(stat[v], scores.max(), rtol=1e-7, atol=1e-9)
            assert scores[best[v]] >= scores.max() - 1e-7 * abs(scores.max())
        else:
            assert stat[v] == 0.0


def test_qfc_bench_loop_prints_every_stage(tmp_path):
    out = run_qfc(["bench", "loop", "--duration", "4", "--keep", tmp_path], timeout=240)
    assert out.returncode == 0, out.stdout + out.stderr
    rows = {ln.split()[0]: ln.split() for ln in out.stdout.splitlines() if ln.split() and ln.split()[0] in
            (*STAGES, TICK)}
    assert set(rows) == set(STAGES) - {"telemetry"} | {"telemetry", TICK}
    assert int(rows[TICK][1]) > 100  # ticks flown
    doc = json.loads((tmp_path / "stage_times.json").read_text())
    assert doc["ticks"] == int(rows[TICK][1]) and doc["modules"]["supervisor"] == "fault_tolerant"
    assert "missed deadlines" in out.stdout and "goal tick p99" in out.stdout


def test_a_real_time_loop_asks_for_sched_fifo_by_default_and_a_lockstep_loop_does_not(monkeypatch):
    """Issue 10/13: in real time the loop asks for SCHED_FIFO REALTIME_PRIORITY unless configured (a starved
    normal-class loop flew away under load); a lockstep loop, which has no deadline, stays in the normal class."""
    from qfc.realtime import REALTIME_PRIORITY

    calls = []
    monkeypatch.setattr("os.sched_setscheduler", lambda pid, policy, param: calls.append(param.sched_priority))
    settings = LoopSettings.from_config(Section({}, "test.toml"))
    assert settings.priority == REALTIME_PRIORITY > 0
    lockstep = LoopRuntime(settings)
    lockstep.enter(realtime=False)
    lockstep.exit()
    assert calls == []
    realtime = LoopRuntime(settings)
    realtime.enter(realtime=True)
    realtime.exit()
    assert calls == [REALTIME_PRIORITY] and any("SCHED_FIFO priority 10" in n for n in realtime.notes)
    assert LoopSettings.from_config(Section({"priority": 0}, "test.toml")).priority == 0
