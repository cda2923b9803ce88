"""Identification, sensitivity and Monte Carlo studies on top of :mod:`mecanum_jax`.

The public names are loaded on first use (PEP 562), so that importing the command line does
not start JAX before ``mecanum-jax bench`` has chosen the number of CPU devices.

The fits need float64: call :func:`mecanum_jax.enable_x64` first (they raise
:class:`mecanum_jax.PrecisionError` otherwise; the command line turns it on itself).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FitResult": "fit.run",
    "FitOptions": "fit.run",
    "fit_run": "fit.run",
    "fit_runs": "fit.run",
    "start_points": "fit.run",
    "DEFAULT_FREE": "fit.problem",
    "Transform": "fit.problem",
    "Data": "fit.types",
    "Measurements": "fit.types",
    "Samples": "fit.types",
    "SegmentState": "fit.types",
    "METRICS": "studies.metrics",
    "calibrate_run": "fit.calibrate",
    "calibration_truth": "fit.calibrate",
    "CALIBRATION_NAMES": "fit.calibrate",
    "CalibrationFailure": "fit.calibrate",
    "trajectory_sensitivities": "studies.sensitivity",
    "run_sweep": "studies.sensitivity",
    "parse_axis": "studies.sensitivity",
    "MonteCarloSpec": "studies.montecarlo",
    "Distribution": "studies.montecarlo",
    "run_monte_carlo": "studies.montecarlo",
    "identification_monte_carlo": "studies.coverage",
    "recording_monte_carlo": "studies.coverage",
    "coverage_study": "studies.coverage",
    "segment_bootstrap": "studies.coverage",
    "Processes": "studies.distributed",
    "design_experiment": "studies.design",
    "SegmentLM": "fit.solver",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
