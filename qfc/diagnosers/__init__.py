"""Rotor fault diagnosers (thesis Ch. 3): residual generation, detection, isolation and identification."""

from qfc.diagnosers import fd  # noqa: F401  (registers "reduced_ftsmo" and "residuals")
