"""Rotor fault diagnosers (thesis Ch. 3): residual generation, detection, isolation and identification; and
the fast abrupt-change estimator the supervisor reacts on first."""

from qfc.diagnosers import abrupt, fd, sequential  # noqa: F401  (register "reduced_ftsmo", "residuals", "abrupt_change", "sequential")
