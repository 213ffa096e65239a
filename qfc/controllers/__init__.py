"""Tracking controllers: position (10)-(12) and attitude (11b) with the laws (14)-(19); AEM (27)."""

from qfc.controllers import aem, attitude, position  # noqa: F401  (register the modules)
