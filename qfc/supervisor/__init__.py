"""The supervisor (between the diagnoser and the controllers): flight modes, fault accommodation (Ch. 4),
rotor-failure control (Ch. 5) and the emergency landing."""

from qfc.supervisor import supervisor  # noqa: F401  (registers "fault_tolerant")
