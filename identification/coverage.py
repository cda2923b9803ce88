"""Identification Monte Carlo: K noisy realisations of one synthetic run, fitted at once.

This is how to check, before running an experiment, whether it can identify what is
needed, and how to check that the reported uncertainty is honest: the same torque
programme and truth, K independent sensor-noise draws, every realisation fitted by the
single-shooting Levenberg-Marquardt of :mod:`identification.solver` (``vmap`` over the
realisations, one batched computation), noise levels re-estimated per realisation as in
:func:`identification.fit.fit_runs`.  Reported: the bias and spread of the estimates, the
mean reported standard error, the Cramér-Rao bound at the truth (with the sensors' own
noise levels), and the empirical coverage of the 95% intervals.

Every realisation has the same number of samples per stream (the stamps are jittered,
the counts are not), so all are fitted by one compiled program; each draws its encoder zero
at random so that quantisation errors differ between realisations (with stamps on an exactly periodic
clock, and no jitter, quantisation errors at a steady wheel speed are correlated from
sample to sample: the spread of the estimates then exceeds the Gauss-Newton standard
errors by about 1.3x, measured; with the realistic 0.2 ms jitter it does not); the fits start at the truth, because the
question here is the local statistics of the estimator; finding the minimum from far off is
the business of the multi-start (:func:`identification.fit.start_points`).

Several processes (:mod:`identification.distributed`): each fits its share of the
realisations (realisation ``k`` is recorded with seed ``seed + k`` whoever fits it) and the
estimates are gathered.  They agree with one process's to rounding, not bit for bit: the
batch that a fit is vectorised in is a different length.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .fit import _initial_states, run_mounting
from .problem import (DEFAULT_FREE, SEGMENT_FIELDS, STATE_SIZE, Data, Transform, measurement_tuple, prepare_single,
                      stack_data, stream_rms)
from .solver import SegmentLM, information, iterate
from .uncertainty import uncertainty

__all__ = ["CoverageResult", "identification_monte_carlo", "recording_monte_carlo"]


@dataclasses.dataclass
class CoverageResult:
    free: tuple[str, ...]
    truth: dict[str, float]
    estimates: np.ndarray  # (K, p)
    std: np.ndarray  # (K, p) reported standard errors
    crb: np.ndarray  # (p,) Cramér-Rao bound at the truth
    converged: np.ndarray  # (K,) bool
    wall_time_s: float

    def summary(self) -> dict[str, dict[str, float]]:
        t = np.array([self.truth[n] for n in self.free])
        err = self.estimates - t
        inside = np.abs(err) <= 1.96 * self.std
        out = {}
        for i, n in enumerate(self.free):
            mean_std = float(np.mean(self.std[:, i]))
            out[n] = {
                "truth": float(t[i]),
                "bias": float(np.mean(err[:, i])),
                "bias_in_std": float(np.mean(err[:, i]) / mean_std),
                "spread": float(np.std(err[:, i], ddof=1)),
                "mean_reported_std": mean_std,
                "crb": float(self.crb[i]),
                "coverage_95": float(np.mean(inside[:, i])),
            }
        return out


def _row(stacked: Data, k: int) -> Data:
    """Segment ``k`` of stacked data as a one-segment :class:`Data`."""
    take = {f: getattr(stacked, f)[k:k + 1] for f in SEGMENT_FIELDS}
    return dataclasses.replace(stacked, n_seg=1, sigma=dict(stacked.sigma), **take)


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
    max_iter: int = 30,
    progress: bool = False,
    processes=None,
) -> CoverageResult:
    """Fit ``n`` noise realisations of the run that ``torque_values`` (held from the stamps
    ``torque_t``) drive from rest, ``duration`` seconds on a grid of ``dt``; with
    ``processes``, this process's share of them, and gather all."""
    from . import distributed

    t_begin = time.perf_counter()
    processes = processes or distributed.Processes()
    if n < processes.count:
        raise ValueError(f"{n} realisations cannot be shared by {processes.count} processes: give at least one each")
    free = tuple(free)
    distributed.agree(processes, distributed.fingerprint("identification", truth, np.asarray(torque_t),
                                                         np.asarray(torque_values), duration, n, seed, sensors,
                                                         free, dt, max_iter))
    n_all = n
    first, n = processes.share(n_all, block=1)
    progress = progress and processes.writes
    sensors = dataclasses.replace(sensors, encoder_phase=True)
    steps = int(round(duration / dt))
    grid = dt * np.arange(steps)
    held = mj.zoh_resample(np.asarray(torque_t, float), np.asarray(torque_values, float), grid + 0.5 * dt)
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
    meas = tuple(a.reshape((n, 1) + a.shape[1:]) for a in measurement_tuple(stacked))  # (n, 1, ...)
    datas = [_row(stacked, k) for k in range(n)]
    layout = datas[0]
    torques = jnp.asarray(layout.torques)
    transform = Transform(truth, free)
    lm = SegmentLM.for_dynamics(transform, dt, mounting=run_mounting(runs[0]))
    over = (0, None, 0, 0)
    init = jax.jit(jax.vmap(lm.init, in_axes=(0, 0, None, 0, 0)))
    propose = jax.jit(jax.vmap(lm.propose, in_axes=over))
    relinearize = jax.jit(jax.vmap(lm.relinearize, in_axes=over))
    residuals = jax.jit(jax.vmap(lm.residuals, in_axes=(0, 0, None, 0, 0)))
    z = np.zeros((n, len(free)))
    xs = np.stack([_initial_states(run, d) for run, d in zip(runs, datas)])  # (n, 1, 10 or 13)
    sigma = {k: np.full(n, v) for k, v in layout.sigma.items()}
    for n_pass in range(2):
        def report(it, state, n_pass=n_pass):
            if progress:
                print(f"  pass {n_pass + 1} iter {it:3d}: {int(np.asarray(state.done).sum())}/{n} realisations "
                      f"converged ({time.perf_counter() - t_begin:.0f} s)", file=sys.stderr, flush=True)

        state = init(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma)
        state, _ = iterate(propose, relinearize, state, (torques, meas, sigma), max_iter, report)
        z, xs = np.asarray(state.z), np.asarray(state.xs)
        if n_pass == 0:  # re-estimate each realisation's noise levels, as fit_runs does
            r = np.asarray(residuals(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
            for k in range(n):
                rms = stream_rms(r[k], datas[k])
                for key in rms:
                    sigma[key][k] = max(sigma[key][k] * rms[key], 1e-12)
    est = np.zeros((n, len(free)))
    std = np.zeros((n, len(free)))
    for k in range(n):
        blocks = jax.tree_util.tree_map(lambda a: np.asarray(a)[k], state.blocks)
        dof = datas[k].n_residuals - len(free) - datas[k].state_size
        vals = transform.values(z[k])
        # The fit's own rule (identification.uncertainty): an unidentifiable direction
        # gives NaN here (no interval), never a truncated inverse.
        unc = uncertainty(free, vals, transform.jacobian(z[k]), information(blocks), float(state.cost[k]) / dof)
        est[k] = [vals[name] for name in free]
        std[k] = [unc["std"][name] if unc["std"][name] is not None else np.nan for name in free]
    # Cramér-Rao bound at the truth with the sensors' noise levels.
    true_sigma = {"xy": sensors.pose_noise, "psi": sensors.heading_noise,
                  "phi": 2 * np.pi / sensors.counts_per_rev / np.sqrt(12) if sensors.counts_per_rev else 1e-4,
                  "gyro": sensors.gyro_noise, "acc": sensors.accel_noise}
    i0 = int(round(layout.t0 / dt))
    bias = [sensors.gyro_bias, sensors.accel_bias, sensors.accel_bias][:layout.state_size - STATE_SIZE]
    x_true = jnp.concatenate([traj.pose[i0], traj.velocity[i0], traj.wheel_angles[i0], jnp.asarray(bias)])[None]
    first = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), meas)
    info_true = information(jax.jit(lm.linearize)(jnp.zeros(len(free)), x_true, torques, first, true_sigma))
    crb = np.abs(np.diag(transform.jacobian(np.zeros(len(free))))) * np.sqrt(np.diag(np.linalg.inv(info_true)))
    est, std, done = (distributed.gather_rows(processes, a, n_all, block=1) for a in (est, std, np.asarray(state.done)))
    distributed.finished(processes)
    return CoverageResult(free, {n_: float(getattr(truth, n_)) for n_ in free}, est, std, crb, done,
                          time.perf_counter() - t_begin)


def recording_monte_carlo(run: mj.RunLog, n: int = 50, seed: int = 0, free=DEFAULT_FREE, source: str = "",
                          progress: bool = False, processes=None) -> CoverageResult:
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
    return identification_monte_carlo(truth, t - t[0], run.torques.values, float(t[-1] - t[0]), n=n, seed=seed,
                                      free=free, progress=progress, processes=processes)
