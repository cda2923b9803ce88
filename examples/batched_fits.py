"""Fit many recordings at once: one ``jax.vmap``-ed least-squares fit per recording.

    python examples/batched_fits.py [OUT_DIR] [--robots 16] [--seed 0]

Makes ``--robots`` short synthetic recordings, each of a different robot (a fleet of NEXUS
robots with different payloads: chassis mass m0, yaw inertia J0 and centre of mass rho1 drawn
at random), driven by the paper's ``complex`` torque sequence (16 s) and recorded by the
realistic simulated motion capture (120 Hz, 0.5 mm, 3 mrad, jittered stamps; the pose of the
geometric centre, as a mocap body on a real robot).  Then fits (m0, J0, rho1) of every robot
to its own recording: a Gauss-Newton / Levenberg-Marquardt loop written with ``jax.jacfwd``
through ``mecanum_jax.simulate``, ``jax.vmap``-ed over the recordings and compiled once, so all
fits run as one batched computation.  Prints truth, estimate and standard error per robot
and how many estimates lie within two standard errors; writes ``OUT_DIR/estimates.csv``.

This is the pattern for fleets and for studies over many runs.  Recordings of *one* robot
that should share its parameters are fitted together by ``identification.fit_runs(runs)``
instead (multiple shooting, friction, the IMU, model-mismatch checks and intervals).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

mj.enable_x64()  # float64, as the command line computes (the fits need it)

FREE = ("m0", "J0", "rho1")
#: The horizon [s] of each Levenberg-Marquardt iteration (the whole run at the end).
HORIZONS = jnp.asarray([4.0] * 4 + [8.0] * 4 + [jnp.inf] * 6)


def make_recordings(n: int, seed: int):
    """``n`` robots (truth (n, 3)) and their recordings, stacked (every recording has the
    same number of pose samples: the stamps are jittered, the counts are not)."""
    rng = np.random.default_rng(seed)
    nominal = mj.nexus_params()
    scenario = mj.paper_scenario("complex")
    truths, stamps, poses = [], [], []
    for k in range(n):
        truth = nominal.replace(
            m0=rng.uniform(18.0, 22.0), J0=float(nominal.J0) * rng.uniform(0.85, 1.15), rho1=rng.uniform(0.17, 0.23)
        )
        truth = truth.replace(rho2=0.4 - float(truth.rho1))
        traj = mj.simulate(truth, mj.rest_state(), scenario.torques, scenario.dt)
        t_cmd = scenario.dt * np.arange(len(scenario.torques))
        run = mj.record(traj, t_cmd, scenario.torques, truth, mj.REALISTIC, seed=seed * 1000 + k)
        truths.append([float(getattr(truth, name)) for name in FREE])
        stamps.append(run.pose.t)
        poses.append(run.pose.values)
    return nominal, scenario, np.array(truths), np.stack(stamps), np.stack(poses)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", help="output folder (default: a new temporary folder)")
    parser.add_argument("--robots", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="batched-fits-"))
    out.mkdir(parents=True, exist_ok=True)

    nominal, scenario, truth, stamps, poses = make_recordings(args.robots, args.seed)
    torques, dt = jnp.asarray(scenario.torques), scenario.dt
    wheelbase = float(nominal.rho1 + nominal.rho2)
    sigma = jnp.asarray([mj.REALISTIC.pose_noise, mj.REALISTIC.pose_noise, mj.REALISTIC.heading_noise])

    def params_of(theta):
        """Unconstrained theta (3,) -> Params: m0, J0 by a log scale, rho1 by a logistic in
        (0, rho1 + rho2) with the axles held; theta = 0 is the nominal robot."""
        rho1 = wheelbase * jax.nn.sigmoid(theta[2])
        return nominal.replace(
            m0=nominal.m0 * jnp.exp(theta[0]), J0=nominal.J0 * jnp.exp(theta[1]), rho1=rho1, rho2=wheelbase - rho1
        )

    def residuals(theta, t, measured, horizon=jnp.inf):
        """Weighted pose residuals of one recording, the samples after ``horizon`` [s] left out."""
        p = params_of(theta)
        traj = mj.simulate(p, mj.rest_state(), torques, dt)
        # The recorded point is the geometric centre, not C: its pose from C's (rho1 moves it).
        pose = mj.point_pose(traj.pose, mj.lever_arm(p, mj.Mounting(), "pose"))
        predicted = jnp.stack([jnp.interp(t, traj.time, pose[:, j]) for j in range(3)], axis=-1)
        return ((predicted - measured) / sigma * (t <= horizon)[:, None]).ravel()

    def fit_one(t, measured):
        """Levenberg-Marquardt from the nominal robot over a growing horizon (4 s, 8 s, then
        the whole run: a path that has drifted far from the data cannot be pulled back), a
        fixed number of iterations, steps at most 0.5 in theta."""

        def step(carry, horizon):
            theta, lam = carry
            r = residuals(theta, t, measured, horizon)
            J = jax.jacfwd(residuals)(theta, t, measured, horizon)
            H, g = J.T @ J, J.T @ r
            delta = -jnp.linalg.solve(H + lam * jnp.diag(jnp.diag(H)), g)
            trial = theta + delta * jnp.minimum(1.0, 0.5 / jnp.max(jnp.abs(delta)))
            better = jnp.sum(residuals(trial, t, measured, horizon) ** 2) < jnp.sum(r**2)
            return (jnp.where(better, trial, theta), jnp.where(better, lam / 3, lam * 4)), None

        (theta, _), _ = jax.lax.scan(step, (jnp.zeros(3), jnp.asarray(1e-2)), HORIZONS)
        r = residuals(theta, t, measured)
        J = jax.jacfwd(residuals)(theta, t, measured)
        s2 = jnp.sum(r**2) / (r.size - theta.size)  # noise level re-estimated from the fit
        cov_theta = s2 * jnp.linalg.inv(J.T @ J)
        # Back to parameter values: d value / d theta is diagonal.
        p = params_of(theta)
        values = jnp.stack([p.m0, p.J0, p.rho1])
        scale = jnp.stack([p.m0, p.J0, p.rho1 * (1 - p.rho1 / wheelbase)])
        return values, scale * jnp.sqrt(jnp.diag(cov_theta)), jnp.sqrt(s2)

    fit_all = jax.jit(jax.vmap(fit_one))  # one program for every recording
    import time

    start = time.perf_counter()
    estimate, std, rms = jax.block_until_ready(fit_all(jnp.asarray(stamps), jnp.asarray(poses)))
    elapsed = time.perf_counter() - start
    estimate, std, rms = np.asarray(estimate), np.asarray(std), np.asarray(rms)

    print(
        f"{args.robots} recordings of {scenario.duration:g} s ({stamps.shape[1]} pose samples each), "
        f"fitted in one batched computation: {elapsed:.1f} s (compilation included)"
    )
    print(f"{'robot':>5} " + " ".join(f"{n + ' truth':>11} {n + ' estimate':>18}" for n in FREE) + f" {'RMS/noise':>9}")
    for k in range(args.robots):
        cells = [f"{truth[k, j]:>11.5g} {estimate[k, j]:>10.5g}±{std[k, j]:<7.2g}" for j in range(3)]
        print(f"{k:>5} " + " ".join(cells) + f" {rms[k]:>9.3f}")
    z = (estimate - truth) / std
    inside = np.mean(np.abs(z) <= 2.0, axis=0)
    print(
        "within two standard errors of the truth: "
        + ", ".join(f"{n} {round(f * args.robots)}/{args.robots}" for n, f in zip(FREE, inside))
    )
    header = ["robot"] + [f"{n}_{kind}" for n in FREE for kind in ("truth", "estimate", "std")] + ["rms_over_noise"]
    rows = np.column_stack(
        [np.arange(args.robots)] + [a[:, j] for j in range(3) for a in (truth, estimate, std)] + [rms]
    )
    np.savetxt(out / "estimates.csv", rows, delimiter=",", header=",".join(header), comments="", fmt="%.9g")
    print(f"wrote {out / 'estimates.csv'}")


if __name__ == "__main__":
    main()
