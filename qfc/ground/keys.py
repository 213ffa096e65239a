"""Zenoh key expressions of qfc's telemetry and the fields of every sample (README "Telemetry").

Every sample is one JSON object (encoding ``application/json``) with the common fields ``t`` (sim time, s,
the pose's time stamp), ``wall`` (publisher's wall clock, Unix s), ``seq`` (per-key counter from 0: a gap
means a lost sample) and ``vehicle``. Vectors are in the thesis frames (world x forward, y left, z up;
Z-Y-X Euler angles phi, theta, psi), rotors in mixer (2) order 1..4. ``schema(name)`` gives the JSON schema of
each key (the recorder writes them into MCAP channels).
"""

from __future__ import annotations

from typing import Any

ROOT = "qfc"

# rate class of each key: "state" keys go out at state_rate_hz, "health" keys at health_rate_hz,
# "event" keys on change (and at health rate).
KEY_RATES = {
    "state": "state",
    "reference": "state",
    "estimate": "state",
    "thrust": "state",
    "residuals": "state",
    "fd": "state",
    "supervisor": "state",
    "mode": "health",
    "loop": "health",
    "truth": "state",
}
COMPANION_KEYS = ("state", "reference", "estimate", "thrust", "mode", "loop")
DIAGNOSER_KEYS = ("residuals", "fd")
SUPERVISOR_KEYS = ("supervisor",)
PLANT_KEYS = ("truth",)


def key(vehicle: str, name: str) -> str:
    """``qfc/<vehicle>/<name>``; the vehicle name must be one key chunk."""
    return f"{ROOT}/{vehicle}/{name}"


def alive_key(vehicle: str) -> str:
    """Liveliness token of the companion flying ``vehicle``."""
    return key(vehicle, "alive")


def plant_alive_key(vehicle: str) -> str:
    """Liveliness token of the plant (SITL) playing ``vehicle``."""
    return key(vehicle, "plant/alive")


def status_key(vehicle: str) -> str:
    """Queryable: config, modules, mode and counters of the companion."""
    return key(vehicle, "status")


def check_vehicle(name: str) -> str:
    """A vehicle name is one key-expression chunk: no '/', '*', '$', '?', '#' and not empty."""
    bad = set("/*$?#") & set(name)
    if not name or bad or name.strip() != name:
        raise ValueError(f"vehicle name {name!r} must be one key chunk (no / * $ ? #, no spaces around)")
    return name


_NUM = {"type": "number"}
_BOOL = {"type": "boolean"}
_STR = {"type": "string"}


def _vec(n: int, item: dict[str, Any] = _NUM) -> dict[str, Any]:
    return {"type": "array", "items": item, "minItems": n, "maxItems": n}


_COMMON = {"t": _NUM, "wall": _NUM, "seq": {"type": "integer"}, "vehicle": _STR}

FIELDS: dict[str, dict[str, dict[str, Any]]] = {
    "state": {"position": _vec(3), "attitude": _vec(3)},
    "reference": {"position": _vec(3), "velocity": _vec(3), "acceleration": _vec(3), "yaw": _NUM,
                  "yaw_rate": _NUM, "attitude": _vec(3), "thrust": _NUM},
    "estimate": {"position": _vec(3), "velocity": _vec(3), "d_xi": _vec(3), "attitude": _vec(3),
                 "rates": _vec(3), "d_eta": _vec(3)},
    "thrust": {"thrust": _vec(4), "t_max": _NUM, "saturated": _BOOL, "u_z": _NUM, "torque": _vec(3)},
    "residuals": {"residuals": _vec(4), "filtered": _vec(4),
                  "thresholds": {"anyOf": [_vec(4), {"type": "null"}]}},
    "fd": {"detected": _BOOL, "alarms": _vec(4, _BOOL), "fault_estimate": _vec(4), "loe_estimate": _vec(4)},
    # The supervisor's decision (qfc/supervisor): the rotor given up (0: none), the accommodated LOE, the
    # averaged constraint margins (69) (rad/s^2, null unless a rotor has failed) and (71) roll, pitch (rad/s),
    # and the fast abrupt-change estimator's hypothesis (null fields without one).
    "supervisor": {"mode": _STR, "failed_rotor": {"type": "integer"}, "loe": _vec(4),
                   "margins": _vec(3, {"anyOf": [_NUM, {"type": "null"}]}),
                   "fast_loe": {"anyOf": [_vec(4), {"type": "null"}]},
                   "fast_suspected": {"anyOf": [_vec(4, _BOOL), {"type": "null"}]},
                   "fast_statistic": {"anyOf": [_NUM, {"type": "null"}]}},
    "mode": {"mode": _STR, "armed": _BOOL, "reason": _STR, "since": {"anyOf": [_NUM, {"type": "null"}]},
             "diagnoser": {"anyOf": [_STR, {"type": "null"}]}},
    "loop": {"ticks": {"type": "integer"}, "latency_us": {"type": "object"}, "missed_deadlines": {"type": "integer"},
             "skipped_poses": {"type": "integer"}, "saturated_ticks": {"type": "integer"},
             "nonfinite_outputs": {"type": "integer"}, "telemetry": {"type": "object"},
             "wire": {"type": "object"}},
    "truth": {"position": _vec(3), "velocity": _vec(3), "attitude": _vec(3), "rates": _vec(3),
              "thrust_cmd": _vec(4), "thrust_delivered": _vec(4), "loe": _vec(4), "d_xi": _vec(3),
              "d_eta": _vec(3), "on_ground": _BOOL},
}


def schema(name: str) -> dict[str, Any]:
    """JSON schema (draft 2020-12) of the samples under key ``name``."""
    props = {**_COMMON, **FIELDS[name]}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": f"qfc/{name}", "type": "object",
            "properties": props, "required": list(props)}


def name_of(key_expr: str) -> str:
    """The key name after ``qfc/<vehicle>/`` (``"state"``, ``"plant/alive"``...)."""
    parts = key_expr.split("/", 2)
    return parts[2] if len(parts) == 3 else key_expr
