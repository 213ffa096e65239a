"""Flight modes of the supervisor, their order of severity and their MAVLink HEARTBEAT custom_mode numbers.

    nominal            no fault acted on: the baseline laws and the inverse mixer
    accommodating      a partial loss of effectiveness is compensated (52)
    rotor_failure      a rotor is given up: Algorithm 3 on the three others, yaw free (Ch. 5)
    emergency_landing  the spiral-in landing of Case 3 (5.4.3), automatic or commanded
    landed             touchdown detected, rotors spun down

"disarmed" is the companion's own state before it answers its first pose; "failsafe_hold" and "failsafe_land"
are its pose-loss failsafe's (qfc.failsafe), which also ends in "landed".
"""

from __future__ import annotations

MODES = ("nominal", "accommodating", "rotor_failure", "emergency_landing", "landed")
NOMINAL, ACCOMMODATING, ROTOR_FAILURE, EMERGENCY_LANDING, LANDED = range(len(MODES))

# HEARTBEAT custom_mode of each mode (unknown modes are sent as 255).
MODE_NUMBERS = {"disarmed": 0, "nominal": 1, "accommodating": 3, "rotor_failure": 4, "emergency_landing": 5,
                "landed": 6, "failsafe_hold": 7, "failsafe_land": 8}
