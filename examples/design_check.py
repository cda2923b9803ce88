"""Check a designed experiment the way a user would: design it, play it through an
independent simulation at the vehicles it must be safe for, record it, fit the recording,
and compare the standard errors with the design's prediction and with a hand-made run of
arcs of the same length and limits.

    python examples/design_check.py --duration 20 --out design-check.json

The independent simulation is a plain Python loop: at each 10 ms step the wheel-velocity
PI (identification.studies.design.WheelPI) computes the torques from the vehicle's true wheel
rates, and ``mecanum_jax.final_state`` advances the vehicle over the step with ten 1 ms
RK4 steps (the design itself takes one 10 ms step inside a ``lax.scan``).  The recording
is ``mecanum_jax.record`` (mocap 120 Hz 0.5 mm / 3 mrad, 4096-count encoders at 100 Hz, no
IMU) of the vehicle driven by those logged torques; the fit is ``identification.fit_run``.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

#: The vehicles the issue asks the design to be safe for (changes from the prior).
CASES = {
    "prior": {},
    "b +20%": {"b": 1.2},
    "tau_c x2": {"tau_c": 2.0},
    "J0 +10%": {"J0": 1.1},
    "m0 -10%": {"m0": 0.9},
    "C 2 cm forward": {"rho1": None},
    "C 2 cm back": {"rho1": None},
}


def case_params(prior: mj.Params, name: str) -> mj.Params:
    if name.startswith("C 2 cm"):
        shift = 0.02 if "forward" in name else -0.02
        # C forward: further from the rear (rho1) axle, nearer the front one.
        return prior.replace(rho1=float(prior.rho1) + shift, rho2=float(prior.rho2) - shift)
    return prior.replace(**{k: float(getattr(prior, k)) * f for k, f in CASES[name].items()})


@functools.cache
def _step(dt: float, substeps: int):
    """One step of the vehicle (parameters an argument: one compiled step for every vehicle)
    and its wheel rates after it."""

    def step(params, state, M):
        state = mj.final_state(params, state, M[None], dt, substeps=substeps)
        return state, mj.wheel_rates_from_world(params, state.pose[2], state.velocity)

    return jax.jit(step)


def play_closed_loop(params, wheel_ref, dt, m_max, pi, substeps=10):
    """Independent closed-loop simulation: returns (pose (T+1, 3), speed (T+1,), torques (T, 4))."""
    step = _step(float(dt), int(substeps))
    params = jax.tree_util.tree_map(jnp.asarray, params)
    state, integral = mj.rest_state(), np.zeros(4)
    w = np.zeros(4)  # from rest
    poses, speeds, torques = [np.zeros(3)], [0.0], []
    for w_ref in np.asarray(wheel_ref):
        e = w_ref - w
        integral = np.clip(integral + e * dt, -pi.i_clamp, pi.i_clamp)
        M = np.clip(pi.kp * e + pi.ki * integral, -m_max, m_max)
        state, w = step(params, state, jnp.asarray(M))
        w = np.asarray(w)
        poses.append(np.asarray(state.pose))
        speeds.append(float(np.hypot(*np.asarray(state.velocity[:2]))))
        torques.append(M)
    return np.array(poses), np.array(speeds), np.array(torques)


def play_open_loop(params, torques, dt, substeps=10):
    traj = mj.simulate(params, mj.rest_state(), jnp.repeat(jnp.asarray(torques), substeps, axis=0), dt / substeps)
    speed = np.hypot(np.asarray(traj.velocity[:, 0]), np.asarray(traj.velocity[:, 1]))
    return np.asarray(traj.pose), speed


def recording(params, torques, dt, seed=0, substeps=10):
    """A simulated recording of the vehicle under the logged ``torques`` (T, 4)."""
    traj = mj.simulate(params, mj.rest_state(), jnp.repeat(jnp.asarray(torques), substeps, axis=0), dt / substeps)
    t = np.arange(len(torques)) * dt
    sensors = mj.SensorModel(imu_rate=None)
    return mj.record(traj, t, np.asarray(torques), params, sensors=sensors, seed=seed)


def main(argv=None) -> int:
    from identification.fit.problem import DEFAULT_FREE
    from identification.fit.run import fit_run
    from identification.studies.design import DesignSensors, arcs_reference, design_experiment, predicted_std

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--free", default=",".join(DEFAULT_FREE))
    ap.add_argument("--no-fit", action="store_true", help="check the limits only")
    ap.add_argument("--out", help="write the numbers as JSON")
    args = ap.parse_args(argv)
    mj.enable_x64()
    free = tuple(args.free.split(","))
    dt, m_max, arena, max_speed = 0.01, 0.9, 2.0, 1.5
    t0 = time.perf_counter()
    d = design_experiment(
        mj.nexus_params(), free=free, duration=args.duration, iterations=args.iterations, progress=True
    )
    out: dict = {"design_s": time.perf_counter() - t0, "feasible": d.feasible, "assumed": d.assumed}
    prior = mj.nexus_params(**d.assumed)  # the prior the design drew around (its assumed friction)
    print(f"design {out['design_s']:.0f} s; assumed {d.assumed}", file=sys.stderr)
    limits = {}
    for name in CASES:
        p = case_params(prior, name)
        pose, speed, _ = play_closed_loop(p, d.wheel_ref, dt, m_max, d.pi)
        opose, ospeed = play_open_loop(p, d.torques, dt)
        limits[name] = {
            "closed_reach_m": float(np.max(np.abs(pose[:, :2]))),
            "closed_speed_m_s": float(np.max(speed)),
            "open_reach_m": float(np.max(np.abs(opose[:, :2]))),
            "open_speed_m_s": float(np.max(ospeed)),
        }
        print(name, {k: round(v, 3) for k, v in limits[name].items()}, file=sys.stderr)
    out["limits"] = limits
    if not args.no_fit:
        sensors = DesignSensors()
        runs = {}
        arcs_ref = np.asarray(mj.wheel_rates_from_body(prior, arcs_reference(args.duration, dt, max_speed, arena)))
        for label, ref in (("designed", d.wheel_ref), ("arcs", arcs_ref)):
            pose, speed, torques = play_closed_loop(prior, ref, dt, m_max, d.pi)
            predicted = predicted_std(prior, torques, free, dt, sensors)
            run = recording(prior, torques, dt)
            t1 = time.perf_counter()
            start = {n: float(getattr(prior, n)) * (1.1 if n != "rho1" else 1.0) for n in free}
            fit = fit_run(run, free=free, base=prior, start=start)
            runs[label] = {
                "reach_m": float(np.max(np.abs(pose[:, :2]))),
                "speed_m_s": float(np.max(speed)),
                "predicted": predicted,
                "fitted": {n: fit.std[n] for n in free},
                "estimates": fit.estimates,
                "decision": str(getattr(fit, "decision", ""))[:300],
                "fit_s": time.perf_counter() - t1,
            }
            print(label, json.dumps(runs[label], indent=1, default=str), file=sys.stderr)
        out["runs"] = runs
        ratio = {n: runs["designed"]["fitted"][n] / runs["arcs"]["fitted"][n] for n in free}
        out["designed_over_arcs"] = ratio
        out["geometric_mean_designed_over_arcs"] = math.exp(np.mean(np.log(list(ratio.values()))))
        out["fitted_over_predicted"] = {
            label: {n: r["fitted"][n] / r["predicted"][n] for n in free} for label, r in runs.items()
        }
    print(json.dumps(out, indent=1, default=str))
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(out, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
