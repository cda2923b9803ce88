"""The Levenberg-Marquardt step with the segment start states eliminated: its building blocks.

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
covariance needs (:func:`information`, :func:`segment_contributions`).

Segments are independent here (no continuity between them): for several recordings each
run is one segment (single shooting, joint fit), and for a long run cut into pieces each
piece gets its own start state.  That is what makes the step a pure function of arrays,
so :class:`SegmentLM`'s step can be ``vmap``-ed over starting points or over noise
realisations and run as one batched computation.

:class:`SegmentLM` is a frozen dataclass that compares equal to any LM of the same
residual function; its methods (``init``, ``propose``, ``relinearize``) are the single
steps, with geodesic acceleration where asked (:data:`GEODESIC_STEP`).
:class:`DynamicsResiduals` and :class:`FitResiduals` are the residual functions of the
dynamics.  What runs these steps is :mod:`identification.fit.solver`: the compiled solve
(:func:`identification.fit.solver.solve`) and the per-method driver of the studies
(:func:`identification.fit.solver.driver`); it re-exports every public name of this module.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .problem import AT_G, Transform, free_set_params, segment_residuals
from .types import Array

__all__ = [
    "Blocks",
    "LMState",
    "SegmentLM",
    "DynamicsResiduals",
    "FitResiduals",
    "information",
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


def normal_blocks(Jz, Jx, r):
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


def fresh_state(z, xs, cost, blocks: Blocks) -> LMState:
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
    with its logged torques (:func:`identification.fit.problem.segment_residuals`) at the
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
    (:class:`identification.fit.problem.FreeSet`: which parameters ``z``'s slots move, and
    from where) and ``"mounting"`` (:func:`identification.fit.problem.mounting_arms`).  Only
    the grid step is static, so holding a parameter at a bound, freeing ``b_roller`` or
    another vehicle's values change data, not programs (the fit's
    :attr:`identification.fit.stages.FitSetup.lm`)."""

    dt: float

    def __call__(self, z, x, torques, meas, sigma):
        params = free_set_params(sigma["free_set"], z)
        return segment_residuals(params, x, torques, meas, sigma, self.dt, arms=sigma["mounting"])[0]


@dataclasses.dataclass(frozen=True)
class SegmentLM:
    """LM on independent segments of one residual function (:meth:`for_dynamics` builds
    the one of the dynamics, :mod:`identification.fit.calibrate` its own).

    Attributes:
        segment_fn: ``segment_fn(z, x, inputs, meas, sigma)`` -> the weighted residuals of
            one segment with start state ``x``.  It must be hashable, and equal functions
            share compiled programs (a module-level function, or a frozen dataclass with
            ``__call__`` such as :class:`DynamicsResiduals`): the LM is a static argument
            of the programs :func:`~identification.fit.solver.driver` compiles.
        tol: relative cost decrease below which a step counts as converged.
        edm_tol: estimated distance to the minimum below which the current point counts as
            converged (:data:`EDM_TOL`).

    Every method is a pure function of arrays (:func:`~identification.fit.solver.driver` jits and vmaps them):
    ``torques`` the per-segment inputs (for the dynamics (S, steps, 4)), ``meas`` the
    segment-stacked measurements (for the dynamics :class:`identification.fit.types.Measurements`),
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
        return normal_blocks(Jz, Jx, r)

    def init(self, z, xs, torques, meas, sigma) -> LMState:
        """The starting state, not yet linearised (``accepted`` set, zero blocks): call
        ``relinearize`` before the first ``propose``.  Kept apart so that a jitted caller
        compiles the Jacobian once, in ``relinearize``."""
        cost = self.cost(z, xs, torques, meas, sigma)
        p, (S, n) = z.shape[-1], xs.shape[-2:]
        zeros = Blocks(
            jnp.zeros((S, p, p)), jnp.zeros((S, p, n)), jnp.zeros((S, n, n)), jnp.zeros((S, p)), jnp.zeros((S, n))
        )
        return fresh_state(z, xs, cost, zeros)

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
