"""Reference implementations for tests, written independently of the library code.

Everything here is plain numpy and follows the paper's printed equations directly.
"""

import os
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj

FIELDS = mj.PARAM_NAMES


def random_params(rng, friction=False, equal_rho=False, omega_s=0.1):
    """A physically plausible random vehicle (NEXUS-sized, within a factor of about 2)."""
    rho1 = rng.uniform(0.12, 0.28)
    rho2 = rho1 if equal_rho else rng.uniform(0.12, 0.28)
    values = dict(
        m0=rng.uniform(10, 30),
        m1=rng.uniform(0.2, 0.6),
        J0=rng.uniform(0.3, 0.9),
        J1=rng.uniform(2e-4, 8e-4),
        J2=rng.uniform(1e-4, 5e-4),
        rho1=rho1,
        rho2=rho2,
        l=rng.uniform(0.12, 0.25),
        R=rng.uniform(0.04, 0.07),
    )
    if friction:
        values.update(b=rng.uniform(1e-3, 5e-3), tau_c=rng.uniform(0.01, 0.05), omega_s=omega_s)
    return mj.Params(**values)


def pv(p):
    return {k: float(getattr(p, k)) for k in FIELDS}


def inertial_rhs_numpy(p, psi, v, M):
    """(2.43)-(2.45) as printed, assembled as a 3x3 system and solved with numpy."""
    q = pv(p)
    m = q["m0"] + 4 * q["m1"]
    k = q["J1"] / q["R"] ** 2
    d = q["rho1"] - q["rho2"]
    L1, L2, R, m1 = q["l"] + q["rho1"], q["l"] + q["rho2"], q["R"], q["m1"]
    JC = q["J0"] + 4 * q["J2"] + 2 * m1 * (q["rho1"] ** 2 + q["rho2"] ** 2 + 2 * q["l"] ** 2)
    s, c = np.sin(psi), np.cos(psi)
    xd, yd, pd = v
    A = np.array(
        [
            [m + 4 * k, 0.0, 2 * m1 * s * d + 2 * k * s * d],
            [0.0, m + 4 * k, -(2 * m1 * c * d + 2 * k * c * d)],
            [2 * m1 * s * d + 2 * k * s * d, -(2 * m1 * c * d + 2 * k * c * d), JC + 2 * k * (L2**2 + L1**2)],
        ]
    )
    b = np.array(
        [
            -4 * k * yd * pd - 2 * m1 * pd**2 * c * d + (c + s) / R * (M[0] + M[3]) + (c - s) / R * (M[1] + M[2]),
            4 * k * xd * pd - 2 * m1 * pd**2 * s * d - (c - s) / R * (M[0] + M[3]) + (c + s) / R * (M[1] + M[2]),
            -2 * k * xd * pd * c * d - 2 * k * yd * pd * s * d + L2 / R * (M[1] - M[0]) + L1 / R * (M[3] - M[2]),
        ]
    )
    return np.linalg.solve(A, b)


def constraint_rows_numpy(p, psi):
    """f^b_a of (2.13)-(2.16) for q = (x, y, psi, phi1..4), typed in from the paper."""
    q = pv(p)
    s, c = np.sin(psi), np.cos(psi)
    L1, L2, R = q["l"] + q["rho1"], q["l"] + q["rho2"], q["R"]
    return np.array(
        [
            [-(c + s), c - s, L2, R, 0, 0, 0],
            [c - s, c + s, L2, 0, -R, 0, 0],
            [c - s, c + s, -L1, 0, 0, -R, 0],
            [-(c + s), c - s, -L1, 0, 0, 0, R],
        ]
    )


def wheel_rates_numpy(p, psi, v):
    F = constraint_rows_numpy(p, psi)
    # F[:, :3] v + F[:, 3:] phidot = 0, with F[:, 3:] diagonal
    return -(F[:, :3] @ v) / np.diag(F[:, 3:])


def full_ode_numpy(p, M):
    """State y = (x, y, psi, xd, yd, psid, phi1..4) of the paper's model plus friction."""
    q = pv(p)

    def f(t, y):
        psi, v = y[2], y[3:6]
        phid = wheel_rates_numpy(p, psi, v)
        Meff = M - q["b"] * phid - q["tau_c"] * np.tanh(phid / q["omega_s"])
        acc = inertial_rhs_numpy(p, psi, v, Meff)
        return np.concatenate([v, acc, phid])

    return f


#: Files nobody on this project wrote (``../shared/fixtures/third_party`` from the repository root).
THIRD_PARTY = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "third_party"


def third_party(*parts, root=None):
    """A path under the third-party test files.  Where that folder is absent the test skips
    (a user's fresh clone has no ``../shared``), except in CI (``CI=true``), where it fails:
    CI always runs these tests."""
    root = THIRD_PARTY if root is None else root
    if not root.is_dir():
        reason = f"third-party test files not found at {root} (they live beside the repository, in ../shared)"
        if os.environ.get("CI", "").strip().lower() == "true":
            pytest.fail(f"{reason}; CI=true, so they must be there", pytrace=False)
        pytest.skip(reason)
    return root.joinpath(*parts)


def independent_crb(run, truth, free, sigma, dt=1e-3, biases=(0.0, 0.0, 0.0), t_end=None):
    """Cramér-Rao bound (values' standard errors, one per ``free``) of a single-shooting fit
    of ``run`` at ``truth`` (an :class:`mecanum_jax.Params`), from ``jax.jacfwd`` of a
    prediction written here, not from the identification's residuals or linearisation:
    the plain :func:`mecanum_jax.simulate` from a free start state (pose, velocity, wheel
    angles) and, at the streams' own stamps, the pose of the run's mounting point, the
    wheel angles, and, where the run has an IMU, the yaw rate plus a bias and the
    body-axes acceleration of the IMU point plus a bias, the acceleration by central
    differences of the simulated velocity.  Every start state and bias is a nuisance
    parameter (marginalised).  Linear interpolation on the grid of ``dt``; ``rho1 + rho2``
    held, as the fit holds it; ``sigma`` has the fit's keys (``xy``, ``psi``, ``phi``,
    ``gyro``, ``acc``)."""
    import jax
    import jax.numpy as jnp

    mounting = run.mounting or mj.Mounting()
    t_end = min(float(s.t[-1]) for s in (run.torques, run.pose, run.joints)) if t_end is None else t_end
    steps = int(t_end / dt) - 1
    held = jnp.asarray(mj.hold_on_grid(run.torques.t, run.torques.values, 0.0, dt, steps))
    total = float(truth.rho1 + truth.rho2)
    imu = run.imu is not None and "gyro" in sigma

    def at(values, t):  # linear interpolation of grid values (T+1, ...) at stamps t
        t = np.asarray(t)
        t = t[(t >= 0) & (t <= (steps - 1) * dt)]
        i = np.minimum((t / dt).astype(int), steps - 1)
        f = jnp.asarray((t / dt - i)[:, None])
        return values[i] * (1 - f) + values[i + 1] * f

    def predict(theta, x0):
        values = dict(zip(free, theta))
        if "rho1" in free:
            values["rho2"] = total - values["rho1"]
        p = truth.replace(**values)
        traj = mj.simulate(p, mj.State(x0[0:3], x0[3:6], x0[6:10]), held, dt)
        g = (p.rho2 - p.rho1) / 2 if mounting.reference == "G" else 0.0
        out = []
        psi = traj.pose[:, 2]
        c, s = jnp.cos(psi), jnp.sin(psi)
        rx, ry = g + mounting.pose_x, mounting.pose_y
        pose = jnp.stack([traj.pose[:, 0] + c * rx - s * ry, traj.pose[:, 1] + s * rx + c * ry], axis=1)
        out += [at(pose, run.pose.t).ravel() / sigma["xy"], at(psi[:, None], run.pose.t).ravel() / sigma["psi"]]
        out.append(at(traj.wheel_angles, run.joints.t).ravel() / sigma["phi"])
        if imu:
            v = traj.velocity
            a = jnp.concatenate([(v[1:2] - v[0:1]), (v[2:] - v[:-2]) / 2, (v[-1:] - v[-2:-1])]) / dt
            ax, ay = c * a[:, 0] + s * a[:, 1], -s * a[:, 0] + c * a[:, 1]  # C's acceleration, body axes
            om, omd = v[:, 2], a[:, 2]
            rx, ry = g + mounting.imu_x, mounting.imu_y
            acc = jnp.stack([ax - omd * ry - om**2 * rx, ay + omd * rx - om**2 * ry], axis=1) + x0[None, 11:13]
            out.append((at(om[:, None], run.imu.t).ravel() + x0[10]) / sigma["gyro"])
            out.append(at(acc, run.imu.t).ravel() / sigma["acc"])
        return jnp.concatenate(out)

    theta = jnp.array([float(getattr(truth, n)) for n in free])
    x0 = jnp.concatenate([jnp.zeros(10), jnp.asarray(biases, float)])
    Jt, Jx = jax.jacfwd(predict, argnums=(0, 1))(theta, x0)
    J = np.concatenate([np.asarray(Jt), np.asarray(Jx)[:, : 13 if imu else 10]], axis=1)
    cov = np.linalg.inv(J.T @ J)
    return dict(zip(free, np.sqrt(np.diag(cov)[: len(free)])))


def binomial_floor(k, p=0.95, alpha=0.005):
    """The coverage floor of ``k`` intervals that hold with probability ``p``: the
    fraction c / k for the largest count c with P(Binomial(k, p) < c) <= ``alpha`` (the
    false alarm of the check, per parameter).  At k = 50: 43/50 (P(42 or fewer) = 0.003)."""
    from scipy.stats import binom

    c = 0
    while c < k and binom.cdf(c, k, p) <= alpha:
        c += 1
    return c / k
