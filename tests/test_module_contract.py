"""Every registered module of every kind against its contract (qfc/contracts.py).

For each (kind, name) in the registry: the module is built by ``registry.build`` from a config section that
names it (the first of configs/companion/*.toml, the scenarios' companion tables merged onto their companion
config, the controllers of configs/compare/*.toml; else MINIMAL, else ``{type = NAME}``) for N = 2 vehicles,
then stepped once the way qfc.loop.FlightStack calls it, on inputs a default companion of two vehicles produced
on its first tick (two different poses, so that a mixed-up vehicle axis shows). Checked: the class satisfies
its kind's Protocol (isinstance, runtime_checkable) and its methods accept the Protocol's positional calls
(inspect), and every array of every output has the kind's shape for N = 2 and is finite.
"""

from __future__ import annotations

import dataclasses
import inspect
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from qfc import registry
from qfc.config import Section, load_toml
from qfc.contracts import CONTRACTS, Reacquires
from qfc.loop import FlightStack, companion_config
from qfc.messages import (
    AttitudeReference,
    Diagnosis,
    FaultEstimate,
    Measurement,
    Reference,
    RotorThrusts,
    StateEstimate,
    SupervisorDecision,
)
from qfc.model import load_vehicle
from qfc.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
N = 2
DT = 0.002
# Sections for modules that no shipped config names (kind -> name -> table without "type").
MINIMAL: dict[str, dict[str, dict[str, Any]]] = {
    "trajectory": {"helix": {"radius": 0.2, "phase": 15.0, "omega": 0.5236, "z_offset": 0.63,
                             "z_terms": [[0.25, 7.5, 1.0], [0.1, 36.0, 3.0]]}},  # (47)'s numbers
}


@dataclasses.dataclass(frozen=True)
class Maybe:
    """An optional field: None, or an array of this trailing shape."""

    shape: tuple[int, ...]


# Trailing shape of each array field of each output message (leading axis: N); None: anything (an array of it
# with the leading axis N). A field not listed (added since) is checked for the leading axis N only.
SHAPES: dict[type, dict[str, tuple[int, ...] | Maybe | None]] = {
    Reference: {"position": (3,), "velocity": (3,), "acceleration": (3,), "yaw": (), "yaw_rate": (),
                "yaw_acceleration": (), "yaw_free": Maybe(())},
    StateEstimate: {"xi1": (3,), "xi2": (3,), "xi3": (3,), "eta1": (3,), "eta2": (3,), "eta3": (3,)},
    AttitudeReference: {"thrust": (), "angles": (3,), "rates": (3,), "accelerations": (3,)},
    RotorThrusts: {"thrust": (4,), "saturated": ()},
    Diagnosis: {"residuals": (4,), "filtered": (4,), "detected": (), "alarms": (4,), "fault_estimate": (4,),
                "loe_estimate": (4,), "loe_interval": Maybe((4,))},
    FaultEstimate: {"unexplained": (4,), "change": (4,), "loe": (4,), "statistic": (), "suspected": (4,)},
    # margins: (69)/(71) averages, NaN until a rotor has failed
    SupervisorDecision: {"mode": (), "failed_rotor": (), "loe": (4,), "margins": None, "reference": None},
}


def modules() -> list[tuple[str, str]]:
    return [(kind, name) for kind in registry.KINDS for name in registry.names(kind)]


@cache
def shipped_sections() -> list[tuple[str, dict[str, Any], str]]:
    """(kind, table, where) of every module table the shipped configs hold, in order of preference."""
    out = []
    for path in sorted((ROOT / "configs" / "companion").glob("*.toml")):
        data = load_toml(path)
        out += [(k, data[k], str(path)) for k in registry.KINDS if isinstance(data.get(k), dict)]
    for path in sorted((ROOT / "configs" / "scenarios").glob("*.toml")):
        scn = load_scenario(path)
        cfg, source = companion_config(scn.companion, scn.companion_overrides)
        out += [(k, cfg[k], f"{source} + {path}") for k in registry.KINDS if k in scn.companion_overrides]
    for path in sorted((ROOT / "configs" / "compare").glob("*.toml")):
        for name, entry in load_toml(path).get("controllers", {}).items():
            out += [(k, entry[k], f"{path} [controllers.{name}]") for k in registry.KINDS
                    if isinstance(entry.get(k), dict)]
    return out


def section(kind: str, name: str) -> tuple[dict[str, Any], str]:
    for k, table, where in shipped_sections():
        if k == kind and table.get("type") == name:
            return table, where
    return {"type": name, **MINIMAL.get(kind, {}).get(name, {})}, f"test_module_contract [{kind}]"


def build(kind: str, name: str, params) -> Any:
    table, where = section(kind, name)
    sub = Section({kind: table}, where).sub(kind)
    return registry.build(kind, sub, N) if kind == "trajectory" else registry.build(kind, sub, params, N, DT)


@cache
def inputs() -> dict[str, Any]:
    """What the loop hands the modules on a tick: the first tick of a default companion of two vehicles."""
    params = load_vehicle("qball2")
    cfg, source = companion_config("default")
    stack = FlightStack(cfg, source, params, N, DT, quiet=True)
    ref = stack.trajectory.evaluate(DT)
    meas = Measurement(DT, ref.position + np.array([[0.01, -0.02, 0.0], [-0.03, 0.01, 0.02]]),
                       np.array([[0.01, -0.02, 0.0], [0.0, 0.015, -0.01]]))
    record = stack.step(meas)
    assert record.diagnosis is not None and record.fault_estimate is not None
    return {"params": params, "meas": meas, "record": record, "applied": stack.applied,
            "expected": np.full((N, 4), params.hover_thrust), "allocation": stack.allocation}


def check(value: Any, expected: type | tuple[int, ...], what: str) -> None:
    """``value`` is a message of type ``expected`` (each field its shape) or an array of trailing shape
    ``expected``, finite, for N vehicles."""
    if isinstance(expected, tuple):
        array = np.asarray(value)
        assert array.shape == (N, *expected), f"{what}: shape {array.shape}, expected {(N, *expected)}"
        if array.dtype.kind in "fc":
            assert np.all(np.isfinite(array)), f"{what}: not finite: {array}"
        return
    assert isinstance(value, expected), f"{what}: {type(value).__name__}, expected {expected.__name__}"
    shapes = SHAPES[expected]
    for field in (f.name for f in dataclasses.fields(value)):
        item, shape = getattr(value, field), shapes.get(field)
        if isinstance(shape, Maybe):
            shape = None if item is None else shape.shape
        if isinstance(shape, tuple):
            check(item, shape, f"{what}.{field}")
        elif isinstance(item, np.ndarray):
            assert item.shape[0] == N, f"{what}.{field}: shape {item.shape}"
        elif dataclasses.is_dataclass(item):
            check(item, type(item), f"{what}.{field}")


def step_once(kind: str, module: Any, x: dict[str, Any]) -> None:
    """One call of each of the kind's methods as FlightStack.step makes it; the outputs checked."""
    rec, meas, expected = x["record"], x["meas"], x["expected"]
    if kind == "trajectory":
        check(module.evaluate(1.0), Reference, "evaluate")
    elif kind == "observer":
        check(module.step(meas, x["applied"], DT), StateEstimate, "step")
        check(module.estimate(), StateEstimate, "estimate")
        module.shift_disturbance(np.zeros((N, 6)))
        check(module.estimate(), StateEstimate, "estimate after shift_disturbance")
    elif kind == "diagnoser":
        check(module.step(meas, rec.estimate, expected, DT), Diagnosis, "step")
    elif kind == "fault_estimator":
        check(module.step(meas, expected, DT), FaultEstimate, "step")
    elif kind == "supervisor":
        module.trajectory_centre = np.zeros(2)
        decision = module.decide(meas, rec.estimate, rec.diagnosis, rec.fault_estimate, rec.reference, DT)
        check(decision, SupervisorDecision, "decide")
        shift = module.disturbance_shift(meas, rec.estimate, rec.fault_estimate, expected)
        if shift is not None:
            check(shift, (6,), "disturbance_shift")
        check(module.constrain(rec.wrench.torque.copy()), (3,), "constrain")
        check(module.allocate(x["allocation"], rec.wrench, meas.t), RotorThrusts, "allocate")
        assert module.monitor(rec.attitude_reference, rec.estimate, meas, DT) is None
        check(module.loe, (4,), "loe")
    elif kind == "position_controller":
        check(module.step(rec.reference, rec.estimate, meas, DT), AttitudeReference, "step")
    elif kind == "attitude_controller":
        check(module.step(rec.attitude_reference, rec.estimate, meas, DT), (3,), "step")
    elif kind == "allocation":
        check(module.step(rec.wrench), RotorThrusts, "step")
        check(module.step(rec.wrench, np.full((N, 4), 0.8), np.array([0, 1])), RotorThrusts, "step (supervised)")
    else:
        raise AssertionError(f"no step for kind {kind!r}: add it here and to qfc/contracts.py")
    if isinstance(module, Reacquires):
        module.reacquire(3)


def protocol_methods(protocol: type) -> dict[str, inspect.Signature]:
    out = {}
    for name, member in vars(protocol).items():
        if name.startswith("_"):
            continue
        if isinstance(member, classmethod):
            out[name] = inspect.signature(getattr(protocol, name))  # without cls
        elif inspect.isfunction(member):
            out[name] = inspect.signature(member)
    return out


def positional_counts(sig: inspect.Signature) -> range:
    """How many positional arguments a call of ``sig`` may pass (self included for a method)."""
    params = [p for p in sig.parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required = sum(p.default is p.empty for p in params)
    return range(required, len(params) + 1)


def test_every_kind_has_a_contract() -> None:
    assert set(CONTRACTS) == set(registry.KINDS)
    assert all(registry.names(kind) for kind in registry.KINDS if kind not in registry.OPTIONAL_KINDS)


@pytest.mark.parametrize(("kind", "name"), modules(), ids=[f"{k}:{n}" for k, n in modules()])
def test_module_contract(kind: str, name: str) -> None:
    protocol = CONTRACTS[kind]
    x = inputs()
    module = build(kind, name, x["params"])
    cls = type(module)
    assert isinstance(module, protocol), \
        f"{cls.__qualname__} lacks {[m for m in dir(protocol) if not m.startswith('_') and not hasattr(module, m)]}"
    for method, wanted in protocol_methods(protocol).items():
        have = inspect.signature(getattr(cls, method) if method == "from_config" else getattr(module, method))
        if method != "from_config":  # bound method: the protocol's self is not passed
            wanted = wanted.replace(parameters=list(wanted.parameters.values())[1:])
        for count in positional_counts(wanted):
            try:
                have.bind(*range(count))
            except TypeError as exc:
                raise AssertionError(f"{cls.__qualname__}.{method}{have} cannot be called as {protocol.__name__}"
                                     f".{method}{wanted} with {count} arguments: {exc}") from None
    step_once(kind, module, x)
