"""Fitting: batched Levenberg-Marquardt on independent segments, then a single-shooting
polish whose covariance is the answer.

Why two stages (``../shared/design/identification-notes.md``): single shooting over a long
run has a cost valley too narrow to find from far away.  Cutting the run into segments of a
couple of seconds, each with its own start state as an unknown, gives a well-conditioned
problem that converges from 50% off (multiple shooting).  Here the segments are left
untied; a stiff continuity penalty (tried first) made LM crawl, since the penalty
dominated the cost, and a looser one let the segments drift into a wrong minimum.  The
single-shooting polish over each whole run then makes continuity exact, and the
covariance is read off that problem (a penalised Hessian is over-confident), with the
noise levels re-estimated from its residuals.

Every stage is one batched computation (:class:`identification.solver.SegmentLM`,
``vmap``-ed over starting points); several runs share the physical parameters and keep
their own initial states.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import sys
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .problem import (DEFAULT_FREE, IMU_BIAS_NAMES, IMU_CHANNELS, STATE_SIZE, Data, Transform, measurement_tuple,
                      prepare, prepare_single, stack_data, stream_rms)
from .solver import SegmentLM, information, iterate

__all__ = ["FitResult", "fit_run", "fit_runs", "start_points"]


@dataclasses.dataclass
class FitResult:
    free: tuple[str, ...]
    estimates: dict[str, float]
    std: dict[str, float | None]
    ci95: dict[str, tuple[float, float] | None]
    fixed: dict[str, float]
    correlation: np.ndarray
    condition_number: float
    unidentifiable: list[str]
    residual_rms: dict[str, float]
    sigma: dict[str, float]
    converged: bool
    iterations: int
    wall_time_s: float
    cost: float
    initial_states: list[np.ndarray]  # (10,) per run: pose, world velocity, wheel angles [, IMU biases]
    start_costs: list[float] = dataclasses.field(default_factory=list)
    delay: dict | None = None  # {"value", "std", "ci95", "profile"} with --estimate-delay
    #: Per run, where the IMU was fitted: {"gyro_rad_s" | "accel_x_m_s2" | "accel_y_m_s2":
    #: {"value", "std"}}, the constant biases estimated with the initial state.
    imu_bias: list[dict] | None = None
    message: str = ""

    @property
    def initial_state(self) -> np.ndarray:
        return self.initial_states[0]

    def to_json(self, truth: dict[str, float] | None = None) -> dict:
        out = {
            "estimates": {
                n: {"value": self.estimates[n], "std": self.std[n],
                    "ci95": list(self.ci95[n]) if self.ci95[n] is not None else None}
                for n in self.free
            },
            "fixed": self.fixed,
            "correlation": {"names": list(self.free), "matrix": np.asarray(self.correlation).tolist()},
            "identifiability": {"condition_number": self.condition_number,
                                "unidentifiable": self.unidentifiable},
            "residual_rms": self.residual_rms,
            "noise_sigma": self.sigma,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "starts": {"count": len(self.start_costs), "costs": self.start_costs},
            "message": self.message,
        }
        if self.delay is not None:
            out["delay_s"] = self.delay
        if self.imu_bias is not None:
            out["imu_bias"] = self.imu_bias
        if truth:
            out["truth"] = {n: truth[n] for n in self.free if n in truth}
        return out


def _progress(enabled: bool, text: str) -> None:
    if enabled:
        print(text, file=sys.stderr, flush=True)


#: LM iterations that fit the segment start states alone before the parameters move.
STATE_ITERATIONS = 10


def start_points(transform: Transform, count: int, seed: int = 0, spread: float = 2.0) -> np.ndarray:
    """``count`` starting points in z, (count, p): the first is the start itself (z = 0);
    the others multiply every positive parameter by a factor drawn log-uniformly from
    [1/spread, spread] and move the rho fraction by up to +-log(spread) in its logit."""
    rng = np.random.default_rng(seed)
    width = math.log(spread)
    z = np.zeros((count, len(transform.free)))
    z[1:] = rng.uniform(-width, width, (count - 1, len(transform.free)))
    return z


def _batched(lm: SegmentLM):
    """jit(vmap) of init, propose and relinearize over starting points (data shared)."""
    over_starts = (0, None, None, None)
    states_only = functools.partial(lm.propose, states_only=True)
    return (jax.jit(jax.vmap(lm.init, in_axes=(0, 0, None, None, None))),
            {False: jax.jit(jax.vmap(lm.propose, in_axes=over_starts)),
             True: jax.jit(jax.vmap(states_only, in_axes=over_starts))},
            jax.jit(jax.vmap(lm.relinearize, in_axes=over_starts)))


def _solve(batched, Z, XS, data: Data, max_iter: int, progress: bool, label: str,
           states_only: bool = False):
    """Run LM from every row of (Z, XS) at once until all are done or ``max_iter``."""
    init, proposers, relinearize = batched
    propose = proposers[states_only]
    t_start = time.perf_counter()
    meas, torques, sigma = measurement_tuple(data), jnp.asarray(data.torques), dict(data.sigma)
    state = init(jnp.asarray(Z), jnp.asarray(XS), torques, meas, sigma)

    def report(it, state):
        done = np.asarray(state.done)
        _progress(progress, f"  {label}  iter {it:3d}  best cost {np.nanmin(np.asarray(state.cost)):.6e}  "
                            f"done {done.sum()}/{done.size}  {time.perf_counter() - t_start:6.1f} s")

    state, it = iterate(propose, relinearize, state, (torques, meas, sigma), max_iter, report)
    return jax.tree_util.tree_map(np.asarray, state), it


#: Iteration budgets of the gradient-based alternatives (per stage).
OPTAX_ITERATIONS = {"lbfgs": 400, "adam": 3000}


def _optax_solve(lm: SegmentLM, z0, xs0, data: Data, method: str, max_iter: int, progress: bool, label: str):
    """Minimise the same cost with optax (L-BFGS with its zoom line search, or Adam) over
    (z, start states) flattened and preconditioned, gradients by reverse mode through the
    rollouts.  Returns
    ``(z, xs, cost, iterations, converged)``; converged means the gradient norm fell below
    1e-8 of its start or the cost stopped changing (relative 1e-12 over 20 iterations)."""
    import optax

    meas, torques, sigma = measurement_tuple(data), jnp.asarray(data.torques), dict(data.sigma)
    p, shape = len(z0), np.shape(xs0)
    n_res = float(data.n_residuals)

    # Jacobi preconditioning: optimise v = u * sqrt(diag H), H the Gauss-Newton matrix at
    # the start, so that every unknown has unit curvature (parameters and states differ
    # by many orders of magnitude in scale).
    blocks = jax.jit(lm.linearize)(jnp.asarray(z0), jnp.asarray(xs0), torques, meas, sigma)
    diag = np.concatenate([np.diag(np.asarray(blocks.A)), np.diagonal(np.asarray(blocks.C), axis1=1, axis2=2).ravel()])
    scale = jnp.asarray(np.sqrt(np.maximum(diag, 1e-12 * diag.max())))

    def loss(v):
        u = v / scale
        return lm.cost(u[:p], u[p:].reshape(shape), torques, meas, sigma) / n_res

    opt = optax.lbfgs() if method == "lbfgs" else optax.adam(1e-3)
    value_and_grad = optax.value_and_grad_from_state(loss) if method == "lbfgs" else jax.value_and_grad(loss)

    @jax.jit
    def step(u, state):
        if method == "lbfgs":
            value, grad = value_and_grad(u, state=state)
            updates, state = opt.update(grad, state, u, value=value, grad=grad, value_fn=loss)
        else:
            value, grad = value_and_grad(u)
            updates, state = opt.update(grad, state, u)
        return optax.apply_updates(u, updates), state, value, jnp.linalg.norm(grad)

    u = jnp.concatenate([jnp.asarray(z0, float), jnp.asarray(xs0, float).ravel()]) * scale
    state = opt.init(u)
    history, g0, converged, it = [], None, False, 0
    t_start = time.perf_counter()
    for it in range(1, max_iter + 1):
        u, state, value, gnorm = step(u, state)
        value, gnorm = float(value), float(gnorm)
        g0 = gnorm if g0 is None else g0
        history.append(value)
        if it % 20 == 0:
            _progress(progress, f"  {label}  iter {it:4d}  cost {value * n_res:.6e}  |grad| {gnorm:.2e}"
                                f"  {time.perf_counter() - t_start:6.1f} s")
        if gnorm < 1e-8 * g0 or (len(history) > 20 and abs(history[-21] - value) <= 1e-12 * abs(value)):
            converged = True
            break
    cost = float(loss(u)) * n_res
    u = np.asarray(u / scale)
    return u[:p], u[p:].reshape(shape), cost, it, converged


def _initial_states(run: mj.RunLog, data: Data) -> np.ndarray:
    """Segment start states (n_seg, data.state_size) from the measurements (a guess: they
    are unknowns).  The IMU biases start at zero: the residuals are linear in them."""
    t = data.t0 + data.dt * data.seg * np.arange(data.n_seg)
    pose = np.column_stack([np.interp(t, run.pose.t, run.pose.values[:, j]) for j in range(3)])
    h = 0.05
    vel = np.column_stack([
        (np.interp(t + h, run.pose.t, run.pose.values[:, j]) - np.interp(t - h, run.pose.t, run.pose.values[:, j])) / (2 * h)
        for j in range(3)
    ])
    phi = np.column_stack([np.interp(t, run.joints.t, run.joints.values[:, j]) for j in range(4)])
    bias = np.zeros((len(t), data.state_size - STATE_SIZE))
    return np.concatenate([pose, vel, phi, bias], axis=1)


def profile_delay(runs, lm: SegmentLM, z0: np.ndarray, dt: float, segment: float,
                  max_delay: float, max_iter: int, progress: bool, imu: Sequence[str] = IMU_CHANNELS):
    """The torque delay by profiling: the multiple-shooting fit at a grid of delays, all
    candidates in one batched computation, coarse (10 steps of ``max_delay / 10``) then
    fine (every ``dt`` around the best).  The delay is the vertex of a parabola through the
    profile's minimum and its neighbours; its standard error follows from the curvature,
    ``sqrt(2 s2 / C'')`` with ``s2`` the cost per degree of freedom (the profile cost is a
    chi-square in the fit's noise units).  Resolution: one grid step ``dt`` (torque
    switches land on grid points).  Returns ``(steps, report)``."""
    n_max = max(1, int(round(max_delay / dt)))

    def costs(steps):
        parts = [[prepare(run, dt=dt, segment=segment, delay_steps=int(k), imu=imu) for run in runs] for k in steps]
        datas = [stack_data(p) for p in parts]
        meas, sigma = measurement_tuple(datas[0]), dict(datas[0].sigma)
        torques = jnp.asarray(np.stack([d.torques for d in datas]))
        xs0 = np.concatenate([_initial_states(run, d) for run, d in zip(runs, parts[0])])
        C = len(steps)
        # vmap over candidates: each its own torques (and state), measurements shared
        over = (0, 0, None, None)
        b_init = jax.jit(jax.vmap(lm.init, in_axes=(0, 0, 0, None, None)))
        b_lin = jax.jit(jax.vmap(lm.relinearize, in_axes=over))
        state = b_init(jnp.asarray(np.broadcast_to(z0[0], (C, len(z0[0])))),
                       jnp.asarray(np.broadcast_to(xs0, (C,) + xs0.shape)), torques, meas, sigma)
        for states_only, n_iter in ((True, STATE_ITERATIONS), (False, max_iter)):
            b_prop = jax.jit(jax.vmap(functools.partial(lm.propose, states_only=states_only), in_axes=over))
            state = state._replace(done=jnp.zeros_like(state.done), lam=jnp.full_like(state.lam, 1e-3))
            state, _ = iterate(b_prop, b_lin, state, (torques, meas, sigma), n_iter)
        c = np.asarray(state.cost)
        _progress(progress, "  delay profile: " + ", ".join(f"{k * dt * 1e3:.0f} ms {v:.4e}" for k, v in zip(steps, c)))
        return c, datas[0].n_residuals - len(z0[0]) - datas[0].state_size * datas[0].n_seg

    coarse = np.unique(np.round(np.linspace(0, n_max, 11)).astype(int))
    c_coarse, _ = costs(coarse)
    best = int(coarse[int(np.argmin(c_coarse))])
    span = max(1, int(np.ceil(n_max / 10)))
    fine = np.arange(max(0, best - span), min(n_max, best + span) + 1)
    c_fine, dof = costs(fine)
    i = int(np.argmin(c_fine))
    k = int(fine[i])
    value, std = k * dt, None
    if 0 < i < len(fine) - 1:
        y0, y1, y2 = c_fine[i - 1], c_fine[i], c_fine[i + 1]
        curv = (y0 - 2 * y1 + y2) / dt**2
        if curv > 0:
            value = (k - 0.5 * (y2 - y0) / (y0 - 2 * y1 + y2)) * dt
            std = float(np.sqrt(2 * (y1 / dof) / curv))
    profile = sorted(zip((coarse * dt).tolist() + (fine * dt).tolist(), c_coarse.tolist() + c_fine.tolist()))
    report = {"value": float(value), "std": std,
              "ci95": [float(value - 1.96 * std), float(value + 1.96 * std)] if std is not None else None,
              "steps": k, "resolution_s": dt, "profile": [list(p) for p in profile]}
    if std is None:
        report["message"] = "the delay is at the edge of the searched range or the profile is flat there"
    return k, report


def _with_start(base: mj.Params, start: dict[str, float]) -> mj.Params:
    """``base`` with starting values; a start for rho1 (or rho2) alone keeps rho1 + rho2,
    the known wheelbase, as it is."""
    start = dict(start)
    total = float(base.rho1 + base.rho2)
    if "rho1" in start and "rho2" not in start:
        start["rho2"] = total - start["rho1"]
    elif "rho2" in start and "rho1" not in start:
        start["rho1"] = total - start["rho2"]
    return base.replace(**start)


def fit_run(run: mj.RunLog, **kwargs) -> FitResult:
    """Fit one recorded run; see :func:`fit_runs`."""
    return fit_runs([run], **kwargs)


def fit_runs(
    runs: Sequence[mj.RunLog],
    free=DEFAULT_FREE,
    base: mj.Params | None = None,
    start: dict[str, float] | None = None,
    dt: float = 1e-3,
    segment: float = 2.0,
    shooting: str = "multiple",
    starts: int = 1,
    seed: int = 0,
    max_iter: int = 40,
    progress: bool = False,
    delay: float = 0.0,
    estimate_delay: bool = False,
    max_delay: float = 0.1,
    method: str = "lm",
    imu: Sequence[str] = IMU_CHANNELS,
) -> FitResult:
    """Fit the free parameters of ``base`` to one or more recorded runs (shared physical
    parameters, one initial state per run).

    Args:
        base: known constants (default: the first run's vehicle metadata over the NEXUS
            values); ``start`` overrides the starting values of free parameters.
        segment: multiple-shooting segment length [s].
        shooting: "multiple" (segments, then the polish) or "single" (the polish only).
        starts: number of starting points fitted at once (:func:`start_points`); the one
            with the lowest cost is polished.
        delay: a known delay [s] between the torque stamps and their action (rounded to
            whole steps of ``dt``).
        estimate_delay: estimate the delay in [0, max_delay] instead
            (:func:`profile_delay`); the fit then uses it and reports it.
        method: "lm" (default), or the gradient-based alternatives "lbfgs" and "adam"
            (optax, one start, :data:`OPTAX_ITERATIONS` per stage); the covariance is the
            Gauss-Newton information at their result either way.
        imu: the IMU channels fitted where a run has an IMU ("gyro", "accel"; empty for
            none); their biases are estimated per run (:attr:`FitResult.imu_bias`).
    """
    t_begin = time.perf_counter()
    runs = list(runs)
    if not runs:
        raise ValueError("no runs to fit")
    if shooting not in ("multiple", "single"):
        raise ValueError(f"shooting must be 'multiple' or 'single', got {shooting!r}")
    if starts < 1:
        raise ValueError(f"starts must be at least 1, got {starts}")
    if method not in ("lm", "lbfgs", "adam"):
        raise ValueError(f"method must be 'lm', 'lbfgs' or 'adam', got {method!r}")
    if method != "lm" and (starts > 1 or estimate_delay):
        raise ValueError(f"--method {method} fits one start without delay estimation; use lm for those")
    if base is None:
        v = runs[0].vehicle
        base = mj.Params.from_dict(v, base=mj.nexus_params()) if v else mj.nexus_params()
    if start:
        base = _with_start(base, start)
    free = tuple(free)
    transform = Transform(base, free)
    lm = SegmentLM.for_dynamics(transform, dt)
    batched = _batched(lm)
    p = len(free)
    delay_steps = int(round(delay / dt))
    delay_report = None
    if estimate_delay:
        delay_steps, delay_report = profile_delay(runs, lm, start_points(transform, 1), dt, segment,
                                                  max_delay, max_iter, progress, imu)
    singles = [prepare_single(run, dt=dt, segment=segment, delay_steps=delay_steps, imu=imu) for run in runs]
    data1 = stack_data(singles)
    Z0 = start_points(transform, starts, seed)
    iterations = 0
    start_costs: list[float] = []
    if shooting == "multiple":
        parts = [prepare(run, dt=dt, segment=segment, delay_steps=delay_steps, imu=imu) for run in runs]
        data = stack_data(parts)
        xs0 = np.concatenate([_initial_states(run, d) for run, d in zip(runs, parts)])
        _progress(progress, f"fit: {len(runs)} run(s), {data.n_seg} segments of {segment:g} s, "
                            f"{p} free parameters, {starts} start(s)")
        # The segment states first, each start's parameters held; then everything.
        state, _ = _solve(batched, Z0, np.broadcast_to(xs0, (starts,) + xs0.shape), data,
                          STATE_ITERATIONS, progress, "segment states   ", states_only=True)
        first = np.cumsum([0] + [d.n_seg for d in parts])[:-1]
        if method == "lm":
            state, it = _solve(batched, Z0, state.xs, data, max_iter, progress, "multiple shooting")
            start_costs = [float(c) for c in state.cost]
            best = int(np.nanargmin(np.where(np.isfinite(state.cost), state.cost, np.nan)))
            z, x1 = state.z[best], state.xs[best][first]
        else:
            z, xs, cost_ms, it, _ = _optax_solve(lm, Z0[0], state.xs[0], data, method, OPTAX_ITERATIONS[method],
                                                 progress, f"multiple shooting ({method})")
            start_costs, x1 = [cost_ms], xs[first]
        iterations += it
    else:
        x1 = np.concatenate([_initial_states(run, d) for run, d in zip(runs, singles)])
        if starts > 1:
            state, it = _solve(batched, Z0, np.broadcast_to(x1, (starts,) + x1.shape), data1,
                               max_iter, progress, "single shooting (starts)")
            iterations += it
            start_costs = [float(c) for c in state.cost]
            best = int(np.nanargmin(np.where(np.isfinite(state.cost), state.cost, np.nan)))
            z, x1 = state.z[best], state.xs[best]
        else:
            z = Z0[0]
    # Polish by single shooting; then re-weight each stream by its residual RMS (the noise
    # level estimated from the data) and polish again for the covariance.
    residuals = jax.jit(lm.residuals)
    meas, torques = measurement_tuple(data1), jnp.asarray(data1.torques)
    passes = 2
    for n_pass in range(passes):
        if method == "lm":
            state, it = _solve(batched, z[None], x1[None], data1, max_iter, progress, "single shooting  ")
            z, x1, converged = state.z[0], state.xs[0], bool(state.done[0])
        else:
            z, x1, _, it, converged = _optax_solve(lm, z, x1, data1, method, OPTAX_ITERATIONS[method], progress,
                                                   f"single shooting ({method})")
            # the Gauss-Newton blocks at the result, for the covariance
            state = _solve(batched, z[None], x1[None], data1, 0, False, "")[0]
        iterations += it
        rms = stream_rms(np.asarray(residuals(z, x1, torques, meas, dict(data1.sigma))), data1)
        if n_pass == passes - 1 or all(abs(v - 1) < 0.05 for v in rms.values()):
            break  # keep the weights the last polish ran with
        # Floor: noise-free data would otherwise drive a weight to infinity.
        data1.sigma.update({k: max(data1.sigma[k] * rms[k], 1e-12) for k in rms})
    residual_rms = {
        "pose_xy_m": data1.sigma["xy"] * rms["xy"],
        "pose_psi_rad": data1.sigma["psi"] * rms["psi"],
        "wheel_angles_rad": data1.sigma["phi"] * rms["phi"],
    }
    residual_rms.update({name: data1.sigma[k] * rms[k] for k, name in
                         (("gyro", "imu_gyro_rad_s"), ("acc", "imu_accel_m_s2")) if k in rms})
    info_z, cost = information(state.blocks, 0), float(state.cost[0])
    dof = max(data1.n_residuals - p - data1.state_size * len(runs), 1)
    unc = _uncertainty(free, transform.values(z), transform.jacobian(z), info_z, float(cost) / dof)
    imu_bias = None
    if data1.uses_imu:
        state_std = _state_std(state.blocks, float(cost) / dof)
        used = [i for i in range(3) if data1.imu_w[..., i].any()]  # a channel left out has only its prior
        imu_bias = [{IMU_BIAS_NAMES[i]: {"value": float(x[STATE_SIZE + i]), "std": float(sd[STATE_SIZE + i])}
                     for i in used}
                    for x, sd in zip(x1, state_std)]
    fitted = transform.params(jnp.asarray(z))
    fixed = {n: float(getattr(fitted, n)) for n in mj.PARAM_NAMES if n not in free}
    return FitResult(
        free=free, fixed=fixed, residual_rms=residual_rms, sigma=dict(data1.sigma),
        converged=converged, iterations=iterations, wall_time_s=time.perf_counter() - t_begin,
        cost=float(cost), initial_states=[np.asarray(x) for x in x1], start_costs=start_costs,
        delay=delay_report if estimate_delay else ({"value": delay_steps * dt, "std": None, "ci95": None,
                                                    "steps": delay_steps} if delay_steps else None),
        imu_bias=imu_bias, **unc,
    )


def _state_std(blocks, s2: float) -> np.ndarray:
    """Standard errors of every segment's start state (S, n), parameters marginalised:
    the state blocks of the inverse of the whole Gauss-Newton matrix (small here: one
    segment per run)."""
    A, B, C = (np.asarray(a[0]) for a in blocks[:3])
    S, p, n = B.shape
    full = np.zeros((p + S * n, p + S * n))
    full[:p, :p] = A
    for s_ in range(S):
        rows = slice(p + s_ * n, p + (s_ + 1) * n)
        full[:p, rows], full[rows, :p], full[rows, rows] = B[s_], B[s_].T, C[s_]
    # Normalised by the diagonal first: parameters (in z) and states (m, rad, m/s^2)
    # differ by many orders of magnitude in scale.
    scale = np.sqrt(np.maximum(np.diag(full), 1e-300))
    cov = s2 * np.linalg.pinv(full / np.outer(scale, scale), rcond=1e-14, hermitian=True) / np.outer(scale, scale)
    return np.sqrt(np.maximum(np.diag(cov)[p:], 0.0)).reshape(S, n)


def _uncertainty(free: Sequence[str], values: dict[str, float], dvalue_dz: np.ndarray, info_z: np.ndarray,
                 s2: float) -> dict:
    """Standard errors, intervals, correlations and identifiability of the parameters
    ``free`` (at ``values``) from the marginal information of their transformed
    coordinates z, the transform's Jacobian ``dvalue_dz`` (p, p) and the residual
    variance factor ``s2``."""
    p = len(free)
    scale = np.sqrt(np.maximum(np.abs(np.diag(info_z)), 1e-300))
    normed = info_z / np.outer(scale, scale)
    # SVD of the symmetric, normalised information: robust where it is (near) singular.
    vecs, svals, _ = np.linalg.svd(normed)
    eigval, eigvec = svals[::-1], vecs[:, ::-1]
    cond = float(eigval[-1] / max(eigval[0], 1e-300))
    unidentifiable: list[str] = []
    bad_params: set[str] = set()
    for k in range(p):
        if eigval[k] / eigval[-1] < 1e-10:
            vec = eigvec[:, k] / scale
            vec = vec / np.max(np.abs(vec))
            # In value space: a change d value_i = value_i * vec_i leaves the fit unchanged.
            names = [n for n, c in zip(free, vec) if abs(c) > 1e-3]
            terms = " ".join(f"{'+' if c * values[n] > 0 else '-'} {abs(c * values[n]):.3g} d{n}"
                             for n, c in zip(free, vec) if abs(c) > 1e-3)
            unidentifiable.append(f"the data do not tell {', '.join(names)} apart: "
                                  f"changing them together as {terms.lstrip('+ ')} leaves the fit unchanged")
            bad_params.update(names)
    cov_z = s2 * np.linalg.pinv(info_z, rcond=1e-12)
    D = np.diag(dvalue_dz)
    cov_v = D[:, None] * cov_z * D[None, :]
    std, ci = {}, {}
    for i, n in enumerate(free):
        if n in bad_params:
            std[n], ci[n] = None, None
        else:
            sd = float(np.sqrt(max(cov_v[i, i], 0.0)))
            std[n], ci[n] = sd, (values[n] - 1.96 * sd, values[n] + 1.96 * sd)
    sd_all = np.sqrt(np.maximum(np.diag(cov_v), 1e-300))
    return dict(estimates=values, std=std, ci95=ci, correlation=cov_v / np.outer(sd_all, sd_all),
                condition_number=cond, unidentifiable=unidentifiable)
