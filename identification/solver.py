"""A batched Levenberg-Marquardt step with the segment start states eliminated.

The unknowns are the transformed parameters ``z`` (p,) and one start state per segment
``xs`` (S, n) (n = 10 for the dynamics: pose, velocity, wheel angles, 13 with the IMU
biases; 3 for kinematic calibration: the pose).  Each segment's residuals depend only on
``z`` and its own start state, so the Gauss-Newton matrix is block-arrow:

    [ sum_s A_s   B_1  ...  B_S ]          A_s = Jz_s^T Jz_s
    [ B_1^T       C_1           ]          B_s = Jz_s^T Jx_s
    [ ...              ...      ]          C_s = Jx_s^T Jx_s  (n x n)
    [ B_S^T                 C_S ]

and the damped system is solved by eliminating the states (a Schur complement): a p x p
system for ``dz``, then ``dx_s = -C_s^-1 (gx_s + B_s^T dz)``.  The same reduction at zero
damping is the information of ``z`` with the start states marginalised, which is what the
covariance needs.

Segments are independent here (no continuity between them): for several recordings each
run is one segment (single shooting, joint fit), and for a long run cut into pieces each
piece gets its own start state.  That is what makes the step a pure function of arrays,
so :class:`SegmentLM`'s step can be ``vmap``-ed over starting points or over noise
realisations and run as one batched computation.

:func:`solve` runs a whole solve as one compiled program per layout: the states-only
warm-up, the damped step, acceptance, the EDM test, relinearisation after an accepted
step and the switch to geodesic acceleration (where plain LM crawls along a curved
valley: weak excitation, m0, J0 and J1 correlated above 0.99, steps accepted and rejected
in turn; :data:`GEODESIC_STEP`) are one ``lax.while_loop`` over a :class:`SolveState`
carry of fixed dtypes, its limits data (:class:`SolveControl`), so that every budget and
every chunk of progress runs the same program.  :class:`FitResiduals` is the fit's
residual function, with the free set and the mounting as data, so that every free set
runs that program too.  Where the compilation cache is on, the program is kept traced and
lowered beside it (``jax.export``), so that a new process does not trace it again.

:class:`SegmentLM` is a frozen dataclass that compares equal to any LM of the same
residual function; its methods (``init``, ``propose``, ``relinearize``) are the single
steps the studies still drive from Python (:func:`driver` compiles them once per method
and layout, :func:`iterate` drives them).  The fit pads its shapes to bucket sizes
(:func:`identification.stages.padded`), so that recordings of other lengths have the
same shapes.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj
from mecanum_jax._atomic import atomic_path

from .problem import AT_G, Transform, free_set_params, segment_residuals
from .types import Array

__all__ = [
    "Blocks",
    "LMState",
    "SegmentLM",
    "DynamicsResiduals",
    "FitResiduals",
    "SolveState",
    "SolveControl",
    "solve",
    "Driver",
    "driver",
    "information",
    "iterate",
    "segment_contributions",
]

#: Largest change of a transformed parameter in one step (a factor e^2 on a positive
#: parameter).  Along a direction the data cannot see the damped step is unbounded and
#: would overflow exp(z); a longer step is scaled back to this length.
MAX_PARAM_STEP = 2.0
#: Marquardt damping above which no step lowers the cost: a minimum, to rounding.
LAMBDA_MAX = 1e12
#: Converged when the estimated distance to the minimum (MINUIT's EDM: the cost decrease
#: the undamped Gauss-Newton step promises, in chi^2 units where the noise levels are
#: right) is below this: the point is then within sqrt(2 * 2e-4) = 0.02 standard errors
#: of the quadratic model's minimum in every direction (MINUIT's MIGRAD default).
#: Needed where the model does not follow the data: there the cost keeps falling by
#: 1e-8 of itself per step for many steps, and the relative test below never fires.
EDM_TOL = 2e-4
#: The parameters' share of the EDM (:attr:`LMState.edm_params`: the profile's, with the
#: start states re-fitted) is what EDM_TOL judges; the start states are nuisance
#: parameters and need only be near their minimum: all of them together may still promise
#: this much (chi^2 units).  Where the model does not follow the data the states alone
#: creep for hundreds of steps (a MuJoCo recording: the parameters' EDM 3e-6, the states'
#: 2e-3 falling by a few percent a step), which no estimate notices.
STATES_EDM_TOL = 0.1
#: Marquardt damping of the step the EDM is computed from: undamped to rounding, but
#: solvable where a direction is unseen or a padded segment has no data.
EDM_DAMPING = 1e-12
#: Geodesic acceleration (Transtrum and Sethna 2012, arXiv:1201.5885): the second-order
#: correction ``a = -(J^T J + lam D)^-1 J^T r_vv`` to the step ``v``, ``r_vv`` the residuals'
#: second directional derivative along ``v`` by finite differences of step
#: :data:`GEODESIC_STEP` (their value), the step ``v + a / 2`` taken only where
#: ``2 |a| / |v| <= GEODESIC_ALPHA`` (their value; norms in Marquardt's scaling).  It follows
#: a curved valley that plain LM crawls along, alternating accepted and rejected steps.
GEODESIC_STEP = 0.1
#: The largest ratio ``2 |a| / |v|`` of a step with geodesic acceleration (see
#: :data:`GEODESIC_STEP`); a step past it is rejected and the damping raised.
GEODESIC_ALPHA = 0.75
#: :func:`iterate` turns geodesic acceleration on for the rest of a solve once a member not
#: yet done has had at least :data:`CRAWL_REJECTIONS` rejected and as many accepted steps
#: among its last :data:`CRAWL_WINDOW`.  Only then: its step computes the Jacobian again (forward mode)
#: and two more rollouts, and on a well-posed fit it saves no iterations (the bundled run,
#: geodesic throughout: 42 iterations instead of 28, compiling 143 s instead of 117 s with
#: the cache off while another job ran).
CRAWL_WINDOW = 20
CRAWL_REJECTIONS = 5
#: No switch before this many steps of a solve: well-posed stages converge within it
#: (the bundled run: 28 over all its stages), and near a minimum reached to rounding LM
#: can accept and reject in turn too, where a switch would only cost compiles.
CRAWL_START = 30


class Blocks(NamedTuple):
    """Gauss-Newton blocks at the current point (see the module docstring), kept per
    segment: the sums over segments make the step, the per-segment parts the robust
    (segment-jackknife) covariance of :func:`segment_contributions`."""

    A: jax.Array  # (S, p, p): A_s = Jz_s^T Jz_s
    B: jax.Array  # (S, p, n)
    C: jax.Array  # (S, n, n)
    gz: jax.Array  # (S, p): Jz_s^T r_s
    gx: jax.Array  # (S, n)


class LMState(NamedTuple):
    z: Array  # (p,)
    xs: Array  # (S, n)
    lam: Array  # ()
    nu: Array  # () growth factor of lam on the next rejection (Nielsen's rule)
    cost: Array  # () sum of squared weighted residuals
    rel_decrease: Array  # () of the last accepted step (inf before the first)
    edm: Array  # () estimated distance to the minimum at z, xs (inf before the first step)
    edm_params: Array  # () the part of edm along z, the start states re-fitted: g_z^T S^-1 g_z
    # of the Schur complement S (the profile cost's); edm - edm_params is the states' alone
    done: Array  # () bool: converged (EDM or decrease tiny) or damping past LAMBDA_MAX
    accepted: Array  # () bool: the last step was accepted (blocks are stale)
    blocks: Blocks


def _normal_blocks(Jz, Jx, r):
    return Blocks(
        A=jnp.einsum("skp,skq->spq", Jz, Jz),
        B=jnp.einsum("skp,skx->spx", Jz, Jx),
        C=jnp.einsum("skx,sky->sxy", Jx, Jx),
        gz=jnp.einsum("skp,sk->sp", Jz, r),
        gx=jnp.einsum("skx,sk->sx", Jx, r),
    )


def _solve_reduced(A, B, C, gz, gx, lam, states_only=False):
    """Damped step (Marquardt scaling by the diagonal) with the states eliminated;
    ``states_only`` holds z where it is.  Returns ``dz, dx`` and ``gx^T C^-1 gx`` summed
    over segments: what a step of the states alone would promise, from the same
    factorisation (a second solve would be one more LAPACK call: see ``propose``)."""
    A, gz = A.sum(axis=0), gz.sum(axis=0)
    dA = jnp.maximum(jnp.diagonal(A), 1e-12)
    dC = jnp.maximum(jnp.diagonal(C, axis1=-2, axis2=-1), 1e-12)
    Cd = C + lam * jax.vmap(jnp.diag)(dC)
    rhs = jnp.concatenate([jnp.swapaxes(B, 1, 2), gx[:, :, None]], axis=2)  # (S, n, p+1)
    sol = jnp.linalg.solve(Cd, rhs)
    CinvBt, Cinvg = sol[..., :-1], sol[..., -1]
    H = A + lam * jnp.diag(dA) - jnp.einsum("spx,sxq->pq", B, CinvBt)
    g = gz - jnp.einsum("spx,sx->p", B, Cinvg)
    if isinstance(states_only, bool):
        dz = jnp.zeros_like(gz) if states_only else -jnp.linalg.solve(H, g)
    else:  # a traced flag (the compiled solve's states-only warm-up)
        dz = jnp.where(states_only, jnp.zeros_like(gz), -jnp.linalg.solve(H, g))
    longest = jnp.max(jnp.abs(dz))
    dz = jnp.where(longest > MAX_PARAM_STEP, dz * (MAX_PARAM_STEP / longest), dz)
    dx = -(Cinvg + jnp.einsum("sxp,p->sx", CinvBt, dz))
    return dz, dx, jnp.sum(gx * Cinvg)


def _fresh_state(z, xs, cost, blocks: Blocks) -> LMState:
    """An LM state at (z, xs) before its first step, in z's dtype throughout (a weakly
    typed scalar in the carry would make the step's program trace and compile twice)."""
    dtype = jnp.result_type(z)

    def scalar(v):
        return jnp.full((), v, dtype)

    return LMState(
        z,
        xs,
        scalar(1e-3),
        scalar(2.0),
        jnp.asarray(cost, dtype),
        scalar(jnp.inf),
        scalar(jnp.inf),
        scalar(jnp.inf),
        jnp.zeros((), bool),
        jnp.ones((), bool),
        blocks,
    )


@dataclasses.dataclass(frozen=True)
class DynamicsResiduals:
    """The residual function of the dynamics, for :class:`SegmentLM`: one segment simulated
    with its logged torques (:func:`identification.problem.segment_residuals`) at the
    parameters ``Transform(base, free).params(z)``, the pose and IMU compared where
    ``mounting`` puts them.  Frozen and made of numbers, so that equal configurations
    compare equal and share compiled programs; the known values ``base`` (in the order of
    :data:`mecanum_jax.PARAM_NAMES`) are compile-time constants, as they were in the
    closures this replaces (traced instead, they changed the rounding of the compiled
    programs enough to flip the convergence flag of a noise-free fit)."""

    free: tuple[str, ...]
    base: tuple[float, ...]
    dt: float
    mounting: mj.Mounting

    @classmethod
    def of(cls, transform: Transform, dt: float, mounting: mj.Mounting) -> DynamicsResiduals:
        base = tuple(float(v) for v in transform.base.to_dict().values())
        mounting = mj.Mounting(**mounting.to_dict(), reference=mounting.reference)
        return cls(tuple(transform.free), base, float(dt), mounting)

    @property
    def transform(self) -> Transform:
        return Transform(mj.Params(**dict(zip(mj.PARAM_NAMES, self.base))), self.free)

    def __call__(self, z, x, torques, meas, sigma):
        params = self.transform.params(z)
        return segment_residuals(params, x, torques, meas, sigma, self.dt, self.mounting)[0]


@dataclasses.dataclass(frozen=True)
class FitResiduals:
    """The residual function of the dynamics with the free set and the mounting as data:
    ``sigma`` carries, beside the noise levels, ``"free_set"``
    (:class:`identification.problem.FreeSet`: which parameters ``z``'s slots move, and
    from where) and ``"mounting"`` (:func:`identification.problem.mounting_arms`).  Only
    the grid step is static, so holding a parameter at a bound, freeing ``b_roller`` or
    another vehicle's values change data, not programs (the fit's
    :attr:`identification.stages.FitSetup.lm`)."""

    dt: float

    def __call__(self, z, x, torques, meas, sigma):
        params = free_set_params(sigma["free_set"], z)
        return segment_residuals(params, x, torques, meas, sigma, self.dt, arms=sigma["mounting"])[0]


@dataclasses.dataclass(frozen=True)
class SegmentLM:
    """LM on independent segments of one residual function (:meth:`for_dynamics` builds
    the one of the dynamics, :mod:`identification.calibrate` its own).

    Attributes:
        segment_fn: ``segment_fn(z, x, inputs, meas, sigma)`` -> the weighted residuals of
            one segment with start state ``x``.  It must be hashable, and equal functions
            share compiled programs (a module-level function, or a frozen dataclass with
            ``__call__`` such as :class:`DynamicsResiduals`): the LM is a static argument
            of the programs :func:`driver` compiles.
        tol: relative cost decrease below which a step counts as converged.
        edm_tol: estimated distance to the minimum below which the current point counts as
            converged (:data:`EDM_TOL`).

    Every method is a pure function of arrays (:func:`driver` jits and vmaps them):
    ``torques`` the per-segment inputs (for the dynamics (S, steps, 4)), ``meas`` the
    segment-stacked measurements (for the dynamics :class:`identification.types.Measurements`),
    ``sigma`` the noise levels (an argument, so re-weighting does not recompile).

    - ``residuals(z, xs, torques, meas, sigma)`` -> (S, k) weighted residuals;
    - ``init(z, xs, torques, meas, sigma)`` -> :class:`LMState`, to be linearised;
    - ``propose(state, torques, meas, sigma)`` -> :class:`LMState`: one damped step, tried
      with a forward simulation only.  A step that does not lower the cost is rejected and
      raises the damping by a factor that doubles with each rejection in a row (2, 4,
      8, ...: Nielsen's rule); an accepted one lowers it threefold and leaves the
      blocks stale (``accepted``).  ``done`` turns on when the estimated distance to the
      minimum at the current point along the parameters (``edm_params``, the start states
      re-fitted) is below ``edm_tol`` and the states' own part of it (``edm - edm_params``)
      below :data:`STATES_EDM_TOL`, when an accepted step
      lowers the cost by less than ``tol`` relative, or when the damping passes
      :data:`LAMBDA_MAX`.
      ``states_only`` (static) moves the start states alone, z held: fitting the states to
      the start's parameters first keeps a poor guess of one segment's state from pulling
      the parameters into a wrong minimum.  ``geodesic`` (static) adds geodesic
      acceleration (:data:`GEODESIC_STEP`): the step is ``v + a / 2``, tried only where
      ``2 |a| / |v| <= GEODESIC_ALPHA`` and otherwise rejected as a step that does not
      lower the cost is; it costs the Jacobian (forward mode) and two rollouts more;
    - ``relinearize(state, torques, meas, sigma)``: fresh blocks where ``accepted``.
      Splitting the step this way lets the caller skip the Jacobian (the expensive part,
      p + n forward-mode directions) after a rejected step;
    - ``step``: ``relinearize`` then ``propose``.

    :func:`information` turns the blocks at a solution into the information of ``z``.
    """

    segment_fn: Callable
    tol: float = 1e-12
    edm_tol: float = EDM_TOL

    @classmethod
    def for_dynamics(cls, transform: Transform, dt: float, tol: float = 1e-12, mounting=AT_G) -> SegmentLM:
        """Segments simulated with the logged torques (:func:`segment_residuals`), the pose
        and IMU compared where ``mounting`` puts them."""
        return cls(DynamicsResiduals.of(transform, dt, mounting), tol)

    def residuals(self, z, xs, torques, meas, sigma):
        return jax.vmap(self.segment_fn, in_axes=(None, 0, 0, 0, None))(z, xs, torques, meas, sigma)

    def cost(self, z, xs, torques, meas, sigma):
        return jnp.sum(self.residuals(z, xs, torques, meas, sigma) ** 2)

    def linearize(self, z, xs, torques, meas, sigma) -> Blocks:
        r, Jz, Jx = self.values_and_jacobians(z, xs, torques, meas, sigma)
        return _normal_blocks(Jz, Jx, r)

    def init(self, z, xs, torques, meas, sigma) -> LMState:
        """The starting state, not yet linearised (``accepted`` set, zero blocks): call
        ``relinearize`` before the first ``propose``.  Kept apart so that a jitted caller
        compiles the Jacobian once, in ``relinearize``."""
        cost = self.cost(z, xs, torques, meas, sigma)
        p, (S, n) = z.shape[-1], xs.shape[-2:]
        zeros = Blocks(
            jnp.zeros((S, p, p)), jnp.zeros((S, p, n)), jnp.zeros((S, n, n)), jnp.zeros((S, p)), jnp.zeros((S, n))
        )
        return _fresh_state(z, xs, cost, zeros)

    def propose(
        self, state: LMState, torques, meas, sigma, states_only: bool = False, geodesic: bool = False
    ) -> LMState:
        jacobian = None
        if geodesic:  # static: a program of its own (GEODESIC_STEP)
            # The Jacobian again, by forward mode as relinearize computes it: J^T r_vv by a
            # reverse-mode pass through the rollout instead compiled for 165 s more (bundled run).
            r0, Jz, Jx = self.values_and_jacobians(state.z, state.xs, torques, meas, sigma)
            jacobian = (Jz, Jx, r0)
        return self._propose(state, torques, meas, sigma, states_only, geodesic, jacobian)

    def values_and_jacobians(self, z, xs, inputs, meas, sigma):
        """``(r, Jz, Jx)``: the residuals (S, k) and their Jacobians (S, k, p), (S, k, n)
        by forward mode, the residuals from the same pass (one rollout in the program,
        where ``residuals`` beside ``jax.jacfwd`` would be two)."""
        p, n = z.shape[-1], xs.shape[-1]
        basis = jnp.eye(p + n, dtype=jnp.result_type(z))

        def one(x, inp, m):
            def push(t):
                return jax.jvp(lambda z_, x_: self.segment_fn(z_, x_, inp, m, sigma), (z, x), (t[:p], t[p:]))

            r, J = jax.vmap(push, out_axes=(None, -1))(basis)
            return r, J[:, :p], J[:, p:]

        return jax.vmap(one)(xs, inputs, meas)

    def _geodesic_correction(self, state: LMState, Jz, Jx, r0, r_h, dz, dx, states_only):
        """The geodesic acceleration ``(az, ax)`` of the step ``(dz, dx)`` from the
        Jacobian ``Jz, Jx`` and residuals ``r0`` at the current point and ``r_h`` at
        ``GEODESIC_STEP`` along the step, and whether the step with it is short enough to
        try (:data:`GEODESIC_ALPHA`)."""
        bl = state.blocks
        h = GEODESIC_STEP
        jv = jnp.einsum("skp,p->sk", Jz, dz) + jnp.einsum("skx,sx->sk", Jx, dx)
        rvv = (2 / h) * ((r_h - r0) / h - jv)
        gz_vv, gx_vv = jnp.einsum("skp,sk->sp", Jz, rvv), jnp.einsum("skx,sk->sx", Jx, rvv)  # J^T r_vv
        # The factorisation of C does not need dz; the barrier keeps XLA from running
        # it beside the step's own (see the first comment of _propose).
        A, B, C, _ = jax.lax.optimization_barrier((bl.A, bl.B, bl.C, rvv))
        az, ax, _ = _solve_reduced(A, B, C, gz_vv, gx_vv, state.lam, states_only)
        dA = jnp.maximum(jnp.diagonal(bl.A.sum(axis=0)), 1e-12)
        dC = jnp.maximum(jnp.diagonal(bl.C, axis1=-2, axis2=-1), 1e-12)
        size_v = jnp.sqrt(jnp.sum(dA * dz**2) + jnp.sum(dC * dx**2))
        size_a = jnp.sqrt(jnp.sum(dA * az**2) + jnp.sum(dC * ax**2))
        return az, ax, 2 * size_a <= GEODESIC_ALPHA * size_v

    def _trial(self, state: LMState, dz, dx, torques, meas, sigma, states_only, geodesic, jacobian):
        """The step tried, ``(tz, tx, ok, cost there)``: ``v = (dz, dx)``, or with
        ``geodesic`` (a bool or a traced flag) ``v + a / 2`` and ``ok`` whether ``a`` is
        small enough.  Both rollouts (the residuals a short way along ``v`` for ``a``,
        then the trial's cost) go through one residual evaluation in a loop of two
        passes, so that the program holds one copy of the rollout."""
        ok = jnp.ones((), bool)
        if geodesic is False:
            return dz, dx, ok, self.cost(state.z + dz, state.xs + dx, torques, meas, sigma)
        Jz, Jx, r0 = jacobian

        def trial(i, c):
            tz, tx, ok, _ = c
            probe = i == 0
            r = self.residuals(
                state.z + jnp.where(probe, GEODESIC_STEP * dz, tz),
                state.xs + jnp.where(probe, GEODESIC_STEP * dx, tx),
                torques,
                meas,
                sigma,
            )

            def corrected(_):
                az, ax, small = self._geodesic_correction(state, Jz, Jx, r0, r, dz, dx, states_only)
                return dz + 0.5 * az, dx + 0.5 * ax, small

            tz, tx, ok = jax.lax.cond(probe, corrected, lambda _: (tz, tx, ok), None)
            return tz, tx, ok, jnp.sum(r**2)

        first = jnp.where(geodesic, 0, 1).astype(jnp.int32)
        return jax.lax.fori_loop(first, 2, trial, (dz, dx, ok, jnp.zeros((), jnp.result_type(state.cost))))

    def _propose(self, state: LMState, torques, meas, sigma, states_only, geodesic, jacobian=None) -> LMState:
        """``propose`` with ``states_only`` and ``geodesic`` bools or traced flags, and
        ``jacobian`` ``(Jz, Jx, r0)`` at the current point where ``geodesic`` may be on."""
        bl = state.blocks
        # The step (damping lam) and the EDM's (undamped to rounding: the blocks belong to
        # the current point, relinearised after every accepted step) in one batched solve.
        # Two independent solves would be two LAPACK calls (getrf) that XLA's CPU runtime
        # may run at once; each splits its batch over the same thread pool and waits for
        # it, so with as many such calls as threads (2 on a 2-core machine) neither ever
        # returns (jax 0.10.2, seen in a vmap-ed bootstrap: every thread idle for an hour).
        steps = jax.vmap(lambda lam: _solve_reduced(*bl, lam, states_only))(
            jnp.stack([state.lam, jnp.asarray(EDM_DAMPING, dtype=state.lam.dtype)])
        )
        (dz, dz0), (dx, dx0), (_, edm_states) = steps
        tz, tx, geodesic_ok, new_cost = self._trial(
            state, dz, dx, torques, meas, sigma, states_only, geodesic, jacobian
        )
        accept = jnp.isfinite(new_cost) & (new_cost < state.cost) & ~state.done & geodesic_ok
        rel = (state.cost - new_cost) / jnp.maximum(state.cost, 1e-300)
        # Decrease the Gauss-Newton model promises for this (lightly damped) step: when it
        # is below tol the minimum is reached, however the trial came out (rounding).
        quad = (
            dz @ bl.A.sum(axis=0) @ dz
            + 2 * jnp.einsum("p,spx,sx->", dz, bl.B, dx)
            + jnp.einsum("sx,sxy,sy->", dx, bl.C, dx)
        )
        predicted = -2 * (bl.gz.sum(axis=0) @ dz + jnp.sum(bl.gx * dx)) - quad
        flat = predicted < self.tol * jnp.maximum(state.cost, 1e-300)
        edm = -(bl.gz.sum(axis=0) @ dz0 + jnp.sum(bl.gx * dx0))
        edm_params = edm - edm_states
        lam = jnp.where(accept, jnp.maximum(state.lam / 3, 1e-12), state.lam * state.nu)
        nu = jnp.where(accept, 2.0, state.nu * 2)
        # With z held the states' EDM is the whole of it.
        near_states = edm < self.edm_tol
        near_all = (edm_params < self.edm_tol) & (edm - edm_params < STATES_EDM_TOL)
        near = jnp.where(states_only, near_states, near_all)
        done = state.done | (accept & (rel < self.tol)) | (flat & (state.lam < 1.0)) | near | (lam > LAMBDA_MAX)
        return LMState(
            z=jnp.where(accept, state.z + tz, state.z),
            xs=jnp.where(accept, state.xs + tx, state.xs),
            lam=jnp.where(state.done, state.lam, lam),
            nu=jnp.where(state.done, state.nu, nu),
            cost=jnp.where(accept, new_cost, state.cost),
            rel_decrease=jnp.where(accept, rel, state.rel_decrease),
            edm=jnp.where(state.done, state.edm, edm),
            edm_params=jnp.where(state.done, state.edm_params, edm_params),
            done=done,
            accepted=accept,
            blocks=state.blocks,
        )

    def relinearize(self, state: LMState, torques, meas, sigma) -> LMState:
        fresh = self.linearize(state.z, state.xs, torques, meas, sigma)
        blocks = jax.tree_util.tree_map(lambda new, old: jnp.where(state.accepted, new, old), fresh, state.blocks)
        return state._replace(blocks=blocks, accepted=jnp.asarray(False))

    def step(self, state: LMState, torques, meas, sigma) -> LMState:
        state = self.relinearize(state, torques, meas, sigma)  # a no-op unless init or accepted
        return self.propose(state, torques, meas, sigma)


@functools.cache
def _compiled(method: str, in_axes: tuple | None, states_only: bool = False, geodesic: bool = False):
    """``SegmentLM.<method>`` jitted with the LM static, vmapped over ``in_axes`` of the
    arguments after it (None: not vmapped); built once per (method, in_axes, states_only,
    geodesic), so that jax's cache of compiled programs (keyed on the LM and the shapes)
    is kept."""
    fn = getattr(SegmentLM, method)
    if states_only or geodesic:
        fn = functools.partial(fn, states_only=states_only, geodesic=geodesic)

    def run(lm, *args):
        bound = functools.partial(fn, lm)
        return bound(*args) if in_axes is None else jax.vmap(bound, in_axes=in_axes)(*args)

    return jax.jit(run, static_argnums=0)


class Driver(NamedTuple):
    """The methods of one :class:`SegmentLM`, compiled (see :func:`driver`); each takes
    the method's own arguments."""

    init: Callable
    propose: Callable
    propose_states: Callable  # propose with states_only=True
    propose_geodesic: Callable  # propose with geodesic=True
    relinearize: Callable
    residuals: Callable
    linearize: Callable
    cost: Callable


def driver(lm: SegmentLM, batched: tuple[bool, bool, bool] | None = None) -> Driver:
    """``lm``'s methods jitted (and vmapped) once per layout and reused by every LM of the
    same static configuration and shapes: a second fit of a same-shaped problem traces
    and compiles nothing.

    ``batched``: None for one problem; else which of (inputs, meas, sigma) carry the batch
    axis that z, xs and the LM state carry: ``(False, False, False)`` for starting points
    sharing the data, ``(True, False, False)`` for candidates with their own torques,
    ``(False, True, True)`` for noise realisations of one torque programme."""
    if batched is None:
        point = stateful = None
    else:
        extra = tuple(0 if b else None for b in batched)
        point, stateful = (0, 0) + extra, (0,) + extra

    def bind(method, axes, states_only=False, geodesic=False):
        return functools.partial(_compiled(method, axes, states_only, geodesic), lm)

    return Driver(
        init=bind("init", point),
        propose=bind("propose", stateful),
        propose_states=bind("propose", stateful, True),
        propose_geodesic=bind("propose", stateful, False, True),
        relinearize=bind("relinearize", stateful),
        residuals=bind("residuals", point),
        linearize=bind("linearize", point),
        cost=bind("cost", point),
    )


def segment_contributions(blocks: Blocks, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's share of the information of z and of the gradient, its start state
    marginalised: ``H_s = A_s - B_s C_s^+ B_s^T`` (S, p, p) and
    ``g_s = gz_s - B_s C_s^+ gx_s`` (S, p), from blocks at a point; ``index`` picks one of
    a batch.  pinv: the state block of a padded segment with no data is singular."""
    A, B, C, gz, gx = (np.asarray(a if index is None else a[index]) for a in blocks)
    Cinv = np.linalg.pinv(C, rcond=1e-14, hermitian=True)
    H = A - np.einsum("spx,sxy,sqy->spq", B, Cinv, B)
    g = gz - np.einsum("spx,sxy,sy->sp", B, Cinv, gx)
    return H, g


def information(blocks: Blocks, index: int | None = None) -> np.ndarray:
    """The Gauss-Newton information of z with every start state marginalised (the Schur
    complement sum_s A_s - B_s C_s^+ B_s^T), from blocks at the solution; ``index`` picks
    one of a batch."""
    return segment_contributions(blocks, index)[0].sum(axis=0)


def iterate(
    propose, relinearize, state: LMState, args: tuple, max_iter: int, on_iteration=None, geodesic=None, on_switch=None
):
    """Drive LM from ``state`` until it is done or ``max_iter`` steps: ``propose`` and
    ``relinearize`` are :class:`SegmentLM`'s (jitted, and ``vmap``-ed over a batch or not;
    the batch runs until every member is done), ``args`` what they take after the state.
    A Jacobian is computed only where the last step was accepted, and once more at the end
    where the blocks are stale, so the returned blocks belong to the returned point (what
    :func:`information` needs).  ``on_iteration(it, state)`` is called after each step.

    ``geodesic``: the propose with geodesic acceleration (:attr:`Driver.propose_geodesic`),
    used for the rest of the budget once a member crawls (:data:`CRAWL_REJECTIONS`);
    ``on_switch(it)`` is then called once.  Returns ``(state, iterations)``."""
    it = 0
    history: list[np.ndarray] = []
    for it in range(1, max_iter + 1):
        if np.asarray(state.accepted).any():
            state = relinearize(state, *args)
        state = propose(state, *args)
        if on_iteration is not None:
            on_iteration(it, state)
        done = np.asarray(state.done)
        if done.all():
            break
        if geodesic is not None and propose is not geodesic:
            # Crawling is steps accepted and rejected in turn; rejections alone are a minimum
            # reached to rounding (noise-free data), where the damping rises to LAMBDA_MAX.
            history = (history + [np.asarray(state.accepted)])[-CRAWL_WINDOW:]
        if geodesic is not None and propose is not geodesic and it >= CRAWL_START:
            accepted = np.sum(history, axis=0)
            crawling = (len(history) - accepted >= CRAWL_REJECTIONS) & (accepted >= CRAWL_REJECTIONS) & ~done
            if crawling.any():
                propose = geodesic
                if on_switch is not None:
                    on_switch(it)
    if np.asarray(state.accepted).any():
        state = relinearize(state, *args)
    return state, it


# ------------------------------------------------------------------ the compiled solve


class SolveState(NamedTuple):
    """The carry of the compiled solve (:func:`solve`): the LM state and what the loop
    itself decides from (every entry strongly typed, so that one program serves every
    call).

    Attributes:
        lm: the :class:`LMState`.
        iterations: steps taken in all (the states-only warm-up included).
        warmup: steps taken in the warm-up (start states alone, z held).
        in_warmup: whether the next step moves the start states alone.
        accepted_history: (CRAWL_WINDOW,) bool, the last steps' acceptance (ring buffer,
            slot ``steps % CRAWL_WINDOW``) while plain LM runs.
        geodesic: whether steps carry geodesic acceleration (:data:`GEODESIC_STEP`).
        switched_at: the step after which geodesic acceleration came on (-1: never).
        Jz, Jx: (S, k, p), (S, k, n) the Jacobian where ``lm.blocks`` were formed (what
            geodesic acceleration needs, kept so that it costs no second Jacobian).
        r: (S, k) the weighted residuals at the current point (after :func:`solve`).
    """

    lm: LMState
    iterations: Array
    warmup: Array
    in_warmup: Array
    accepted_history: Array
    geodesic: Array
    switched_at: Array
    Jz: Array
    Jx: Array
    r: Array

    @property
    def steps(self) -> Array:
        """Steps of the solve proper (the warm-up not counted)."""
        return self.iterations - self.warmup


class SolveControl(NamedTuple):
    """The traced limits of one call of the compiled solve (int32 scalars, bool): data,
    so that every budget, chunk and choice runs the same program."""

    warmup: Array  # steps of the states-only warm-up (0: none)
    max_steps: Array  # steps of the solve proper
    stop: Array  # the call returns once ``iterations`` reaches this (a chunk's end)
    allow_geodesic: Array  # whether crawling switches geodesic acceleration on


def start_state(
    lm: SegmentLM, z, xs, inputs, meas, sigma, batched: tuple[bool, bool, bool] | None = None
) -> SolveState:
    """The carry at (z, xs), built on the host: not yet linearised, its cost set by the
    first relinearisation.  ``batched`` as in :func:`solve` (z (B, p), xs (B, S, n))."""
    z, xs = np.asarray(z, float), np.asarray(xs, float)
    k = _residual_size(lm, z.shape[-1], xs.shape[-1], inputs, meas, sigma, batched)
    S, n = xs.shape[-2:]
    p = z.shape[-1]
    lead = z.shape[:-1]

    def zeros(*shape, dtype=float):
        return np.zeros(lead + shape, dtype)

    blocks = Blocks(zeros(S, p, p), zeros(S, p, n), zeros(S, n, n), zeros(S, p), zeros(S, n))
    state = LMState(
        z,
        xs,
        np.full(lead, 1e-3),
        np.full(lead, 2.0),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        zeros(dtype=bool),
        np.ones(lead, bool),
        blocks,
    )
    ints = zeros(dtype=np.int32)
    return SolveState(
        state,
        ints,
        ints,
        zeros(dtype=bool),
        zeros(CRAWL_WINDOW, dtype=bool),
        zeros(dtype=bool),
        ints - 1,
        zeros(S, k, p),
        zeros(S, k, n),
        zeros(S, k),
    )


def _residual_size(lm, p: int, n: int, inputs, meas, sigma, batched) -> int:
    """Residuals per segment, from their shape (:func:`jax.eval_shape`: traced once per
    layout, compiles nothing)."""
    lead = [1 + bool(b) for b in (batched or (False, False, False))]

    def per_segment(skip):
        return lambda a: jax.ShapeDtypeStruct(np.shape(a)[skip:], _dtype(a))

    one_input = jax.tree_util.tree_map(per_segment(lead[0]), inputs)
    one_meas = jax.tree_util.tree_map(per_segment(lead[1]), meas)
    one_sigma = jax.tree_util.tree_map(per_segment(lead[2] - 1), sigma)
    leaves, tree = jax.tree_util.tree_flatten((one_input, one_meas, one_sigma))
    key = (lm, p, n, tree, tuple((a.shape, a.dtype) for a in leaves))
    if key not in _SIZES:
        out = jax.eval_shape(
            lm.segment_fn,
            jax.ShapeDtypeStruct((p,), np.float64),
            jax.ShapeDtypeStruct((n,), np.float64),
            one_input,
            one_meas,
            one_sigma,
        )
        _SIZES[key] = int(out.shape[0])
    return _SIZES[key]


def _dtype(a):
    """``a``'s dtype without copying a device array to the host (Python scalars included)."""
    return a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype


#: Residuals per segment of each layout seen (:func:`_residual_size`).
_SIZES: dict = {}


def _relinearize(lm: SegmentLM, carry: SolveState, inputs, meas, sigma) -> SolveState:
    """Fresh blocks, Jacobian and residuals at the current point; the first time, the
    cost too (the start state's is a placeholder)."""
    st = carry.lm
    r, Jz, Jx = lm.values_and_jacobians(st.z, st.xs, inputs, meas, sigma)
    first = jnp.isinf(st.cost) & (carry.iterations == 0)
    cost = jnp.where(first, jnp.sum(r**2), st.cost)
    st = st._replace(blocks=_normal_blocks(Jz, Jx, r), accepted=jnp.zeros((), bool), cost=cost)
    return carry._replace(lm=st, Jz=Jz, Jx=Jx, r=r)


def _maybe_relinearize(lm, carry, inputs, meas, sigma):
    return jax.lax.cond(carry.lm.accepted, lambda c: _relinearize(lm, c, inputs, meas, sigma), lambda c: c, carry)


def _solve_step(lm: SegmentLM, carry: SolveState, inputs, meas, sigma, control: SolveControl) -> SolveState:
    """One LM step of the compiled solve: the damped step (with geodesic acceleration once
    on), then the loop's own decisions (the warm-up's end, the switch to geodesic
    acceleration).  The blocks must belong to the current point (relinearised after an
    accepted step)."""
    new = lm._propose(carry.lm, inputs, meas, sigma, carry.in_warmup, carry.geodesic, (carry.Jz, carry.Jx, carry.r))
    iterations = carry.iterations + 1
    warmup = carry.warmup + carry.in_warmup.astype(jnp.int32)
    # The warm-up ends when it has converged or used its steps; the solve proper then
    # starts afresh from its states, as a new LM would (damping, convergence tests).
    end_warmup = carry.in_warmup & (new.done | (warmup >= control.warmup))
    restart = _fresh_state(new.z, new.xs, new.cost, new.blocks)._replace(accepted=new.accepted)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(end_warmup, a, b), restart, new)
    in_warmup = carry.in_warmup & ~end_warmup
    # Crawling (CRAWL_REJECTIONS) turns geodesic acceleration on for the rest of the solve.
    steps = iterations - warmup
    counted = ~carry.in_warmup & ~carry.geodesic
    slot = jnp.mod(steps - 1, CRAWL_WINDOW)
    history = jnp.where(counted, carry.accepted_history.at[slot].set(new.accepted), carry.accepted_history)
    accepted = jnp.sum(history.astype(jnp.int32))
    window = jnp.minimum(steps, CRAWL_WINDOW)
    crawling = (window - accepted >= CRAWL_REJECTIONS) & (accepted >= CRAWL_REJECTIONS) & ~new.done
    switch = counted & control.allow_geodesic & (steps >= CRAWL_START) & crawling
    return carry._replace(
        lm=new,
        iterations=iterations,
        warmup=warmup,
        in_warmup=in_warmup,
        accepted_history=history,
        geodesic=carry.geodesic | switch,
        switched_at=jnp.where(switch, steps, carry.switched_at),
    )


def _advance(lm: SegmentLM, carry: SolveState, inputs, meas, sigma, control: SolveControl) -> SolveState:
    """Steps until done, out of steps, or at ``control.stop``; then the blocks, Jacobian
    and residuals of the point reached (so that they belong to it, as :func:`information`
    needs)."""

    def going(c):
        steps_left = c.in_warmup | (c.steps < control.max_steps)
        return ~c.lm.done & steps_left & (c.iterations < control.stop)

    def body(c):
        # The Jacobian appears once in the program: the pass after the last step only
        # relinearises (the loop runs while a step is due or the blocks are stale).
        c = _maybe_relinearize(lm, c, inputs, meas, sigma)
        return jax.lax.cond(going(c), lambda c: _solve_step(lm, c, inputs, meas, sigma, control), lambda c: c, c)

    carry = carry._replace(in_warmup=carry.in_warmup | ((carry.iterations == 0) & (control.warmup > 0)))
    return jax.lax.while_loop(lambda c: going(c) | c.lm.accepted, body, carry)


@functools.cache
def _compiled_solve(in_axes: tuple | None):
    def run(lm, carry, inputs, meas, sigma, control):
        if in_axes is None:
            return _advance(lm, carry, inputs, meas, sigma, control)
        return jax.vmap(functools.partial(_advance, lm), in_axes=in_axes + (None,))(carry, inputs, meas, sigma, control)

    return jax.jit(run, static_argnums=0)


#: Steps per call of the compiled solve: the host reports progress between calls.
CHUNK = 5


def _program(lm: SegmentLM, in_axes, args) -> Callable:
    """The compiled solve for ``lm``, ``in_axes`` and the shapes of ``args`` (carry,
    inputs, meas, sigma): ``program(carry, inputs, meas, sigma, control) -> carry``.

    Where JAX's persistent compilation cache is on (the command line turns it on), the
    program is also kept traced and lowered (``jax.export``, StableHLO) in a folder
    beside it, keyed on the layout and on the source of both packages: XLA's cache saves
    the backend compile only, and tracing this program took 3 s a new process, on every
    fit (the bundled run's: two such programs).  A program read back computes the same
    numbers (bit for bit, tested)."""
    jitted = functools.partial(_compiled_solve(in_axes), lm)
    folder = _exported_folder()
    if folder is None:
        return jitted
    leaves, treedef = jax.tree_util.tree_flatten((*args, _CONTROL_SHAPE))
    key = _export_key(lm, in_axes, treedef, leaves)
    if key in _EXPORTED:
        return _EXPORTED[key]
    path = folder / f"{key}.stablehlo"
    exported = None
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes())) if path.exists() else None
    except Exception:  # a damaged or foreign entry: trace and write it again
        exported = None
    if exported is None:

        def flat(*leaves_):
            carry, inputs, meas, sigma, control = jax.tree_util.tree_unflatten(treedef, leaves_)
            return jax.tree_util.tree_leaves(_compiled_solve(in_axes)(lm, carry, inputs, meas, sigma, control))

        shapes = [jax.ShapeDtypeStruct(np.shape(a), _dtype(a)) for a in leaves]
        try:
            exported = jax.export.export(jax.jit(flat))(*shapes)
            folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:  # a fit beside this one never reads half a program
                tmp.write_bytes(exported.serialize())
        except Exception:  # export or serialisation unavailable here: the plain program
            _EXPORTED[key] = jitted
            return jitted
    call = jax.jit(exported.call)
    out_tree = jax.tree_util.tree_structure(args[0])

    device = jax.devices()[0]

    def program(carry, inputs, meas, sigma, control):
        # Committed to the device every time: a host array's first call and a device
        # array's later ones would otherwise lower with other shardings, compiling twice.
        leaves_ = jax.device_put(jax.tree_util.tree_leaves((carry, inputs, meas, sigma, control)), device)
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves_))

    _EXPORTED[key] = program
    return program


#: A :class:`SolveControl`'s leaves, for the exported program's signature.
_CONTROL_SHAPE = SolveControl(np.int32(0), np.int32(0), np.int32(0), np.asarray(False))
#: Exported programs read or written in this process, by key.
_EXPORTED: dict = {}


def _exported_folder():
    """Where exported programs are kept: beside JAX's persistent compilation cache (None
    where that is off)."""
    from pathlib import Path

    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) / "mecanum-jax-exported" if folder else None


@functools.cache
def _source_digest() -> str:
    """A digest of every Python source file of both packages, of the JAX and jaxlib
    versions and of the settings that change a program (float64, XLA's flags): an
    exported program is read back only by the code that wrote it."""
    import hashlib
    import os
    from pathlib import Path

    import jaxlib

    h = hashlib.sha256()
    for package in (Path(mj.__file__).parent, Path(__file__).parent):
        for f in sorted(package.rglob("*.py")):
            h.update(str(f.relative_to(package.parent)).encode())
            h.update(f.read_bytes())
    x64 = jax.config.read("jax_enable_x64")
    h.update(f"{jax.__version__} {jaxlib.__version__} {x64} {os.environ.get('XLA_FLAGS', '')}".encode())
    return h.hexdigest()


def _export_key(lm, in_axes, treedef, leaves) -> str:
    import hashlib

    signature = repr((lm, in_axes, str(treedef), [(np.shape(a), str(_dtype(a))) for a in leaves]))
    return hashlib.sha256((_source_digest() + signature).encode()).hexdigest()[:32]


def solve(
    lm: SegmentLM,
    z,
    xs,
    inputs,
    meas,
    sigma,
    max_steps: int,
    warmup: int = 0,
    batched: tuple[bool, bool, bool] | None = None,
    geodesic: bool = True,
    on_chunk=None,
    chunk: int = CHUNK,
) -> SolveState:
    """LM from (z, xs) in one compiled program per layout: an optional states-only
    warm-up of ``warmup`` steps (z held: the start states fitted to the start's
    parameters first), then up to ``max_steps`` steps of everything, switching to
    geodesic acceleration where plain LM crawls (``geodesic``; :data:`CRAWL_REJECTIONS`).

    The loop runs inside ``lax.while_loop``; the host calls it every ``chunk`` steps
    (the same program: the limits are data, :class:`SolveControl`) and calls
    ``on_chunk(carry)`` after each, for progress.  ``batched`` as in :func:`driver`
    (None: one problem, where the loop's branches are real; a batch runs until every
    member is done).  A second solve of the same layout, with any budget, compiles
    nothing.  Returns the final :class:`SolveState` (its blocks, Jacobian and residuals
    at its point)."""
    if batched is None:
        in_axes = None
    else:
        in_axes = (0,) + tuple(0 if b else None for b in batched)
    carry = start_state(lm, z, xs, inputs, meas, sigma, batched)
    program = _program(lm, in_axes, (carry, inputs, meas, sigma))
    total = max_steps + warmup
    stop = 0
    while True:
        stop = min(stop + chunk, total) if on_chunk is not None else total
        control = SolveControl(
            np.asarray(warmup, np.int32),
            np.asarray(max_steps, np.int32),
            np.asarray(stop, np.int32),
            np.asarray(geodesic),
        )
        carry = program(carry, inputs, meas, sigma, control)
        if on_chunk is not None:
            on_chunk(carry)
        # Members still going stopped at the chunk's end; the others are done or out of steps.
        going = (np.asarray(carry.iterations) >= stop) & ~np.asarray(carry.lm.done)
        if stop >= total or not going.any():
            return carry
