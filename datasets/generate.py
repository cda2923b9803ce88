"""Regenerate the bundled recordings bit for bit: ``python datasets/generate.py [--check]``.

Every file here is synthetic: simulated with :mod:`mecanum_jax` at known parameters (kept
in each file's ``mecanum_jax.truth`` metadata) and recorded through simulated sensors.

- ``nexus_paper_scenarios.mcap``: the paper's section-3 ramp runs (M_i = M_max t / T,
  T = 2 s, M_max = 0.9 N m) for the ten standard motions, each followed by the mirrored ramp
  down so that the centred NEXUS robot (rho1 = rho2 = 0.2 m, no friction) is at rest again
  before the next; ideal sensors at 100 Hz.
- ``nexus_run.mcap``: a stand-in for the paper's NEXUS experiment (Fig. 9-10): 60 s of
  closed-loop manoeuvres (straight runs, strafing, diagonals, turns in place, translation
  with rotation) inside a 6 m x 6 m motion-capture area below 1.5 m/s, with an off-centre
  payload (rho1 != rho2), wheel friction and realistic sensors: mocap 120 Hz (0.5 mm,
  3 mrad), encoders 100 Hz (4096 counts/rev), torque commands 50 Hz, IMU 200 Hz,
  0.2 ms stamp jitter.

Each run starts at 2026-01-01T12:00:00Z (its stamps are epoch times, as a robot's are); the
IMU's messages carry +g on z and the covariances of the sensor noise (REP 145).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

mj.enable_x64()  # recordings and fits in float64, as the command line computes them
HERE = Path(__file__).resolve().parent
SEED = 20140101
#: Absolute time of t = 0 of every bundled run [ns since the epoch]: 2026-01-01T12:00:00Z.
START_NS = 1_767_268_800 * 10**9

#: Nominal constants a user would know (written as mecanum_jax.vehicle).
NOMINAL = mj.nexus_params()
#: What nexus_run.mcap was generated with: a 2.5 kg payload behind the centre.
NEXUS_RUN_TRUTH = mj.nexus_params(
    m0=22.5,
    J0=0.56,
    J1=4.0e-4,
    rho1=0.17,
    rho2=0.23,
    b=0.003,
    tau_c=0.025,
    omega_s=0.1,
)

SIM_DT = 1e-3  # s, integration grid of the synthetic runs
COMMAND_EVERY = 20  # grid steps per torque command (50 Hz)

# (x [m], y [m], psi [rad], seconds): the manoeuvres of nexus_run, inside +-2.5 m.
WAYPOINTS = [
    (1.5, 0.0, 0.0, 5.0),  # forward
    (1.5, 1.5, 0.0, 5.0),  # strafe left
    (0.0, 0.0, 0.0, 5.0),  # diagonal back
    (0.0, 0.0, np.pi / 2, 4.0),  # turn in place
    (-1.5, -1.5, np.pi, 6.0),  # translate while turning
    (-1.5, 1.0, np.pi, 5.0),  # strafe (sideways in the world: the robot faces -x)
    (1.0, -1.0, 0.0, 6.0),  # diagonal with rotation
    (1.0, -1.0, -np.pi, 4.0),  # turn in place the other way
    (0.0, 1.8, -np.pi / 2, 6.0),  # translate while turning
    (-2.0, 0.0, 0.0, 6.0),  # translate while turning back
    (0.0, 0.0, 0.0, 8.0),  # home
]


def paper_scenarios_run() -> mj.RunLog:
    dt = 0.01
    parts = []
    for name in mj.MOTIONS:
        up = mj.paper_scenario(name, dt=dt).torques
        parts.append(np.concatenate([up, -up[::-1]]))
    torques = np.concatenate(parts)
    traj = mj.simulate(NOMINAL, mj.rest_state(), torques, dt)
    run = mj.run_from_trajectory(
        traj, torques, NOMINAL, noise="ideal", description="paper section 3 ramp runs: " + ", ".join(mj.MOTIONS)
    )
    run.sim_pose = None
    run.info["generator"] = "datasets/generate.py"
    run.start_ns = START_NS
    return run


def _controller(p: mj.Params, pose, vel, goal, t, rng_phase):
    """Pose -> body velocity -> wheel-rate tracking, plus a small multisine dither."""
    psi = pose[2]
    err = np.asarray(goal[:2]) - pose[:2]
    e_body = np.array([np.cos(psi) * err[0] + np.sin(psi) * err[1], -np.sin(psi) * err[0] + np.cos(psi) * err[1]])
    v_cmd = 1.2 * e_body
    speed = np.linalg.norm(v_cmd)
    if speed > 1.0:
        v_cmd *= 1.0 / speed
    om_cmd = np.clip(1.5 * (goal[2] - psi), -1.5, 1.5)
    u_cmd = jnp.array([v_cmd[0], v_cmd[1], om_cmd])
    u = mj.world_to_body(psi, jnp.asarray(vel))
    rate_err = np.asarray(mj.wheel_rates_from_body(p, u_cmd - u))
    dither = 0.12 * np.sin(2 * np.pi * np.array([0.7, 1.3, 1.9, 2.9]) * t + rng_phase)
    return np.clip(0.08 * rate_err + dither, -1.5, 1.5)


def nexus_run(
    seed: int = SEED,
    waypoints=WAYPOINTS,
    sensors: mj.SensorModel | None = mj.REALISTIC,
    truth: mj.Params = NEXUS_RUN_TRUTH,
    mounting: mj.Mounting | None = None,
) -> mj.RunLog:
    """The closed-loop run; tests make shorter or noise-free variants through the arguments."""
    rng = np.random.default_rng(seed)
    p = truth
    step = jax.jit(lambda state, torque: mj.simulate(p, state, jnp.tile(torque, (COMMAND_EVERY, 1)), SIM_DT).state())
    phases = rng.uniform(0, 2 * np.pi, 4)
    state = mj.rest_state()
    t_cmd, commands, states = [], [], [state]
    t = 0.0
    for x, y, psi, seconds in waypoints:
        for _ in range(int(round(seconds / (COMMAND_EVERY * SIM_DT)))):
            torque = _controller(p, np.asarray(state.pose), np.asarray(state.velocity), (x, y, psi), t, phases)
            t_cmd.append(t)
            commands.append(torque)
            state = step(state, jnp.asarray(torque))
            states.append(state)
            t += COMMAND_EVERY * SIM_DT
    commands = np.asarray(commands)
    # Re-simulate in one rollout on the 1 ms grid (the same held commands) for the sensors.
    held = np.repeat(commands, COMMAND_EVERY, axis=0)
    traj = mj.simulate(p, mj.rest_state(), held, SIM_DT)
    speed = np.linalg.norm(np.asarray(traj.velocity[:, :2]), axis=1)
    assert speed.max() < 1.5 and np.abs(np.asarray(traj.pose[:, :2])).max() < 3.0, "left the arena"
    run = mj.record(traj, np.asarray(t_cmd), commands, p, sensors, seed=seed, mounting=mounting)
    run.vehicle = {k: float(v) for k, v in NOMINAL.to_dict().items()}
    run.truth = {k: float(v) for k, v in p.to_dict().items()}
    run.info = {
        "description": "synthetic NEXUS run: 60 s closed-loop manoeuvres, off-centre payload, "
        "wheel friction, realistic sensors",
        "generator": "datasets/generate.py",
    }
    run.start_ns = START_NS
    return run


DATASETS = {"nexus_paper_scenarios.mcap": paper_scenarios_run, "nexus_run.mcap": nexus_run}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(HERE), help="folder to write into (default: datasets/)")
    args = parser.parse_args(argv)
    for name, make in DATASETS.items():
        path = Path(args.out) / name
        mj.save_run(path, make())
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
