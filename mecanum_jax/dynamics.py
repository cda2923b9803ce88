"""Dynamics: accelerations of the vehicle under wheel torques M1..M4.

Three models, all functions of ``(params, velocities, torques)`` with shapes (..., 3) and
(..., 4):

- :func:`accelerations_inertial`: the paper's reduced equations (2.43)-(2.45) in world
  coordinates, as printed (general rho1 != rho2).
- :func:`accelerations_body`: the same equations rotated into the body frame
  (model-notes section 4); free of psi, so no trigonometry.
- :func:`accelerations_holonomized`: the "holonomized" shortcut the paper compares against
  (section 4): the constraints substituted into the kinetic energy (2.42) before the
  Lagrange equations are formed, which turns the vehicle into a rigid body with locked-in
  inertia.  It loses the terms proportional to ``k = J1 / R^2`` that the constraint forces
  produce; it agrees with the non-holonomic model for pure translation, and for pure
  rotation about C when rho1 = rho2.

Notation: ``m = m0 + 4 m1``, ``k = J1 / R^2``, ``d = rho1 - rho2``, ``L1 = l + rho1``,
``L2 = l + rho2``, ``J_C`` from :func:`~mecanum_jax.params.inertia_about_C`,
``Jz = J_C + 2 k (L1^2 + L2^2)``.

Wheel friction (model-notes section 6, an extension beyond the paper) enters through the
effective torques ``M_i,eff = M_i - b phidot_i - tau_c tanh(phidot_i / omega_s)``; with
``b = tau_c = 0`` every function here is the paper's model exactly.

The rollers' rolling loss (an extension too, :func:`roller_forces`) is a force on the
chassis, not a wheel torque, so the acceleration functions apply it themselves from the
velocity they are given; with ``b_roller = 0`` (the default) it is exactly zero.

The rollers' kinematic factors (an extension too; :mod:`mecanum_jax.kinematics`) scale the
constraint to ``R phidot = W K u`` with ``K = diag(1, k_y, k_psi)``.  Everything the
constraint (2.13)-(2.16) brings into the reduced equations (2.43)-(2.45) follows it:

- *Generalised forces.*  The power of the wheel torques is
  ``sum_i M_i phidot_i = M . (W K u) / R = (K W^T M / R) . u``, so the forces on u are
  ``F = K W^T M / R``: ``F2`` times k_y, ``F3`` times k_psi (a wheel that turns f times as
  fast pushes f times as hard).  Friction acts through the same scaled wheel rates.
- *Mass matrix.*  The wheels' spin energy ``J1/2 |phidot|^2 = 1/2 u^T (k K W^T W K) u``
  (k = J1 / R^2) replaces ``k W^T W`` in the locked inertia: with
  ``W^T W = [[4, 0, 0], [0, 4, -2 d], [0, -2 d, 2 (L1^2 + L2^2)]]``,

      A1 = m + 4k,   A2 = m + 4k k_y^2,   e = 2 (m1 + k k_y k_psi) d,
      Jz = J_C + 2k k_psi^2 (L1^2 + L2^2).

- *The non-holonomic terms.*  The Lagrange-d'Alembert equations of the chassis (a rigid
  body on SE(2) with body inertia ``M_c = [[m, 0, 0], [0, m, -2 m1 d], [0, -2 m1 d, J_C]]``)
  and of the wheels (``J1 phi'' = M + lambda``), with the constraint forces
  ``-(W K / R)^T lambda`` on the chassis and ``phi'' = W K u' / R`` (W K constant in the
  body frame), give

      (M_c + k K W^T W K) u' = ad*_u (M_c u) + K W^T M / R

  whose gyroscopic side is the chassis' alone: the body form's ``m Omega u2 - 2 m1 d
  Omega^2``, ``-m Omega u1``, ``2 m1 d Omega u1`` do not change with K (model-notes 4, of
  which this is the K = 1 case).  In world axes (:func:`accelerations_inertial`) the
  ``-4k y' psi'``, ``4k x' psi'`` and ``-2k d psi' (x' c + y' s)`` of (2.43)-(2.45) become
  ``(M_c - M) Omega (-u2, u1, 0)`` rotated: ``4k Omega (-u2)``, ``4k k_y^2 Omega u1`` and
  ``-2k k_y k_psi d Omega u1``.

The energy ``E = 1/2 u^T (M_c + k K W^T W K) u`` (which is the chassis' plus
``J1/2 sum phidot_i^2`` at the scaled rates, :func:`kinetic_energy`) then changes at the
power ``sum_i M_i,eff phidot_i`` plus the rollers' loss (``u . ad*_u(.) = 0``), the test in
``tests/test_dynamics.py``.  At ``k_y = k_psi = 1`` every factor multiplies by exactly 1.0
(and every added term is an exact zero), so the values are the paper model's to the last
bit (``tests/test_integrate.py``).
"""

from __future__ import annotations

import jax.numpy as jnp

from .kinematics import body_to_world, wheel_rates_from_body, world_to_body
from .params import Params, total_mass, wheel_inertia_ratio, yaw_inertia

__all__ = [
    "MODELS",
    "friction_torques",
    "effective_torques",
    "generalized_forces",
    "roller_forces",
    "accelerations_inertial",
    "accelerations_body",
    "accelerations_holonomized",
    "accelerations",
    "body_frame_acceleration",
    "body_mass_matrix",
    "kinetic_energy",
]

MODELS = ("nonholonomic", "holonomized")


def friction_torques(p: Params, phidot):
    """Friction torque at each wheel, b phidot + tau_c tanh(phidot / omega_s), shape (..., 4)."""
    return p.b * phidot + p.tau_c * jnp.tanh(phidot / p.omega_s)


def effective_torques(p: Params, torques, phidot):
    """M_i,eff = M_i - b phidot_i - tau_c tanh(phidot_i / omega_s) (model-notes section 6)."""
    return torques - friction_torques(p, phidot)


def generalized_forces(p: Params, torques):
    """Body-frame generalised forces F = W^T M / R of the wheel torques, shape (..., 3).

    ``F1 = (M1 + M2 + M3 + M4) / R``, ``F2 = (-M1 + M2 + M3 - M4) / R``,
    ``F3 = (L2 (M2 - M1) + L1 (M4 - M3)) / R``: the right-hand sides of model-notes section 4.
    With the rollers' kinematic factors ``F = K W^T M / R`` (module docstring): ``F2`` times
    k_y, ``F3`` times k_psi.
    """
    M1, M2, M3, M4 = (torques[..., i] for i in range(4))
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    return (
        jnp.stack(
            [M1 + M2 + M3 + M4, (-M1 + M2 + M3 - M4) * p.k_y, (L2 * (M2 - M1) + L1 * (M4 - M3)) * p.k_psi], axis=-1
        )
        / p.R
    )


def roller_forces(p: Params, u):
    """Body-frame generalised forces (..., 3) of the rollers' rolling loss.

    On the constraints a wheel's rollers spin at a rate proportional to the sideways speed
    of its centre, ``w_i = u2 + x_i Omega`` (``x_i = +rho2`` for wheels 1, 2 and ``-rho1``
    for 3, 4): for 45 degree rollers the contact point rolls along the roller's free
    direction at ``sqrt(2) w_i``, whatever the wheel's own rate.  A viscous loss in the
    roller bearings and contacts then has the Rayleigh function
    ``D = b_roller / 2 sum_i w_i^2``, and its generalised forces are ``-dD/du``:

        F1 = 0
        F2 = -b_roller (4 u2 + 2 (rho2 - rho1) Omega)
        F3 = -b_roller (2 (rho2 - rho1) u2 + 2 (rho1^2 + rho2^2) Omega)

    Pure forward motion spins no roller, which is what tells this loss from the axle's
    ``b`` (which acts on every wheel rate alike).
    """
    u2, om = u[..., 1], u[..., 2]
    d = p.rho2 - p.rho1
    return p.b_roller * jnp.stack(
        [jnp.zeros_like(u2 * d), -(4.0 * u2 + 2.0 * d * om), -(2.0 * d * u2 + 2.0 * (p.rho1**2 + p.rho2**2) * om)],
        axis=-1,
    )


def _coefficients(p: Params):
    m = total_mass(p)
    k = wheel_inertia_ratio(p)
    d = p.rho1 - p.rho2
    return m, k, d


def _inertia(p: Params):
    """m, k, d and the body mass matrix's entries A1, A2, e, Jz (module docstring)."""
    m, k, d = _coefficients(p)
    A1 = m + 4.0 * k
    A2 = m + 4.0 * k * p.k_y**2
    e = 2.0 * (p.m1 + k * (p.k_y * p.k_psi)) * d
    return m, k, d, A1, A2, e, yaw_inertia(p)


def accelerations_inertial(p: Params, psi, v, torques):
    """World accelerations (x'', y'', psi'') from the reduced equations (2.43)-(2.45).

    With ``s = sin psi``, ``c = cos psi``, ``A = m + 4k``, ``e = 2 (m1 + k) d`` the paper's
    equations are the linear system

        A x''           + e s psi''  = -4k y' psi' - 2 m1 psi'^2 c d
                                       + (c + s)/R (M1 + M4) + (c - s)/R (M2 + M3)    (2.43)
        A y''           - e c psi''  =  4k x' psi' - 2 m1 psi'^2 s d
                                       - (c - s)/R (M1 + M4) + (c + s)/R (M2 + M3)    (2.44)
        e s x'' - e c y'' + Jz psi'' = -2k d psi' (x' c + y' s)
                                       + L2/R (M2 - M1) + L1/R (M4 - M3)              (2.45)

    solved here in closed form (eliminate x'', y'' from (2.45)).  ``torques`` are the
    torques acting on the wheels, friction already included by the caller if wanted; the
    rollers' loss (:func:`roller_forces`, rotated into world axes) is added to the right
    sides here.

    With the rollers' kinematic factors (module docstring) the translational inertia is
    ``A1 = m + 4k`` along the body x axis and ``A2 = m + 4k k_y^2`` across it, so the
    top-left block is ``Rot(psi) diag(A1, A2) Rot(psi)^T``; e and Jz take their factors;
    the right sides gain ``g (-s, c, 0)`` with ``g = 4k (k_y^2 - 1) psi' u1 + (k_y - 1) F2``
    (u1 = x' c + y' s, F2 = (-M1 + M2 + M3 - M4) / R), the term ``-2k d psi' u1`` of (2.45)
    becomes ``-2k k_y k_psi d psi' u1`` and its torque term is multiplied by k_psi.  The
    solve uses ``(Rot diag(A1, A2) Rot^T)^-1 q = q / A1 + (1/A2 - 1/A1) (n . q) n`` with
    ``n = (-s, c)``; at k = 1 each added term is an exact zero.
    """
    m, k, d, A, A2, e, Jz = _inertia(p)
    c, s = jnp.cos(psi), jnp.sin(psi)
    xd, yd, psid = v[..., 0], v[..., 1], v[..., 2]
    M1, M2, M3, M4 = (torques[..., i] for i in range(4))
    R = p.R
    L1 = p.l + p.rho1
    L2 = p.l + p.rho2
    u1 = xd * c + yd * s
    r1 = -4.0 * k * yd * psid - 2.0 * p.m1 * psid**2 * c * d + ((c + s) * (M1 + M4) + (c - s) * (M2 + M3)) / R
    r2 = 4.0 * k * xd * psid - 2.0 * p.m1 * psid**2 * s * d + (-(c - s) * (M1 + M4) + (c + s) * (M2 + M3)) / R
    r3 = -2.0 * k * (p.k_y * p.k_psi) * d * psid * u1 + (L2 * (M2 - M1) + L1 * (M4 - M3)) * p.k_psi / R
    g = 4.0 * k * (p.k_y**2 - 1.0) * psid * u1 + (p.k_y - 1.0) * (-M1 + M2 + M3 - M4) / R
    r1 = r1 - s * g
    r2 = r2 + c * g
    Q = roller_forces(p, jnp.stack([c * xd + s * yd, -s * xd + c * yd, psid], axis=-1))
    r1 = r1 + c * Q[..., 0] - s * Q[..., 1]
    r2 = r2 + s * Q[..., 0] + c * Q[..., 1]
    r3 = r3 + Q[..., 2]
    # Row 3 minus b^T N^-1 (rows 1, 2), b = (e s, -e c): (Jz - e^2 / A2) psi'' = ...
    psidd = (r3 - e * (s * r1 - c * r2) / A2) / (Jz - e**2 / A2)
    q1 = r1 - e * s * psidd
    q2 = r2 + e * c * psidd
    across = (1.0 / A2 - 1.0 / A) * (c * q2 - s * q1)
    xdd = q1 / A - s * across
    ydd = q2 / A + c * across
    return jnp.stack([xdd, ydd, psidd], axis=-1)


def accelerations_body(p: Params, u, torques):
    """Body accelerations (u1', u2', Omega') from the body-frame form (model-notes section 4).

        (m + 4k) u1'                   =  m Omega u2 - 2 m1 d Omega^2 + F1
        (m + 4k) u2' - 2 (m1 + k) d Omega' = -m Omega u1 + F2
        Jz Omega'    - 2 (m1 + k) d u2'    =  2 m1 d Omega u1 + F3

    with F from :func:`generalized_forces` plus :func:`roller_forces`.  This is
    (2.43)-(2.45) rotated by psi; both forms give the same trajectories.  With the rollers'
    kinematic factors the left sides are ``A1 u1'`` and ``A2 u2' - e Omega'``,
    ``Jz Omega' - e u2'`` (module docstring); the right sides keep their form.
    """
    m, k, d, A1, A2, e, Jz = _inertia(p)
    u1, u2, om = u[..., 0], u[..., 1], u[..., 2]
    F = generalized_forces(p, torques) + roller_forces(p, u)
    g1 = m * om * u2 - 2.0 * p.m1 * d * om**2 + F[..., 0]
    g2 = -m * om * u1 + F[..., 1]
    g3 = 2.0 * p.m1 * d * om * u1 + F[..., 2]
    return _solve_body(A1, A2, e, Jz, g1, g2, g3)


def _solve_body(A1, A2, e, Jz, g1, g2, g3):
    # [[A2, -e], [-e, Jz]] (u2', Omega') = (g2, g3), and A1 u1' = g1.
    det = A2 * Jz - e**2
    return jnp.stack([g1 / A1, (Jz * g2 + e * g3) / det, (e * g2 + A2 * g3) / det], axis=-1)


def accelerations_holonomized(p: Params, u, torques):
    """Body accelerations of the "holonomized" model (the paper's section 4 comparison).

    Substituting ``R phidot = W u`` into (2.42) first gives the psi-free kinetic energy
    ``T = 1/2 u^T M_b u`` (:func:`body_mass_matrix`), and the Lagrange (Euler-Poincare)
    equations of a rigid body on SE(2) with that inertia:

        (m + 4k) u1'                     =  (m + 4k) Omega u2 - 2 (m1 + k) d Omega^2 + F1
        (m + 4k) u2' - 2 (m1 + k) d Omega' = -(m + 4k) Omega u1 + F2
        Jz Omega'    - 2 (m1 + k) d u2'    =  2 (m1 + k) d Omega u1 + F3

    They differ from :func:`accelerations_body` by the k-terms (the wheels' spin inertia
    seen through the constraint forces): ``4k Omega u2 - 2 k d Omega^2``, ``-4k Omega u1``,
    ``2k d Omega u1``.  In world coordinates the -4k y' psi' and +4k x' psi' of
    (2.46)-(2.47) vanish.  All vanish for pure translation (Omega = 0); for pure rotation
    about C (u1 = u2 = 0) they vanish when d = 0.

    With the rollers' kinematic factors the locked inertia is ``M_b`` of
    :func:`body_mass_matrix` (A1 along, A2 across) and the right sides are
    ``ad*_u (M_b u)``: ``A2 Omega u2 - e Omega^2``, ``-A1 Omega u1``,
    ``e Omega u1 + (A1 - A2) u1 u2``.
    """
    m, k, d, A1, A2, e, Jz = _inertia(p)
    u1, u2, om = u[..., 0], u[..., 1], u[..., 2]
    F = generalized_forces(p, torques) + roller_forces(p, u)
    g1 = A2 * om * u2 - e * om**2 + F[..., 0]
    g2 = -A1 * om * u1 + F[..., 1]
    g3 = e * om * u1 + F[..., 2] + (A1 - A2) * u1 * u2
    return _solve_body(A1, A2, e, Jz, g1, g2, g3)


def body_mass_matrix(p: Params):
    """M_b, shape (..., 3, 3), with kinetic energy (2.42) = 1/2 u^T M_b u on the constraints.

    ``M_b = [[m + 4k, 0, 0], [0, m + 4k, -2 (m1 + k) d], [0, -2 (m1 + k) d, Jz]]``; with the
    rollers' kinematic factors ``M_c + k K W^T W K``: ``[[A1, 0, 0], [0, A2, -e], [0, -e, Jz]]``
    (module docstring).
    """
    m, k, d, A1, A2, e, Jz = _inertia(p)
    z = jnp.zeros_like(jnp.asarray(A1 + A2 + e + Jz))
    rows = [[A1 + z, z, z], [z, A2 + z, -e + z], [z, -e + z, Jz + z]]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def kinetic_energy(p: Params, u):
    """Kinetic energy (2.42) of chassis and wheels, constraints satisfied, from body velocity u.

    ``T = 1/2 (m + 4k)(u1^2 + u2^2) + 1/2 Jz Omega^2 - 2 (m1 + k) d u2 Omega``; with the
    rollers' kinematic factors ``1/2 u^T M_b u`` (:func:`body_mass_matrix`), which is the
    chassis' energy plus ``J1/2 sum_i phidot_i^2`` at the scaled wheel rates.
    """
    m, k, d, A1, A2, e, Jz = _inertia(p)
    u1, u2, om = u[..., 0], u[..., 1], u[..., 2]
    return 0.5 * A1 * (u1**2 + u2**2) + 0.5 * (A2 - A1) * u2**2 + 0.5 * Jz * om**2 - e * u2 * om


def accelerations(p: Params, state, torques, model: str = "nonholonomic", form: str = "body"):
    """World accelerations (x'', y'', psi'') for a :class:`~mecanum_jax.State` and torques.

    Friction is applied from the wheel rates the constraints give.  ``model`` is
    ``"nonholonomic"`` (the paper's) or ``"holonomized"``; ``form`` picks which equations
    evaluate the non-holonomic model, ``"body"`` (model-notes 4) or ``"inertial"``
    ((2.43)-(2.45)); the answers agree to rounding.
    """
    psi = state.pose[..., 2]
    v = state.velocity
    u = world_to_body(psi, v)
    M = effective_torques(p, torques, wheel_rates_from_body(p, u))
    if model == "nonholonomic" and form == "inertial":
        return accelerations_inertial(p, psi, v, M)
    if model == "nonholonomic" and form == "body":
        ud = accelerations_body(p, u, M)
    elif model == "holonomized":
        ud = accelerations_holonomized(p, u, M)
    else:
        raise ValueError(f"unknown model {model!r} / form {form!r}; models: {MODELS}")
    # d/dt (Rot(psi) u) = Rot(psi) u' + Omega Rot(psi) (-u2, u1)
    om = u[..., 2]
    rot = body_to_world(psi, ud)
    turn = body_to_world(psi, jnp.stack([-u[..., 1], u[..., 0], jnp.zeros_like(om)], axis=-1))
    return rot + om[..., None] * turn


def body_frame_acceleration(p: Params, u, torques):
    """Acceleration of the reference point in body axes (..., 2): what an accelerometer
    mounted there reads, gravity removed, from body velocity ``u`` (..., 3) under wheel
    ``torques`` (friction applied from the wheel rates).

    The world acceleration is ``d/dt (Rot(psi) u) = Rot(psi) (u' + Omega (-u2, u1))``, so
    in body axes it is ``(u1' - Omega u2, u2' + Omega u1)``, with ``u'`` from the body form
    (model-notes section 4): no trigonometry needed.
    """
    ud = accelerations_body(p, u, effective_torques(p, torques, wheel_rates_from_body(p, u)))
    om = u[..., 2]
    return jnp.stack([ud[..., 0] - om * u[..., 1], ud[..., 1] + om * u[..., 0]], axis=-1)
