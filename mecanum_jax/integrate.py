"""Time integration: a classical RK4 step and a zero-order-hold rollout on ``lax.scan``.

The integrated state is ``(pose, velocity, wheel_angles)`` with ``pose = (x, y, psi)`` and
the wheel angles phi1..phi4 advanced from the constraints (2.13)-(2.16).  Which velocity is
carried depends on the equations: world velocities for the inertial form (2.43)-(2.45),
body velocities for the body form and the holonomized model.  The public :class:`State`
always holds world velocities; conversion happens only at the ends of a rollout and at the
output samples.

The body form also carries the heading as a unit complex number ``(cos psi, sin psi)``,
integrated with the rest (``d/dt (c, s) = Omega (-s, c)``) and renormalised after each
step, so that its steps need no trigonometry: on a CPU, XLA evaluates float64 sin and cos
one element at a time (about 8 ns each, against about 1 ns for its vectorised tanh); this
made batches of 64 to 4096 variants 1.2x faster (README, performance).  ``psi`` itself is
still integrated (``psi' = Omega``), continuous and unwrapped; ``(cos psi, sin psi)`` and
the carried heading agree to the RK4 error (about 1e-12 rad at 1 ms steps).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

from .dynamics import (
    accelerations_body,
    accelerations_holonomized,
    accelerations_inertial,
    effective_torques,
)
from .kinematics import wheel_rates_from_body, world_to_body
from .params import Params

__all__ = ["State", "Trajectory", "rest_state", "simulate", "final_state", "final_states", "rk4_step", "FORMS"]

#: (model, form) combinations :func:`simulate` accepts.
FORMS = {
    ("nonholonomic", "body"),
    ("nonholonomic", "inertial"),
    ("holonomized", "body"),
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class State:
    """Vehicle state: pose (..., 3) = (x, y, psi), world velocity (..., 3) =
    (xdot, ydot, psidot), wheel angles (..., 4) = phi1..phi4 [rad]."""

    pose: Any
    velocity: Any
    wheel_angles: Any


def rest_state(x=0.0, y=0.0, psi=0.0, dtype=None) -> State:
    """A vehicle at rest at (x, y, psi), wheel angles zero."""
    dtype = dtype or jnp.result_type(float)
    return State(
        pose=jnp.asarray([x, y, psi], dtype=dtype),
        velocity=jnp.zeros(3, dtype=dtype),
        wheel_angles=jnp.zeros(4, dtype=dtype),
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A rollout sampled at ``T + 1`` instants ``t_0 = 0, dt, ..., T dt`` (leading batch axes
    allowed in front of the shapes below).

    Attributes:
        time: (T+1,) seconds.
        pose: (T+1, 3) x, y [m], psi [rad] (continuous, not wrapped).
        velocity: (T+1, 3) world velocity xdot, ydot [m/s], psidot [rad/s].
        body_velocity: (T+1, 3) u1 (forward), u2 (left) [m/s], Omega [rad/s].
        wheel_angles: (T+1, 4) phi1..phi4 [rad], integrated from (2.13)-(2.16).
        wheel_rates: (T+1, 4) phidot1..phidot4 [rad/s] from the constraints.
    """

    time: Any
    pose: Any
    velocity: Any
    body_velocity: Any
    wheel_angles: Any
    wheel_rates: Any

    def state(self, i: int = -1) -> State:
        """The :class:`State` at sample ``i``."""
        return State(self.pose[..., i, :], self.velocity[..., i, :], self.wheel_angles[..., i, :])


def _rotate(heading, u):
    """Rot(psi) applied to the planar part of body velocity ``u`` (..., 3), with psi given
    as ``heading = (cos psi, sin psi)`` (..., 2): the world velocity (..., 3)."""
    c, s = heading[..., 0], heading[..., 1]
    return jnp.stack([c * u[..., 0] - s * u[..., 1], s * u[..., 0] + c * u[..., 1], u[..., 2]], axis=-1)


def _derivative(p: Params, carry, torques, model: str, form: str):
    if form == "inertial":
        pose, vel, _ = carry
        psi = pose[..., 2]
        u = world_to_body(psi, vel)
        phidot = wheel_rates_from_body(p, u)
        acc = accelerations_inertial(p, psi, vel, effective_torques(p, torques, phidot))
        return vel, acc, phidot
    _, vel, _, heading = carry
    phidot = wheel_rates_from_body(p, vel)
    M = effective_torques(p, torques, phidot)
    if model == "nonholonomic":
        acc = accelerations_body(p, vel, M)
    else:
        acc = accelerations_holonomized(p, vel, M)
    omega = vel[..., 2:]
    turn = jnp.concatenate([-heading[..., 1:], heading[..., :1]], axis=-1) * omega
    return _rotate(heading, vel), acc, phidot, turn


def rk4_step(f, carry, h):
    """One classical Runge-Kutta step of ``carry' = f(carry)`` (pytree carry), order 4."""
    add = lambda a, b, c: jax.tree_util.tree_map(lambda x, y: x + c * y, a, b)  # noqa: E731
    k1 = f(carry)
    k2 = f(add(carry, k1, h / 2))
    k3 = f(add(carry, k2, h / 2))
    k4 = f(add(carry, k3, h))
    return jax.tree_util.tree_map(lambda x, a, b, c, d: x + (h / 6) * (a + 2 * b + 2 * c + d), carry, k1, k2, k3, k4)


def _to_internal(state: State, form: str):
    if form == "inertial":
        return (state.pose, state.velocity, state.wheel_angles)
    psi = state.pose[..., 2]
    heading = jnp.stack([jnp.cos(psi), jnp.sin(psi)], axis=-1)
    return (state.pose, world_to_body(psi, state.velocity), state.wheel_angles, heading)


def _renormalised(carry, form: str):
    """The carry with its unit-complex heading (body form) pulled back onto the circle."""
    if form == "inertial":
        return carry
    pose, vel, phi, heading = carry
    return (pose, vel, phi, heading * lax.rsqrt(jnp.sum(heading**2, axis=-1, keepdims=True)))


def _rollout(params, initial_state, torques, dt, substeps, model, form, checkpoint, keep_samples):
    """The RK4 scan behind :func:`simulate` and :func:`final_state`: validates the inputs and
    returns ``(carry0, final carry, samples or None)`` in internal coordinates."""
    if (model, form) not in FORMS:
        raise ValueError(f"unknown model/form {model!r}/{form!r}; choose from {sorted(FORMS)}")
    if not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    torques = jnp.asarray(torques)
    if torques.ndim != 2 or torques.shape[-1] != 4:
        raise ValueError(f"torques must have shape (T, 4), got {torques.shape}")
    h = jnp.asarray(dt, dtype=torques.dtype) / substeps

    def interval(carry, M):
        f = lambda c: _derivative(params, c, M, model, form)  # noqa: E731
        step = lambda c: _renormalised(rk4_step(f, c, h), form)  # noqa: E731
        if substeps == 1:
            carry = step(carry)
        else:
            carry = lax.fori_loop(0, substeps, lambda _, c: step(c), carry)
        return carry, (carry if keep_samples else None)

    if checkpoint:
        interval = jax.checkpoint(interval)
    carry0 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=torques.dtype), _to_internal(initial_state, form))
    final, samples = lax.scan(interval, carry0, torques)
    return carry0, final, samples


def simulate(
    params: Params,
    initial_state: State,
    torques,
    dt,
    substeps: int = 1,
    model: str = "nonholonomic",
    form: str = "body",
    checkpoint: bool = False,
) -> Trajectory:
    """Roll the vehicle forward under sampled wheel torques.

    ``torques[i]`` (N m, wheels 1..4) is held constant over ``[i dt, (i + 1) dt)``
    (zero-order hold, as a logged command is), and each interval is crossed with
    ``substeps`` classical RK4 steps of size ``dt / substeps``.  The equations are the
    non-holonomic model in its body form (model-notes section 4, the fastest) by default,
    or the paper's inertial form (2.43)-(2.45) with ``form="inertial"``, or the holonomized
    comparison model with ``model="holonomized"``.

    This is a pure function of arrays: ``jax.jit``, ``jax.vmap`` (over parameters, initial
    states and torques in any combination), ``jax.grad`` and ``jax.jacfwd`` go through it.
    The dtype follows the inputs (float64 by default, float32 if the inputs are float32).

    Args:
        params: vehicle parameters (scalar leaves; vmap for batches).
        initial_state: the :class:`State` at t = 0.
        torques: (T, 4) wheel torques.
        dt: sample interval [s].
        substeps: RK4 steps per sample interval (static).
        model: ``"nonholonomic"`` (the paper's) or ``"holonomized"`` (static).
        form: ``"body"`` or ``"inertial"``, which equations evaluate the model, see above
            (static; :data:`FORMS` lists the combinations).
        checkpoint: rematerialise each sample interval in reverse mode, so memory for a
            gradient grows with T states instead of T * substeps * 4 stages.

    Returns:
        A :class:`Trajectory` of ``T + 1`` samples, the first being ``initial_state``.
    """
    carry0, _, samples = _rollout(
        params, initial_state, torques, dt, substeps, model, form, checkpoint, keep_samples=True
    )
    pose, vel, phi, *heading = jax.tree_util.tree_map(
        lambda x0, xs: jnp.concatenate([x0[None], xs], axis=0), carry0, samples
    )
    if form == "inertial":
        velocity, body_velocity = vel, world_to_body(pose[:, 2], vel)
    else:
        velocity, body_velocity = _rotate(heading[0], vel), vel
    n, dtype = samples[0].shape[0], pose.dtype
    time = jnp.arange(n + 1, dtype=dtype) * jnp.asarray(dt, dtype=dtype)
    return Trajectory(
        time=time,
        pose=pose,
        velocity=velocity,
        body_velocity=body_velocity,
        wheel_angles=phi,
        wheel_rates=wheel_rates_from_body(params, body_velocity),
    )


def final_state(
    params: Params,
    initial_state: State,
    torques,
    dt,
    substeps: int = 1,
    model: str = "nonholonomic",
    form: str = "body",
    checkpoint: bool = False,
) -> State:
    """The state after the whole of ``torques``, as :func:`simulate`'s last sample, without
    keeping the samples in between: memory independent of the horizon, for large batches
    (Monte Carlo, benchmarks) that need the end point only."""
    _, (pose, vel, phi, *heading), _ = _rollout(
        params, initial_state, torques, dt, substeps, model, form, checkpoint, keep_samples=False
    )
    velocity = vel if form == "inertial" else _rotate(heading[0], vel)
    return State(pose, velocity, phi)


def final_states(
    params: Params,
    initial_state: State,
    torques,
    dt,
    substeps: int = 1,
    model: str = "nonholonomic",
) -> State:
    """:func:`final_state` (body form) of a whole batch of variants at once, laid out as
    structure of arrays: the fast path for large float batches on a CPU.

    ``params`` has leaves of shape (n,) (or scalars, shared), ``initial_state`` leaves of
    shape (n, 3), (n, 3), (n, 4) (or unbatched, shared); ``torques`` (T, 4) are shared.
    Returns a :class:`State` with leaves (n, 3), (n, 3), (n, 4).

    ``jax.vmap`` of :func:`final_state` carries each state as an (n, 3) array, whose
    columns XLA's CPU code reads with strides and splits into several loops per RK4 step.
    Here every component of the state is its own (n,) array, so the whole RK4 step is one
    elementwise computation over the variants (variants on the inner, contiguous axis):
    1.7x the throughput of the vmap at 4096 float64 variants on a 2-core CPU (``bench``).
    The equations and the order of the operations are those of :func:`final_state`; the
    two agree to rounding (about 1e-14 relative after 200 steps, ``tests/test_integrate.py``).
    """
    if model not in ("nonholonomic", "holonomized"):
        raise ValueError(f"unknown model {model!r}; choose nonholonomic or holonomized")
    if not isinstance(substeps, int) or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    torques = jnp.asarray(torques)
    if torques.ndim != 2 or torques.shape[-1] != 4:
        raise ValueError(f"torques must have shape (T, 4), got {torques.shape}")
    dtype = torques.dtype
    leaves = [jnp.asarray(getattr(params, f.name), dtype) for f in dataclasses.fields(params)]
    sizes = {x.shape[0] for x in leaves if x.ndim == 1}
    sizes |= {jnp.shape(x)[0] for x in jax.tree_util.tree_leaves(initial_state) if jnp.ndim(x) == 2}
    if len(sizes) > 1:
        raise ValueError(f"params and initial_state must share one batch length, got {sorted(sizes)}")
    n = sizes.pop() if sizes else 1
    p = Params(**{f.name: jnp.broadcast_to(x, (n,)) for f, x in zip(dataclasses.fields(params), leaves)})
    state = State(
        *(
            jnp.broadcast_to(jnp.asarray(x, dtype), (n, w))
            for x, w in zip(dataclasses.astuple(initial_state), (3, 3, 4))
        )
    )
    h = jnp.asarray(dt, dtype=dtype) / substeps

    # Per-variant constants, as accelerations_body / accelerations_holonomized form them.
    from .params import total_mass, wheel_inertia_ratio, yaw_inertia

    m, k, d = total_mass(p), wheel_inertia_ratio(p), p.rho1 - p.rho2
    A = m + 4.0 * k
    A2 = m + 4.0 * k * p.k_y**2
    e = 2.0 * (p.m1 + k * (p.k_y * p.k_psi)) * d
    Jz = yaw_inertia(p)
    det = A2 * Jz - e**2
    L1, L2, R = p.l + p.rho1, p.l + p.rho2, p.R
    dr, rr = p.rho2 - p.rho1, p.rho1**2 + p.rho2**2

    def f(c, M):
        _, _, _, u1, u2, om, _, _, _, _, hc, hs = c
        # wheel_rates_from_body, effective_torques, generalized_forces
        v2, w = u2 * p.k_y, om * p.k_psi
        ph = (
            (u1 - v2 - L2 * w) / R,
            (u1 + v2 + L2 * w) / R,
            (u1 + v2 - L1 * w) / R,
            (u1 - v2 + L1 * w) / R,
        )
        M1, M2, M3, M4 = (M[i] - (p.b * ph[i] + p.tau_c * jnp.tanh(ph[i] / p.omega_s)) for i in range(4))
        F1 = (M1 + M2 + M3 + M4) / R
        F2 = (-M1 + M2 + M3 - M4) * p.k_y / R
        F3 = (L2 * (M2 - M1) + L1 * (M4 - M3)) * p.k_psi / R
        # roller_forces
        F2 = F2 - p.b_roller * (4.0 * u2 + 2.0 * dr * om)
        F3 = F3 - p.b_roller * (2.0 * dr * u2 + 2.0 * rr * om)
        if model == "nonholonomic":
            g1 = m * om * u2 - 2.0 * p.m1 * d * om**2 + F1
            g2 = -m * om * u1 + F2
            g3 = 2.0 * p.m1 * d * om * u1 + F3
        else:
            g1 = A2 * om * u2 - e * om**2 + F1
            g2 = -A * om * u1 + F2
            g3 = e * om * u1 + F3 + (A - A2) * u1 * u2
        # _solve_body, _rotate and the heading's turn
        return (
            hc * u1 - hs * u2,
            hs * u1 + hc * u2,
            om,
            g1 / A,
            (Jz * g2 + e * g3) / det,
            (e * g2 + A2 * g3) / det,
            *ph,
            -hs * om,
            hc * om,
        )

    def step(c, M):
        k1 = f(c, M)
        k2 = f(tuple(x + (h / 2) * y for x, y in zip(c, k1)), M)
        k3 = f(tuple(x + (h / 2) * y for x, y in zip(c, k2)), M)
        k4 = f(tuple(x + h * y for x, y in zip(c, k3)), M)
        c = tuple(x + (h / 6) * (a + 2 * b + 2 * cc + dd) for x, a, b, cc, dd in zip(c, k1, k2, k3, k4))
        r = lax.rsqrt(c[10] ** 2 + c[11] ** 2)
        return c[:10] + (c[10] * r, c[11] * r)

    def interval(c, M):
        if substeps == 1:
            return step(c, M), None
        return lax.fori_loop(0, substeps, lambda _, c: step(c, M), c), None

    pose, vel, phi, heading = _to_internal(state, "body")
    carry0 = tuple(pose.T) + tuple(vel.T) + tuple(phi.T) + tuple(heading.T)
    c, _ = lax.scan(interval, carry0, torques)
    pose = jnp.stack(c[0:3], axis=-1)
    vel = jnp.stack(c[3:6], axis=-1)
    phi = jnp.stack(c[6:10], axis=-1)
    return State(pose, _rotate(jnp.stack(c[10:12], axis=-1), vel), phi)
