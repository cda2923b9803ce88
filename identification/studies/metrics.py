"""Per-trajectory summaries shared by the Monte Carlo study and the parameter sweep.

:func:`path_metrics` reduces one rollout to the :data:`METRICS`, against a nominal path;
:mod:`identification.studies.montecarlo` keeps them per variant, :mod:`identification.studies.sensitivity`
per grid point.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import mecanum_jax as mj

__all__ = ["METRICS", "METRIC_UNITS", "path_metrics"]

#: Per-trajectory summaries, in the column order :func:`path_metrics` returns: the final
#: pose (x, y [m], heading [rad]), the final distance from the nominal path's end [m],
#: the largest and the RMS distance from the nominal path over time [m], the peak speed [m/s].
METRICS = ("final_x", "final_y", "final_psi", "final_offset", "max_deviation", "rms_deviation", "peak_speed")
#: Unit of each metric (and of a sweep's ``fit_cost``: a sum of squared residuals, each
#: divided by its stream's noise level, so without unit).
METRIC_UNITS = {
    "final_x": "m",
    "final_y": "m",
    "final_psi": "rad",
    "final_offset": "m",
    "max_deviation": "m",
    "rms_deviation": "m",
    "peak_speed": "m/s",
    "fit_cost": "-",
}


def path_metrics(traj: mj.Trajectory, nominal_xy) -> jax.Array:
    """The :data:`METRICS` of one trajectory, (7,), against the nominal path's positions
    ``nominal_xy`` (T + 1, 2)."""
    xy = traj.pose[:, :2]
    dev = jnp.sqrt(jnp.sum((xy - nominal_xy) ** 2, axis=-1))
    speed = jnp.sqrt(jnp.sum(traj.velocity[:, :2] ** 2, axis=-1))
    return jnp.stack(
        [
            traj.pose[-1, 0],
            traj.pose[-1, 1],
            traj.pose[-1, 2],
            dev[-1],
            jnp.max(dev),
            jnp.sqrt(jnp.mean(dev**2)),
            jnp.max(speed),
        ]
    )
