"""Identification Monte Carlo: K noisy realisations of one synthetic run, fitted at once.

This is how to check, before running an experiment, whether it can identify what is
needed, and how to check that the reported uncertainty is honest: the same torque
programme and truth, K independent sensor-noise draws, every realisation fitted by the
single-shooting Levenberg-Marquardt of :mod:`identification.solver` (``vmap`` over the
realisations, one batched computation), noise levels re-estimated per realisation as in
:func:`identification.fit.fit_runs`.  Reported: the bias and spread of the estimates, the
mean reported standard error, the Cramér-Rao bound at the truth (with the sensors' own
noise levels), and the empirical coverage of the 95% intervals.

The realisations use the sensor model without stamp jitter so that every realisation has
the same sample layout (one compiled program), and with a random encoder zero so that their
quantisation errors differ; the fits start at the truth, because the
question here is the local statistics of the estimator; finding the minimum from far off is
the business of the multi-start (:func:`identification.fit.start_points`).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .fit import _initial_states, _stream_rms
from .problem import DEFAULT_FREE, Transform, measurement_tuple, prepare_single, residual_times
from .solver import SegmentLM, information, sandwich_covariance

__all__ = ["CoverageResult", "identification_monte_carlo"]


@dataclasses.dataclass
class CoverageResult:
    free: tuple[str, ...]
    truth: dict[str, float]
    estimates: np.ndarray  # (K, p)
    std: np.ndarray  # (K, p) reported standard errors
    crb: np.ndarray  # (p,) Cramér-Rao bound at the truth
    converged: np.ndarray  # (K,) bool
    wall_time_s: float
    std_robust: np.ndarray | None = None  # (K, p) block-sandwich standard errors

    def summary(self) -> dict[str, dict[str, float]]:
        t = np.array([self.truth[n] for n in self.free])
        err = self.estimates - t
        inside = np.abs(err) <= 1.96 * self.std
        inside_robust = np.abs(err) <= 1.96 * self.std_robust if self.std_robust is not None else None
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
            if inside_robust is not None:
                out[n]["mean_robust_std"] = float(np.mean(self.std_robust[:, i]))
                out[n]["coverage_95_robust"] = float(np.mean(inside_robust[:, i]))
        return out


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
    block: float = 1.0,
) -> CoverageResult:
    """Fit ``n`` noise realisations of the run that ``torque_values`` (held from the stamps
    ``torque_t``) drive from rest, ``duration`` seconds on a grid of ``dt``."""
    t_begin = time.perf_counter()
    free = tuple(free)
    sensors = dataclasses.replace(sensors, jitter=0.0, encoder_phase=True)
    steps = int(round(duration / dt))
    grid = dt * np.arange(steps)
    held = mj.zoh_resample(np.asarray(torque_t, float), np.asarray(torque_values, float), grid + 0.5 * dt)
    traj = mj.simulate(truth, mj.rest_state(), jnp.asarray(held), dt)
    runs = [mj.record(traj, torque_t, torque_values, truth, sensors, seed=seed + k) for k in range(n)]
    datas = [prepare_single(run, dt=dt, segment=duration / 2) for run in runs]
    layout = datas[0]
    for d in datas[1:]:
        if d.pose_idx.shape != layout.pose_idx.shape or d.enc_idx.shape != layout.enc_idx.shape:
            raise ValueError("realisations differ in layout; they need identical sample stamps")
    meas = tuple(np.stack(parts) for parts in zip(*(measurement_tuple(d) for d in datas)))  # (n, 1, ...)
    torques = jnp.asarray(layout.torques)
    transform = Transform(truth, free)
    lm = SegmentLM.for_dynamics(transform, dt)
    over = (0, None, 0, 0)
    init = jax.jit(jax.vmap(lm.init, in_axes=(0, 0, None, 0, 0)))
    propose = jax.jit(jax.vmap(lm.propose, in_axes=over))
    relinearize = jax.jit(jax.vmap(lm.relinearize, in_axes=over))
    residuals = jax.jit(jax.vmap(lm.residuals, in_axes=(0, 0, None, 0, 0)))
    z = np.zeros((n, len(free)))
    xs = np.stack([_initial_states(run, d) for run, d in zip(runs, datas)])  # (n, 1, 10)
    sigma = {k: np.full(n, v) for k, v in layout.sigma.items()}
    for n_pass in range(2):
        state = init(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma)
        for it in range(1, max_iter + 1):
            if np.asarray(state.accepted).any():
                state = relinearize(state, torques, meas, sigma)
            state = propose(state, torques, meas, sigma)
            done = np.asarray(state.done)
            if progress:
                print(f"  pass {n_pass + 1} iter {it:3d}: {done.sum()}/{n} realisations converged "
                      f"({time.perf_counter() - t_begin:.0f} s)", file=sys.stderr, flush=True)
            if done.all():
                break
        state = relinearize(state, torques, meas, sigma)
        z, xs = np.asarray(state.z), np.asarray(state.xs)
        if n_pass == 0:  # re-estimate each realisation's noise levels, as fit_runs does
            r = np.asarray(residuals(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
            for k in range(n):
                rms = _stream_rms(r[k], datas[k])
                for key in sigma:
                    sigma[key][k] = max(sigma[key][k] * rms[key], 1e-12)
    n_res = 3 * layout.pose_w.sum() + 4 * layout.enc_w.sum()
    dof = n_res - len(free) - 10
    est = np.zeros((n, len(free)))
    std = np.zeros((n, len(free)))
    for k in range(n):
        blocks = jax.tree_util.tree_map(lambda a: np.asarray(a)[k], state.blocks)
        info = information(blocks)
        cov_z = float(state.cost[k]) / dof * np.linalg.inv(info)
        D = np.abs(np.diag(transform.jacobian(z[k])))
        vals = transform.values(z[k])
        est[k] = [vals[name] for name in free]
        std[k] = D * np.sqrt(np.diag(cov_z))
    # The block sandwich, robust to residuals correlated in time (1 s blocks).
    jac = jax.jit(jax.vmap(lm._jacobians, in_axes=(0, 0, None, 0, 0)))
    Jz, Jx = (np.asarray(a) for a in jac(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
    r = np.asarray(residuals(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
    block_ids = np.floor(residual_times(layout) / block).astype(int)
    std_robust = np.zeros((n, len(free)))
    for k in range(n):
        cov_z = sandwich_covariance(Jz[k], Jx[k], r[k], block_ids)
        std_robust[k] = np.abs(np.diag(transform.jacobian(z[k]))) * np.sqrt(np.diag(cov_z))
    # Cramér-Rao bound at the truth with the sensors' noise levels.
    true_sigma = {"xy": sensors.pose_noise, "psi": sensors.heading_noise,
                  "phi": 2 * np.pi / sensors.counts_per_rev / np.sqrt(12) if sensors.counts_per_rev else 1e-4}
    x_true = jnp.zeros((1, 10))
    first = jax.tree_util.tree_map(lambda a: jnp.asarray(a[0]), meas)
    info_true = information(jax.jit(lm.linearize)(jnp.zeros(len(free)), x_true, torques, first, true_sigma))
    crb = np.abs(np.diag(transform.jacobian(np.zeros(len(free))))) * np.sqrt(np.diag(np.linalg.inv(info_true)))
    return CoverageResult(free, {n_: float(getattr(truth, n_)) for n_ in free}, est, std, crb,
                          np.asarray(state.done), time.perf_counter() - t_begin, std_robust)
