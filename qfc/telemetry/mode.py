"""The flight mode that telemetry and the GCS view report.

There is no supervisor yet: a stack that carries ``supervisor`` with ``mode`` and ``reason`` attributes is
reported as such; otherwise the mode is "disarmed" until the companion answers its first pose, then
"nominal".
"""

from __future__ import annotations

# MAVLink HEARTBEAT custom_mode numbers of the modes (unknown modes get 255).
MODE_NUMBERS = {"disarmed": 0, "nominal": 1, "fault_detected": 2, "accommodating": 3, "rotor_failure": 4,
                "landing": 5}


def current_mode(stack, companion) -> tuple[str, str]:
    """(mode, reason of the last transition)."""
    sup = getattr(stack, "supervisor", None)
    if sup is not None and hasattr(sup, "mode"):
        return (str(sup.mode), str(getattr(sup, "reason", "")))
    armed = companion.armed if companion is not None else True
    if armed:
        return ("nominal", "armed: answering poses (no supervisor)")
    return ("disarmed", "waiting for the first pose")
