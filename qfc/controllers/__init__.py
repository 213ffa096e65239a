"""Tracking controllers: position (10)-(12) and attitude (11b) with the laws (14)-(19)."""

from qfc.controllers import attitude, position  # noqa: F401  (register the modules)
