"""The module contract: one Protocol per registry kind (qfc.registry.KINDS), as qfc.loop.FlightStack calls it.

A config names a module (``type = "ctc"``); ``registry.build(kind, section, *args)`` calls the registered class's
``from_config(section, *args)``: ``(section, n_vehicles)`` for a trajectory, ``(section, params, n_vehicles,
dt)`` for every other kind. The loop then calls the methods below, positionally, with arrays over N vehicles
(leading axis N, shapes in qfc.messages). Names of parameters are free; their number and order are the contract.

Optional hooks the loop looks up with ``getattr`` (a module without them is still a module of its kind):

- ``reacquire(samples)`` on an observer, a diagnoser or a fault estimator: start again from the poses after a
  gap (qfc.observers.reacquire; :class:`Reacquires`);
- ``companion_warnings(config) -> list[str]`` on a diagnoser: warnings about the rest of the companion config;
- ``hosm`` on an observer (its differentiator: ``discretization`` "euler" or "implicit" decides how a coasted
  pose is predicted), ``centre`` on a trajectory (the xy point a landing spirals into), ``landing`` on a
  supervisor (its spiral-in landing; the failsafe's floor).

tests/test_module_contract.py builds every registered module of every kind and checks it against these.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from qfc.config import Section
from qfc.messages import (
    AttitudeReference,
    Diagnosis,
    FaultEstimate,
    Measurement,
    Reference,
    RotorThrusts,
    StateEstimate,
    SupervisorDecision,
    Wrench,
)
from qfc.model import QBall2Params


@runtime_checkable
class Trajectory(Protocol):
    """The reference: ``evaluate(t)`` at sim time t, with analytic derivatives, for every vehicle."""

    @classmethod
    def from_config(cls, section: Section, n_vehicles: int) -> Trajectory: ...

    def evaluate(self, t: float) -> Reference: ...


@runtime_checkable
class Observer(Protocol):
    """The state and disturbance estimate from the pose and the wrench the rotors delivered over the last step."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> Observer: ...

    def step(self, meas: Measurement, applied: Wrench, dt: float) -> StateEstimate: ...

    def estimate(self) -> StateEstimate:
        """The current estimate without stepping (the failsafe coasts on it)."""
        ...

    def shift_disturbance(self, shift: np.ndarray) -> None:
        """Move the disturbance estimates by ``shift`` (N, 6): (d_xi, d_eta) (the supervisor's bumpless transfer,
        the failsafe's coasting)."""
        ...


@runtime_checkable
class Diagnoser(Protocol):
    """Rotor fault diagnosis (Ch. 3) from the pose, the estimate and the thrusts (N, 4) the rotors were expected
    to deliver over the last step if healthy."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> Diagnoser: ...

    def step(self, meas: Measurement, est: StateEstimate, expected_thrust: np.ndarray, dt: float) -> Diagnosis: ...


@runtime_checkable
class FaultEstimator(Protocol):
    """The fast rotor-fault estimate from the pose and the expected thrusts (N, 4)."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> FaultEstimator:
        ...

    def step(self, meas: Measurement, expected_thrust: np.ndarray, dt: float) -> FaultEstimate: ...


@runtime_checkable
class Allocation(Protocol):
    """Wrench -> rotor thrusts: ``step(wrench)`` on healthy rotors; the supervisor passes the effectiveness
    1 - gamma (N, 4) it accommodates and the failed rotor (N,) int (0: none)."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> Allocation: ...

    def step(self, wrench: Wrench, effectiveness: np.ndarray | None = None,
             failed_rotor: np.ndarray | None = None) -> RotorThrusts: ...


@runtime_checkable
class Supervisor(Protocol):
    """Owns the flight mode: between the diagnosers and the controllers, once per tick in this order: ``decide``
    (the reference to fly), ``disturbance_shift`` (the observer's bumpless transfer, or None), ``constrain`` (the
    attitude law's torque), ``allocate`` (through the allocation module), ``monitor`` (constraints, touchdown).
    ``loe`` (N, 4) is the gamma the observer's input is accommodated with; ``trajectory_centre`` is set by the
    loop; ``mode``, ``reason``, ``since``, ``events`` are what the companion logs and telemetry shows;
    ``request_land`` may be called from any thread."""

    loe: np.ndarray
    trajectory_centre: np.ndarray
    mode: str
    reason: str
    since: np.ndarray
    events: list[tuple[float, int, str, str]]

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> Supervisor: ...

    def decide(self, meas: Measurement, est: StateEstimate, diagnosis: Diagnosis, fast: FaultEstimate | None,
               ref: Reference, dt: float) -> SupervisorDecision: ...

    def disturbance_shift(self, meas: Measurement, est: StateEstimate, fast: FaultEstimate | None,
                          expected_thrust: np.ndarray) -> np.ndarray | None: ...

    def constrain(self, torque: np.ndarray) -> np.ndarray: ...

    def allocate(self, allocation: Allocation, wrench: Wrench, t: float) -> RotorThrusts: ...

    def monitor(self, att: AttitudeReference, est: StateEstimate, meas: Measurement, dt: float) -> None: ...

    def request_land(self, source: str) -> str | None: ...


@runtime_checkable
class PositionController(Protocol):
    """Reference and estimate -> main thrust and desired angles (10) with their derivatives."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> PositionController:
        ...

    def step(self, ref: Reference, est: StateEstimate, meas: Measurement, dt: float) -> AttitudeReference: ...


@runtime_checkable
class AttitudeController(Protocol):
    """Attitude reference and estimate -> body torques (N, 3): a bare array; the loop makes the Wrench with the
    position controller's thrust."""

    @classmethod
    def from_config(cls, section: Section, params: QBall2Params, n_vehicles: int, dt: float) -> AttitudeController:
        ...

    def step(self, att: AttitudeReference, est: StateEstimate, meas: Measurement, dt: float) -> np.ndarray: ...


@runtime_checkable
class Reacquires(Protocol):
    """The optional hook of observers, diagnosers and fault estimators: after a gap in the poses, start again
    from the last ``samples`` measurements."""

    def reacquire(self, samples: int) -> None: ...


CONTRACTS: dict[str, Any] = {
    "trajectory": Trajectory,
    "observer": Observer,
    "diagnoser": Diagnoser,
    "fault_estimator": FaultEstimator,
    "supervisor": Supervisor,
    "position_controller": PositionController,
    "attitude_controller": AttitudeController,
    "allocation": Allocation,
}
