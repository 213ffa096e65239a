"""The flight mode that telemetry and the GCS view report.

A stack with a supervisor (qfc.supervisor) reports the supervisor's mode and the reason of its last transition
once the companion is armed; otherwise the mode is "disarmed" until the companion answers its first pose, then
"nominal". While the companion's pose-loss failsafe (qfc.failsafe) flies, its mode ("failsafe_hold",
"failsafe_land", "landed") and reason win; after it ends, its reason ("poses back after ...") stays the reason
until the supervisor's next transition. The HEARTBEAT custom_mode numbers are qfc.supervisor.modes.MODE_NUMBERS.
"""

from __future__ import annotations


def current_mode(stack, companion) -> tuple[str, str]:
    """(mode, reason of the last transition)."""
    armed = companion.armed if companion is not None else True
    sup = getattr(stack, "supervisor", None)
    failsafe = getattr(companion, "failsafe", None)
    if failsafe is not None and armed and failsafe.events:
        if failsafe.mode is not None:
            return (str(failsafe.mode), str(failsafe.reason))
        if sup is None or not sup.since[0] > failsafe.since:
            return (str(sup.mode) if sup is not None else "nominal", str(failsafe.reason))
    if sup is not None and armed:
        return (str(sup.mode), str(sup.reason))
    if armed:
        return ("nominal", "armed: answering poses (no supervisor)")
    return ("disarmed", "waiting for the first pose")
