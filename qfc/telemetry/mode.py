"""The flight mode that telemetry and the GCS view report.

A stack with a supervisor (qfc.supervisor) reports the supervisor's mode and the reason of its last transition
once the companion is armed; otherwise the mode is "disarmed" until the companion answers its first pose, then
"nominal". The HEARTBEAT custom_mode numbers are qfc.supervisor.modes.MODE_NUMBERS.
"""

from __future__ import annotations


def current_mode(stack, companion) -> tuple[str, str]:
    """(mode, reason of the last transition)."""
    armed = companion.armed if companion is not None else True
    sup = getattr(stack, "supervisor", None)
    if sup is not None and armed:
        return (str(sup.mode), str(sup.reason))
    if armed:
        return ("nominal", "armed: answering poses (no supervisor)")
    return ("disarmed", "waiting for the first pose")
