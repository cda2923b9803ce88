"""The equations of motion against independent references (model-notes sections 1, 4, 5)."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import constraint_rows_numpy, inertial_rhs_numpy, pv, random_params

import mecanum_jax as mj


def lagrange_multiplier_accelerations(p, psi, v, M):
    """Solve the 7-coordinate Lagrange equations with multipliers (2.34)-(2.41) numerically.

    Kinetic energy (2.42) as a psi-dependent mass matrix, constraints (2.13)-(2.16), and the
    KKT system [[M7, -F^T], [F, 0]] (q'', lambda) = (Q - M7' psi' q' + dT/dq, -F' psi' q').
    Nothing here uses the reduced equations.
    """
    q = pv(p)
    m0, m1, J0, J1, J2 = q["m0"], q["m1"], q["J0"], q["J1"], q["J2"]
    d = q["rho1"] - q["rho2"]
    s, c = np.sin(psi), np.cos(psi)
    M7 = np.zeros((7, 7))
    M7[0, 0] = M7[1, 1] = m0 + 4 * m1
    M7[2, 2] = J0 + m1 * (2 * q["rho1"] ** 2 + 2 * q["rho2"] ** 2 + 4 * q["l"] ** 2) + 4 * J2
    M7[0, 2] = M7[2, 0] = 2 * m1 * s * d
    M7[1, 2] = M7[2, 1] = -2 * m1 * c * d
    M7[3:, 3:] = J1 * np.eye(4)
    dM7 = np.zeros((7, 7))  # d M7 / d psi
    dM7[0, 2] = dM7[2, 0] = 2 * m1 * c * d
    dM7[1, 2] = dM7[2, 1] = 2 * m1 * s * d
    F = constraint_rows_numpy(p, psi)
    # d F / d psi: (c + s) -> (c - s), (c - s) -> -(c + s) in the first two columns.
    dF = np.zeros_like(F)
    dF[:, :2] = np.array(
        [
            [-(c - s), -(c + s)],
            [-(c + s), c - s],
            [-(c + s), c - s],
            [-(c - s), -(c + s)],
        ]
    )
    phid = -(F[:, :3] @ v) / np.diag(F[:, 3:])
    qd = np.concatenate([v, phid])
    assert np.allclose(F @ qd, 0, atol=1e-12)
    Q = np.concatenate([np.zeros(3), M])
    dTdq = np.zeros(7)
    dTdq[2] = 0.5 * qd @ dM7 @ qd
    kkt = np.block([[M7, -F.T], [F, np.zeros((4, 4))]])
    rhs = np.concatenate([Q - dM7 @ qd * v[2] + dTdq, -(dF @ qd) * v[2]])
    sol = np.linalg.solve(kkt, rhs)
    return sol[:3]


@pytest.mark.parametrize("seed", range(5))
def test_printed_reduced_equations_match_lagrange_projection(seed):
    rng = np.random.default_rng(seed)
    p = random_params(rng)
    assert abs(p.rho1 - p.rho2) > 1e-3
    psi = rng.uniform(-np.pi, np.pi)
    v = rng.normal(size=3) * np.array([1.0, 1.0, 2.0])
    M = rng.normal(size=4)
    ref = lagrange_multiplier_accelerations(p, psi, v, M)
    printed = np.asarray(mj.accelerations_inertial(p, psi, jnp.asarray(v), jnp.asarray(M)))
    np.testing.assert_allclose(printed, ref, rtol=1e-10, atol=1e-10)
    # And our transcription agrees with a plain-numpy one of the printed equations.
    np.testing.assert_allclose(printed, inertial_rhs_numpy(p, psi, v, M), rtol=1e-12, atol=1e-12)
    # The body form, rotated back, gives the same world accelerations.
    state = mj.State(jnp.array([0.3, -0.2, psi]), jnp.asarray(v), jnp.zeros(4))
    body = np.asarray(mj.accelerations(p, state, jnp.asarray(M), form="body"))
    np.testing.assert_allclose(body, ref, rtol=1e-10, atol=1e-10)


def test_equal_rho_reduces_to_2_46_2_48():
    rng = np.random.default_rng(11)
    p = random_params(rng, equal_rho=True)
    q = pv(p)
    m = q["m0"] + 4 * q["m1"]
    k = q["J1"] / q["R"] ** 2
    rho = q["rho1"]
    JC = q["J0"] + 4 * (q["J2"] + q["m1"] * (q["l"] ** 2 + rho**2))  # the paper's J_C below (2.48)
    for _ in range(5):
        psi = rng.uniform(-np.pi, np.pi)
        xd, yd, pd = rng.normal(size=3)
        M1, M2, M3, M4 = rng.normal(size=4)
        s, c, R = np.sin(psi), np.cos(psi), q["R"]
        xdd = (-4 * k * yd * pd + (c + s) / R * (M1 + M4) + (c - s) / R * (M2 + M3)) / (m + 4 * k)
        ydd = (4 * k * xd * pd - (c - s) / R * (M1 + M4) + (c + s) / R * (M2 + M3)) / (m + 4 * k)
        pdd = (q["l"] + rho) / R * (M2 - M1 + M4 - M3) / (JC + 4 * k * (q["l"] + rho) ** 2)
        got = mj.accelerations_inertial(p, psi, jnp.array([xd, yd, pd]), jnp.array([M1, M2, M3, M4]))
        np.testing.assert_allclose(np.asarray(got), [xdd, ydd, pdd], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(float(mj.inertia_about_C(p)), JC, rtol=1e-14)


def test_body_mass_matrix_gives_kinetic_energy_2_42():
    rng = np.random.default_rng(3)
    p = random_params(rng)
    q = pv(p)
    psi = 0.7
    v = rng.normal(size=3)
    s, c = np.sin(psi), np.cos(psi)
    xd, yd, pd = v
    phid = -(constraint_rows_numpy(p, psi)[:, :3] @ v) / np.diag(constraint_rows_numpy(p, psi)[:, 3:])
    T = (
        0.5 * q["m0"] * (xd**2 + yd**2)
        + 0.5 * q["J0"] * pd**2
        + 0.5
        * q["m1"]
        * (
            4 * (xd**2 + yd**2)
            + (2 * q["rho1"] ** 2 + 2 * q["rho2"] ** 2 + 4 * q["l"] ** 2) * pd**2
            + 4 * xd * pd * s * (q["rho1"] - q["rho2"])
            + 4 * yd * pd * c * (q["rho2"] - q["rho1"])
        )
        + 0.5 * q["J1"] * np.sum(phid**2)
        + 2 * q["J2"] * pd**2
    )
    u = mj.world_to_body(psi, jnp.asarray(v))
    assert float(mj.kinetic_energy(p, u)) == pytest.approx(T, rel=1e-13)
    Mb = np.asarray(mj.body_mass_matrix(p))
    assert 0.5 * np.asarray(u) @ Mb @ np.asarray(u) == pytest.approx(T, rel=1e-13)


def test_holonomized_agrees_for_pure_translation_and_rotation_only():
    rng = np.random.default_rng(5)
    p = random_params(rng)  # rho1 != rho2
    M = jnp.asarray(rng.normal(size=4))
    # Pure translation (Omega = 0): identical accelerations whatever the torques.
    u = jnp.array([0.8, -0.5, 0.0])
    np.testing.assert_allclose(
        mj.accelerations_holonomized(p, u, M), mj.accelerations_body(p, u, M), rtol=1e-13, atol=1e-13
    )
    # Pure rotation about C: identical when rho1 = rho2 ...
    p_eq = random_params(rng, equal_rho=True)
    u = jnp.array([0.0, 0.0, 1.3])
    np.testing.assert_allclose(
        mj.accelerations_holonomized(p_eq, u, M), mj.accelerations_body(p_eq, u, M), rtol=1e-13, atol=1e-13
    )
    # ... and both at once: they differ by exactly the k-terms (gyroscopic terms).
    u = jnp.array([0.8, -0.5, 1.3])
    diff = np.asarray(mj.accelerations_holonomized(p, u, M) - mj.accelerations_body(p, u, M))
    k = p.J1 / p.R**2
    d = p.rho1 - p.rho2
    u1, u2, om = 0.8, -0.5, 1.3
    g = np.array([4 * k * om * u2 - 2 * k * d * om**2, -4 * k * om * u1, 2 * k * d * om * u1])
    Mb = np.asarray(mj.body_mass_matrix(p))
    np.testing.assert_allclose(diff, np.linalg.solve(Mb, g), rtol=1e-10)
    assert np.max(np.abs(diff)) > 1e-3


def test_holonomized_trajectories_match_and_differ():
    p = mj.nexus_params(rho1=0.2)
    x0 = mj.rest_state()
    for name in ("forward-right", "rotate-left"):
        torques = mj.paper_scenario(name, dt=0.01).torques
        a = mj.simulate(p, x0, torques, 0.01)
        b = mj.simulate(p, x0, torques, 0.01, model="holonomized")
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
    # Translation and rotation together: the paths part.
    torques = mj.paper_scenario("forward", dt=0.01).torques + mj.paper_scenario("rotate-left", dt=0.01).torques * 0.3
    a = mj.simulate(p, x0, torques, 0.01)
    b = mj.simulate(p, x0, torques, 0.01, model="holonomized")
    assert np.max(np.abs(np.asarray(a.pose - b.pose)[:, :2])) > 1e-3


def test_friction_torques_are_model_notes_section_6():
    p = mj.nexus_params(b=0.01, tau_c=0.05, omega_s=0.2)
    phid = jnp.array([-3.0, -0.1, 0.05, 4.0])
    got = np.asarray(mj.effective_torques(p, jnp.ones(4), phid))
    want = 1.0 - 0.01 * np.asarray(phid) - 0.05 * np.tanh(np.asarray(phid) / 0.2)
    np.testing.assert_allclose(got, want, rtol=1e-14)


def test_roller_loss_is_the_force_at_each_wheel_centre_against_its_sideways_speed():
    """roller_forces, from its Rayleigh function, against forces built point by point: at
    each wheel centre (x_i, y_i) a force -b_roller w_i along the body y axis, w_i that
    centre's sideways speed, as world forces and a moment about C on the left-hand side of
    (2.43)-(2.45) (its mass matrix, the torques' part from the 7-coordinate Lagrange solve).
    The body and the inertial form both agree."""
    rng = np.random.default_rng(11)
    p = random_params(rng).replace(b_roller=0.7)
    q = pv(p)
    psi = 0.4
    v = np.array([0.3, -0.5, 1.2])
    M = rng.normal(size=4)
    s, c = np.sin(psi), np.cos(psi)
    u = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])
    Q = np.zeros(3)
    for x_i in (q["rho2"], q["rho2"], -q["rho1"], -q["rho1"]):
        f = -0.7 * (u[1] + x_i * u[2])  # along body y, against the centre's sideways speed
        Q += np.array([-s * f, c * f, x_i * f])
    k = float(mj.wheel_inertia_ratio(p))
    A, e, Jz = float(mj.total_mass(p)) + 4 * k, 2.0 * (q["m1"] + k) * (q["rho1"] - q["rho2"]), float(mj.yaw_inertia(p))
    mass = np.array([[A, 0, e * s], [0, A, -e * c], [e * s, -e * c, Jz]])  # (2.43)-(2.45)
    torques_only = lagrange_multiplier_accelerations(p, psi, v, M)
    want = torques_only + np.linalg.solve(mass, Q)
    assert np.max(np.abs(want - torques_only)) > 1e-2  # the loss matters here
    got_inertial = np.asarray(mj.accelerations_inertial(p, psi, jnp.asarray(v), jnp.asarray(M)))
    state = mj.State(jnp.array([0.0, 0.0, psi]), jnp.asarray(v), jnp.zeros(4))
    got_body = np.asarray(mj.accelerations(p, state, jnp.asarray(M), form="body"))
    np.testing.assert_allclose(got_inertial, want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_body, want, rtol=1e-10, atol=1e-12)
    # Pure forward motion spins no roller: no force at all.
    np.testing.assert_array_equal(np.asarray(mj.roller_forces(p, jnp.array([1.5, 0.0, 0.0]))), 0.0)
