"""The rollers' kinematic factors k_y, k_psi (R phidot = W diag(1, k_y, k_psi) u).

Against references written here from the scaled constraint alone: the 7-coordinate
Lagrange equations with multipliers (no reduced equations), an independent DOP853
integration of them, the work-energy balance with the wheels' spin energy at the scaled
rates, and a frozen copy of the code before the factors existed (k = 1 is that model to
the last bit).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import pv, random_params
from scipy.integrate import solve_ivp

import mecanum_jax as mj
import mecanum_jax.integrate as integrate_module

SIGMA = np.array([-1.0, 1.0, 1.0, -1.0])  # sign of u2 in (2.13)-(2.16)


def _arms(q):
    L1, L2 = q["l"] + q["rho1"], q["l"] + q["rho2"]
    return np.array([-L2, L2, -L1, L1])  # coefficient of Omega in (2.13)-(2.16)


def scaled_rows(p, psi):
    """Constraint rows F (4, 7), F @ (x', y', psi', phi') = 0, of R phidot_i = u1 + sigma_i
    k_y u2 + a_i k_psi Omega with u1 = c x' + s y', u2 = -s x' + c y'; and dF / dpsi."""
    q = pv(p)
    s, c = np.sin(psi), np.cos(psi)
    ky, kp = q["k_y"], q["k_psi"]
    F = np.zeros((4, 7))
    dF = np.zeros((4, 7))
    for i in range(4):
        F[i, 0] = -(c - SIGMA[i] * ky * s)
        F[i, 1] = -(s + SIGMA[i] * ky * c)
        F[i, 2] = -_arms(q)[i] * kp
        F[i, 3 + i] = q["R"]
        dF[i, 0] = s + SIGMA[i] * ky * c
        dF[i, 1] = -c + SIGMA[i] * ky * s
    return F, dF


def chassis_mass(p, psi):
    """The chassis' (with the wheels' masses and J2) 3x3 world mass matrix of (2.42)."""
    q = pv(p)
    m1, d = q["m1"], q["rho1"] - q["rho2"]
    s, c = np.sin(psi), np.cos(psi)
    M3 = np.zeros((3, 3))
    M3[0, 0] = M3[1, 1] = q["m0"] + 4 * m1
    M3[2, 2] = q["J0"] + m1 * (2 * q["rho1"] ** 2 + 2 * q["rho2"] ** 2 + 4 * q["l"] ** 2) + 4 * q["J2"]
    M3[0, 2] = M3[2, 0] = 2 * m1 * s * d
    M3[1, 2] = M3[2, 1] = -2 * m1 * c * d
    dM3 = np.zeros((3, 3))
    dM3[0, 2] = dM3[2, 0] = 2 * m1 * c * d
    dM3[1, 2] = dM3[2, 1] = 2 * m1 * s * d
    return M3, dM3


def kkt_accelerations(p, psi, v, M):
    """(x'', y'', psi'') of the 7-coordinate Lagrange equations with multipliers under the
    scaled constraints; M the wheel torques (friction included by the caller)."""
    q = pv(p)
    M3, dM3 = chassis_mass(p, psi)
    M7 = np.zeros((7, 7))
    M7[:3, :3] = M3
    M7[3:, 3:] = q["J1"] * np.eye(4)
    dM7 = np.zeros((7, 7))
    dM7[:3, :3] = dM3
    F, dF = scaled_rows(p, psi)
    phid = -(F[:, :3] @ v) / np.diag(F[:, 3:])
    qd = np.concatenate([v, phid])
    dTdq = np.zeros(7)
    dTdq[2] = 0.5 * qd @ dM7 @ qd
    Q = np.concatenate([np.zeros(3), M])
    kkt = np.block([[M7, -F.T], [F, np.zeros((4, 4))]])
    rhs = np.concatenate([Q - dM7 @ qd * v[2] + dTdq, -(dF @ qd) * v[2]])
    return np.linalg.solve(kkt, rhs)[:3], phid


def _factored(rng, friction=False, **extra):
    return random_params(rng, friction=friction).replace(
        k_y=rng.uniform(1.05, 1.3), k_psi=rng.uniform(0.8, 0.95), **extra
    )


@pytest.mark.parametrize("seed", range(3))
def test_reduced_equations_match_the_lagrange_projection_of_the_scaled_constraint(seed):
    rng = np.random.default_rng(100 + seed)
    p = _factored(rng)
    psi = rng.uniform(-np.pi, np.pi)
    v = rng.normal(size=3) * np.array([1.0, 1.0, 2.0])
    M = rng.normal(size=4)
    ref, phid = kkt_accelerations(p, psi, v, M)
    state = mj.State(jnp.array([0.3, -0.2, psi]), jnp.asarray(v), jnp.zeros(4))
    for form in ("body", "inertial"):
        got = np.asarray(mj.accelerations(p, state, jnp.asarray(M), form=form))
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10, err_msg=form)
    # The kinematics: rates, the constraint rows, W K and the least-squares inverse.
    np.testing.assert_allclose(np.asarray(mj.wheel_rates_from_world(p, psi, jnp.asarray(v))), phid, rtol=1e-12)
    rows = np.asarray(mj.constraint_matrix(p, psi))  # the paper's rows 2 and 3 carry -R: same constraints
    np.testing.assert_allclose(rows * np.sign(rows[:, 3:].sum(1))[:, None], scaled_rows(p, psi)[0], atol=1e-15)
    u = np.asarray(mj.world_to_body(psi, jnp.asarray(v)))
    np.testing.assert_allclose(np.asarray(mj.wheel_matrix(p)) @ u / float(p.R), phid, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(mj.body_velocity_from_wheel_rates(p, jnp.asarray(phid))), u, rtol=1e-12)
    # The factors matter here: the paper's model gives other accelerations.
    plain = np.asarray(mj.accelerations(p.replace(k_y=1.0, k_psi=1.0), state, jnp.asarray(M)))
    assert np.max(np.abs(plain - ref)) > 1e-3 * np.max(np.abs(ref))


def test_energy_balance_and_dop853_with_factors():
    """Work-energy with friction and the rollers' loss at k != 1 (E with the wheels' spin
    energy J1/2 sum phidot^2 at the scaled rates), and the trajectory against DOP853 of the
    Lagrange equations with multipliers."""
    rng = np.random.default_rng(7)
    p = _factored(rng, friction=True, omega_s=1.0, b_roller=0.5)
    q = pv(p)
    pieces, piece_len, dt = 6, 100, 2e-3
    torques = np.repeat(rng.normal(scale=0.6, size=(pieces, 4)), piece_len, axis=0)
    x0 = mj.State(jnp.array([0.1, -0.2, 0.3]), jnp.array([0.2, -0.1, 0.5]), jnp.zeros(4))
    traj = mj.simulate(p, x0, torques, dt)

    # Energy: chassis from its world mass matrix, wheels from the typed-in scaled rates.
    pose, vel = np.asarray(traj.pose), np.asarray(traj.velocity)
    E, phid = [], []
    for psi, v in zip(pose[:, 2], vel):
        M3, _ = chassis_mass(p, psi)
        F, _ = scaled_rows(p, psi)
        r = -(F[:, :3] @ v) / q["R"]
        phid.append(r)
        E.append(0.5 * v @ M3 @ v + 0.5 * q["J1"] * r @ r)
    E, phid = np.array(E), np.array(phid)
    # (The body form carries the heading as a unit complex number beside psi: ~1e-8 apart.)
    np.testing.assert_allclose(np.asarray(traj.wheel_rates), phid, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(np.asarray(mj.kinetic_energy(p, traj.body_velocity)), E, rtol=1e-7)
    work = np.concatenate([[0.0], np.cumsum(np.sum(torques * np.diff(np.asarray(traj.wheel_angles), axis=0), axis=1))])
    u = np.asarray(traj.body_velocity)
    sideways = np.stack([u[:, 1] + x * u[:, 2] for x in (q["rho2"], q["rho2"], -q["rho1"], -q["rho1"])], axis=1)
    power = np.sum((q["b"] * phid + q["tau_c"] * np.tanh(phid / q["omega_s"])) * phid, axis=1)
    power = power + q["b_roller"] * np.sum(sideways**2, axis=1)
    loss = np.zeros_like(power)
    for i in range(0, len(power) - 2, 2):  # Simpson over each pair of intervals
        loss[i + 2] = loss[i] + dt / 3 * (power[i] + 4 * power[i + 1] + power[i + 2])
    even = slice(0, len(E), 2)
    assert loss[even][-1] > 0.05 * np.ptp(E)  # the losses matter
    np.testing.assert_allclose((E - E[0])[even], (work - loss)[even], atol=1e-5 * loss[even][-1])

    # DOP853 of the 7-coordinate equations, piece by piece (restarting at each torque switch).
    def rhs(M):
        def f(t, y):
            F, _ = scaled_rows(p, y[2])
            r = -(F[:, :3] @ y[3:6]) / q["R"]
            Meff = M - q["b"] * r - q["tau_c"] * np.tanh(r / q["omega_s"])
            acc, _ = kkt_accelerations(p, y[2], y[3:6], Meff)
            # The rollers' loss: forces -b_roller w_i along body y at each wheel centre.
            c, s = np.cos(y[2]), np.sin(y[2])
            ub = np.array([c * y[3] + s * y[4], -s * y[3] + c * y[4], y[5]])
            w = ub[1] + np.array([q["rho2"], q["rho2"], -q["rho1"], -q["rho1"]]) * ub[2]
            Fy = -q["b_roller"] * w.sum()
            Mz = -q["b_roller"] * (w * np.array([q["rho2"], q["rho2"], -q["rho1"], -q["rho1"]])).sum()
            # Their accelerations through the same KKT system (it is linear in the forces).
            return np.concatenate([y[3:6], acc + _extra(p, y[2], np.array([-s * Fy, c * Fy, Mz])), r])

        return f

    y = np.concatenate([np.asarray(x0.pose), np.asarray(x0.velocity), np.zeros(4)])
    ref = [y.copy()]
    for i in range(pieces):
        t0 = i * piece_len * dt
        t_eval = t0 + dt * np.arange(1, piece_len + 1)
        sol = solve_ivp(
            rhs(torques[i * piece_len]), (t0, t_eval[-1]), y, method="DOP853", rtol=1e-11, atol=1e-12, t_eval=t_eval
        )
        assert sol.success
        ref.extend(sol.y.T)
        y = sol.y[:, -1]
    ref = np.array(ref)
    assert np.ptp(ref[:, 2]) > 0.2  # it turns
    np.testing.assert_allclose(pose, ref[:, :3], atol=1e-8)
    np.testing.assert_allclose(np.asarray(traj.wheel_angles), ref[:, 6:], atol=1e-7)


def _extra(p, psi, Qw):
    """Accelerations from world generalised forces Qw on (x, y, psi) alone, through the KKT
    system at zero velocity terms: the difference of two solves (the system is linear in Q)."""
    q = pv(p)
    M3, _ = chassis_mass(p, psi)
    M7 = np.zeros((7, 7))
    M7[:3, :3] = M3
    M7[3:, 3:] = q["J1"] * np.eye(4)
    F, _ = scaled_rows(p, psi)
    kkt = np.block([[M7, -F.T], [F, np.zeros((4, 4))]])
    return np.linalg.solve(kkt, np.concatenate([Qw, np.zeros(8)]))[:3]


# A frozen copy of the body form as it was before the kinematic factors (commit 4c9c684):
# wheel_rates_from_body, effective_torques, generalized_forces, roller_forces,
# accelerations_body / accelerations_holonomized and yaw_inertia, operation for operation.
def _frozen_derivative(p, carry, torques, model, form):
    assert form == "body"
    _, vel, _, heading = carry
    u1, u2, om = vel[..., 0], vel[..., 1], vel[..., 2]
    L1, L2 = p.l + p.rho1, p.l + p.rho2
    phidot = jnp.stack([u1 - u2 - L2 * om, u1 + u2 + L2 * om, u1 + u2 - L1 * om, u1 - u2 + L1 * om], axis=-1) / p.R
    M = torques - (p.b * phidot + p.tau_c * jnp.tanh(phidot / p.omega_s))
    M1, M2, M3, M4 = (M[..., i] for i in range(4))
    F = jnp.stack([M1 + M2 + M3 + M4, -M1 + M2 + M3 - M4, L2 * (M2 - M1) + L1 * (M4 - M3)], axis=-1) / p.R
    dr = p.rho2 - p.rho1
    F = F + p.b_roller * jnp.stack(
        [jnp.zeros_like(u2 * dr), -(4.0 * u2 + 2.0 * dr * om), -(2.0 * dr * u2 + 2.0 * (p.rho1**2 + p.rho2**2) * om)],
        axis=-1,
    )
    m = p.m0 + 4.0 * p.m1
    k = p.J1 / p.R**2
    d = p.rho1 - p.rho2
    A = m + 4.0 * k
    e = 2.0 * (p.m1 + k) * d
    JC = p.J0 + 4.0 * p.J2 + 2.0 * p.m1 * (p.rho1**2 + p.rho2**2 + 2.0 * p.l**2)
    Jz = JC + 2.0 * k * ((p.l + p.rho1) ** 2 + (p.l + p.rho2) ** 2)
    if model == "nonholonomic":
        g1 = m * om * u2 - 2.0 * p.m1 * d * om**2 + F[..., 0]
        g2 = -m * om * u1 + F[..., 1]
        g3 = 2.0 * p.m1 * d * om * u1 + F[..., 2]
    else:
        g1 = A * om * u2 - e * om**2 + F[..., 0]
        g2 = -A * om * u1 + F[..., 1]
        g3 = e * om * u1 + F[..., 2]
    det = A * Jz - e**2
    acc = jnp.stack([g1 / A, (Jz * g2 + e * g3) / det, (e * g2 + A * g3) / det], axis=-1)
    omega = vel[..., 2:]
    turn = jnp.concatenate([-heading[..., 1:], heading[..., :1]], axis=-1) * omega
    return integrate_module._rotate(heading, vel), acc, phidot, turn


def _frozen_wheel_rates(p, u):
    u1, u2, om = u[..., 0], u[..., 1], u[..., 2]
    L1, L2 = p.l + p.rho1, p.l + p.rho2
    return jnp.stack([u1 - u2 - L2 * om, u1 + u2 + L2 * om, u1 + u2 - L1 * om, u1 - u2 + L1 * om], axis=-1) / p.R


def test_unit_factors_are_the_model_before_them_bit_for_bit(monkeypatch):
    rng = np.random.default_rng(3)
    p = random_params(rng, friction=True).replace(b_roller=0.3)
    assert p.k_y == 1.0 and p.k_psi == 1.0  # the defaults
    torques = jnp.asarray(np.repeat(rng.normal(scale=0.6, size=(5, 4)), 20, axis=0))

    def run(model, params=p):  # a fresh function each time: traced again, with what the module holds now
        x0 = mj.State(jnp.array([0.1, -0.2, 0.3]), jnp.array([0.4, -0.3, 0.8]), jnp.zeros(4))
        return jax.jit(lambda p, x0, t: mj.simulate(p, x0, t, 0.01, model=model))(params, x0, torques)

    now = {model: run(model) for model in ("nonholonomic", "holonomized")}
    # A factor just off 1 changes the last bits: the comparison below can fail.
    off = run("nonholonomic", p.replace(k_y=1.0 + 2**-40))
    monkeypatch.setattr(integrate_module, "_derivative", _frozen_derivative)
    monkeypatch.setattr(integrate_module, "wheel_rates_from_body", _frozen_wheel_rates)
    for model, traj in now.items():
        before = run(model)
        for name in ("pose", "velocity", "body_velocity", "wheel_angles", "wheel_rates"):
            np.testing.assert_array_equal(
                np.asarray(getattr(traj, name)), np.asarray(getattr(before, name)), err_msg=name
            )
        assert np.ptp(np.asarray(traj.pose[:, 2])) > 0.1  # it turns: the yaw terms are exercised
        if model == "nonholonomic":
            assert np.any(np.asarray(off.pose) != np.asarray(before.pose))


def test_locked_axle_circle_with_factors():
    """Rear wheels locked: C runs on a circle of radius (l + rho1) k_psi / k_y at the yaw rate
    R phidot / (k_psi (2l + rho1 + rho2)), as the scaled constraints integrated say."""
    p = mj.nexus_params(rho1=0.15, k_y=1.2, k_psi=0.9)
    phidot = 6.0
    t = np.linspace(0.0, 1.0, 11)
    closed = mj.locked_axle_motion(p, phidot, t)
    rates = jnp.asarray(closed.wheel_rates)
    u = np.asarray(mj.body_velocity_from_wheel_rates(p, rates))
    # Locked rear wheels and the front ones at -phidot, phidot: consistent, so W K u = R phidot.
    np.testing.assert_allclose(np.asarray(mj.wheel_rates_from_body(p, jnp.asarray(u))), np.asarray(rates), atol=1e-12)
    assert float(closed.psidot) == pytest.approx(u[2], rel=1e-12)
    assert float(closed.radius) == pytest.approx(np.hypot(u[0], u[1]) / abs(u[2]), rel=1e-12)
    assert float(closed.radius) == pytest.approx((0.18 + 0.15) * 0.9 / 1.2, rel=1e-12)


@pytest.mark.ci_study  # two whole fits of a 23 s run (about a minute on 2 cores): CI runs it
def test_encoders_stay_in_the_fit_where_they_agree_within_a_freed_k_y():
    """A run the model made with k_y = 1.03, so the factor is all that differs from the
    fit's model.  With the factors held at 1 (``--kinematic-factors held``) the encoders
    disagree with the pose and are left out.  With the defaults the fit leaves them out
    first, then, as the model cannot follow the run, frees the factors, which the data
    support: the encoders agree again and are back in, the model follows the whole run
    (single shooting), the pose's warning is gone, and k_y's interval holds 1.03."""
    import sys
    from pathlib import Path

    from identification.fit.problem import DEFAULT_FREE
    from identification.fit.run import fit_run

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "datasets"))
    try:
        import generate
    finally:
        sys.path.pop(0)
    truth = generate.NEXUS_RUN_TRUTH.replace(k_y=1.03)
    short = generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)]  # 23 s: every kind of motion once
    run = generate.nexus_run(seed=7, waypoints=short, truth=truth)
    held = fit_run(run, kinematic_factors="held")
    assert not held.streams["phi"]["used"] and "k_y" not in held.free, held.streams["phi"]
    free = fit_run(run)
    assert free.converged and free.streams["phi"]["used"], free.streams["phi"]
    assert any("they are back in the fit" in d["text"] for d in free.decisions), free.decisions
    assert free.shooting == "single" and not free.warnings, (free.shooting, free.warnings)
    lo, hi = free.ci95["k_y"]
    assert lo <= 1.03 <= hi, (lo, hi)
    for name in DEFAULT_FREE:
        assert abs(free.estimates[name] - run.truth[name]) < 3 * free.std[name], name


@pytest.mark.ci_study  # a whole multiple-shooting fit of a 23 s run (about 25 s on 2 cores): CI runs it
def test_the_fit_holds_the_factors_where_the_data_do_not_ask_for_them(monkeypatch):
    """The likelihood-ratio test's other side: on a run the model made (k = 1), told that
    the model cannot follow the whole run (so that the kinematic stage runs), the factors
    are freed, lower the cost by no more than a vehicle whose factors are 1 gives, and are
    held at 1 again; the decision says so.  (On MuJoCo recordings they stay free:
    tests/test_mismatch.py.)"""
    import sys
    from pathlib import Path

    from identification.fit import procedure
    from identification.fit.run import fit_run

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "datasets"))
    try:
        import generate
    finally:
        sys.path.pop(0)
    run = generate.nexus_run(seed=7, waypoints=generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)])
    monkeypatch.setattr(procedure, "_whole_run", lambda state: False)
    res = fit_run(run, roller_loss="held")
    kinematic = [d["text"] for d in res.decisions if d["stage"] == "kinematic"]
    assert len(kinematic) == 1 and "so they are held at 1" in kinematic[0], kinematic
    drop = float(kinematic[0].split("lower the cost by ")[1].split(" ")[0])
    assert 0 <= drop <= procedure.KINEMATIC_TEST, kinematic
    assert "k_y" not in res.free and res.converged
