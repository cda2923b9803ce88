"""Identification, sensitivity and Monte Carlo studies on top of :mod:`mecanum_jax`.

The public names are loaded on first use (PEP 562), so that importing the command line does
not start JAX before ``mecanum-jax bench`` has chosen the number of CPU devices.

The fits need float64: call :func:`mecanum_jax.enable_x64` first (they raise
:class:`mecanum_jax.PrecisionError` otherwise; the command line turns it on itself).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FitResult": "fit",
    "FitOptions": "fit",
    "fit_run": "fit",
    "fit_runs": "fit",
    "start_points": "fit",
    "DEFAULT_FREE": "problem",
    "Transform": "problem",
    "Data": "types",
    "Measurements": "types",
    "Samples": "types",
    "SegmentState": "types",
    "METRICS": "metrics",
    "calibrate_run": "calibrate",
    "calibration_truth": "calibrate",
    "CALIBRATION_NAMES": "calibrate",
    "CalibrationFailure": "calibrate",
    "trajectory_sensitivities": "sensitivity",
    "run_sweep": "sensitivity",
    "parse_axis": "sensitivity",
    "MonteCarloSpec": "montecarlo",
    "Distribution": "montecarlo",
    "run_monte_carlo": "montecarlo",
    "identification_monte_carlo": "coverage",
    "recording_monte_carlo": "coverage",
    "coverage_study": "coverage",
    "segment_bootstrap": "coverage",
    "Processes": "distributed",
    "design_experiment": "design",
    "SegmentLM": "solver",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
