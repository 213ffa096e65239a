"""State and disturbance observers (finite-time sliding-mode observers of the thesis)."""

from qfc.observers import ftsmo, gsto  # noqa: F401  (registers "ftsmo", "gsto")
