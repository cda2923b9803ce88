"""Coverage studies: do the fit's 95% intervals contain the truth as often as they say?

The intervals are checked, not assumed, on four truths (:data:`TRUTHS`,
:func:`coverage_study`; ``python -m identification.studies.coverage --truth NAME`` prints the table):

- ``bundled``: the torque programme of the first 23 s of ``datasets/nexus_run.mcap`` (every
  kind of motion once: straight, strafe, diagonal, turn in place, translation with turn) at
  that file's truth (off-centre payload, viscous and Coulomb wheel friction);
- ``no_friction``: the same truth with ``b = tau_c = 0``, driven along the same path (each
  command less the friction the bundled vehicle met over its hold).  The friction terms run
  to their bound (zero); the check is that their one-sided intervals contain the truth 0
  and that the other parameters' intervals, computed with them held there, cover as often
  as they say;
- ``weak``: the same programme at a tenth of the torque, smoothed over 0.5 s (peak
  0.15 N m, a few times the Coulomb friction; at most 0.14 m/s).  The inertias are weakly
  identifiable there (Cramér-Rao bound of J1 8% relative, m0, J0 and J1 correlated above
  0.99);
- ``mujoco``: ``datasets/mujoco_rollers_run.mcap``, a vehicle MuJoCo simulated with
  discrete rollers, compliant contacts and suspension (its truth in the file's metadata).
  There is one recording, so this is a segment bootstrap (:func:`segment_bootstrap`).

**Synthetic truths** (:func:`identification_monte_carlo`): the same torque programme and
truth, K independent sensor-noise draws, every realisation fitted by the single-shooting
Levenberg-Marquardt of :mod:`identification.fit.solver` (``vmap`` over the realisations, one
batched computation), noise levels re-estimated per realisation as in
:func:`identification.fit.run.fit_runs`.  On data the model made, single shooting over the whole
run is the fit's own answer (its prediction horizon and residual check allow it).  Every
realisation has the same number of samples per stream (the stamps are jittered, the counts
are not), so all are fitted by one compiled program; each draws its encoder zero at random
so that quantisation errors differ between realisations (with stamps on an exactly periodic
clock, and no jitter, quantisation errors at a steady wheel speed are correlated from sample
to sample: the spread of the estimates then exceeds the Gauss-Newton standard errors by
about 1.3x, measured; with the realistic 0.2 ms jitter it does not).  The fits start at the
truth, because the question here is the local statistics of the estimator; finding the minimum from
far off is the business of the multi-start (:func:`identification.fit.run.start_points`).  (A
truth of zero starts at 1e-9 of its typical scale, zero to the model.  Started at the
typical scale itself, 1e-3 N m s and 1e-2 N m, single shooting over 23 s of a frictionless
run fell into a wrong minimum, m0 6 kg and J0 near zero, in a trial.)

**The fit's rules apply to every realisation**: the noise levels are re-estimated by
:func:`identification.fit.stages.stream_weights`, so a stream whose residuals are correlated
past the whiteness limit is weighted at its effective level (its RMS times
sqrt((1 + r) / (1 - r))) and the residual variance counts it at that level
(:func:`identification.fit.stages.residual_variance`).  Data the model made can need it: on
the weak truth the wheels turn a tenth of a count per sample at the median, and the
encoders' rounding errors have a lag-1 autocorrelation of 0.36 to 0.41; weighted as white,
the intervals were 1.6x too narrow (coverage 0.69).  The Cramér-Rao bound is computed for
the same levels (:func:`_true_crb`).  LM switches to geodesic acceleration where it crawls,
as the fit's does (:func:`identification.fit.solver.iterate`).  A parameter at a bound
(:func:`identification.fit.uncertainty.at_bound`) gets the bound and a one-sided interval from
the information before it is held, and the others are solved again
with it held (realisations with the same parameters at a bound are refitted together, one
compiled program per pattern); a direction below the identifiability cut gets no interval
and is counted as unidentifiable, never given one.  Coverage counts every interval the fit
reports, two-sided or one-sided, over the realisations that got one.

How many realisations: with K = 50 and intervals that really hold 95%, the count inside is
binomial(50, 0.95); a coverage below 0.85 (fewer than 43 of 50) then has probability 0.003,
while intervals that hold only 75% pass 0.85 with probability 0.045.  So 0.85 at K = 50 is a
test with a 0.3% false alarm per parameter and 95% power against 0.75.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from ..fit.diagnostics import mismatched, whiteness
from ..fit.problem import (
    DEFAULT_FREE,
    Transform,
    guess_start_states,
    prepare,
    prepare_single,
    run_mounting,
    stack_data,
    stream_rms,
)
from ..fit.run import FitResult, fit_run
from ..fit.solver import SegmentLM
from ..fit.stages import MAX_ITERATIONS, log_progress, reweighted_sigma, stream_weights
from ..fit.types import STATE_SIZE, Data
from .batch_fit import BatchLM, crb_at_truth, fit_batch, segment_row, take_segments, z_at_truth

__all__ = [
    "TRUTHS",
    "CoverageResult",
    "coverage_study",
    "identification_monte_carlo",
    "recording_monte_carlo",
    "segment_bootstrap",
    "synthetic_truth",
]

DATASETS = Path(__file__).resolve().parents[2] / "datasets"
#: The study's truths (module docstring), by name.
TRUTHS = ("bundled", "no_friction", "weak", "mujoco")
#: Span of the bundled programme the synthetic truths drive [s] (every kind of motion once).
SPAN = 23.0
#: The weakly excited programme: the bundled torques times this, averaged over this many
#: commands (0.5 s at 50 Hz).
WEAK_SCALE, WEAK_AVERAGE = 0.1, 25


@dataclasses.dataclass
class CoverageResult:
    """K fits of one truth (noise realisations, or bootstrap resamples of one recording)."""

    free: tuple[str, ...]
    truth: dict[str, float]
    estimates: np.ndarray  # (K, p); a parameter at a bound at the bound
    std: np.ndarray  # (K, p) reported standard errors; NaN where there is no two-sided interval
    lower: np.ndarray  # (K, p) the reported 95% interval (one-sided at a bound); NaN where none
    upper: np.ndarray  # (K, p)
    at_bound: np.ndarray  # (K, p) bool: held at a bound, one-sided interval
    unidentifiable: np.ndarray  # (K, p) bool: in a direction the data do not see, no interval
    crb: np.ndarray  # (p,) Cramér-Rao bound at the truth (NaN where not computed)
    converged: np.ndarray  # (K,) bool
    wall_time_s: float
    name: str = ""
    covariance: str = "model"  # "model" (information) or "robust" (segment jackknife)
    #: Bootstrap only: the estimate from the whole recording, the resampling world's truth.
    centre: dict[str, float] | None = None
    #: Bootstrap only: the fit's model-form share per parameter, in every resample's ``std``
    #: (:attr:`identification.fit.run.FitResult.model_form`); None where the fit had none.
    model_form: dict[str, float] | None = None

    def statistical_std(self) -> np.ndarray:
        """(K, p) the standard errors without the model-form share (``std`` where there is
        none): what the resampling spread can check."""
        if not self.model_form:
            return self.std
        share = np.array([self.model_form.get(n, 0.0) for n in self.free])
        return np.sqrt(np.maximum(self.std**2 - share**2, 0.0))

    def summary(self) -> dict[str, dict[str, float]]:
        """Per parameter, over the converged fits (a fit that did not converge says so and
        presents no result: :func:`identification.fit.run.fit_runs`): ``bias``, ``spread`` (of the
        estimates about their mean), ``bias_in_std`` and ``spread_over_std`` (in units of the
        mean reported standard error), ``crb``, ``coverage_95`` (of the truth, over the fits
        with an interval), the counts ``intervals``, ``at_bound``, ``unidentifiable``,
        ``converged`` and ``n`` (all), and, for a bootstrap, ``coverage_95_of_centre`` (of the
        whole recording's estimate)."""
        t = np.array([self.truth[n] for n in self.free])
        ok = np.asarray(self.converged, bool)[:, None]
        has = np.isfinite(self.lower) & np.isfinite(self.upper) & ok
        inside = has & (self.lower <= t) & (t <= self.upper)
        out = {}
        for i, n in enumerate(self.free):
            rows = has[:, i]
            two = np.isfinite(self.std[:, i]) & ok[:, 0]
            err = self.estimates[rows, i] - t[i]
            mean_std = float(np.mean(self.std[two, i])) if two.any() else float("nan")
            bias = float(np.mean(err)) if rows.any() else float("nan")
            spread = float(np.std(self.estimates[rows, i], ddof=1)) if rows.sum() > 1 else float("nan")
            out[n] = {
                "truth": float(t[i]),
                "bias": bias,
                "bias_in_std": bias / mean_std,
                "spread": spread,
                "mean_reported_std": mean_std,
                "spread_over_std": spread / mean_std,
                "crb": float(self.crb[i]),
                "coverage_95": float(np.mean(inside[rows, i])) if rows.any() else float("nan"),
                "intervals": int(rows.sum()),
                "at_bound": int((self.at_bound[:, i] & ok[:, 0]).sum()),
                "unidentifiable": int((self.unidentifiable[:, i] & ok[:, 0]).sum()),
                "converged": int(ok.sum()),
                "n": len(self.estimates),
            }
            held = self.at_bound[:, i] & ok[:, 0]
            if held.any():
                out[n]["mean_one_sided_edge"] = float(
                    np.mean(np.where(self.lower[:, i] == 0.0, self.upper[:, i], self.lower[:, i])[held])
                )
            if self.centre is not None:
                c = self.centre[n]
                out[n]["centre"] = c
                out[n]["coverage_95_of_centre"] = (
                    float(np.mean((self.lower[rows, i] <= c) & (c <= self.upper[rows, i])))
                    if rows.any()
                    else float("nan")
                )
        return out

    def table(self) -> str:
        """The summary as a plain-text table."""
        s = self.summary()
        centre = self.centre is not None
        head = (
            f"{'parameter':<10} {'truth':>11} {'bias/SE':>8} {'spread/SE':>9} {'SE/CRB':>7} {'coverage':>8}"
            + (f" {'cov(est)':>8}" if centre else "")
            + f" {'intervals':>9} {'at bound':>8} {'unident.':>8}"
        )
        lines = [head]
        for n, r in s.items():
            lines.append(
                f"{n:<10} {r['truth']:>11.5g} {r['bias_in_std']:>+8.2f} {r['spread_over_std']:>9.2f} "
                f"{r['mean_reported_std'] / r['crb']:>7.2f} {r['coverage_95']:>8.2f}"
                + (f" {r['coverage_95_of_centre']:>8.2f}" if centre else "")
                + f" {r['intervals']:>6d}/{r['converged']:<2d} {r['at_bound']:>8d} {r['unidentifiable']:>8d}"
            )
        return "\n".join(lines)


def identification_monte_carlo(
    truth: mj.Params,
    torque_t: np.ndarray,
    torque_values: np.ndarray,
    duration: float,
    n: int = 50,
    seed: int = 0,
    sensors: mj.SensorModel = mj.REALISTIC,
    free=DEFAULT_FREE,
    dt: float = 1e-3,
    max_iter: int = MAX_ITERATIONS,
    progress: bool = False,
    name: str = "",
    crb: bool = True,
    processes=None,
) -> CoverageResult:
    """Fit ``n`` noise realisations of the run that ``torque_values`` (held from the stamps
    ``torque_t``) drive from rest, ``duration`` seconds on a grid of ``dt`` (module docstring);
    ``crb``: compute the Cramér-Rao bound at the truth (NaN otherwise).  With ``processes``
    (:class:`identification.studies.distributed.Processes`), this process fits its share of the
    realisations (realisation ``k`` is recorded with seed ``seed + k`` whoever fits it) and
    all are gathered; they agree with one process's to rounding, not bit for bit (the batch
    a fit is vectorised in has another length)."""
    from . import distributed

    t_begin = time.perf_counter()
    processes = processes or distributed.Processes()
    if n < processes.count:
        raise ValueError(f"{n} realisations cannot be shared by {processes.count} processes: give at least one each")
    free = tuple(free)
    distributed.agree(
        processes,
        distributed.fingerprint(
            "identification",
            truth,
            np.asarray(torque_t),
            np.asarray(torque_values),
            duration,
            n,
            seed,
            sensors,
            free,
            dt,
            max_iter,
        ),
    )
    n_all = n
    first, n = processes.share(n_all, block=1)
    progress = progress and processes.writes
    sensors = dataclasses.replace(sensors, encoder_phase=True)
    steps = int(round(duration / dt))
    held = mj.hold_on_grid(np.asarray(torque_t, float), np.asarray(torque_values, float), 0.0, dt, steps)
    traj = mj.simulate(truth, mj.rest_state(), jnp.asarray(held), dt)
    runs = [mj.record(traj, torque_t, torque_values, truth, sensors, seed=seed + k) for k in range(first, first + n)]
    # A common start for all (jittered first stamps would otherwise move it by a step).
    t_start = 0.02
    datas = [prepare_single(run, dt=dt, segment=(duration - 2 * t_start) / 2, t_start=t_start) for run in runs]
    if len({(d.t0, d.n_seg * d.seg) for d in datas}) != 1:
        raise ValueError("realisations do not share one fitted span")
    # One layout for all: pad every realisation to the largest sample counts (jittered
    # stamps can put one sample more or less inside the fitted span).
    stacked = stack_data(datas)
    meas = jax.tree_util.tree_map(lambda a: np.asarray(a).reshape((n, 1) + a.shape[1:]), stacked.meas)  # (n, 1, ...)
    datas = [segment_row(stacked, k) for k in range(n)]
    layout = datas[0]
    torques = np.asarray(layout.torques)
    transform = Transform(truth, free)
    mounting = run_mounting(runs[0])
    # At the truth; a truth of zero (at its bound) at 1e-9 of its typical scale, zero to the model.
    z_truth = z_at_truth(transform)
    batch = BatchLM(lambda tr: SegmentLM.for_dynamics(tr, dt, mounting=mounting), transform, per_member_torques=False)
    z = np.tile(z_truth, (n, 1))
    xs = np.stack([guess_start_states(run, d) for run, d in zip(runs, datas)])  # (n, 1, 10 or 13)
    sigma = {k: np.full(n, v) for k, v in layout.sigma.items()}

    def report(it, state, first, label="pass 1"):
        log_progress(
            progress,
            f"  {name} {label} iter {it:3d}: {int(np.asarray(state.done).sum())}/{len(state.done)} "
            f"converged ({time.perf_counter() - t_begin:.0f} s)",
        )

    # Pass 1 at the start's noise levels; then each realisation's levels re-estimated from
    # its residuals by the fit's own rule (stream_weights): the RMS, times
    # sqrt((1 + r) / (1 - r)) for a stream whose lag-1 autocorrelation r is past the
    # whiteness limit.  Data the model made can have one: on the weak truth the wheels
    # barely turn (median 0.09 counts per sample), so an encoder's quantisation error stays
    # nearly the same from sample to sample (lag-1 0.37 to 0.41), and white-noise weights
    # gave intervals 1.6x too narrow.  Then the fit that counts (pass 2) from there.
    state = batch.solve(z, xs, torques, meas, sigma, max_iter, report=report)
    r = batch.weighted_residuals(state.z, state.xs, torques, meas, sigma)
    levels = [
        reweighted_sigma({key: v[k] for key, v in sigma.items()}, stream_weights(r[k], datas[k])[1]) for k in range(n)
    ]
    sigma = {key: np.array([level[key] for level in levels]) for key in sigma}
    out = fit_batch(
        batch,
        state.z,
        state.xs,
        torques,
        meas,
        sigma,
        datas,
        max_iter,
        False,
        progress=lambda it, st, a: report(it, st, a, "pass 2"),
    )
    bound = np.full(len(free), np.nan)
    if crb:  # at the truth, with the levels the fit's rule gives the true errors
        bound = _true_crb(transform, batch, traj, datas, torques, meas, sensors, dt)
    out = {key: distributed.gather_rows(processes, np.asarray(value), n_all, block=1) for key, value in out.items()}
    distributed.finished(processes)
    return CoverageResult(
        free,
        {n_: float(getattr(truth, n_)) for n_ in free},
        crb=bound,
        wall_time_s=time.perf_counter() - t_begin,
        name=name,
        **out,
    )


def _true_crb(transform, batch: BatchLM, traj, datas: list[Data], torques, meas, sensors: mj.SensorModel, dt: float):
    """:func:`crb_at_truth` of a synthetic run at its true start state, for Gaussian white noise at
    the levels the fit's rule (:func:`identification.fit.stages.stream_weights`) gives the
    realisations' true errors (their residuals at the truth): the sensors' own, and for a
    stream whose true errors' lag-1 autocorrelation r (mean over the realisations) is past
    the whiteness limit, that times sqrt((1 + r) / (1 - r)), the white level with as many
    independent errors (quantised encoders on a slowly turning wheel)."""
    layout = datas[0]
    true_sigma = {
        "xy": sensors.pose_noise,
        "psi": sensors.heading_noise,
        "phi": 2 * np.pi / sensors.counts_per_rev / np.sqrt(12) if sensors.counts_per_rev else 1e-4,
        "gyro": sensors.gyro_noise,
        "acc": sensors.accel_noise,
    }
    i0 = int(round(layout.t0 / dt))
    bias = [sensors.gyro_bias, sensors.accel_bias, sensors.accel_bias][: layout.state_size - STATE_SIZE]
    x_true = np.concatenate([traj.pose[i0], traj.velocity[i0], traj.wheel_angles[i0], np.asarray(bias)])[None]
    n = len(datas)
    r = batch.weighted_residuals(
        np.tile(z_at_truth(transform), (n, 1)),
        np.tile(x_true, (n, 1, 1)),
        torques,
        meas,
        {k: np.full(n, v) for k, v in true_sigma.items()},
    )
    lag1 = {key: float(np.mean([whiteness(r[k], datas[k])[key] for k in range(n)])) for key in true_sigma}
    rms = stream_rms(r[0], layout)
    lag1 = {key: v for key, v in lag1.items() if key in rms}
    levels = {key: true_sigma[key] * v for key, v in rms.items()}
    for key in mismatched(lag1, levels):
        true_sigma[key] *= np.sqrt((1 + lag1[key]) / (1 - lag1[key]))
    first = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), meas)
    return crb_at_truth(transform, batch.lm, jnp.asarray(x_true), jnp.asarray(layout.torques), first, true_sigma)


@functools.lru_cache(maxsize=4)
def _load(path: str) -> mj.RunLog:
    return mj.load_run(path, warn=False)


def synthetic_truth(name: str, run_path: str | Path | None = None):
    """The truth and torque programme of a synthetic truth of :data:`TRUTHS` (module
    docstring), from ``run_path`` (default ``datasets/nexus_run.mcap``): returns
    ``(truth, torque_t, torque_values, duration)``."""
    if name not in TRUTHS[:3]:
        raise ValueError(f"synthetic truths are {', '.join(TRUTHS[:3])}; got {name!r}")
    run = _load(str(run_path or DATASETS / "nexus_run.mcap"))
    if run.torques is None or not run.truth:
        raise ValueError(f"{run_path}: needs torques and a truth")
    truth = mj.Params.from_dict(run.truth, base=mj.nexus_params())
    t = run.torques.t - run.torques.t[0]
    keep = t < SPAN
    t, values = t[keep], np.asarray(run.torques.values[keep], float)
    if name == "no_friction":
        # The bundled path without friction: each command less the mean friction torque the
        # bundled vehicle met over its hold (played open loop, the bundled commands would spin a
        # frictionless vehicle up to 7 rad/s and 20 m away).  The frictionless vehicle then
        # follows the bundled path to 0.2 mm over the 23 s.
        dt = 1e-3
        grid = dt * np.arange(int(round(SPAN / dt)))
        which = np.searchsorted(t, grid + 0.5 * dt, side="right") - 1
        traj = mj.simulate(truth, mj.rest_state(), jnp.asarray(values[which]), dt)
        rates = np.asarray(traj.wheel_rates)
        friction = np.asarray(mj.friction_torques(truth, jnp.asarray(0.5 * (rates[:-1] + rates[1:]))))
        counts = np.bincount(which, minlength=len(t))[:, None]
        mean = np.stack([np.bincount(which, weights=friction[:, j], minlength=len(t)) for j in range(4)], axis=1)
        values = values - mean / np.maximum(counts, 1)
        truth = truth.replace(b=0.0, tau_c=0.0)
    elif name == "weak":
        # Causal moving average over WEAK_AVERAGE commands (the first held before the start).
        padded = np.concatenate([np.repeat(values[:1], WEAK_AVERAGE - 1, axis=0), values])
        c = np.cumsum(np.concatenate([np.zeros((1, 4)), padded]), axis=0)
        values = WEAK_SCALE * (c[WEAK_AVERAGE:] - c[:-WEAK_AVERAGE]) / WEAK_AVERAGE
    return truth, t, values, SPAN


def segment_bootstrap(
    run: mj.RunLog | None = None,
    n: int = 50,
    seed: int = 0,
    fit: FitResult | None = None,
    max_iter: int = 15,
    chunk: int = 2,
    progress: bool = False,
    name: str = "mujoco",
    dt: float = 1e-3,
) -> CoverageResult:
    """Segment (block) bootstrap of one recording fitted by multiple shooting.

    ``fit`` (default: :func:`identification.fit.run.fit_run` of ``run`` with its defaults) must
    have answered with multiple shooting.  Each of ``n`` resamples draws the fit's segments
    with replacement (as many as there are; a segment is the block: its residuals share a
    start state, and the correlated errors of model mismatch sit within it), and is fitted
    by the fit's own formulation: the same segments, streams (the encoders left out where
    the fit left them out) and noise levels (those of the fit's final solve), every segment's
    start state free, LM from the whole recording's solution, ``vmap``-ed over resamples in
    chunks of ``chunk`` (2: on two cores the 50 resamples of the MuJoCo recording took 115 s
    with the fit, against 138 s in chunks of 10, where the slowest member holds up the
    other nine).  Its intervals
    follow the fit's rules: the robust ones (segment jackknife) where the fit's were, with
    the fit's model-form share where it had one
    (:attr:`~identification.fit.run.FitResult.model_form`), at-bound and unidentifiable as above.

    What it measures: the resamples' estimates scatter about the whole recording's
    estimate as repeated recordings would scatter about the estimator's own limit, so the
    coverage of that estimate (``coverage_95_of_centre``) checks the interval widths.  The
    coverage of the truth also carries the recording's own error, which is one draw and the
    model mismatch's bias together: a parameter whose whole-recording error is e robust
    standard errors is covered by about P(|N(e, 1)| < 2) of the resamples even where the
    widths are right (0.70 at e = 1.5, 0.5 at e = 2).
    """
    t_begin = time.perf_counter()
    if run is None:
        run = mj.load_run(DATASETS / "mujoco_rollers_run.mcap", warn=False)
    if not run.truth:
        raise ValueError("the recording needs a truth (mecanum_jax.truth metadata)")
    if fit is None:
        fit = fit_run(run, dt=dt, progress=progress)
    if fit.shooting != "multiple" or len(fit.segment_states) != 1:
        raise ValueError(
            "a segment bootstrap needs one run fitted by multiple shooting; this fit answered "
            f"with {fit.shooting} shooting"
        )
    encoders = "wheel_angles_rad" in fit.residual_rms  # the fit left them out where they are not reported
    data = prepare(run, dt=dt, segment=fit.segment_s, sigma=fit.sigma, encoders=encoders)
    xs_fit = np.asarray(fit.segment_states[0])
    if data.n_seg != len(xs_fit) or abs(data.t0 - fit.segment_t0[0]) > 1e-9:
        raise ValueError("the segments laid out here are not the fit's")
    if fit.at_bound:  # not met on the MuJoCo run; the resamples would have to hold them too
        raise NotImplementedError(f"a segment bootstrap of a fit with {', '.join(fit.at_bound)} at a bound")
    base = mj.Params.from_dict({**fit.fixed, **fit.estimates})
    fitted = tuple(fit.free)
    # The fit's model-form share, in every resample's std as in its own.
    shares = {n_: abs(float(v)) for n_, v in ((fit.model_form or {}).get("shift") or {}).items()} or None
    transform = Transform(base, fitted)
    mounting = fit.mounting or run_mounting(run)
    S = data.n_seg
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, S, size=(n, S))
    datas = [take_segments(data, r) for r in rows]
    meas = jax.tree_util.tree_map(lambda a: np.asarray(a)[rows], data.meas)  # (n, S, ...)
    torques = np.asarray(data.torques)[rows]
    sigma = {k: np.full(n, v) for k, v in data.sigma.items()}
    batch = BatchLM(lambda tr: SegmentLM.for_dynamics(tr, dt, mounting=mounting), transform, per_member_torques=True)

    def report(it, state, first):
        log_progress(
            progress,
            f"  bootstrap resamples {first + 1}-{first + len(state.done)} iter {it:3d}: "
            f"{int(np.asarray(state.done).sum())} converged, largest last relative decrease "
            f"{float(np.max(np.where(state.done, 0.0, state.rel_decrease))):.1e} "
            f"({time.perf_counter() - t_begin:.0f} s)",
        )

    out = fit_batch(
        batch,
        np.zeros((n, len(fitted))),
        xs_fit[rows],
        torques,
        meas,
        sigma,
        datas,
        max_iter,
        fit.covariance == "robust",
        chunk=chunk,
        progress=report,
        model_form=shares,
    )
    # b_roller has no value in the compiled model (MuJoCo's energy books give one): NaN, no coverage.
    truth = {n_: float(run.truth.get(n_, np.nan)) for n_ in fitted}
    return CoverageResult(
        fitted,
        truth,
        crb=np.full(len(fitted), np.nan),
        wall_time_s=time.perf_counter() - t_begin,
        name=name,
        covariance=fit.covariance,
        centre={n_: float(fit.estimates[n_]) for n_ in fitted},
        model_form=shares,
        **out,
    )


def coverage_study(truth: str, n: int = 50, seed: int = 100, progress: bool = False, **kwargs) -> CoverageResult:
    """The coverage study of one of :data:`TRUTHS` with ``n`` realisations (resamples for
    ``mujoco``); ``kwargs`` go to :func:`identification_monte_carlo` or
    :func:`segment_bootstrap`."""
    if truth not in TRUTHS:
        raise ValueError(f"unknown truth {truth!r}; choose from {', '.join(TRUTHS)}")
    if truth == "mujoco":
        return segment_bootstrap(n=n, seed=seed, progress=progress, name=truth, **kwargs)
    params, t, values, duration = synthetic_truth(truth, kwargs.pop("run_path", None))
    return identification_monte_carlo(
        params, t, values, duration, n=n, seed=seed, progress=progress, name=truth, **kwargs
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m identification.studies.coverage",
        description="Coverage of the fit's 95%% intervals on a truth of the study.",
    )
    parser.add_argument("--truth", default="bundled", choices=TRUTHS + ("all",))
    parser.add_argument("--realisations", type=int, default=50, help="noise realisations (bootstrap resamples)")
    parser.add_argument("--seed", type=int, default=100)
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.realisations < 2:
        parser.error("--realisations must be at least 2")
    mj.enable_x64()  # the fits need float64 (a script chooses for itself; this one is a command)
    mj.enable_compilation_cache()
    for name in TRUTHS if args.truth == "all" else (args.truth,):
        res = coverage_study(name, n=args.realisations, seed=args.seed, progress=not args.quiet)
        kind = "segment-bootstrap resamples" if name == "mujoco" else "noise realisations"
        print(
            f"\n{name}: {len(res.estimates)} {kind}, {int(res.converged.sum())} converged, "
            f"{res.covariance} intervals, {res.wall_time_s:.0f} s"
        )
        print(res.table())
    return 0


if __name__ == "__main__":
    sys.exit(main())


def recording_monte_carlo(
    run: mj.RunLog,
    n: int = 50,
    seed: int = 0,
    free=DEFAULT_FREE,
    source: str = "",
    progress: bool = False,
    processes=None,
) -> CoverageResult:
    """:func:`identification_monte_carlo` of a recording's torque programme (its stamps
    from zero, over their whole span), with the run's ``truth`` metadata as the truth
    (else its ``vehicle`` metadata, else the NEXUS values).

    Raises:
        mecanum_jax.MissingTopicsError: the run has no torques (``source`` starts the message).
    """
    run.require(["torques"], source=source)
    values = run.truth or run.vehicle
    truth = mj.Params.from_dict(values, base=mj.nexus_params()) if values else mj.nexus_params()
    t = run.torques.t
    return identification_monte_carlo(
        truth,
        t - t[0],
        run.torques.values,
        float(t[-1] - t[0]),
        n=n,
        seed=seed,
        free=free,
        progress=progress,
        processes=processes,
    )
