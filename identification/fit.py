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
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .diagnostics import NUMERICAL_FLOOR, STREAM_LABELS, mismatch_warnings, mismatched, prediction_errors, whiteness
from .problem import (
    AT_C,
    DEFAULT_FREE,
    IMU_BIAS_NAMES,
    IMU_CHANNELS,
    STATE_SIZE,
    Data,
    Transform,
    measurement_tuple,
    prepare,
    prepare_single,
    stack_data,
    stream_rms,
)
from .solver import LMState, SegmentLM, information, iterate, segment_contributions
from .uncertainty import at_bound, bound_intervals, uncertainty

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
    #: The formulation that gave the answer: "single" (each whole run) or "multiple"
    #: (segments of ``segment_s`` with free start states), and why (``decision``).
    shooting: str = "single"
    segment_s: float = 0.0
    decision: str = ""
    #: "model" (information) or "robust" (segment jackknife) intervals.
    covariance: str = "model"
    #: Parameters at a bound: name -> {"bound", "ci95" (one-sided)}.
    at_bound: dict = dataclasses.field(default_factory=dict)
    #: Lag-1 autocorrelation of each stream's residuals ("xy", "psi", "phi", "gyro", "acc").
    whiteness: dict = dataclasses.field(default_factory=dict)
    #: Open-loop prediction error against horizon (:func:`identification.diagnostics.prediction_errors`).
    prediction: dict | None = None
    #: Plain sentences about model mismatch, bounds and identifiability.
    warnings: list[str] = dataclasses.field(default_factory=list)
    #: Per run, the start state of each segment (n_seg, n) and the first segment's start time.
    segment_states: list[np.ndarray] = dataclasses.field(default_factory=list)
    segment_t0: list[float] = dataclasses.field(default_factory=list)
    #: Where the pose point and the IMU were taken to sit.
    mounting: mj.Mounting | None = None

    @property
    def initial_state(self) -> np.ndarray:
        return self.initial_states[0]

    def to_json(self, truth: dict[str, float] | None = None) -> dict:
        out = {
            "estimates": {
                n: {
                    "value": self.estimates[n],
                    "std": self.std[n],
                    "ci95": list(ci) if (ci := self.ci95[n]) is not None else None,
                }
                for n in self.free
            },
            "fixed": self.fixed,
            "correlation": {"names": list(self.free), "matrix": np.asarray(self.correlation).tolist()},
            "identifiability": {"condition_number": self.condition_number, "unidentifiable": self.unidentifiable},
            "residual_rms": self.residual_rms,
            "noise_sigma": self.sigma,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "starts": {"count": len(self.start_costs), "costs": self.start_costs},
            "message": self.message,
            "formulation": {
                "shooting": self.shooting,
                "segment_s": self.segment_s,
                "decision": self.decision,
                "covariance": self.covariance,
            },
            "at_bound": self.at_bound,
            "residual_whiteness_lag1": self.whiteness,
            "prediction_error": self.prediction,
            "warnings": self.warnings,
        }
        if self.mounting is not None:
            out["mounting"] = {**self.mounting.to_dict(), "reference": self.mounting.reference}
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
    return (
        jax.jit(jax.vmap(lm.init, in_axes=(0, 0, None, None, None))),
        {
            False: jax.jit(jax.vmap(lm.propose, in_axes=over_starts)),
            True: jax.jit(jax.vmap(states_only, in_axes=over_starts)),
        },
        jax.jit(jax.vmap(lm.relinearize, in_axes=over_starts)),
    )


def _solve(batched, Z, XS, data: Data, max_iter: int, progress: bool, label: str, states_only: bool = False):
    """Run LM from every row of (Z, XS) at once until all are done or ``max_iter``."""
    init, proposers, relinearize = batched
    propose = proposers[states_only]
    t_start = time.perf_counter()
    meas, torques, sigma = measurement_tuple(data), jnp.asarray(data.torques), dict(data.sigma)
    state = init(jnp.asarray(Z), jnp.asarray(XS), torques, meas, sigma)

    def report(it, state):
        done = np.asarray(state.done)
        _progress(
            progress,
            f"  {label}  iter {it:3d}  best cost {np.nanmin(np.asarray(state.cost)):.6e}  "
            f"done {done.sum()}/{done.size}  {time.perf_counter() - t_start:6.1f} s",
        )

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
    diag = np.concatenate(
        [np.diag(np.asarray(blocks.A).sum(axis=0)), np.diagonal(np.asarray(blocks.C), axis1=1, axis2=2).ravel()]
    )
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
            _progress(
                progress,
                f"  {label}  iter {it:4d}  cost {value * n_res:.6e}  |grad| {gnorm:.2e}"
                f"  {time.perf_counter() - t_start:6.1f} s",
            )
        if gnorm < 1e-8 * g0 or (len(history) > 20 and abs(history[-21] - value) <= 1e-12 * abs(value)):
            converged = True
            break
    cost = float(loss(u)) * n_res
    solution = np.asarray(u / scale)
    return solution[:p], solution[p:].reshape(shape), cost, it, converged


def run_mounting(run: mj.RunLog) -> mj.Mounting:
    """Where ``run``'s pose point and IMU sit (a log without the attribute: the pose of C)."""
    return getattr(run, "mounting", None) or AT_C


def runs_mounting(runs: Sequence[mj.RunLog]) -> mj.Mounting:
    """The one mounting several runs fitted together share (ValueError where they differ)."""
    mountings = {run_mounting(run) for run in runs}
    if len(mountings) > 1:
        raise ValueError(
            "runs fitted together need the same pose-point and IMU mounting; got "
            + "; ".join(str(m) for m in mountings)
        )
    return mountings.pop()


def _initial_states(run: mj.RunLog, data: Data, base: mj.Params | None = None) -> np.ndarray:
    """Segment start states (n_seg, data.state_size) from the measurements (a guess: they
    are unknowns): C's pose from the pose point's with ``base``'s geometry.  The IMU biases
    start at zero: the residuals are linear in them."""
    t = data.t0 + data.dt * data.seg * np.arange(data.n_seg)
    pose = np.column_stack([np.interp(t, run.pose.t, run.pose.values[:, j]) for j in range(3)])
    arm = mj.lever_arm(base or mj.nexus_params(), run_mounting(run), "pose")
    pose = np.asarray(mj.point_pose(jnp.asarray(pose), -arm))  # C = P - Rot(psi) r
    h = 0.05
    vel = np.column_stack(
        [
            (np.interp(t + h, run.pose.t, run.pose.values[:, j]) - np.interp(t - h, run.pose.t, run.pose.values[:, j]))
            / (2 * h)
            for j in range(3)
        ]
    )
    phi = np.column_stack([np.interp(t, run.joints.t, run.joints.values[:, j]) for j in range(4)])
    bias = np.zeros((len(t), data.state_size - STATE_SIZE))
    return np.concatenate([pose, vel, phi, bias], axis=1)


def profile_delay(
    runs,
    lm: SegmentLM,
    z0: np.ndarray,
    dt: float,
    segment: float,
    max_delay: float,
    max_iter: int,
    progress: bool,
    imu: Sequence[str] = IMU_CHANNELS,
):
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
        state = b_init(
            jnp.asarray(np.broadcast_to(z0[0], (C, len(z0[0])))),
            jnp.asarray(np.broadcast_to(xs0, (C,) + xs0.shape)),
            torques,
            meas,
            sigma,
        )
        for states_only, n_iter in ((True, STATE_ITERATIONS), (False, max_iter)):
            b_prop = jax.jit(jax.vmap(functools.partial(lm.propose, states_only=states_only), in_axes=over))
            state = state._replace(done=jnp.zeros_like(state.done), lam=jnp.full_like(state.lam, 1e-3))
            state, _ = iterate(b_prop, b_lin, state, (torques, meas, sigma), n_iter)
        c = np.asarray(state.cost)
        _progress(progress, "  delay profile: " + ", ".join(f"{k * dt * 1e3:.0f} ms {v:.4e}" for k, v in zip(steps, c)))
        return c, datas[0].degrees_of_freedom(len(z0[0]))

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
    report: dict[str, object] = {
        "value": float(value),
        "std": std,
        "ci95": [float(value - 1.96 * std), float(value + 1.96 * std)] if std is not None else None,
        "steps": k,
        "resolution_s": dt,
        "profile": [list(p) for p in profile],
    }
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


#: Segment length the multiple-shooting stage starts from [s] (shorter segments follow a
#: model that is not exact better; 1 s kept J0 within 5% on a roller-level MuJoCo vehicle
#: where 2 s did not).
DEFAULT_SEGMENT = 1.0
#: Segment lengths the automatic choice takes [s].
SEGMENT_CHOICES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: Bin edges of the open-loop prediction-error curve [s].
HORIZONS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: The model predicts "within the noise" up to a horizon where its prediction error stays
#: below this factor of the noise level the segments leave (the error includes that noise:
#: 1.5x means the prediction adds at most 1.1x the noise in quadrature).
HORIZON_TOLERANCE = 1.5
#: Single shooting over the whole run is the answer only where every stream's residual RMS
#: is within this factor of the segments' (about 1 + 5 S / N on data the model made).
SINGLE_SHOOTING_TOLERANCE = 1.1


@dataclasses.dataclass
class _Stage:
    """One solved formulation: its data, solution, blocks (batch of one) and residuals."""

    z: np.ndarray  # (p,)
    xs: np.ndarray  # (S, n) segment start states
    data: Data
    parts: list[Data]  # per run
    state: LMState  # with a leading batch axis of 1
    converged: bool
    iterations: int
    segment: float  # s (the whole span for single shooting)
    r: np.ndarray  # (S, k) weighted residuals at the solution
    rms: dict[str, float]  # physical residual RMS per stream ("xy", "psi", "phi", "gyro", "acc")

    def firsts(self) -> np.ndarray:
        return np.cumsum([0] + [d.n_seg for d in self.parts])[:-1]


def _polish(batched, lm, z, xs, data: Data, parts, segment, max_iter, progress, label, method) -> _Stage:
    """Solve from (z, xs); re-weight each stream by its residual RMS (the noise level
    estimated from the data) and solve again; the second solve gives the covariance."""
    residuals = jax.jit(lm.residuals)
    meas, torques = measurement_tuple(data), jnp.asarray(data.torques)
    iterations = 0
    for n_pass in range(2):
        if method == "lm":
            state, it = _solve(batched, z[None], xs[None], data, max_iter, progress, label)
            z, xs, converged = state.z[0], state.xs[0], bool(state.done[0])
        else:
            z, xs, _, it, converged = _optax_solve(
                lm, z, xs, data, method, OPTAX_ITERATIONS[method], progress, f"{label.strip()} ({method})"
            )
            state = _solve(batched, z[None], xs[None], data, 0, False, "")[0]  # blocks for the covariance
        iterations += it
        r = np.asarray(residuals(z, xs, torques, meas, dict(data.sigma)))
        factors = stream_rms(r, data)
        # A stream whose residuals are correlated carries fewer independent errors than
        # samples: about (1 - r) / (1 + r) as many for a lag-1 autocorrelation r.  Its
        # weight is its effective noise level, RMS * sqrt((1 + r) / (1 - r)), so that a
        # stream the model cannot follow (model mismatch) does not pull the parameters in
        # proportion to its sample count.  White streams (r ~ 0) keep their RMS.
        lag1 = whiteness(r, data)
        level = {k: data.sigma[k] * v for k, v in factors.items()}
        inflation = {k: math.sqrt((1 + lag1[k]) / (1 - lag1[k])) for k in mismatched(lag1, level)}
        weights = {k: factors[k] * inflation.get(k, 1.0) for k in factors}
        if n_pass == 1 or all(abs(v - 1) < 0.05 for v in weights.values()):
            break  # keep the weights the last solve ran with
        # Floor: noise-free data would otherwise drive a weight to infinity.
        data = dataclasses.replace(
            data, sigma={**data.sigma, **{k: max(data.sigma[k] * weights[k], 1e-12) for k in weights}}
        )
        label = label.rstrip() + " (re-weighted)"
    rms = {k: data.sigma[k] * v for k, v in factors.items()}
    return _Stage(np.asarray(z), np.asarray(xs), data, parts, state, converged, iterations, segment, r, rms)


def _multiple_shooting(runs, batched, lm, Z0, segment, dt, delay_steps, imu, max_iter, progress, method, encoders=True):
    """Segments of ``segment`` seconds with free start states: the states first (each
    start's parameters held), then everything from every start; the best start is then
    re-weighted and solved again.  Returns ``(stage, start_costs)``."""
    parts = [prepare(run, dt=dt, segment=segment, delay_steps=delay_steps, imu=imu, encoders=encoders) for run in runs]
    data = stack_data(parts)
    xs0 = np.concatenate([_initial_states(run, d) for run, d in zip(runs, parts)])
    starts = len(Z0)
    _progress(
        progress,
        f"fit: {len(runs)} run(s), {data.n_seg} segments of {segment:g} s, "
        f"{len(Z0[0])} free parameters, {starts} start(s)",
    )
    state, _ = _solve(
        batched,
        Z0,
        np.broadcast_to(xs0, (starts,) + xs0.shape),
        data,
        STATE_ITERATIONS,
        progress,
        "segment states   ",
        states_only=True,
    )
    iterations = 0
    if method == "lm":
        state, iterations = _solve(batched, Z0, state.xs, data, max_iter, progress, "multiple shooting")
        start_costs = [float(c) for c in state.cost]
        best = int(np.nanargmin(np.where(np.isfinite(state.cost), state.cost, np.nan)))
        z, xs = state.z[best], state.xs[best]
    else:
        z, xs, cost_ms, iterations, _ = _optax_solve(
            lm, Z0[0], state.xs[0], data, method, OPTAX_ITERATIONS[method], progress, f"multiple shooting ({method})"
        )
        start_costs = [cost_ms]
    stage = _polish(
        batched,
        lm,
        np.asarray(z),
        np.asarray(xs),
        data,
        parts,
        segment,
        max_iter,
        progress,
        "multiple shooting",
        method,
    )
    stage.iterations += iterations
    return stage, start_costs


def _hold_bounds(transform: Transform, lm, batched, stage: _Stage, dt, max_iter, progress, method, mounting):
    """Hold the parameters that ran to a bound there and solve again: in log or logit
    coordinates they only creep towards it, and no later stage would converge.  Their
    one-sided intervals come from ``stage``'s information, before they are held.  Returns
    ``(transform, lm, batched, stage, bound_report)`` (all as given where none is at a bound)."""
    free = transform.free
    bounds = at_bound(
        free,
        transform.values(stage.z),
        {n: transform.scale(n) for n in free},
        float(transform.base.rho1 + transform.base.rho2),
    )
    if not bounds:
        return transform, lm, batched, stage, {}
    data = stage.data
    s2 = float(stage.state.cost[0]) / data.degrees_of_freedom(len(free))
    report = bound_intervals(free, transform.jacobian(stage.z), information(stage.state.blocks, 0), s2, bounds)
    at_solution = {k: float(v) for k, v in transform.params(jnp.asarray(stage.z)).to_dict().items()}
    held = tuple(n for n in free if n not in bounds)
    transform = Transform(mj.Params.from_dict({**at_solution, **bounds}), held)
    lm = SegmentLM.for_dynamics(transform, dt, mounting=mounting)
    batched = _batched(lm)
    label = "single shooting" if data.n_seg == len(stage.parts) else "multiple shooting"
    stage = _polish(
        batched,
        lm,
        np.zeros(len(held)),
        stage.xs,
        data,
        stage.parts,
        stage.segment,
        max_iter,
        progress,
        f"{label} ({', '.join(bounds)} held at bound)",
        method,
    )
    return transform, lm, batched, stage, report


def _prediction_curve(transform: Transform, stage: _Stage, runs, dt: float, mounting: mj.Mounting) -> dict:
    """Open-loop prediction error against horizon: the fitted model run from every
    segment's fitted start state over the next :data:`HORIZONS` seconds, against the
    measured pose (:func:`identification.diagnostics.prediction_errors`)."""
    span = min(d.n_seg * d.seg * dt for d in stage.parts)
    horizons = tuple(h for h in HORIZONS if h <= span + 1e-9) or (span,)
    W = int(round(horizons[-1] / dt))
    params = transform.params(jnp.asarray(stage.z))
    arm = mj.lever_arm(params, mounting, "pose")
    windows, x0, meas_t, meas_v = [], [], [], []
    for run, part, first in zip(runs, stage.parts, stage.firsts()):
        flat = part.torques.reshape(-1, 4)[: part.n_seg * part.seg]
        end = part.t0 + len(flat) * dt
        padded = np.concatenate([flat, np.zeros((W, 4))])
        for s in range(part.n_seg):
            k = s * part.seg
            windows.append(padded[k : k + W])
            x0.append(stage.xs[first + s, :STATE_SIZE])
            t_s = part.t0 + k * dt
            sel = (run.pose.t > t_s) & (run.pose.t <= min(t_s + W * dt, end))
            meas_t.append(run.pose.t[sel] - t_s)
            meas_v.append(run.pose.values[sel])

    @jax.jit
    def predict(x, tq):
        return jax.vmap(
            lambda xx, tt: mj.point_pose(mj.simulate(params, mj.State(xx[:3], xx[3:6], xx[6:10]), tt, dt).pose, arm)
        )(x, tq)

    poses = np.asarray(predict(jnp.asarray(np.stack(x0)), jnp.asarray(np.stack(windows))))
    return prediction_errors(dt * np.arange(W + 1), poses, meas_t, meas_v, horizons)


def _predicts_within_noise(curve: dict, noise: dict[str, float]) -> float:
    """The longest horizon up to which every bin of ``curve`` is within
    :data:`HORIZON_TOLERANCE` of the noise (0 if not even the first)."""
    good = 0.0
    for h, exy, epsi in zip(curve["horizon_s"], curve["pose_xy_m"], curve["pose_psi_rad"]):
        if exy is None:
            continue
        if exy > HORIZON_TOLERANCE * max(noise["xy"], NUMERICAL_FLOOR["xy"]) or epsi > HORIZON_TOLERANCE * max(
            noise["psi"], NUMERICAL_FLOOR["psi"]
        ):
            break
        good = h
    return good


def fit_runs(
    runs: Sequence[mj.RunLog],
    free=DEFAULT_FREE,
    base: mj.Params | None = None,
    start: dict[str, float] | None = None,
    dt: float = 1e-3,
    segment: float | None = None,
    shooting: str = "auto",
    starts: int = 1,
    seed: int = 0,
    max_iter: int = 40,
    progress: bool = False,
    delay: float = 0.0,
    estimate_delay: bool = False,
    max_delay: float = 0.1,
    method: str = "lm",
    imu: Sequence[str] = IMU_CHANNELS,
    mounting: mj.Mounting | None = None,
) -> FitResult:
    """Fit the free parameters of ``base`` to one or more recorded runs (shared physical
    parameters, one initial state per run).

    How the answer is decided (``shooting="auto"``):

    1. Multiple shooting: the run cut into segments of ``segment`` seconds (default
       :data:`DEFAULT_SEGMENT`), each with its own free start state, solved from every
       start; each stream is then re-weighted by its residual RMS (the noise level the
       segments leave) and solved again.
    2. The open-loop prediction error against horizon (:func:`_prediction_curve`) says
       how long the fitted model predicts within the noise.  Where it does for the longest
       horizon, a single-shooting polish over each whole run is tried, and it is the answer
       only if every stream's residual RMS stays within :data:`SINGLE_SHOOTING_TOLERANCE`
       of the segments'.  Otherwise the segments are the answer, refitted at the longest
       of :data:`SEGMENT_CHOICES` the model predicts over (when ``segment`` is not given).
    3. Intervals: from the information where the residuals are white; from the
       delete-one-segment jackknife (:mod:`identification.uncertainty`) where a stream's
       residuals are correlated (model mismatch), with a warning naming the stream.
       Parameters at a bound and unidentifiable directions are reported as such.

    Args:
        base: known constants (default: the first run's vehicle metadata over the NEXUS
            values); ``start`` overrides the starting values of free parameters.
        segment: multiple-shooting segment length [s] (default: chosen, starting at
            :data:`DEFAULT_SEGMENT`).
        shooting: "auto" (above), "multiple" (the segments are the answer), or "single"
            (single shooting over each whole run from the start, no segments).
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
        mounting: where the pose point and the IMU sit (:class:`mecanum_jax.Mounting`;
            default: the runs' own, :func:`run_mounting`).
    """
    t_begin = time.perf_counter()
    runs = list(runs)
    if not runs:
        raise ValueError("no runs to fit")
    if shooting not in ("auto", "multiple", "single"):
        raise ValueError(f"shooting must be 'auto', 'multiple' or 'single', got {shooting!r}")
    if starts < 1:
        raise ValueError(f"starts must be at least 1, got {starts}")
    if segment is not None and segment <= 0:
        raise ValueError(f"segment must be positive, got {segment}")
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    if delay < 0 or not max_delay > 0:
        raise ValueError(f"delay must be non-negative and max_delay positive, got {delay} and {max_delay}")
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
    if mounting is None:
        mounting = runs_mounting(runs)
    transform = Transform(base, free)
    lm = SegmentLM.for_dynamics(transform, dt, mounting=mounting)
    batched = _batched(lm)
    seg0 = DEFAULT_SEGMENT if segment is None else float(segment)
    delay_steps = int(round(delay / dt))
    delay_report = None
    if estimate_delay:
        delay_steps, delay_report = profile_delay(
            runs, lm, start_points(transform, 1), dt, seg0, max_delay, max_iter, progress, imu
        )
    Z0 = start_points(transform, starts, seed)
    start_costs: list[float] = []
    curve = None
    decision = []
    bound_report: dict[str, dict] = {}
    encoder_note = ""
    if shooting == "single":
        singles = [prepare_single(run, dt=dt, segment=seg0, delay_steps=delay_steps, imu=imu) for run in runs]
        data1 = stack_data(singles)
        x1 = np.concatenate([_initial_states(run, d) for run, d in zip(runs, singles)])
        iterations = 0
        if starts > 1:
            state, iterations = _solve(
                batched,
                Z0,
                np.broadcast_to(x1, (starts,) + x1.shape),
                data1,
                max_iter,
                progress,
                "single shooting (starts)",
            )
            start_costs = [float(c) for c in state.cost]
            best = int(np.nanargmin(np.where(np.isfinite(state.cost), state.cost, np.nan)))
            z, x1 = state.z[best], state.xs[best]
        else:
            z = Z0[0]
        final = _polish(
            batched,
            lm,
            np.asarray(z),
            np.asarray(x1),
            data1,
            singles,
            data1.seg * dt,
            max_iter,
            progress,
            "single shooting  ",
            method,
        )
        iterations += final.iterations
        unheld = final
        transform, lm, batched, final, bound_report = _hold_bounds(
            transform, lm, batched, final, dt, max_iter, progress, method, mounting
        )
        final.iterations = iterations + (final.iterations if final is not unheld else 0)
        decision.append("single shooting over each whole run, as asked (shooting='single')")
    else:
        ms, start_costs = _multiple_shooting(
            runs, batched, lm, Z0, seg0, dt, delay_steps, imu, max_iter, progress, method
        )
        iterations = ms.iterations
        unheld = ms
        transform, lm, batched, ms, bound_report = _hold_bounds(
            transform, lm, batched, ms, dt, max_iter, progress, method, mounting
        )
        if ms is not unheld:
            iterations += ms.iterations
        encoders = True
        lag1 = whiteness(ms.r, ms.data)
        if "phi" in mismatched(lag1, ms.rms):
            # The encoders see the motion only through the constraints (2.13)-(2.16); where
            # they disagree with the pose (discrete rollers, slip, a radius that is off),
            # they pull the parameters by that kinematic error.  Left out if the pose then
            # follows the model better.
            parts = [dataclasses.replace(d, enc_w=np.zeros_like(d.enc_w)) for d in ms.parts]
            data = dataclasses.replace(ms.data, enc_w=np.zeros_like(ms.data.enc_w))
            trial = _polish(
                batched,
                lm,
                ms.z,
                ms.xs,
                data,
                parts,
                ms.segment,
                max_iter,
                progress,
                "multiple shooting (encoders left out)",
                method,
            )
            iterations += trial.iterations
            pose_before = max(lag1.get("xy", 0.0), lag1.get("psi", 0.0))
            after = whiteness(trial.r, trial.data)
            if max(after.get("xy", 0.0), after.get("psi", 0.0)) < pose_before:
                encoders = False
                decision.append(
                    f"the wheel encoders disagree with the pose through the constraints (residual RMS "
                    f"{ms.rms['phi'] * 1e3:.3g} mrad, lag-1 autocorrelation {lag1['phi']:.2f}) and the pose follows "
                    f"the model better without them (pose lag-1 {pose_before:.2f} -> "
                    f"{max(after.get('xy', 0.0), after.get('psi', 0.0)):.2f}): they are left out of the dynamics "
                    f"fit (check R and the lever arms with mecanum-jax calibrate);"
                )
                encoder_note = (
                    f"The wheel encoders were left out of the fit: through the constraints they "
                    f"disagree with the pose (residual RMS {ms.rms['phi'] * 1e3:.3g} mrad, lag-1 "
                    f"autocorrelation {lag1['phi']:.2f}). Usual causes: discrete rollers or tyre "
                    f"compliance, wheel slip, a wheel radius or lever arm that is off (run "
                    f"mecanum-jax calibrate)."
                )
                ms = trial
        curve = _prediction_curve(transform, ms, runs, dt, mounting)
        good = _predicts_within_noise(curve, ms.rms)
        _progress(
            progress,
            "  prediction error: "
            + ", ".join(
                f"{h:g} s {e * 1e3:.2f} mm" for h, e in zip(curve["horizon_s"], curve["pose_xy_m"]) if e is not None
            )
            + f" (noise {ms.rms['xy'] * 1e3:.2f} mm)",
        )
        final = ms
        if shooting == "auto" and good >= curve["horizon_s"][-1]:
            singles = [
                prepare_single(run, dt=dt, segment=seg0, delay_steps=delay_steps, imu=imu, encoders=encoders)
                for run in runs
            ]
            data1 = stack_data(singles)
            data1 = dataclasses.replace(data1, sigma=dict(ms.data.sigma))
            x1 = ms.xs[ms.firsts()]
            ss = _polish(
                batched, lm, ms.z, x1, data1, singles, data1.seg * dt, max_iter, progress, "single shooting  ", method
            )
            iterations += ss.iterations
            worse = {k: ss.rms[k] / max(ms.rms[k], NUMERICAL_FLOOR[k]) for k in ms.rms if k in ss.rms}
            if ss.converged and all(v <= SINGLE_SHOOTING_TOLERANCE for v in worse.values()):
                final = ss
                decision.append(
                    f"the model predicts within the noise over {good:g} s, and single shooting over "
                    f"each whole run fits every stream as well as the {seg0:g} s segments "
                    f"(RMS ratios {', '.join(f'{k} {v:.3f}' for k, v in worse.items())})"
                )
            else:
                bad = ", ".join(
                    f"{STREAM_LABELS[k]} {v:.2f}x" for k, v in worse.items() if v > SINGLE_SHOOTING_TOLERANCE
                )
                decision.append(
                    "single shooting over the whole run was tried and rejected: "
                    + (f"its residuals exceed the segments' ({bad})" if bad else "it did not converge")
                    + f"; the {seg0:g} s segments are the answer"
                )
        else:
            choice = max([c for c in SEGMENT_CHOICES if c <= max(good, SEGMENT_CHOICES[0])])
            reason = (
                f"the fitted model predicts within the noise for {good:g} s only"
                if good < curve["horizon_s"][-1]
                else "multiple shooting asked (shooting='multiple')"
            )
            if segment is None and abs(choice - seg0) > 1e-9:
                final = _multiple_shooting(
                    runs,
                    batched,
                    lm,
                    final.z[None],
                    choice,
                    dt,
                    delay_steps,
                    imu,
                    max_iter,
                    progress,
                    method,
                    encoders=encoders,
                )[0]
                iterations += final.iterations
            decision.append(f"{reason}: segments of {final.segment:g} s with free start states are the answer")
        final.iterations = iterations
    result = _result(
        transform,
        final,
        free,
        bound_report,
        start_costs,
        curve,
        decision,
        t_begin,
        delay_report
        if estimate_delay
        else ({"value": delay_steps * dt, "std": None, "ci95": None, "steps": delay_steps} if delay_steps else None),
    )
    if encoder_note:
        result.warnings.insert(0, encoder_note)
    result.mounting = mounting
    return result


def _result(transform, final: _Stage, free, bound_report, start_costs, curve, decision, t_begin, delay_report):
    """The :class:`FitResult` of the final stage (whose ``transform`` frees ``free`` less
    the parameters held at a bound, ``bound_report``): residual levels, whiteness, the
    covariance (robust where a stream shows model mismatch), bounds."""
    data, z, state = final.data, final.z, final.state
    fitted_free = transform.free
    p = len(fitted_free)
    residual_rms = {
        name: final.rms[k]
        for k, name in (
            ("xy", "pose_xy_m"),
            ("psi", "pose_psi_rad"),
            ("phi", "wheel_angles_rad"),
            ("gyro", "imu_gyro_rad_s"),
            ("acc", "imu_accel_m_s2"),
        )
        if k in final.rms
    }
    lag1 = whiteness(final.r, data)
    cost = float(state.cost[0])
    dof = data.degrees_of_freedom(p)
    values = transform.values(z)
    mismatch = mismatched(lag1, final.rms)
    segments = None
    if mismatch and data.n_seg > 1:
        segments = segment_contributions(state.blocks, 0)
        how = f"The intervals are the robust ones (jackknife over the {data.n_seg} segments of {final.segment:g} s)."
    elif mismatch:
        how = (
            "Single shooting has one segment per run, so no robust interval can be formed: "
            "refit with shooting='multiple' for one."
        )
    else:
        how = ""
    unc = uncertainty(
        fitted_free, values, transform.jacobian(z), information(state.blocks, 0), cost / dof, segments=segments
    )
    warnings_ = mismatch_warnings(lag1, how, mismatch)
    # Back to the parameters asked for: those held at a bound get the bound and a one-sided interval.
    order = {n: i for i, n in enumerate(fitted_free)}
    correlation = np.full((len(free), len(free)), np.nan)
    for a in free:
        for b_ in free:
            if a in order and b_ in order:
                correlation[free.index(a), free.index(b_)] = unc["correlation"][order[a], order[b_]]
    unc["correlation"] = correlation
    for name, rep in bound_report.items():
        unc["estimates"][name] = rep["bound"]
        unc["std"][name] = None
        unc["ci95"][name] = tuple(rep["ci95"])
        edge = rep["ci95"][1] if rep["bound"] == 0 else rep["ci95"][0]
        warnings_.append(
            f"{name} ran to its bound ({rep['bound']:g}): reported at the bound with a one-sided "
            f"95% interval to {edge:.3g}; the other parameters' intervals hold it there"
        )
    unc["at_bound"] = bound_report
    unc["estimates"] = {n: unc["estimates"][n] for n in free}
    unc["std"] = {n: unc["std"][n] for n in free}
    unc["ci95"] = {n: unc["ci95"][n] for n in free}
    warnings_ += list(unc["unidentifiable"])
    imu_bias = None
    firsts = final.firsts()
    if data.uses_imu:
        state_std = _state_std(state.blocks, cost / dof)
        used = [i for i in range(3) if data.imu_w[..., i].any()]  # a channel left out has only its prior
        imu_bias = [
            {
                IMU_BIAS_NAMES[i]: {
                    "value": float(final.xs[f, STATE_SIZE + i]),
                    "std": float(state_std[f, STATE_SIZE + i]),
                }
                for i in used
            }
            for f in firsts
        ]
    fitted = transform.params(jnp.asarray(z))
    fixed = {n: float(getattr(fitted, n)) for n in mj.PARAM_NAMES if n not in free}
    lasts = list(firsts[1:]) + [data.n_seg]
    return FitResult(
        free=free,
        fixed=fixed,
        residual_rms=residual_rms,
        sigma=dict(data.sigma),
        converged=final.converged,
        iterations=final.iterations,
        wall_time_s=time.perf_counter() - t_begin,
        cost=cost,
        initial_states=[np.asarray(final.xs[f]) for f in firsts],
        start_costs=start_costs,
        delay=delay_report,
        imu_bias=imu_bias,
        shooting="single" if all(d.n_seg == 1 for d in final.parts) else "multiple",
        segment_s=float(final.segment),
        whiteness=lag1,
        prediction=curve,
        warnings=warnings_,
        decision=" ".join(decision),
        segment_states=[np.asarray(final.xs[a:b]) for a, b in zip(firsts, lasts)],
        segment_t0=[float(d.t0) for d in final.parts],
        **unc,
    )


def _state_std(blocks, s2: float) -> np.ndarray:
    """Standard errors of every segment's start state (S, n), parameters marginalised:
    the state blocks of the inverse of the whole Gauss-Newton matrix (small here: one
    segment per run)."""
    A, B, C = (np.asarray(a[0]) for a in blocks[:3])
    A = A.sum(axis=0)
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
