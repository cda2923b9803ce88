"""The RK4 rollout against an independent integration, convergence order and invariants."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import full_ode_numpy, pv, random_params
from scipy.integrate import solve_ivp

import mecanum_jax as mj


def piecewise_torques(rng, n_pieces, piece_len, scale=0.6):
    """Random torques constant over pieces of ``piece_len`` samples, shape (n_pieces * piece_len, 4)."""
    return np.repeat(rng.normal(scale=scale, size=(n_pieces, 4)), piece_len, axis=0)


@pytest.mark.parametrize("seed,friction", [(0, False), (1, True)])
def test_matches_solve_ivp_dop853(seed, friction):
    """Position error below 1e-8 m over 5 s at a 1 ms step (issue 2)."""
    rng = np.random.default_rng(seed)
    # omega_s = 1 rad/s: the default 0.1 rad/s makes tanh(phidot / omega_s) switch within a
    # few steps when a wheel reverses, which no fixed-step RK4 resolves to 1e-8.
    p = random_params(rng, friction=friction, omega_s=1.0)
    pieces, piece_len, dt = 25, 200, 1e-3  # torques change every 0.2 s
    torques = piecewise_torques(rng, pieces, piece_len)
    y0 = np.concatenate([[0.1, -0.2, 0.3], [0.2, -0.1, 0.5], np.zeros(4)])
    y0[6:] = 0.0
    x0 = mj.State(jnp.asarray(y0[:3]), jnp.asarray(y0[3:6]), jnp.zeros(4))
    traj = mj.simulate(p, x0, torques, dt, form="inertial")
    # Reference: DOP853 piece by piece, restarting at each torque switch (the ZOH jumps).
    y = y0.copy()
    ref = [y.copy()]
    for i in range(pieces):
        t0 = i * piece_len * dt
        t_eval = t0 + dt * np.arange(1, piece_len + 1)
        sol = solve_ivp(
            full_ode_numpy(p, torques[i * piece_len]),
            (t0, t_eval[-1]),
            y,
            method="DOP853",
            rtol=1e-11,
            atol=1e-12,
            t_eval=t_eval,
        )
        assert sol.success
        ref.extend(sol.y.T)
        y = sol.y[:, -1]
    ref = np.array(ref)
    assert np.max(np.abs(np.asarray(traj.pose[:, :2]) - ref[:, :2])) < 1e-8
    assert np.max(np.abs(np.asarray(traj.pose[:, 2]) - ref[:, 2])) < 1e-8
    assert np.max(np.abs(np.asarray(traj.wheel_angles) - ref[:, 6:])) < 1e-6
    # The run is not trivial: it moves, turns and the heading passes through a range.
    assert np.ptp(ref[:, 0]) > 0.2 and np.ptp(ref[:, 2]) > 0.5
    # The body form follows the same trajectory.
    body = mj.simulate(p, x0, torques, dt, form="body")
    np.testing.assert_allclose(body.pose, traj.pose, atol=1e-10)
    np.testing.assert_allclose(body.wheel_angles, traj.wheel_angles, atol=1e-9)
    np.testing.assert_allclose(body.velocity, traj.velocity, atol=1e-9)


@pytest.mark.parametrize("form", ["body", "inertial"])
def test_rk4_is_fourth_order(form):
    rng = np.random.default_rng(2)
    p = random_params(rng, friction=True, omega_s=2.0)  # smooth friction: see the test above
    torques = np.array([[0.5, -0.2, 0.8, 0.3], [-0.4, 0.6, 0.1, -0.7]])  # two 0.5 s intervals
    x0 = mj.State(jnp.array([0.0, 0.0, 0.2]), jnp.array([0.3, 0.1, 1.0]), jnp.zeros(4))
    ref = mj.simulate(p, x0, torques, 0.5, substeps=2048, form=form).pose[-1]
    steps = [16, 32, 64, 128]  # h = 31 ms ... 4 ms, in the asymptotic range
    errs = [
        float(jnp.max(jnp.abs(mj.simulate(p, x0, torques, 0.5, substeps=n, form=form).pose[-1] - ref))) for n in steps
    ]
    slope = -np.polyfit(np.log(steps), np.log(errs), 1)[0]
    assert 3.5 < slope < 4.5, (errs, slope)


def _energy_and_work(p, torques, dt, x0, substeps=1):
    traj = mj.simulate(p, x0, torques, dt, substeps=substeps)
    T = np.asarray(mj.kinetic_energy(p, traj.body_velocity))
    # Torques are constant over each interval, so their work is exactly M_i * delta phi_i.
    work = np.concatenate([[0.0], np.cumsum(np.sum(torques * np.diff(np.asarray(traj.wheel_angles), axis=0), axis=1))])
    return traj, T, work


def _simpson_cumulative(power, dt):
    """The integral of ``power`` from the first sample to every even one, by Simpson's rule
    over each pair of intervals (odd entries stay 0: compare at the even ones)."""
    loss = np.zeros_like(power)
    for i in range(0, len(power) - 2, 2):
        loss[i + 2] = loss[i] + dt / 3 * (power[i] + 4 * power[i + 1] + power[i + 2])
    return loss


def test_work_energy_without_friction():
    rng = np.random.default_rng(4)
    p = random_params(rng)
    torques = piecewise_torques(rng, 10, 50)
    x0 = mj.rest_state()
    _, T, work = _energy_and_work(p, torques, 0.01, x0, substeps=4)
    assert T[-1] > 1.0  # it really moved
    # RK4 at h = 2.5 ms on a run this fast leaves ~1e-8 relative energy error.
    np.testing.assert_allclose(T - T[0], work, atol=1e-7 * T.max())


def test_friction_removes_exactly_the_friction_work():
    rng = np.random.default_rng(6)
    p = random_params(rng, friction=True)
    torques = piecewise_torques(rng, 10, 50)
    dt = 0.01
    traj, T, work = _energy_and_work(p, torques, dt, mj.rest_state(), substeps=4)
    # Friction power at the samples, integrated by Simpson's rule over each pair of
    # intervals (inside each torque piece the motion is smooth).
    phid = np.asarray(traj.wheel_rates)
    q = pv(p)
    power = np.sum((q["b"] * phid + q["tau_c"] * np.tanh(phid / q["omega_s"])) * phid, axis=1)
    loss = _simpson_cumulative(power, dt)
    even = slice(0, len(T), 2)
    friction_work = loss[even][-1]
    assert friction_work > 0.01 * T.max()  # friction matters in this run
    np.testing.assert_allclose((T - T[0])[even], (work - loss)[even], atol=2e-4 * friction_work)


def test_roller_loss_removes_exactly_its_work():
    """With b_roller as well, kinetic energy falls by the wheel friction's work and the
    rollers' loss, b_roller sum_i w_i^2 integrated (w_i: wheel centre i's sideways speed)."""
    rng = np.random.default_rng(7)
    p = random_params(rng, friction=True).replace(b_roller=2.0)
    torques = piecewise_torques(rng, 10, 50)
    dt = 0.01
    traj, T, work = _energy_and_work(p, torques, dt, mj.rest_state(), substeps=4)
    q = pv(p)
    phid = np.asarray(traj.wheel_rates)
    u = np.asarray(traj.body_velocity)
    sideways = np.stack([u[:, 1] + x * u[:, 2] for x in (q["rho2"], q["rho2"], -q["rho1"], -q["rho1"])], axis=1)
    rollers = 2.0 * np.sum(sideways**2, axis=1)
    power = np.sum((q["b"] * phid + q["tau_c"] * np.tanh(phid / q["omega_s"])) * phid, axis=1) + rollers
    loss = _simpson_cumulative(power, dt)
    even = slice(0, len(T), 2)
    roller_work = float(np.sum(rollers[1:] + rollers[:-1]) * dt / 2)
    assert roller_work > 0.01 * T.max()  # the rollers' loss matters in this run
    np.testing.assert_allclose((T - T[0])[even], (work - loss)[even], atol=2e-4 * loss[even][-1])


def test_equal_torque_ramp_closed_form():
    """model-notes section 5: x(2 s) = 2.2018 m, xdot = 3.3028 m/s, phi_i = 44.037 rad."""
    for rho1 in (0.2, 0.15):
        p = mj.nexus_params(rho1=rho1)
        sc = mj.paper_scenario("forward", dt=0.001)
        traj = mj.simulate(p, mj.rest_state(), sc.torques, sc.dt)
        # Exact solution of (m + 4k) x'' = 4 M(t) / R with M = 0.9 t / 2.
        A = float(mj.total_mass(p) + 4 * mj.wheel_inertia_ratio(p))
        x_exact = 4 * 0.45 / p.R / A * 2.0**3 / 6
        assert float(traj.pose[-1, 0]) == pytest.approx(x_exact, rel=1e-6)
        assert float(traj.pose[-1, 0]) == pytest.approx(2.2018, abs=1e-4)
        assert float(traj.velocity[-1, 0]) == pytest.approx(3.3028, abs=1e-4)
        np.testing.assert_allclose(traj.wheel_angles[-1], 44.037, atol=2e-3)
        np.testing.assert_allclose(traj.pose[:, 1:], 0.0, atol=1e-12)


def test_mirror_symmetry():
    """Swapping torques 1<->2 and 3<->4 mirrors the run about the body x axis (model-notes 5)."""
    rng = np.random.default_rng(8)
    p = random_params(rng, friction=True)
    torques = piecewise_torques(rng, 6, 40)
    a = mj.simulate(p, mj.rest_state(), torques, 0.01)
    b = mj.simulate(p, mj.rest_state(), torques[:, [1, 0, 3, 2]], 0.01)
    np.testing.assert_allclose(b.pose[:, 0], a.pose[:, 0], atol=1e-13)
    np.testing.assert_allclose(b.pose[:, 1:], -a.pose[:, 1:], atol=1e-13)
    np.testing.assert_allclose(b.wheel_angles, a.wheel_angles[:, [1, 0, 3, 2]], atol=1e-12)
    assert np.ptp(np.asarray(a.pose[:, 2])) > 0.1


def test_locked_axle_closed_form_against_kinematic_integration():
    """(2.17)-(2.33): with wheels 3, 4 locked C runs on the circle (2.32), corrected (2.33)."""
    p = mj.nexus_params(rho1=0.15)
    phidot = 6.0
    t = jnp.linspace(0.0, 3.0, 301)
    closed = mj.locked_axle_motion(p, phidot, t)
    L1, span = p.l + p.rho1, 2 * p.l + p.rho1 + p.rho2
    assert float(closed.radius) == pytest.approx(L1)
    np.testing.assert_allclose(closed.centre, [-L1, 0.0])
    assert float(closed.psidot) == pytest.approx(p.R * phidot / span)  # (2.24), phidot = phidot2
    assert float(closed.speed) == pytest.approx(p.R * L1 * phidot / span)  # (2.33) corrected
    np.testing.assert_allclose(closed.wheel_rates, [-phidot, phidot, 0.0, 0.0])
    # Independent check: drive the wheels at those rates, integrate the forward kinematics.
    u = mj.body_velocity_from_wheel_rates(p, closed.wheel_rates)
    np.testing.assert_allclose(mj.wheel_rates_from_body(p, u), closed.wheel_rates, atol=1e-12)

    def f(pose):
        return mj.body_to_world(pose[2], u)

    pose = jnp.zeros(3)
    h = float(t[1] - t[0])
    poses = [pose]
    for _ in range(len(t) - 1):
        pose = mj.rk4_step(f, pose, h)
        poses.append(pose)
    poses = np.array(poses)
    np.testing.assert_allclose(poses, closed.pose, atol=1e-9)
    np.testing.assert_allclose((poses[:, 0] + L1) ** 2 + poses[:, 1] ** 2, L1**2, atol=1e-9)  # (2.32)
    # Front axle locked: the mirror circle.
    front = mj.locked_axle_motion(p, phidot, t, locked="front")
    u = mj.body_velocity_from_wheel_rates(p, front.wheel_rates)
    np.testing.assert_allclose(mj.wheel_rates_from_body(p, u)[:2], 0.0, atol=1e-12)
    L2 = p.l + p.rho2
    np.testing.assert_allclose((front.pose[:, 0] - L2) ** 2 + front.pose[:, 1] ** 2, L2**2, atol=1e-12)


def test_kinematics_round_trip_and_world_form():
    rng = np.random.default_rng(9)
    p = random_params(rng)
    psi = 1.1
    v = jnp.asarray(rng.normal(size=3))
    phid = mj.wheel_rates_from_world(p, psi, v)
    F = mj.constraint_matrix(p, psi)
    np.testing.assert_allclose(F @ jnp.concatenate([v, phid]), 0.0, atol=1e-12)
    np.testing.assert_allclose(mj.wheel_matrix(p) @ mj.world_to_body(psi, v) / p.R, phid, atol=1e-12)
    u = mj.body_velocity_from_wheel_rates(p, phid)
    np.testing.assert_allclose(mj.body_to_world(psi, u), v, atol=1e-12)
    # Inconsistent rates: least squares, as numpy's lstsq gives it.
    bad = phid + jnp.asarray(rng.normal(size=4))
    u_ls = np.linalg.lstsq(np.asarray(mj.wheel_matrix(p)), np.asarray(bad) * p.R, rcond=None)[0]
    np.testing.assert_allclose(mj.body_velocity_from_wheel_rates(p, bad), u_ls, atol=1e-12)


def test_float32_runs_and_stays_close():
    p = mj.nexus_params(rho1=0.15)
    sc = mj.paper_scenario("forward-right", dt=0.01)
    t64 = mj.simulate(p, mj.rest_state(), sc.torques, sc.dt)
    t32 = mj.simulate(
        p.astype(jnp.float32), mj.rest_state(dtype=jnp.float32), jnp.asarray(sc.torques, jnp.float32), sc.dt
    )
    assert t32.pose.dtype == jnp.float32 and t64.pose.dtype == jnp.float64
    # float32 carries ~7 digits; 200 steps of rounding stay well under 1e-4 m here.
    np.testing.assert_allclose(t32.pose, t64.pose, atol=1e-4)


@pytest.mark.parametrize("model,substeps", [("nonholonomic", 1), ("nonholonomic", 2), ("holonomized", 1)])
def test_final_states_structure_of_arrays_matches_vmap(model, substeps):
    """The structure-of-arrays batch rollout (the bench's fast float64 path) is
    final_state under vmap, to rounding, from moving starts with friction and roller loss."""
    import jax

    rng = np.random.default_rng(3)
    n, T, dt = 8, 60, 2e-3
    base = mj.nexus_params(b=0.003, tau_c=0.02, omega_s=0.5, b_roller=0.5)
    rho1 = rng.uniform(0.15, 0.25, n)
    P = mj.Params(**{k: jnp.full(n, float(getattr(base, k))) for k in mj.PARAM_NAMES}).replace(
        m0=jnp.asarray(20 + rng.uniform(0, 3, n)), rho1=jnp.asarray(rho1), rho2=jnp.asarray(0.4 - rho1)
    )
    s0 = mj.State(
        jnp.asarray(rng.normal(0, 1, (n, 3))),
        jnp.asarray(rng.normal(0, 0.5, (n, 3))),
        jnp.asarray(rng.normal(0, 1, (n, 4))),
    )
    tq = jnp.asarray(rng.normal(0, 0.8, (T, 4)))
    ref = jax.vmap(lambda p, s: mj.final_state(p, s, tq, dt, substeps=substeps, model=model))(P, s0)
    out = jax.jit(lambda p, s: mj.final_states(p, s, tq, dt, substeps=substeps, model=model))(P, s0)
    for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(ref)):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    # shared (unbatched) parameters and start broadcast over a batched start / parameters
    one = mj.final_states(base, s0, tq, dt, model=model)
    assert one.pose.shape == (n, 3)
    with pytest.raises(ValueError, match="torques"):
        mj.final_states(P, s0, tq[:, :3], dt)
