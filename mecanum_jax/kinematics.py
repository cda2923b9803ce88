"""Kinematics: the non-holonomic wheel constraints (2.13)-(2.16) and what follows from them.

Body velocities are ``u = (u1, u2, Omega)``: forward speed, leftward speed and yaw rate of
the chassis centre of mass C in the body frame (REP 103: x forward, y left, z up).  World
velocities are ``v = (xdot, ydot, psidot)``.  With ``L1 = l + rho1``, ``L2 = l + rho2`` the
constraints (2.13)-(2.16) read, in the body frame (model-notes section 2),

    R phidot1 = u1 - u2 - L2 Omega        (2.13)
    R phidot2 = u1 + u2 + L2 Omega        (2.14)
    R phidot3 = u1 + u2 - L1 Omega        (2.15)
    R phidot4 = u1 - u2 + L1 Omega        (2.16)

i.e. ``R phidot = W u`` with the (4, 3) matrix :func:`wheel_matrix`.

The rollers' kinematic factors (an extension beyond the paper).  A wheel with a finite
number of rollers does not roll like the ideal wheel of (2.13)-(2.16): its contact point
jumps from roller to roller, so that across the wheel (and in the rotation, which moves the
wheel centres partly across) it rolls on an effective radius that differs from R.  The
reduced model takes that as two factors on the body velocity,

    R phidot = W K u,    K = diag(1, k_y, k_psi)                       (2.13)-(2.16) scaled

(``wheel_matrix`` returns ``W K``): sideways the wheels turn k_y times as fast as the
paper says, in the rotation k_psi times.  ``k_y = k_psi = 1`` (the defaults) is the paper's
constraint exactly: the factors multiply by exactly 1.0 then, so every value is the same
to the last bit.  For 45 degree rollers on N rollers a wheel, the rolling of a polygon
gives ``k_y = ln(sec(pi/N) + tan(pi/N)) / (pi/N)`` (1.0116 for N = 12; the MuJoCo
generator's ``kinematic_factors`` measures it).  How the factors enter the dynamics (the
mass matrix and the generalised forces, by the power balance) is derived in
:mod:`mecanum_jax.dynamics`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .params import Params

__all__ = [
    "WHEEL_NAMES",
    "wheel_matrix",
    "constraint_matrix",
    "body_to_world",
    "world_to_body",
    "wheel_rates_from_body",
    "wheel_rates_from_world",
    "body_velocity_from_wheel_rates",
    "LockedAxleMotion",
    "locked_axle_motion",
]

#: ROS-style names of the paper's wheels 1..4 (model-notes section 2).
WHEEL_NAMES: tuple[str, str, str, str] = ("front_left", "front_right", "rear_left", "rear_right")


def wheel_matrix(p: Params):
    """W K, shape (..., 4, 3), with ``R phidot = W K @ (u1, u2, Omega)`` (2.13)-(2.16),
    ``K = diag(1, k_y, k_psi)`` the rollers' kinematic factors (1 in the paper: then W)."""
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    one = jnp.ones_like(jnp.asarray(L1))
    ky = one * p.k_y
    kp = one * p.k_psi
    rows = [
        [one, -ky, -L2 * kp],
        [one, ky, L2 * kp],
        [one, ky, -L1 * kp],
        [one, -ky, L1 * kp],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def constraint_matrix(p: Params, psi):
    """The coefficients f^b_a of (2.13)-(2.16), shape (..., 4, 7), with ``f @ qdot = 0``.

    Generalised coordinates ``q = (x_C, y_C, psi, phi1, phi2, phi3, phi4)`` as in (2.34).
    Row b holds the coefficients of constraint b exactly as the paper prints it, which are
    also the multiplier coefficients of (2.35)-(2.41).  With the rollers' kinematic factors
    (module docstring) the sideways part ``u2 = -s xdot + c ydot`` carries k_y and the
    yaw rate k_psi; at k_y = k_psi = 1 the rows are the paper's to the last bit.
    """
    c, s = jnp.cos(psi), jnp.sin(psi)
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    R = p.R
    ky, kp = p.k_y, p.k_psi
    z = jnp.zeros_like(c + L1 + ky + kp)
    rows = [
        [-(c + ky * s), ky * c - s, L2 * kp + z, R + z, z, z, z],
        [c - ky * s, ky * c + s, L2 * kp + z, z, -R + z, z, z],
        [c - ky * s, ky * c + s, -L1 * kp + z, z, z, -R + z, z],
        [-(c + ky * s), ky * c - s, -L1 * kp + z, z, z, z, R + z],
    ]
    return jnp.stack([jnp.stack(jnp.broadcast_arrays(*r), axis=-1) for r in rows], axis=-2)


def body_to_world(psi, u):
    """World velocity (xdot, ydot, psidot) from body velocity (u1, u2, Omega), shape (..., 3)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    u1, u2, omega = u[..., 0], u[..., 1], u[..., 2]
    return jnp.stack([c * u1 - s * u2, s * u1 + c * u2, omega], axis=-1)


def world_to_body(psi, v):
    """Body velocity (u1, u2, Omega) from world velocity (xdot, ydot, psidot), shape (..., 3)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    xd, yd, psid = v[..., 0], v[..., 1], v[..., 2]
    return jnp.stack([c * xd + s * yd, -s * xd + c * yd, psid], axis=-1)


def wheel_rates_from_body(p: Params, u):
    """Inverse kinematics: wheel rates phidot (..., 4) from body velocity u (..., 3),
    ``phidot = W K u / R`` (module docstring; K = 1 in the paper)."""
    u1, u2, omega = u[..., 0], u[..., 1] * p.k_y, u[..., 2] * p.k_psi
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    return (
        jnp.stack(
            [
                u1 - u2 - L2 * omega,
                u1 + u2 + L2 * omega,
                u1 + u2 - L1 * omega,
                u1 - u2 + L1 * omega,
            ],
            axis=-1,
        )
        / p.R
    )


def wheel_rates_from_world(p: Params, psi, v):
    """Inverse kinematics from world velocities: (2.13)-(2.16) solved for phidot."""
    return wheel_rates_from_body(p, world_to_body(psi, v))


def body_velocity_from_wheel_rates(p: Params, phidot):
    """Forward kinematics: the least-squares body velocity for four wheel rates (..., 4).

    Four constraints fix three velocities; a consistent set of rates is reproduced exactly,
    an inconsistent one (slip, encoder noise) gives the least-squares ``u`` minimising
    ``|W u - R phidot|^2``.  ``W^T W = [[4, 0, 0], [0, 4, -2 d], [0, -2 d, 2 (L1^2 + L2^2)]]``
    with ``d = rho1 - rho2``, so the normal equations are solved in closed form.  With the
    rollers' kinematic factors ``R phidot = W K u`` and K diagonal, the least-squares ``K u``
    is that of W, and ``u2``, ``Omega`` are divided by k_y, k_psi.
    """
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    d = p.rho1 - p.rho2
    r = phidot * p.R
    r1, r2, r3, r4 = r[..., 0], r[..., 1], r[..., 2], r[..., 3]
    b1 = r1 + r2 + r3 + r4
    b2 = -r1 + r2 + r3 - r4
    b3 = -L2 * r1 + L2 * r2 - L1 * r3 + L1 * r4
    g = 2.0 * (L1**2 + L2**2)
    det = 4.0 * g - 4.0 * d**2
    u1 = b1 / 4.0
    u2 = (g * b2 + 2.0 * d * b3) / det
    omega = (2.0 * d * b2 + 4.0 * b3) / det
    return jnp.stack([u1, u2 / p.k_y, omega / p.k_psi], axis=-1)


class LockedAxleMotion(NamedTuple):
    """Closed-form motion with one axle's wheels locked, section 2.1, (2.17)-(2.33)."""

    pose: jnp.ndarray  # (..., T, 3) x, y, psi
    wheel_rates: jnp.ndarray  # (..., 4)
    psidot: jnp.ndarray  # (...)
    speed: jnp.ndarray  # (...) speed of C, (2.33) with its erratum corrected
    radius: jnp.ndarray  # (...) radius of the circle of C, (2.32)
    centre: jnp.ndarray  # (..., 2) centre of that circle


def locked_axle_motion(p: Params, phidot, t, locked: str = "rear") -> LockedAxleMotion:
    """The paper's locked-axle analysis (2.17)-(2.33), starting from x = y = psi = 0 (2.29).

    With the rear wheels 3 and 4 locked (``locked="rear"``, the paper's case) the free wheels
    must turn oppositely, ``phidot2 = -phidot1 = phidot``.  Note the sign: (2.21)-(2.22) give
    ``psidot (2l + rho1 + rho2) = -R phidot1 = R phidot2``, so (2.24)
    ``psidot = R phidot / (2l + rho1 + rho2)`` holds with ``phidot = phidot2``, not with
    ``phidot1`` as (2.23) suggests (model-notes section 3).  C runs on the circle (2.32) of
    radius ``l + rho1`` centred at ``(-(l + rho1), 0)``: ``x = (l + rho1)(cos psi - 1)``
    (2.30), ``y = (l + rho1) sin psi`` (2.31), at speed ``R (l + rho1) |phidot| /
    (2l + rho1 + rho2)`` ((2.33), whose printed ``rho1 + rho1`` is ``rho1 + rho2``).

    With the front wheels 1 and 2 locked (``locked="front"``) the mirror result holds:
    ``phidot4 = -phidot3 = phidot``, radius ``l + rho2``, centre ``(l + rho2, 0)``,
    ``x = (l + rho2)(1 - cos psi)``, ``y = -(l + rho2) sin psi``.

    With the rollers' kinematic factors (module docstring) the same holds with
    ``psidot = R phidot / (k_psi (2l + rho1 + rho2))`` and the radius ``(l + rho1) k_psi / k_y``
    (``(l + rho2) k_psi / k_y``): the locked wheels hold ``u1 = 0`` and ``k_y u2 = k_psi L1
    Omega``.

    Args:
        phidot: the free wheels' common rate magnitude with the sign convention above.
        t: times (T,) at which to return the pose.
    """
    t = jnp.asarray(t)
    phidot = jnp.asarray(phidot)
    span = 2.0 * p.l + p.rho1 + p.rho2
    psidot = p.R * phidot / (p.k_psi * span)
    psi = psidot[..., None] * t
    zero = jnp.zeros_like(phidot)
    if locked == "rear":
        radius = (p.l + p.rho1) * p.k_psi / p.k_y
        x = radius * (jnp.cos(psi) - 1.0)
        y = radius * jnp.sin(psi)
        rates = jnp.stack([-phidot, phidot, zero, zero], axis=-1)
        centre = jnp.stack([-radius + 0 * zero, 0 * zero], axis=-1)
    elif locked == "front":
        radius = (p.l + p.rho2) * p.k_psi / p.k_y
        x = radius * (1.0 - jnp.cos(psi))
        y = -radius * jnp.sin(psi)
        rates = jnp.stack([zero, zero, -phidot, phidot], axis=-1)
        centre = jnp.stack([radius + 0 * zero, 0 * zero], axis=-1)
    else:
        raise ValueError(f"locked must be 'rear' or 'front', got {locked!r}")
    speed = jnp.abs(psidot) * radius
    return LockedAxleMotion(
        pose=jnp.stack([x, y, psi], axis=-1),
        wheel_rates=rates,
        psidot=psidot,
        speed=speed,
        radius=jnp.asarray(radius),
        centre=centre,
    )
