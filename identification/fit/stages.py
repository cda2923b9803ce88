"""The stages of a fit, each one solve of a formulation of the identification problem.

:func:`identification.fit.run.fit_runs` decides which stages run and in what order (its
docstring says how); the stages themselves are here, for it and for the studies that
repeat parts of it (:mod:`identification.studies.coverage` re-weights and takes standard errors as
the fit does):

- :class:`~identification.fit.setup.FitOptions` (how to fit) and
  :class:`~identification.fit.setup.FitSetup` (what is fitted: runs, transform, mounting,
  delay), both frozen, in :mod:`identification.fit.setup` (re-exported here);
- :func:`solve` (batched LM from several starts) and :func:`optax_solve` (the
  gradient-based alternatives);
- :func:`polish`: solve, re-weight each stream by the noise level its residuals show
  (:func:`stream_weights`, :func:`reweighted_sigma`), solve again;
- :func:`segment_states` (the segments' start states fitted alone, parameters held),
  :func:`multiple_shooting` (segments with free start states, those first) and
  :func:`single_shooting` (one segment per run);
- :func:`hold_bounds` (parameters that ran to a bound held there);
- :func:`prediction_curve` (open-loop prediction error against horizon);
- :func:`standard_errors` and :func:`state_std` (the covariance at a stage's solution);
- :func:`profile_delay` (the torque delay by profiling).

Every stage returns a :class:`~identification.fit.setup.Stage`; none changes its inputs.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import sys
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .diagnostics import mismatched, prediction_errors, whiteness
from .problem import (
    Data,
    Transform,
    bucket,
    host_lever_arm,
    stream_rms,
    stream_spans,
)
from .setup import MAX_ITERATIONS, ROLLER_LOSS, FitOptions, FitSetup, Stage
from .solver import Blocks, LMState, driver, information
from .solver import solve as solver_solve
from .types import SegmentState
from .uncertainty import at_bound, bound_intervals, uncertainty

__all__ = [
    "FitOptions",
    "FitSetup",
    "Stage",
    "log_progress",
    "padded",
    "solve",
    "optax_solve",
    "stream_weights",
    "residual_variance",
    "reweighted_sigma",
    "polish",
    "segment_states",
    "multiple_shooting",
    "single_shooting",
    "hold_bounds",
    "prediction_curve",
    "standard_errors",
    "state_std",
    "profile_delay",
    "STATE_ITERATIONS",
    "HORIZONS",
    "MAX_ITERATIONS",
    "ROLLER_LOSS",
]

#: LM iterations that fit the segment start states alone before the parameters move.
STATE_ITERATIONS = 10
#: Bin edges of the open-loop prediction-error curve [s].
HORIZONS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: Re-weighting stops where every stream's noise level is within this fraction of the
#: level its residuals show.
REWEIGHT_TOLERANCE = 0.05
#: Smallest noise level a re-weighting sets: noise-free data would otherwise drive a weight
#: to infinity.
SIGMA_FLOOR = 1e-12


#: Where the progress lines go when a function was not asked to print them: the standard
#: library's logging, at INFO (``logging.basicConfig(level=logging.INFO)`` shows them).
logger = logging.getLogger("identification")


def log_progress(enabled: bool, text: str) -> None:
    """One progress line of a long step: on stderr where ``enabled`` (the command line,
    or ``progress=True`` from Python), else to the ``identification`` logger at INFO."""
    if enabled:
        print(text, file=sys.stderr, flush=True)
    else:
        logger.info(text)


def padded(data: Data, xs, torques=None):
    """What the compiled programs are given: ``(torques, meas, xs)`` of ``data`` with the
    segment count S padded up to a :func:`~identification.fit.problem.bucket` size, and, for
    whole-run segments (:attr:`Data.whole_runs`, single shooting), the steps N as well;
    the samples per segment are bucketed where the data are laid out.  So recordings of
    other lengths reuse the programs a first fit compiled.

    A padded segment has zero torques, zero-weight measurements and a zero start state
    (``xs`` (..., S, n) is padded with zeros): its residuals are zero and stay zero, and
    its Jacobian is zero, so the LM step leaves it at zero (its state block is damped to
    a zero step) and it adds exact zeros to every sum.  Padded steps come after every
    sample of their segment and change only the end state, which no residual reads.
    :func:`unpadded` cuts a solver state back to the real segments, so nothing after the
    solve (degrees of freedom, jackknife, whiteness, residual levels) sees the padding.
    ``torques`` overrides ``data.torques`` (with leading batch axes: delay candidates)."""
    torques = np.asarray(data.torques if torques is None else torques)
    S, N = data.n_seg, torques.shape[-2]
    extra_s = bucket(S) - S
    extra_n = bucket(N) - N if data.whole_runs else 0
    torques = np.pad(torques, [(0, 0)] * (torques.ndim - 3) + [(0, extra_s), (0, extra_n), (0, 0)])
    meas = jax.tree_util.tree_map(lambda a: np.pad(a, [(0, extra_s)] + [(0, 0)] * (np.ndim(a) - 1)), data.meas)
    xs = np.asarray(xs)
    xs = np.pad(xs, [(0, 0)] * (xs.ndim - 2) + [(0, extra_s), (0, 0)])
    # device_put, not jnp.asarray: the latter dispatches a small program per shape.
    return jax.device_put(torques), jax.device_put(meas), np.asarray(xs)


def unpadded(state: LMState, n_seg: int) -> LMState:
    """A batched solver state (:func:`solve`'s) cut back to its first ``n_seg`` segments:
    the start states and the per-segment blocks of the padded ones (zeros) dropped."""
    return state._replace(xs=state.xs[:, :n_seg], blocks=Blocks(*(b[:, :n_seg] for b in state.blocks)))


def solve(
    setup: FitSetup,
    Z,
    XS,
    data: Data,
    max_iter: int,
    progress: bool,
    label: str,
    states_only: bool = False,
    warmup: int = 0,
) -> tuple[LMState, int, np.ndarray]:
    """Run LM from every row of (Z, XS) at once until all are done or ``max_iter`` steps
    (:func:`identification.fit.solver.solve`: one compiled program per layout), after a
    warm-up of ``warmup`` steps that fits the start states alone (``states_only``: only
    that).  One row runs unbatched, where the loop skips what it does not need (the
    Jacobian after a rejected step, geodesic acceleration until LM crawls).

    Returns ``(state, steps, r)``: the :class:`~identification.fit.solver.LMState` with a
    leading batch axis, cut back to the real segments (:func:`unpadded`), the steps after
    the warm-up, and the weighted residuals (B, S, k) at each row's point."""
    if states_only:
        warmup, max_iter = max_iter, 0
    t_start = time.perf_counter()
    torques, meas, XS = padded(data, XS)
    sigma = setup.shared(data.sigma)
    p = len(setup.transform.free)
    Z = setup.to_slots(Z)
    single = len(Z) == 1
    said_switch: list[bool] = []

    def report(carry):
        c = jax.tree_util.tree_map(lambda a: np.asarray(a)[None] if single else np.asarray(a), carry)
        st = c.lm
        cost = st.cost
        best = int(np.argmin(np.where(np.isfinite(cost), cost, np.inf)))  # 0 where none is finite
        if c.in_warmup[best] or (c.warmup[best] > 0 and c.iterations[best] == c.warmup[best]):
            stage, it = "segment states   ", int(c.warmup[best])
        else:
            stage, it = label, int(c.steps[best])
        switched = c.switched_at[c.switched_at >= 0]
        if len(switched) and not said_switch:
            said_switch.append(True)
            log_progress(
                progress,
                f"  {label}  iter {int(switched.min()):3d}  LM alternates accepted and rejected steps: geodesic "
                "acceleration from here",
            )
        log_progress(
            progress,
            f"  {stage}  iter {it:3d}  best cost {float(cost[best]):.6e}  "
            f"distance to its minimum {float(st.edm[best]):.1e}  "
            f"(parameters {float(st.edm_params[best]):.1e})  "
            f"done {int(st.done.sum())}/{st.done.size}  {time.perf_counter() - t_start:6.1f} s",
        )

    carry = solver_solve(
        setup.lm,
        Z[0] if single else Z,
        np.asarray(XS[0] if single else XS),
        torques,
        meas,
        sigma,
        max_steps=max_iter,
        warmup=warmup,
        batched=None if single else (False, False, False),  # starting points share the data
        on_chunk=report,
    )
    carry = jax.tree_util.tree_map(lambda a: np.asarray(a)[None] if single else np.asarray(a), carry)
    steps = int(np.max(carry.steps))
    return unpadded(from_slots(carry.lm, p), data.n_seg), steps, carry.r[:, : data.n_seg]


def from_slots(state: LMState, p: int) -> LMState:
    """A batched solver state with only its first ``p`` slots of z (the free parameters)."""
    A, B, C, gz, gx = state.blocks
    return state._replace(z=state.z[..., :p], blocks=Blocks(A[..., :p, :p], B[..., :p, :], C, gz[..., :p], gx))


@functools.cache
def _optimizer(method: str):
    import optax

    return optax.lbfgs() if method == "lbfgs" else optax.adam(1e-3)


def _optax_loss(v, lm, scale, torques, meas, sigma, n_res, p, shape):
    """The cost per residual at the preconditioned unknowns ``v`` (see :func:`optax_solve`)."""
    u = v / scale
    return lm.cost(u[:p], u[p:].reshape(shape), torques, meas, sigma) / n_res


@functools.partial(jax.jit, static_argnames=("lm", "method", "p", "shape"))
def _optax_step(u, opt_state, lm, scale, torques, meas, sigma, n_res, method, p, shape):
    """One optax step of :func:`optax_solve`: ``(u, opt_state, cost, |grad|)``."""
    import optax

    opt = _optimizer(method)
    loss = functools.partial(
        _optax_loss, lm=lm, scale=scale, torques=torques, meas=meas, sigma=sigma, n_res=n_res, p=p, shape=shape
    )
    if method == "lbfgs":
        value, grad = optax.value_and_grad_from_state(loss)(u, state=opt_state)
        updates, opt_state = opt.update(grad, opt_state, u, value=value, grad=grad, value_fn=loss)
    else:
        value, grad = jax.value_and_grad(loss)(u)
        updates, opt_state = opt.update(grad, opt_state, u)
    return optax.apply_updates(u, updates), opt_state, value, jnp.linalg.norm(grad)


def optax_solve(setup: FitSetup, z0, xs0, data: Data, method: str, max_iter: int, progress: bool, label: str):
    """Minimise the same cost with optax (L-BFGS with its zoom line search, or Adam) over
    (z, start states) flattened and preconditioned, gradients by reverse mode through the
    rollouts.  Returns
    ``(z, xs, cost, iterations, converged)``; converged means the gradient norm fell below
    1e-8 of its start or the cost stopped changing (relative 1e-12 over 20 iterations)."""
    lm = setup.lm
    torques, meas, xs0 = padded(data, xs0)
    sigma = setup.shared(data.sigma)
    p_free = len(z0)
    z0 = setup.to_slots(z0)
    p, shape = len(z0), tuple(np.shape(xs0))
    n_res = float(data.n_residuals)
    drv = driver(lm)

    # Jacobi preconditioning: optimise v = u * sqrt(diag H), H the Gauss-Newton matrix at
    # the start, so that every unknown has unit curvature (parameters and states differ
    # by many orders of magnitude in scale).
    blocks = drv.linearize(jnp.asarray(z0), jnp.asarray(xs0), torques, meas, sigma)
    diag = np.concatenate(
        [np.diag(np.asarray(blocks.A).sum(axis=0)), np.diagonal(np.asarray(blocks.C), axis1=1, axis2=2).ravel()]
    )
    scale = jnp.asarray(np.sqrt(np.maximum(diag, 1e-12 * diag.max())))

    u = jnp.concatenate([jnp.asarray(z0, float), jnp.asarray(xs0, float).ravel()]) * scale
    state = _optimizer(method).init(u)
    history, g0, converged, it = [], None, False, 0
    t_start = time.perf_counter()
    for it in range(1, max_iter + 1):
        u, state, value, gnorm = _optax_step(u, state, lm, scale, torques, meas, sigma, n_res, method, p, shape)
        value, gnorm = float(value), float(gnorm)
        g0 = gnorm if g0 is None else g0
        history.append(value)
        if it % 20 == 0:
            log_progress(
                progress,
                f"  {label}  iter {it:4d}  cost {value * n_res:.6e}  |grad| {gnorm:.2e}"
                f"  {time.perf_counter() - t_start:6.1f} s",
            )
        if gnorm < 1e-8 * g0 or (len(history) > 20 and abs(history[-21] - value) <= 1e-12 * abs(value)):
            converged = True
            break
    solution = np.asarray(u / scale)
    z, xs = solution[:p], solution[p:].reshape(shape)
    cost = float(drv.cost(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
    return z[:p_free], xs[: data.n_seg], cost, it, converged


def stream_weights(r: np.ndarray, data: Data, whiten: bool = True) -> tuple[dict[str, float], dict[str, float]]:
    """The factor each stream's noise level is off by, from weighted residuals ``r`` (S, k):
    ``(rms, weights)``, ``rms`` the RMS per stream (:func:`identification.fit.problem.stream_rms`)
    and ``weights`` the factor to re-weight by.

    With ``whiten``, a stream whose residuals are correlated (model mismatch,
    :func:`identification.fit.diagnostics.mismatched`) carries fewer independent errors than
    samples: about (1 - r) / (1 + r) as many for a lag-1 autocorrelation r.  Its weight is
    its effective noise level, RMS * sqrt((1 + r) / (1 - r)), so that a stream the model
    cannot follow does not pull the parameters in proportion to its sample count.  White
    streams (r ~ 0), and every stream without ``whiten``, keep their RMS."""
    factors = stream_rms(r, data)
    if not whiten:
        return factors, dict(factors)
    lag1 = whiteness(r, data)
    level = {k: data.sigma[k] * v for k, v in factors.items()}
    inflation = {k: math.sqrt((1 + lag1[k]) / (1 - lag1[k])) for k in mismatched(lag1, level)}
    return factors, {k: factors[k] * inflation.get(k, 1.0) for k in factors}


def residual_variance(r: np.ndarray, data: Data, cost: float, p: int) -> float:
    """The residual variance the information's covariance is scaled by: ``cost`` (of the
    weighted residuals ``r`` (S, k)) per degree of freedom, with each stream that
    :func:`stream_weights` gives an effective level (a correlated one) counted at the RMS
    of its samples instead.  Such a stream's weighted residuals have an RMS of 1/f by
    design (its level is its RMS times f = sqrt((1 + r) / (1 - r))), and counted as they
    are they would cancel the f that the level puts on the intervals.  Without such a
    stream this is ``cost / dof`` exactly."""
    factors, weights = stream_weights(r, data)
    spans = stream_spans(data)
    extra = sum(spans[k][2] * (weights[k] ** 2 - factors[k] ** 2) for k in factors)
    return (cost + extra) / data.degrees_of_freedom(p)


def reweighted_sigma(sigma: dict, weights: dict[str, float]) -> dict:
    """Noise levels ``sigma`` times ``weights`` (:func:`stream_weights`), at least
    :data:`SIGMA_FLOOR`; streams without a weight keep theirs."""
    return {**sigma, **{k: max(sigma[k] * w, SIGMA_FLOOR) for k, w in weights.items()}}


def polish(setup: FitSetup, z, xs, data: Data, parts, segment: float, label: str, solved=None) -> Stage:
    """Solve from (z, xs); re-weight each stream by its residual RMS (the noise level
    estimated from the data, :func:`stream_weights`) and solve again; the second solve
    gives the covariance.  The weights of the last solve are kept, and where it ends at
    the iteration budget not converged, it gets one more round.  ``solved``: the
    ``(state, steps, r)`` of :func:`solve` of this very problem from one start, where it
    converged: the first solve is then that one."""
    o = setup.options
    iterations = 0
    for n_pass in range(2):
        if n_pass == 0 and solved is not None:
            state, it, r = solved
            z, xs, converged = state.z[0], state.xs[0], bool(state.done[0])
        elif o.method == "lm":
            state, it, r = solve(setup, z[None], xs[None], data, o.max_iter, o.progress, label)
            z, xs, converged = state.z[0], state.xs[0], bool(state.done[0])
        else:
            z, xs, _, it, converged = optax_solve(
                setup, z, xs, data, o.method, setup.optax_iterations, o.progress, f"{label.strip()} ({o.method})"
            )
            state, _, r = solve(setup, z[None], xs[None], data, 0, False, "")  # blocks for the covariance
        iterations += it
        r = r[0]
        factors, weights = stream_weights(r, data)
        if n_pass == 1 or all(abs(v - 1) < REWEIGHT_TOLERANCE for v in weights.values()):
            break
        data = data.with_sigma(reweighted_sigma(data.sigma, weights))
        label = label.rstrip()
        label = label[:-1] + ", re-weighted)" if label.endswith(")") else label + " (re-weighted)"
    if not converged and o.method == "lm":
        # A shallow valley (a freed term against m0, J1 and b; a stream left out) that LM
        # may still be descending at the budget (1 of 16 MuJoCo recordings with the rollers'
        # kinematic factors free): one more round from where it got to, the same weights.
        label = label.rstrip()
        label = label[:-1] + ", continued)" if label.endswith(")") else label + " (continued)"
        state, it, r = solve(setup, z[None], xs[None], data, o.max_iter, o.progress, label)
        z, xs, converged = state.z[0], state.xs[0], bool(state.done[0])
        iterations += it
        r = r[0]
        factors = stream_rms(r, data)
    rms = {k: data.sigma[k] * v for k, v in factors.items()}
    return Stage(np.asarray(z), np.asarray(xs), data, parts, state, converged, iterations, segment, r, rms)


def segment_states(setup: FitSetup, Z0, data: Data, parts: Sequence[Data]) -> np.ndarray:
    """The segment start states (len(Z0), S, n) fitted alone from their guesses, each
    row of ``Z0``'s parameters held (:data:`STATE_ITERATIONS` LM steps): fitting the
    states to the start's parameters first keeps a poor guess of one segment's state from
    pulling the parameters into a wrong minimum."""
    xs0 = setup.guess(parts)
    state, _, _ = solve(
        setup,
        Z0,
        np.broadcast_to(xs0, (len(Z0),) + xs0.shape),
        data,
        STATE_ITERATIONS,
        setup.options.progress,
        "segment states   ",
        states_only=True,
    )
    return state.xs


def _best(state):
    """(z, xs) of the start with the lowest finite cost in a batched LM state."""
    best = int(np.nanargmin(np.where(np.isfinite(state.cost), state.cost, np.nan)))
    return state.z[best], state.xs[best]


def multiple_shooting(setup: FitSetup, Z0, segment: float, left_out: Sequence[str] = ()) -> tuple[Stage, list[float]]:
    """Segments of ``segment`` seconds with free start states, from every row of ``Z0``:
    the segment states first (each start's parameters held, :data:`STATE_ITERATIONS`),
    then everything from every start; the best start is then polished (:func:`polish`).
    The streams ``left_out`` are not fitted.  Returns ``(stage, start_costs)``."""
    o = setup.options
    data, parts = setup.layout(segment, left_out)
    log_progress(
        o.progress,
        f"fit: {len(setup.runs)} run(s), {data.n_seg} segments of {segment:g} s, "
        f"{len(Z0[0])} free parameters, {len(Z0)} start(s)",
    )
    iterations = 0
    if o.method == "lm":
        # The segment states first, each start's parameters held (STATE_ITERATIONS steps),
        # then everything: one solve.
        xs0 = setup.guess(parts)
        XS = np.broadcast_to(xs0, (len(Z0),) + xs0.shape)
        state, iterations, r = solve(
            setup, Z0, XS, data, o.max_iter, o.progress, "multiple shooting", warmup=STATE_ITERATIONS
        )
        start_costs = [float(c) for c in state.cost]
        z, xs = _best(state)
        if len(Z0) == 1 and bool(state.done[0]):
            # One start that converged: its solve is the polish's first (a second solve
            # from the same point would take one step that moves nothing measurable).
            stage = polish(setup, z, xs, data, parts, segment, "multiple shooting", solved=(state, 0, r))
            return dataclasses.replace(stage, iterations=stage.iterations + iterations), start_costs
    else:
        XS = segment_states(setup, Z0, data, parts)
        z, xs, cost_ms, iterations, _ = optax_solve(
            setup, Z0[0], XS[0], data, o.method, setup.optax_iterations, o.progress, f"multiple shooting ({o.method})"
        )
        start_costs = [cost_ms]
    # The best start alone again (a batch of one: its own state and blocks for the covariance), then re-weighted.
    stage = polish(setup, np.asarray(z), np.asarray(xs), data, parts, segment, "multiple shooting (best start)")
    return dataclasses.replace(stage, iterations=stage.iterations + iterations), start_costs


def single_shooting(
    setup: FitSetup, Z0, segment: float, x1=None, left_out: Sequence[str] = (), sigma: dict | None = None
) -> tuple[Stage, list[float]]:
    """Each whole run as one segment (the span ``segment``-long segments cover), from
    start states ``x1`` (default: guessed from the measurements) and noise levels
    ``sigma`` (default: the starting ones); several rows of ``Z0`` are solved at once and
    the best polished.  Returns ``(stage, start_costs)`` (no costs from one start)."""
    o = setup.options
    data1, parts = setup.layout_single(segment, left_out)
    if sigma is not None:
        data1 = data1.with_sigma(sigma)
    x1 = setup.guess(parts) if x1 is None else x1
    z, iterations, start_costs = Z0[0], 0, []
    if len(Z0) > 1:
        state, iterations, _ = solve(
            setup,
            Z0,
            np.broadcast_to(x1, (len(Z0),) + x1.shape),
            data1,
            o.max_iter,
            o.progress,
            "single shooting (starts)",
        )
        start_costs = [float(c) for c in state.cost]
        z, x1 = _best(state)
    stage = polish(setup, np.asarray(z), np.asarray(x1), data1, parts, data1.seg * o.dt, "single shooting  ")
    return dataclasses.replace(stage, iterations=stage.iterations + iterations), start_costs


def hold_bounds(setup: FitSetup, stage: Stage) -> tuple[FitSetup, Stage, dict]:
    """Hold the parameters that ran to a bound there and solve again: in log or logit
    coordinates they only creep towards it, and no later stage would converge.  Their
    one-sided intervals come from ``stage``'s information, before they are held.  Returns
    ``(setup, stage, bound_report)``: all as given where none is at a bound, else the
    setup that frees the others and the stage solved with it (its own iterations).

    A mass or inertia running to zero is no bound a vehicle can sit at: the fit has gone
    astray (a bad start, wrong units, data the model cannot follow).  It is not held; its
    report entry has no interval (``ci95`` None, ``astray`` True) and the stage is marked
    not converged, so that no interval is printed as if the fit had succeeded."""
    transform = setup.transform
    free = transform.free
    bounds = at_bound(
        free,
        transform.values(stage.z),
        {n: transform.scale(n) for n in free},
        float(transform.base.rho1 + transform.base.rho2),
    )
    astray = {n: v for n, v in bounds.items() if not _may_be(transform.base, n, v)}
    bounds = {n: v for n, v in bounds.items() if n not in astray}
    astray_report = {n: {"bound": v, "ci95": None, "astray": True} for n, v in astray.items()}
    if astray:
        stage = dataclasses.replace(stage, converged=False)
    if not bounds:
        return setup, stage, astray_report
    data = stage.data
    s2 = residual_variance(stage.r, data, float(stage.state.cost[0]), len(free))
    report = bound_intervals(free, transform.jacobian(stage.z), information(stage.state.blocks, 0), s2, bounds)
    report.update(astray_report)
    at_solution = {k: float(v) for k, v in transform.params(jnp.asarray(stage.z)).to_dict().items()}
    held = tuple(n for n in free if n not in bounds)
    setup = dataclasses.replace(setup, transform=Transform(mj.Params.from_dict({**at_solution, **bounds}), held))
    label = "single shooting" if stage.single else "multiple shooting"
    solved = polish(
        setup,
        np.zeros(len(held)),
        stage.xs,
        data,
        stage.parts,
        stage.segment,
        f"{label} ({', '.join(bounds)} held at bound)",
    )
    if astray:
        solved = dataclasses.replace(solved, converged=False)
    return setup, solved, report


def _may_be(base: mj.Params, name: str, value: float) -> bool:
    """Whether a vehicle may have ``name`` at ``value`` (friction may be zero, a mass not)."""
    try:
        base.replace(**{name: value})
    except mj.ParameterError:
        return False
    return True


def prediction_curve(setup: FitSetup, stage: Stage) -> dict:
    """Open-loop prediction error against horizon: the fitted model run from every
    segment's fitted start state over the next :data:`HORIZONS` seconds, against the
    measured pose (:func:`identification.fit.diagnostics.prediction_errors`)."""
    dt = setup.options.dt
    span = min(d.n_seg * d.seg * dt for d in stage.parts)
    horizons = tuple(h for h in HORIZONS if h <= span + 1e-9) or (span,)
    W = int(round(horizons[-1] / dt))
    # Host-side values (numpy): the parameters go into the compiled rollout as data.
    params = mj.Params.from_dict(setup.transform.all_values(stage.z))
    arm = host_lever_arm(params, setup.mounting, "pose")
    windows, x0, meas_t, meas_v = [], [], [], []
    for run, part, first in zip(setup.runs, stage.parts, stage.firsts()):
        flat = part.torques.reshape(-1, 4)[: part.n_seg * part.seg]
        end = part.t0 + len(flat) * dt
        padded = np.concatenate([flat, np.zeros((W, 4))])
        for s in range(part.n_seg):
            k = s * part.seg
            windows.append(padded[k : k + W])
            x0.append(stage.xs[first + s])
            t_s = part.t0 + k * dt
            sel = (run.pose.t > t_s) & (run.pose.t <= min(t_s + W * dt, end))
            meas_t.append(run.pose.t[sel] - t_s)
            meas_v.append(run.pose.values[sel])
    # Padded to a bucket of windows (zero start, zero torques; cut off after), so that runs
    # of other lengths reuse the compiled rollout.
    P = len(windows)
    extra = [(0, bucket(P) - P)]
    starts = SegmentState.unpack(np.pad(np.stack(x0), extra + [(0, 0)])).vehicle
    windows_ = jax.device_put(np.pad(np.stack(windows), extra + [(0, 0), (0, 0)]))
    poses = np.asarray(_open_loop_poses(params, arm, starts, windows_, dt))[:P]
    return prediction_errors(dt * np.arange(W + 1), poses, meas_t, meas_v, horizons)


@functools.partial(jax.jit, static_argnames="dt")
def _open_loop_poses(params, arm, starts, windows, dt):
    """Pose-point poses (P, W + 1, 3) of open-loop rollouts from ``starts`` (a batch of P
    :class:`mecanum_jax.State`) under ``windows`` (P, W, 4) of torques."""
    return jax.vmap(lambda x, tq: mj.point_pose(mj.simulate(params, x, tq, dt).pose, arm))(starts, windows)


def standard_errors(transform: Transform, z, blocks, s2: float, segments=None, index: int | None = 0, systematic=None):
    """:func:`identification.fit.uncertainty.uncertainty` of the parameters ``transform`` frees,
    at ``z``, from the Gauss-Newton ``blocks`` there (member ``index`` of a batch; None for
    unbatched blocks), the residual variance ``s2`` (:func:`residual_variance`), and the
    segments' shares of the information for the robust covariance (``segments``, or None),
    and a model-form share per parameter (``systematic``: name -> value, added in quadrature)."""
    return uncertainty(
        transform.free,
        transform.values(z),
        transform.jacobian(z),
        information(blocks, index),
        s2,
        segments=segments,
        systematic=None if systematic is None else np.array([systematic.get(n, 0.0) for n in transform.free]),
    )


def state_std(blocks, s2: float) -> np.ndarray:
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


def profile_delay(setup: FitSetup, z0: np.ndarray, segment: float):
    """The torque delay by profiling: the multiple-shooting fit at a grid of delays in
    [0, ``max_delay``], all candidates in one batched computation, coarse (10 steps of
    ``max_delay / 10``) then fine (every ``dt`` around the best).  The delay is the vertex
    of a parabola through the profile's minimum and its neighbours; its standard error
    follows from the curvature, ``sqrt(2 s2 / C'')`` with ``s2`` the cost per degree of
    freedom (the profile cost is a chi-square in the fit's noise units).  Resolution: one
    grid step ``dt`` (torque switches land on grid points).  Returns ``(steps, report)``."""
    o = setup.options
    dt = o.dt
    n_max = max(1, int(round(o.max_delay / dt)))

    coarse = np.unique(np.round(np.linspace(0, n_max, 11)).astype(int))
    span = max(1, int(np.ceil(n_max / 10)))
    # Both rounds run as many candidates (the coarse list padded with its last), so that
    # they share one compiled program.
    width = max(len(coarse), 2 * span + 1)

    def costs(asked):
        steps = np.concatenate([asked, np.full(width - len(asked), asked[-1])])
        layouts = [dataclasses.replace(setup, delay_steps=int(k)).layout(segment) for k in steps]
        datas = [data for data, _ in layouts]
        sigma = setup.shared(datas[0].sigma)
        C = len(steps)
        xs0 = setup.guess(layouts[0][1])
        torques, meas, XS0 = padded(
            datas[0], np.broadcast_to(xs0, (C,) + xs0.shape), np.stack([d.torques for d in datas])
        )
        carry = solver_solve(
            setup.lm,
            setup.to_slots(np.broadcast_to(z0[0], (C, len(z0[0])))),
            XS0,
            torques,
            meas,
            sigma,
            max_steps=o.max_iter,
            warmup=STATE_ITERATIONS,
            batched=(True, False, False),  # candidates: each its own torques, measurements shared
            geodesic=False,
        )
        state = carry.lm
        c = np.asarray(state.cost)[: len(asked)]
        log_progress(
            o.progress, "  delay profile: " + ", ".join(f"{k * dt * 1e3:.0f} ms {v:.4e}" for k, v in zip(asked, c))
        )
        return c, datas[0].degrees_of_freedom(len(z0[0]))

    c_coarse, _ = costs(coarse)
    best = int(coarse[int(np.argmin(c_coarse))])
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
