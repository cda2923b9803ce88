"""Local sensitivities of a trajectory to every parameter, and parameter sweeps.

Sensitivities are forward-mode derivatives (``jax.jacfwd``: one tangent per parameter,
cheap for a dozen) of the outputs ``y(t) = (x, y, psi, phi1..phi4)`` with respect to the
parameters.  Raw: ``dy/dp`` in output units per parameter unit.  Normalised: relative change
per relative change, ``(dy/dp) p / s_y`` with ``s_y`` the RMS of that output over the run
(a reference magnitude; dividing by ``y(t)`` itself would blow up where it crosses zero).
Each parameter is ranked by the RMS of its normalised curves over time and outputs: a
parameter at the bottom of the ranking is one the run's data hardly see.

Sweeps run a grid of 1 or 2 parameters as one batched computation
(:func:`mecanum_jax.map_batched`) and report, per grid point, the metrics of
:data:`identification.studies.metrics.METRICS` against the nominal run, and optionally the fit
cost against a recording (the single-shooting cost of :mod:`identification.fit.problem`).
With ``processes`` (:mod:`identification.studies.distributed`) each process computes its share
of the grid points (whole blocks of 64, in order) and the shares are gathered: bit for bit
the single process's sweep.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .metrics import METRICS, path_metrics

__all__ = [
    "OUTPUT_NAMES",
    "OUTPUT_UNITS",
    "ZERO_SCORE",
    "Sensitivities",
    "trajectory_sensitivities",
    "SweepResult",
    "parse_axis",
    "run_sweep",
    "params_with",
]

OUTPUT_NAMES = ("x", "y", "psi", "phi1", "phi2", "phi3", "phi4")
#: Units of the outputs (raw sensitivities are in these per parameter unit).
OUTPUT_UNITS = ("m", "m", "rad", "rad", "rad", "rad", "rad")

#: A score at or below this fraction of the largest one is zero: the parameter does not
#: enter this run's outputs (J0 and l on a run without rotation, say), and what is left is
#: float64 rounding.  Rounding (2.2e-16 per operation) carried through the derivative of a
#: rollout of 10^3 to 10^5 steps stays below about 1e-11 relative; the paper's scenarios
#: put such parameters at 1e-17 to 1e-20 of the largest, and parameters they do excite at
#: 1e-4 or more, so the threshold sits in a gap of at least six orders either way.
ZERO_SCORE = 1e-10


def params_with(base: mj.Params, values: dict, keep_wheelbase: bool = True) -> mj.Params:
    """``base`` with (possibly traced) ``values``; a rho1 (or rho2) alone keeps
    rho1 + rho2, so that varying it moves the centre of mass, not the axles."""
    values = mj.hold_wheelbase(base, values) if keep_wheelbase else dict(values)
    return mj.Params(**{**{k: jnp.asarray(v, jnp.float64) for k, v in base.to_dict().items()}, **values})


@dataclasses.dataclass
class Sensitivities:
    time: np.ndarray  # (T + 1,)
    names: tuple[str, ...]  # parameters
    values: np.ndarray  # (P,) at which the derivatives are taken
    outputs: np.ndarray  # (T + 1, 7) the nominal outputs
    raw: np.ndarray  # (T + 1, 7, P)
    normalised: np.ndarray  # (T + 1, 7, P)

    @property
    def scores(self) -> dict[str, float]:
        """RMS over time and outputs of each parameter's normalised sensitivity; exactly 0
        for the parameters :attr:`zero` names."""
        s = np.sqrt(np.mean(self.normalised**2, axis=(0, 1)))
        zero = s <= ZERO_SCORE * s.max() if s.size else s
        return dict(zip(self.names, (0.0 if z else float(v) for v, z in zip(s, zero))))

    @property
    def zero(self) -> tuple[str, ...]:
        """The parameters this run does not excite at all: a score at or below
        :data:`ZERO_SCORE` times the largest (rounding, not a sensitivity)."""
        s = np.sqrt(np.mean(self.normalised**2, axis=(0, 1)))
        return tuple(n for n, v in zip(self.names, s) if v <= ZERO_SCORE * s.max())

    def ranking(self) -> list[tuple[str, float]]:
        """(name, score), largest first; the :attr:`zero` ones last, in parameter order."""
        return sorted(self.scores.items(), key=lambda kv: -kv[1])

    def largest_output(self, name: str) -> str:
        """The output (of :data:`OUTPUT_NAMES`) whose normalised curve for parameter
        ``name`` has the largest RMS over time."""
        j = self.names.index(name)
        return OUTPUT_NAMES[int(np.argmax(np.sqrt(np.mean(self.normalised[:, :, j] ** 2, axis=0))))]


def trajectory_sensitivities(
    params: mj.Params,
    torques,
    dt: float,
    x0: mj.State | None = None,
    names: Sequence[str] | None = None,
    substeps: int = 1,
    keep_wheelbase: bool = False,
) -> Sensitivities:
    """d(pose, wheel angles)(t) / d(parameters) along the run driven by ``torques`` (T, 4).

    ``keep_wheelbase=True`` differentiates rho1 with rho1 + rho2 held (a centre-of-mass
    shift) instead of with rho2 held."""
    names = tuple(names) if names is not None else mj.PARAM_NAMES
    unknown = [n for n in names if n not in mj.PARAM_NAMES]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
    x0 = x0 if x0 is not None else mj.rest_state()
    values = jnp.asarray([float(getattr(params, n)) for n in names])
    torques = jnp.asarray(torques)

    def outputs(v):
        p = params_with(params, dict(zip(names, v)), keep_wheelbase)
        traj = mj.simulate(p, x0, torques, dt, substeps=substeps)
        return jnp.concatenate([traj.pose, traj.wheel_angles], axis=1)

    y = np.asarray(outputs(values))
    raw = np.asarray(jax.jacfwd(outputs)(values))
    scale = np.sqrt(np.mean(y**2, axis=0))
    scale = np.where(scale > 1e-9, scale, 1.0)  # an output that stays at zero: absolute
    normalised = raw * np.asarray(values)[None, None, :] / scale[None, :, None]
    time = dt * np.arange(y.shape[0])
    return Sensitivities(time, names, np.asarray(values), y, raw, normalised)


def parse_axis(text: str) -> tuple[str, np.ndarray]:
    """``"rho1=0.15:0.25:41"`` -> ("rho1", 41 points from 0.15 to 0.25)."""
    name, sep, rng = text.partition("=")
    parts = rng.split(":")
    if not sep or len(parts) != 3:
        raise ValueError(f"--param {text!r}: expected NAME=LOW:HIGH:N, e.g. rho1=0.15:0.25:41")
    name = name.strip()
    if name not in mj.PARAM_NAMES:
        raise ValueError(f"--param {text!r}: unknown parameter {name!r}; choose from {', '.join(mj.PARAM_NAMES)}")
    try:
        low, high, n = float(parts[0]), float(parts[1]), int(parts[2])
    except ValueError:
        raise ValueError(f"--param {text!r}: LOW and HIGH must be numbers and N an integer") from None
    if n < 1 or not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError(f"--param {text!r}: N must be at least 1 and the range finite")
    return name, np.linspace(low, high, n)


@dataclasses.dataclass
class SweepResult:
    names: tuple[str, ...]  # swept parameters (1 or 2)
    axes: tuple[np.ndarray, ...]  # grid values of each
    metrics: dict[str, np.ndarray]  # name -> array of the grid's shape
    wall_time_s: float = 0.0

    def rows(self):
        """Flat rows (grid values..., metrics...) for CSV."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        cols = [m.ravel() for m in mesh] + [v.ravel() for v in self.metrics.values()]
        return list(self.names) + list(self.metrics), np.column_stack(cols)


def run_sweep(
    base: mj.Params,
    axes: Sequence[tuple[str, np.ndarray]],
    torques,
    dt: float,
    x0: mj.State | None = None,
    substeps: int = 1,
    fit_run: mj.RunLog | None = None,
    chunk_size: int | None = 4096,
    progress=False,
    processes=None,
) -> SweepResult:
    """Every grid point of ``axes`` (1 or 2 of them) as one batched computation.

    ``progress``: True prints points done, rate and time left on stderr every few seconds
    (process 0 only); a callable gets a :class:`mecanum_jax.Progress`.  ``processes``: an
    :class:`identification.studies.distributed.Processes` to share the grid with."""
    import time

    from . import distributed

    processes = processes or distributed.Processes()

    t0 = time.perf_counter()
    if not 1 <= len(axes) <= 2:
        raise ValueError(f"a sweep takes 1 or 2 parameters, got {len(axes)}")
    names = tuple(a[0] for a in axes)
    if len(set(names)) != len(names):
        raise ValueError(f"a parameter appears twice in the sweep: {names}")
    if set(names) >= {"rho1", "rho2"}:
        raise ValueError("sweep rho1 or rho2, not both: the other follows from rho1 + rho2")
    grids = tuple(np.asarray(a[1], float) for a in axes)
    mesh = np.stack([m.ravel() for m in np.meshgrid(*grids, indexing="ij")], axis=1)  # (N, k)
    for j, n in enumerate(names):  # the grid's extremes, concretely: a clear error if unphysical
        for v in (mesh[:, j].min(), mesh[:, j].max()):
            params_with(base, {n: float(v)})  # Params validates concrete values
    x0 = x0 if x0 is not None else mj.rest_state()
    distributed.agree(
        processes,
        distributed.fingerprint(
            "sweep",
            base,
            names,
            grids,
            np.asarray(torques),
            dt,
            x0,
            substeps,
            None if fit_run is None else _run_arrays(fit_run),
        ),
    )
    torques = jnp.asarray(torques)
    nominal = mj.simulate(base, x0, torques, dt, substeps=substeps)
    cost_fn = _fit_cost(fit_run, dt) if fit_run is not None else None

    def one(values):
        p = params_with(base, dict(zip(names, values)))
        traj = mj.simulate(p, x0, torques, dt, substeps=substeps)
        m = path_metrics(traj, nominal.pose[:, :2])
        if cost_fn is not None:
            m = jnp.concatenate([m, cost_fn(p)[None]])
        return m

    metric_names = METRICS + (("fit_cost",) if cost_fn is not None else ())
    first, count = processes.share(len(mesh))
    reporter = distributed.progress_reporter(progress, processes, count)
    out = np.zeros((0, len(metric_names)))
    if count:
        out = mj.map_batched(
            one,
            mesh[first : first + count],
            chunk_size=chunk_size,
            progress=(lambda done, _n: reporter.update(done)) if reporter else False,
        )
    out = distributed.gather_rows(processes, out, len(mesh))
    distributed.finished(processes)
    shape = tuple(len(g) for g in grids)
    metrics = {n: out[:, j].reshape(shape) for j, n in enumerate(metric_names)}
    return SweepResult(names, grids, metrics, time.perf_counter() - t0)


def _run_arrays(run: mj.RunLog) -> list:
    """What of a recording the fit cost sees (for the processes' agreement)."""
    return [(s.t, s.values) for s in (run.torques, run.pose) if s is not None]


def _fit_cost(run: mj.RunLog, dt: float):
    """Single-shooting cost of a parameter set against ``run`` (its torques, its start
    state estimated from the measurements, the default noise levels)."""
    from ..fit.problem import guess_start_states, prepare_single, segment_residuals

    data1 = prepare_single(run, dt=dt)
    x = jnp.asarray(guess_start_states(run, data1)[0])
    meas = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), data1.meas)
    torques = jnp.asarray(data1.torques[0])
    sigma = dict(data1.sigma)

    def cost(p):
        r, _ = segment_residuals(p, x, torques, meas, sigma, dt)
        return jnp.sum(r**2)

    return cost
