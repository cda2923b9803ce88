"""An independent-physics recording: ``python datasets/generate_mujoco.py [--out DIR]``.

Every other bundled file was made by the project's own equations, so a fit tested on them
is tested on the model it assumes.  This one is made by MuJoCo (``pip install
mecanum-jax[mujoco]``): a four-wheel mecanum vehicle with explicit passive rollers, compliant
contacts and a sprung suspension, driven closed loop for 40 s and recorded through the
project's realistic sensors.  The reduced model of Becker et al. (2014) is only an
approximation of it (discrete rollers, contact compliance and slip, roller spin, suspension
motion), as it would be of a real robot.

The vehicle (MJCF built in :func:`build_model`), in the body frame of model-notes section 2
(x forward, y left, origin at the chassis centre of mass C):

- chassis: 20 kg rigid body with a free joint, its centre of mass 3 cm behind the geometric
  centre, so the front axle (wheels 1, 2) is at x = +rho2 = 0.23 m and the rear axle
  (wheels 3, 4) at x = -rho1 = -0.17 m; half track l = 0.18 m;
- four wheel assemblies (0.3 kg each: a 0.18 kg hub and 12 rollers of 0.01 kg), each on a
  vertical slide joint (spring and damper: the suspension; there is no separate carriage,
  the slide moves the whole wheel assembly) and an axle hinge with viscous damping b and
  Coulomb friction loss tau_c, driven by a torque motor (gear 1);
- 12 passive rollers per wheel, each a free hinge (small damping) carrying a prolate
  ellipsoid along its axis, at 45 degrees to the axle; the ellipsoid's semi-axes are
  chosen so that the envelope of the rollers is a circle of radius R = 0.05 m to within
  17 micrometres; the rollers touch only the floor (elliptic friction cones).

What the script checks and prints (to stderr): the wheel-rate factors of four constant body
velocities against the constraints (2.13)-(2.16) (:func:`kinematic_factors`), the wheel-level
loss of steady drives straight ahead and sideways against the axle's own (:func:`tow_test`), the
best the reduced model can do on the run's noise-free motion (:func:`equation_error_fit`), how far the
reduced model at the true parameters drifts from MuJoCo's path when run open loop under the
logged torques (:func:`open_loop_drift`), the run's duration and top speed, and the wall
time.  It writes ``mujoco_rollers_run.mcap``; seeded, so deterministic on one machine (MuJoCo
itself is not promised bit for bit across platforms or versions).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj
from mecanum_jax.sensors import jittered_stamps, sample_pose_and_encoders, sensor_noise

mj.enable_x64()  # recordings and fits in float64, as the command line computes them
HERE = Path(__file__).resolve().parent
OUT_NAME = "mujoco_rollers_run.mcap"
SEED = 20140102
#: Absolute time of t = 0 of the recording [ns since the epoch]: 2026-01-01T12:00:00Z, as
#: datasets/generate.py's runs (fixed: the file is reproducible).
START_NS = 1_767_268_800 * 10**9

# ---------------------------------------------------------------------------- the vehicle

R = 0.05  # m, envelope radius of the rollers
HALF_TRACK = 0.18  # m, l
RHO1 = 0.17  # m, C to the rear axle (wheels 3, 4)
RHO2 = 0.23  # m, C to the front axle (wheels 1, 2)
CHASSIS_MASS = 20.0  # kg
#: Chassis inertia about C (principal, body axes): a uniform 0.46 x 0.32 x 0.10 m box.
CHASSIS_BOX = (0.46, 0.32, 0.10)
CHASSIS_HEIGHT = 0.03  # m, C above the axles
HUB_MASS = 0.18  # kg
HUB_RADIUS, HUB_WIDTH = 0.03, 0.04  # m, for the hub's inertia (a solid cylinder)
N_ROLLERS = 12
ROLLER_ANGLE = math.pi / 4  # between roller axis and wheel axle
ROLLER_MASS = 0.01  # kg
ROLLER_RADIUS = 0.015  # m, the ellipsoid's short semi-axes
ROLLER_CENTRE = R - ROLLER_RADIUS  # m, roller axes' distance from the wheel axle
#: Long semi-axis: the flattest envelope of the 12 rollers (ripple 17 um, see the tests).
ROLLER_HALF_LENGTH = 0.03655
#: N m s/rad on each roller hinge: a free roller's spin decays in about 0.9 s.  Each roller
#: spends 11/12 of a turn off the floor and is spun up again at every hand-over, so this
#: sets a loss the reduced model does not have: 1e-5 (decay in 0.09 s) doubled the
#: open-loop drift after 4 s, 1e-7 cut it by a third.
ROLLER_DAMPING = 1e-6
AXLE_DAMPING = 0.003  # N m s/rad: b
AXLE_FRICTION = 0.02  # N m: tau_c (MuJoCo frictionloss)
SUSPENSION_STIFFNESS = 2.0e4  # N/m per wheel
SUSPENSION_DAMPING = 400.0  # N s/m per wheel
FRICTION = 1.0  # roller-floor sliding friction coefficient (both geoms: MuJoCo takes the larger)
#: Stiff contacts (time constant 4 timesteps, impedance 0.99 from 0.5 mm of penetration on):
#: 7 micrometres of penetration under the static load.  A softer first try (0.004 s,
#: impedance 0.95-0.99 over 1 mm, 1 ms steps) sank 0.14 mm and its contacts crept: the
#: sideways factor came out 1.017 instead of the discrete-roller 1.012.
SOLREF = "0.002 1"  # contact time constant [s] and damping ratio
SOLIMP = "0.99 0.995 0.0005"
TIMESTEP = 5e-4  # s; 1 ms (solref 0.004) is stable too, but creeps 0.15% more sideways
CONTROL_EVERY = 40  # physics steps per torque command (50 Hz)
OMEGA_S = 0.1  # rad/s, the project's smoothing rate of the Coulomb term

#: (name, x, y, roller hand s): the roller axis at the contact points along (1, s) in the
#: body x-y plane, which is what makes R phidot = u1 - s u2 + ... (model-notes section 2).
WHEELS = (
    ("front_left", RHO2, HALF_TRACK, -1),
    ("front_right", RHO2, -HALF_TRACK, +1),
    ("rear_left", -RHO1, HALF_TRACK, +1),
    ("rear_right", -RHO1, -HALF_TRACK, -1),
)


@dataclasses.dataclass(frozen=True)
class Vehicle:
    """What the studies vary of the vehicle above (everything else as it is): the chassis'
    mass [kg] (its box inertia scales with it), where its centre of mass sits between the
    axles (``rho1``, ``rho2`` [m] from the chassis' C; the wheels' masses move the whole
    vehicle's C a little, :func:`true_params` says where), and the floor's friction."""

    chassis_mass: float = CHASSIS_MASS
    rho1: float = RHO1
    rho2: float = RHO2
    friction: float = FRICTION

    def wheels(self) -> tuple[tuple[str, float, float, int], ...]:
        """(name, x, y, roller hand) of each wheel, as :data:`WHEELS` for this vehicle."""
        x = {"front": self.rho2, "rear": -self.rho1}
        return tuple((name, x[name.split("_")[0]], y, hand) for name, _, y, hand in WHEELS)


#: The bundled recording's vehicle.
BUNDLED = Vehicle()
#: A second vehicle for the studies: 60% heavier, its mass 4 cm ahead of the geometric
#: centre instead of 3 cm behind it, on a floor of friction 0.7.
HEAVY = Vehicle(chassis_mass=32.0, rho1=0.24, rho2=0.16, friction=0.7)
#: The bundled vehicle on a slippery floor (friction 0.35): driven at twice the torque
#: limit, its wheels turn several times as far as it moves.
SLIPPERY = Vehicle(friction=0.35)
VEHICLES = {"bundled": BUNDLED, "heavy": HEAVY, "slippery": SLIPPERY}


def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in np.atleast_1d(v))


def _quat_from_axes(x, y, z) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of the rotation whose columns are the axes x, y, z."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.column_stack([x, y, z]).ravel())
    return q


def _box_inertia(m, a, b, c):
    return m * np.array([b * b + c * c, a * a + c * c, a * a + b * b]) / 12.0


def _roller_frames(hand: int):
    """(position, quaternion) of each roller in its wheel's frame (axle along y).

    Roller k sits at angle theta_k = 2 pi k / N about the axle (theta = 0 straight down),
    its axis a_k = cos(gamma) e_t + hand sin(gamma) y with e_t the rim's direction of
    motion for a positive wheel rate; the roller's local z is its axis.
    """
    frames = []
    g = ROLLER_ANGLE
    for k in range(N_ROLLERS):
        th = 2 * math.pi * k / N_ROLLERS
        e_r = np.array([math.sin(th), 0.0, -math.cos(th)])
        e_t = np.array([math.cos(th), 0.0, math.sin(th)])
        a = math.cos(g) * e_t + hand * math.sin(g) * np.array([0.0, 1.0, 0.0])
        frames.append((ROLLER_CENTRE * e_r, _quat_from_axes(e_r, np.cross(a, e_r), a)))
    return frames


def model_xml(actuator: str = "motor", kv: float = 20.0, vehicle: Vehicle = BUNDLED) -> str:
    """The MJCF text of ``vehicle``.  ``actuator="motor"``: torque motors (the run);
    ``"velocity"``: velocity servos with gain ``kv`` [N m s/rad] (the kinematic check)."""
    hub_i = HUB_MASS * np.array(
        [(3 * HUB_RADIUS**2 + HUB_WIDTH**2) / 12, HUB_RADIUS**2 / 2, (3 * HUB_RADIUS**2 + HUB_WIDTH**2) / 12]
    )
    a, c = ROLLER_RADIUS, ROLLER_HALF_LENGTH
    roller_i = ROLLER_MASS / 5 * np.array([a * a + c * c, a * a + c * c, 2 * a * a])
    preload = (vehicle.chassis_mass * 9.81 / 4) / SUSPENSION_STIFFNESS  # wheel at q = 0 on average
    z0 = R + CHASSIS_HEIGHT
    wheels, actuators = [], []
    for name, x, y, hand in vehicle.wheels():
        rollers = []
        for k, (pos, quat) in enumerate(_roller_frames(hand)):
            rollers.append(f"""
          <body name="{name}_roller{k}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">
            <inertial pos="0 0 0" mass="{ROLLER_MASS}" diaginertia="{_fmt(roller_i)}"/>
            <joint name="{name}_roller{k}" type="hinge" axis="0 0 1" damping="{ROLLER_DAMPING}"/>
            <geom type="ellipsoid" size="{_fmt([a, a, c])}" class="roller"/>
          </body>""")
        wheels.append(f"""
      <body name="{name}" pos="{_fmt([x, y, -CHASSIS_HEIGHT])}">
        <inertial pos="0 0 0" mass="{HUB_MASS}" diaginertia="{_fmt(hub_i)}"/>
        <joint name="{name}_suspension" type="slide" axis="0 0 1" stiffness="{SUSPENSION_STIFFNESS}"
               damping="{SUSPENSION_DAMPING}" springref="{-preload:.10g}"/>
        <joint name="{name}_joint" type="hinge" axis="0 1 0" damping="{AXLE_DAMPING}"
               frictionloss="{AXLE_FRICTION}"/>
        <geom type="cylinder" size="{HUB_RADIUS} {HUB_WIDTH / 2}" euler="90 0 0" class="visual"/>{"".join(rollers)}
      </body>""")
        if actuator == "motor":
            actuators.append(f'<motor name="{name}" joint="{name}_joint" gear="1" ctrlrange="-20 20"/>')
        else:
            actuators.append(
                f'<velocity name="{name}" joint="{name}_joint" kv="{kv}" ctrlrange="-200 200" forcerange="-20 20"/>'
            )
    gx = 0.5 * (vehicle.rho2 - vehicle.rho1)  # geometric centre, in front of C
    return f"""<mujoco model="mecanum_rollers">
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" gravity="0 0 -9.81"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="roller">
      <geom contype="1" conaffinity="0" condim="3" friction="{vehicle.friction} 0 0" solref="{SOLREF}"
            solimp="{SOLIMP}"/>
    </default>
    <default class="visual"><geom contype="0" conaffinity="0" mass="0"/></default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 0.1" contype="0" conaffinity="1" friction="{vehicle.friction} 0 0"
          solref="{SOLREF}" solimp="{SOLIMP}"/>
    <body name="chassis" pos="0 0 {z0}">
      <freejoint name="chassis"/>
      <inertial pos="0 0 0" mass="{vehicle.chassis_mass}"
                diaginertia="{_fmt(_box_inertia(vehicle.chassis_mass, *CHASSIS_BOX))}"/>
      <geom type="box" pos="{gx} 0 0.02" size="{_fmt(np.array(CHASSIS_BOX) / 2)}" class="visual"/>
      <site name="C" pos="0 0 0"/>{"".join(wheels)}
    </body>
  </worldbody>
  <actuator>
    {chr(10).join("    " + s for s in actuators).strip()}
  </actuator>
</mujoco>
"""


def build_model(actuator: str = "motor", kv: float = 20.0, vehicle: Vehicle = BUNDLED):
    """The compiled ``mujoco.MjModel`` (see :func:`model_xml`)."""
    import mujoco

    return mujoco.MjModel.from_xml_string(model_xml(actuator, kv, vehicle))


# ---------------------------------------------------------------------------- state access


class _Index:
    """Addresses of the chassis free joint and the wheel hinges in qpos / qvel."""

    def __init__(self, model):
        j = model.joint("chassis")
        self.free_q, self.free_v = int(j.qposadr[0]), int(j.dofadr[0])
        self.wheel_q = np.array([int(model.joint(n + "_joint").qposadr[0]) for n, *_ in WHEELS])
        self.wheel_v = np.array([int(model.joint(n + "_joint").dofadr[0]) for n, *_ in WHEELS])


def _yaw(quat) -> np.ndarray:
    """Heading psi (z-y-x Euler yaw) of unit quaternions (..., 4) = (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(quat), -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _yaw_rate(quat, omega_body) -> np.ndarray:
    """psidot from body angular velocity (p, q, r): (q sin(roll) + r cos(roll)) / cos(pitch)."""
    w, x, y, z = np.moveaxis(np.asarray(quat), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))
    _, q, r = np.moveaxis(np.asarray(omega_body), -1, 0)
    return (q * np.sin(roll) + r * np.cos(roll)) / np.cos(pitch)


def _snapshot(data, ix: _Index) -> np.ndarray:
    """One row of the sampled state: x, y, psi (wrapped), xdot, ydot, psidot, Omega_body_z,
    phi1..4, phidot1..4 (15 numbers).  MuJoCo's free joint carries the linear velocity of
    the body origin (here C) in world axes and the angular velocity in body axes."""
    q = data.qpos[ix.free_q : ix.free_q + 7]
    v = data.qvel[ix.free_v : ix.free_v + 6]
    quat = q[3:7]
    return np.concatenate(
        [
            q[:2],
            [_yaw(quat)],
            v[:2],
            [_yaw_rate(quat, v[3:6])],
            [v[5]],
            data.qpos[ix.wheel_q],
            data.qvel[ix.wheel_v],
        ]
    )


def settle(model, data, seconds: float = 0.5) -> None:
    """Let the vehicle sink onto its suspension at rest (zero controls), then zero the clock."""
    import mujoco

    data.ctrl[:] = 0.0
    mujoco.mj_step(model, data, nstep=round(seconds / model.opt.timestep))
    data.time = 0.0


# ---------------------------------------------------------------------------- true parameters


def _subtree(model, root: int) -> list[int]:
    return [b for b in range(model.nbody) if _ancestor(model, b, root)]


def _ancestor(model, body: int, root: int) -> bool:
    while body != root and body != 0:
        body = int(model.body_parentid[body])
    return body == root


def _inertia_about(data, model, bodies, point) -> np.ndarray:
    """World-axes inertia tensor (3, 3) of ``bodies`` about ``point``, at the data's pose."""
    total = np.zeros((3, 3))
    for b in bodies:
        rot = data.ximat[b].reshape(3, 3)
        r = data.xipos[b] - point
        m = model.body_mass[b]
        total += rot @ np.diag(model.body_inertia[b]) @ rot.T + m * (r @ r * np.eye(3) - np.outer(r, r))
    return total


def envelope(model, wheel: str = "front_left", samples: int = 721) -> np.ndarray:
    """Radius of the rollers' envelope [m] below the axle over one roller pitch of wheel
    rotation (``samples`` angles): for each angle the lowest point of any roller, from the
    ellipsoids' support functions (geom sizes and frames of the compiled model)."""
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    w = model.body(wheel).id
    centre, wrot = data.xpos[w], data.xmat[w].reshape(3, 3)
    geoms = [
        g
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_ELLIPSOID and _ancestor(model, int(model.geom_bodyid[g]), w)
    ]
    out = np.empty(samples)
    for i, alpha in enumerate(np.linspace(0.0, 2 * np.pi / N_ROLLERS, samples)):
        # Turning the wheel by alpha about its axle = looking along a direction turned by -alpha.
        ca, sa = np.cos(alpha), np.sin(alpha)
        down = wrot @ np.array([sa, 0.0, -ca])  # wheel frame: rotate "down" by -alpha about y
        best = -np.inf
        for g in geoms:
            rot = data.geom_xmat[g].reshape(3, 3)
            shape = rot @ np.diag(model.geom_size[g] ** 2) @ rot.T
            best = max(best, (data.geom_xpos[g] - centre) @ down + np.sqrt(down @ shape @ down))
        out[i] = best
    return out


def true_params(model) -> mj.Params:
    """The reduced parameters of the compiled MuJoCo vehicle (model-notes sections 2 and 6).

    m0: mass of the chassis (everything rigidly attached to it; the suspension has no
    carriage of its own, the slide joints move the wheel assemblies); m1: one wheel assembly
    (hub and its 12 rollers); J0: the chassis' yaw inertia about its centre of mass C;
    J1, J2: one wheel assembly's inertia about its axle and about the vertical through its
    centre (rollers frozen in place; with 12-fold symmetry the inertia is the same about
    every diameter); rho1, rho2, l: from C to the rear and front axles and to the wheel
    centres sideways; R: the mean radius of the rollers' envelope; b, tau_c: the axle
    hinge's damping and friction loss; omega_s: the project's smoothing rate.  ``b_roller``
    is left at 0: the rollers' rolling loss is no one parameter of the compiled model (its
    roller hinges, contacts and suspension together; see ``mujoco_study.py``'s audit).
    """
    import mujoco

    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    chassis = model.body("chassis").id
    rigid = [b for b in _subtree(model, chassis) if all(model.body_jntnum[a] == 0 for a in _path(model, b, chassis))]
    m0 = float(sum(model.body_mass[b] for b in rigid))
    c = sum(model.body_mass[b] * data.xipos[b] for b in rigid) / m0
    frame = data.xmat[chassis].reshape(3, 3)
    J0 = float((frame.T @ _inertia_about(data, model, rigid, c) @ frame)[2, 2])
    wheels = {}
    for name, *_ in WHEELS:
        w = model.body(name).id
        bodies = _subtree(model, w)
        centre = data.xpos[w]
        inertia = frame.T @ _inertia_about(data, model, bodies, centre) @ frame
        wheels[name] = {
            "m": float(sum(model.body_mass[b] for b in bodies)),
            "J1": float(inertia[1, 1]),
            "J2": float(inertia[2, 2]),
            "pos": frame.T @ (centre - c),
        }
    fl, rl = wheels["front_left"], wheels["rear_left"]
    hinge = model.joint("front_left_joint")
    return mj.Params(
        m0=m0,
        m1=fl["m"],
        J0=J0,
        J1=fl["J1"],
        J2=fl["J2"],
        rho1=float(-rl["pos"][0]),
        rho2=float(fl["pos"][0]),
        l=float(fl["pos"][1]),
        R=float(envelope(model).mean()),
        b=float(model.dof_damping[hinge.dofadr[0]]),
        tau_c=float(model.dof_frictionloss[hinge.dofadr[0]]),
        omega_s=OMEGA_S,
    )


def _path(model, body: int, root: int) -> list[int]:
    """Bodies from ``body`` up to (and including) ``root``, whose joints decide rigidity;
    the root's own joint (the chassis' free joint) does not count."""
    out = []
    while body != root:
        out.append(body)
        body = int(model.body_parentid[body])
    return out


# ---------------------------------------------------------------------------- kinematic check

#: Body velocities (u1 [m/s], u2 [m/s], Omega [rad/s]) of the roller-direction check.
CHECK_MOTIONS = {
    "forward": (0.5, 0.0, 0.0),
    "sideways": (0.0, 0.5, 0.0),
    "rotation": (0.0, 0.0, 1.0),
    "mixed": (0.4, -0.3, 0.6),
}


def kinematic_factors(
    motions=CHECK_MOTIONS, seconds: float = 2.0, ramp: float = 0.3, skip: float = 0.8, model=None
) -> dict[str, dict]:
    """Drive at constant body velocities by prescribing the wheel rates of (2.13)-(2.16)
    (velocity servos) and compare the wheel rates MuJoCo's vehicle needs with the
    constraints applied to the body velocity it reaches.

    For each motion: ``factor`` = the least-squares scale f with R phidot = f W u, the
    wheel rates and body velocity averaged over ``[skip, seconds]`` (ramped up over the
    first ``ramp`` seconds); 1 is the reduced model's kinematics exactly, more means the
    wheels turn faster than the constraints say (discrete rollers: sideways about 1.012 for
    12 rollers); ``u`` the mean body velocity reached, ``u_cmd`` the one asked for.
    """
    import mujoco

    model = model or build_model("velocity")
    ix = _Index(model)
    p = true_params(model)
    W = np.asarray(mj.wheel_matrix(p))
    out = {}
    for name, u_cmd in motions.items():
        data = mujoco.MjData(model)
        settle(model, data)
        target = np.asarray(mj.wheel_rates_from_body(p, jnp.asarray(u_cmd, dtype=float)))
        rows = []
        for _ in range(round(seconds / model.opt.timestep)):
            data.ctrl[:] = target * min(data.time / ramp, 1.0)
            mujoco.mj_step(model, data)
            if data.time > skip:
                rows.append(_snapshot(data, ix))
        rows = np.asarray(rows)
        c, s = np.cos(rows[:, 2]), np.sin(rows[:, 2])
        u = np.column_stack([c * rows[:, 3] + s * rows[:, 4], -s * rows[:, 3] + c * rows[:, 4], rows[:, 6]]).mean(
            axis=0
        )
        wu, rphid = W @ u, p.R * rows[:, 11:15].mean(axis=0)
        out[name] = {"factor": float(wu @ rphid / (wu @ wu)), "u": u, "u_cmd": np.asarray(u_cmd, float)}
    return out


#: Forward speeds of the tow test [m/s]: the range the runs drive at (their top speed is
#: about 1 m/s), each driven forward and backward.
TOW_SPEEDS = tuple(round(0.1 * k, 1) for k in range(1, 11))


#: Directions of the tow tests the generator prints: straight ahead spins no roller,
#: sideways spins every roller in contact.
TOW_MOTIONS = {"forward": (1.0, 0.0, 0.0), "sideways": (0.0, 1.0, 0.0)}


def tow_test(
    speeds=TOW_SPEEDS,
    motion=(1.0, 0.0, 0.0),
    seconds: float = 3.0,
    ramp: float = 0.3,
    skip: float = 1.5,
    lifted: bool = False,
    model=None,
) -> dict:
    """The wheel-level loss as a test rig measures it: drive at constant speeds (straight
    ahead unless ``motion`` says otherwise; velocity servos, every wheel at ``v / R``) and read the mean torque the motors
    need once the vehicle runs steadily.  Straight ahead spins no roller (each wheel
    centre's sideways speed is zero), so the rollers' rolling loss ``b_roller`` takes no
    part; what the torque pays for is the axle's damping and friction and whatever else
    the vehicle loses per metre rolled (roller hand-overs, contact and suspension motion).
    ``motion`` (body u1 [m/s], u2 [m/s], Omega [rad/s] per unit of speed) drives another
    direction instead: ``(0, 1, 0)`` sideways, where every roller in contact spins.

    ``lifted=True`` is the same test with the vehicle off the floor (contacts and gravity
    off), the wheels turning alternately forward and backward so that their reaction
    torques on the chassis cancel: it measures the axle alone, and checks the method.

    Returns ``rate`` (n,) the mean |wheel rate| [rad/s] per drive (each speed forward,
    then backward), ``torque`` (n,) the mean torque per wheel that rate needs [N m]
    (``sum_i M_i phidot_i / sum_i |phidot_i|``: the power the four wheels take, which
    velocity servos that push each other about cannot hide), and the straight line
    ``torque = b |rate| + tau_c`` through them by least squares: ``b``, ``tau_c`` (the
    reduced model's two wheel loss terms, at the rates the runs use) and ``residual``
    [N m], the RMS distance of the drives from that line (the loss is not exactly of the
    model's form where it is not zero).
    """
    import mujoco

    model = model or build_model("velocity")
    if lifted:
        model = copy.copy(model)  # the caller's model keeps its floor and gravity
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
        model.opt.gravity[:] = 0.0
    ix = _Index(model)
    p = true_params(model)
    unit = np.asarray(mj.wheel_rates_from_body(p, jnp.asarray(motion, dtype=float)))
    pattern = np.array([1.0, -1.0, 1.0, -1.0]) * np.abs(unit) if lifted else unit
    rate, torque = [], []
    for v in list(speeds) + [-s for s in speeds]:
        data = mujoco.MjData(model)
        settle(model, data)
        target = pattern * v
        power, turning, samples = 0.0, 0.0, 0
        for _ in range(round(seconds / model.opt.timestep)):
            data.ctrl[:] = target * min(data.time / ramp, 1.0)
            mujoco.mj_step(model, data)
            if data.time > skip:
                w = data.qvel[ix.wheel_v]
                power += float(data.actuator_force[:4] @ w)
                turning += float(np.abs(w).sum())
                samples += 1
        rate.append(turning / (4 * samples))
        torque.append(power / turning)
    rate, torque = np.asarray(rate), np.asarray(torque)
    (b, tau_c), *_ = np.linalg.lstsq(np.column_stack([rate, np.ones_like(rate)]), torque, rcond=None)
    return {
        "rate": rate,
        "torque": torque,
        "b": float(b),
        "tau_c": float(tau_c),
        "residual": float(np.sqrt(np.mean((torque - b * rate - tau_c) ** 2))),
    }


# ---------------------------------------------------------------------------- the run

# (x [m], y [m], psi [rad], seconds): manoeuvres inside +-2.5 m, 40 s in all; turns in
# place (J0), straight runs and strafing (m), translation while turning (rho1, J0, m).
WAYPOINTS = [
    (1.5, 0.0, 0.0, 4.0),  # forward
    (1.5, 1.5, 0.0, 3.5),  # strafe left
    (0.0, 0.0, 0.0, 4.0),  # diagonal back
    (0.0, 0.0, np.pi / 2, 3.0),  # turn in place
    (-1.5, -1.5, np.pi, 4.5),  # translate while turning
    (-1.5, 1.0, np.pi, 4.0),  # strafe (sideways in the world: the robot faces -x)
    (1.0, -1.0, 0.0, 5.0),  # diagonal with rotation
    (1.0, -1.0, -np.pi, 3.0),  # turn in place the other way
    (0.0, 1.8, -np.pi / 2, 4.5),  # translate while turning
    (0.0, 0.0, 0.0, 4.5),  # home while turning back
]


#: Torque limit of the controller [N m].  generate.py's 1.5 N m makes the lightly loaded front
#: wheels (C is behind the centre) spin at the start of each manoeuvre: the roller-axis force
#: sqrt(2) M / R = 42 N against about 45 N of load, with a friction coefficient of 1.
TORQUE_LIMIT = 1.0


def _controller(p: mj.Params, pose, vel, goal, t, phases, torque_limit: float = TORQUE_LIMIT):
    """Pose -> body velocity -> wheel-rate tracking plus a multisine dither on the torques
    (as ``datasets/generate.py`` drives ``nexus_run``), from MuJoCo's true state; the
    gain and the dither grow with ``torque_limit`` beyond :data:`TORQUE_LIMIT`."""
    psi = pose[2]
    err = np.asarray(goal[:2]) - pose[:2]
    e_body = np.array([np.cos(psi) * err[0] + np.sin(psi) * err[1], -np.sin(psi) * err[0] + np.cos(psi) * err[1]])
    v_cmd = 1.2 * e_body
    speed = np.linalg.norm(v_cmd)
    if speed > 1.0:
        v_cmd *= 1.0 / speed
    om_cmd = np.clip(1.5 * (goal[2] - psi), -1.5, 1.5)
    u = np.asarray(mj.world_to_body(psi, jnp.asarray(vel)))
    rate_err = np.asarray(mj.wheel_rates_from_body(p, jnp.asarray([v_cmd[0], v_cmd[1], om_cmd]) - u))
    hard = torque_limit / TORQUE_LIMIT
    dither = 0.12 * hard * np.sin(2 * np.pi * np.array([0.7, 1.3, 1.9, 2.9]) * t + phases)
    return np.clip(0.08 * hard * rate_err + dither, -torque_limit, torque_limit)


def closed_loop_run(
    model=None, waypoints=WAYPOINTS, seed: int = SEED, monitor=None, torque_limit: float = TORQUE_LIMIT
) -> dict[str, np.ndarray]:
    """Drive MuJoCo's vehicle through ``waypoints`` with torques updated at 50 Hz and held
    (at most ``torque_limit`` [N m]: beyond :data:`TORQUE_LIMIT` the controller drives harder).

    ``monitor(model, data)``, where given, is called after settling and after every physics
    step (it must not change the state; the energy audit of ``mujoco_study.py`` uses it).

    Returns ``t`` (n,) on the physics grid, ``states`` (n, 15) as :func:`_snapshot` with the
    heading unwrapped, ``acc`` (n - 1, 2) MuJoCo's world acceleration of C over each step
    (the integrator's (v_{k+1} - v_k) / dt), ``t_cmd`` (T,) and ``commands`` (T, 4) the
    held torques [N m].
    """
    import mujoco

    model = model or build_model()
    ix = _Index(model)
    p = true_params(model)
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, 4)
    data = mujoco.MjData(model)
    settle(model, data)
    dt = model.opt.timestep
    rows = [_snapshot(data, ix)]
    if monitor is not None:
        monitor(model, data)
    t_cmd, commands = [], []
    heading = rows[0][2]  # continuous, for the controller
    for x, y, psi_goal, seconds in waypoints:
        for _ in range(round(seconds / (CONTROL_EVERY * dt))):
            now = rows[-1]
            heading = now[2] + 2 * np.pi * np.round((heading - now[2]) / (2 * np.pi))
            pose = np.array([now[0], now[1], heading])
            torque = _controller(
                p, pose, now[3:6], (x, y, psi_goal), len(t_cmd) * CONTROL_EVERY * dt, phases, torque_limit
            )
            t_cmd.append(len(t_cmd) * CONTROL_EVERY * dt)
            commands.append(torque)
            data.ctrl[:] = torque
            for _ in range(CONTROL_EVERY):
                mujoco.mj_step(model, data)
                rows.append(_snapshot(data, ix))
                if monitor is not None:
                    monitor(model, data)
    states = np.asarray(rows)
    states[:, 2] = np.unwrap(states[:, 2])
    t = np.arange(len(states)) * dt
    return {
        "t": t,
        "states": states,
        "acc": np.diff(states[:, 3:5], axis=0) / dt,
        "t_cmd": np.asarray(t_cmd),
        "commands": np.asarray(commands),
    }


# ---------------------------------------------------------------------------- sensors


def record(
    run: dict, sensors: mj.SensorModel = mj.REALISTIC, seed: int = SEED, pose_arm: tuple[float, float] = (0.0, 0.0)
) -> mj.RunLog:
    """The :class:`mecanum_jax.RunLog` MuJoCo's run would give, built as
    :func:`mecanum_jax.record` builds one (same streams, draws in the same order) except
    that the IMU reads MuJoCo's own accelerations instead of the reduced model's.

    Pose of the point ``pose_arm`` from C (x, y, unwrapped psi) and wheel angles by cubic Hermite interpolation of the
    physics-step samples with their velocities; wheel rates and the gyro (the chassis'
    body-z angular rate) linearly; the accelerometer: the world acceleration of C over each
    physics step, turned into the body axes by the heading, linearly between step midpoints.
    """
    tg, x = run["t"], run["states"]
    # The mocap body at ``pose_arm`` (body frame, from C): its pose and world velocity.
    arm = jnp.asarray(pose_arm, dtype=float)
    pose = np.asarray(mj.point_pose(jnp.asarray(x[:, 0:3]), arm))
    vel = np.asarray(mj.point_velocity(jnp.asarray(x[:, 3:6]), jnp.asarray(x[:, 2]), arm))
    phi, phid = x[:, 7:11], x[:, 11:15]
    rng = np.random.default_rng(seed)
    t_end = float(tg[-1])
    pose_stream, joints = sample_pose_and_encoders(tg, pose, vel, phi, phid, sensors, rng, seed)
    log = mj.RunLog(
        torques=mj.Stream(t=np.asarray(run["t_cmd"], float), values=np.asarray(run["commands"], float)),
        joints=joints,
        pose=pose_stream,
        noise=sensor_noise(sensors),
        start_ns=START_NS,
    )
    if sensors.imu_rate:
        ti = jittered_stamps(rng, sensors.imu_rate, t_end, sensors.jitter)
        tm = 0.5 * (tg[1:] + tg[:-1])
        psi_m = 0.5 * (pose[1:, 2] + pose[:-1, 2])
        c, s = np.cos(psi_m), np.sin(psi_m)
        ax, ay = run["acc"][:, 0], run["acc"][:, 1]
        acc_b = np.column_stack([np.interp(ti, tm, c * ax + s * ay), np.interp(ti, tm, -s * ax + c * ay)])
        gyro = np.interp(ti, tg, x[:, 6])
        gyro = gyro + sensors.gyro_bias + rng.normal(scale=sensors.gyro_noise, size=len(ti))
        acc_b = acc_b + sensors.accel_bias + rng.normal(scale=sensors.accel_noise, size=acc_b.shape)
        log.imu = mj.Stream(t=ti, values=gyro[:, None], extra={"linear_acceleration": acc_b})
    return log


# ---------------------------------------------------------------------------- open-loop drift


#: Start times [s] of the open-loop drift check: every 2 s, each with 4 s of run after it.
DRIFT_STARTS = tuple(float(t) for t in np.arange(2.0, 35.0, 2.0))


def open_loop_drift(
    run: dict, truth: mj.Params, starts=DRIFT_STARTS, horizons=(0.5, 2.0, 4.0)
) -> dict[float, dict[str, np.ndarray]]:
    """Run the reduced model (:func:`mecanum_jax.simulate`, RK4 at 1 ms) open loop under the
    logged held torques from MuJoCo's true state at each of ``starts`` [s] (on the command
    grid, each at least ``max(horizons)`` before the end) and measure how far it drifts
    from MuJoCo's path.

    Returns, for each horizon [s], ``position`` (per start: distance between the two
    positions of C [m]) and ``heading`` (per start: model minus MuJoCo heading [rad]).
    """
    tg, x = run["t"], run["states"]
    dt_cmd = float(run["t_cmd"][1] - run["t_cmd"][0])
    n_cmd = round(max(horizons) / dt_cmd)
    sub = round(dt_cmd / 1e-3)
    per_cmd = round(dt_cmd / (tg[1] - tg[0]))  # physics samples per command
    c0 = np.array([round(t0 / dt_cmd) for t0 in starts])
    if (c0 + n_cmd > len(run["commands"])).any():
        raise ValueError(f"starts {starts} leave less than {max(horizons)} s of the run")
    s = x[c0 * per_cmd]
    states = mj.State(
        pose=jnp.asarray(s[:, 0:3]), velocity=jnp.asarray(s[:, 3:6]), wheel_angles=jnp.asarray(s[:, 7:11])
    )
    torques = jnp.asarray(np.stack([run["commands"][c : c + n_cmd] for c in c0]))
    rollout = jax.jit(jax.vmap(lambda st, tq: mj.simulate(truth, st, tq, dt_cmd, substeps=sub).pose))
    pose = np.asarray(rollout(states, torques))
    out = {}
    for h in horizons:
        i = round(h / dt_cmd)
        ref = x[(c0 + i) * per_cmd]
        out[h] = {"position": np.hypot(*(pose[:, i, :2] - ref[:, :2]).T), "heading": pose[:, i, 2] - ref[:, 2]}
    return out


#: Lever arm [m] that weighs the yaw rate's rows against the velocities' in
#: :func:`equation_error_fit`: about the distance from C to a wheel.
YAW_LEVER = 0.3


def equation_error_fit(
    run: dict,
    truth: mj.Params,
    free=("m0", "J0", "J1", "b", "tau_c"),
    force_scale=(1.0, 1.0, 1.0),
    skip: float = 1.0,
    iterations: int = 6,
) -> dict[str, float]:
    """The best the reduced model can do on MuJoCo's own noise-free motion (``run``, as
    :func:`closed_loop_run` returns it), without integrating it: least squares of the change of MuJoCo's world velocity (x', y', psi')
    over each torque hold period against the reduced model's accelerations (2.43)-(2.45)
    summed over the physics steps inside it, evaluated on MuJoCo's states with the held
    torques (Gauss-Newton from the truth; the first ``skip`` s left out).  The velocity
    changes carry the contacts' chatter as output noise only (a force-residual form, with
    the accelerations multiplying the masses, would bias them low), and averaging over
    the hold period cuts it down.  The yaw rows are weighted by :data:`YAW_LEVER` squared
    (rad/s against m/s).

    ``force_scale`` scales the wheel torques' generalised forces per body direction
    (forward, sideways, yaw): by the power balance a wheel that must turn ``f`` times as
    fast as the constraints say for a body speed pushes ``f`` times as hard along it, so
    the discrete rollers' factors of :func:`kinematic_factors` ask how much of a bias
    those factors explain.

    Returns each free parameter's relative error against ``truth`` and ``rms``, the
    residual's RMS [m/s per hold period].
    """
    from mecanum_jax.dynamics import accelerations_body

    x, dt = run["states"], float(run["t"][1] - run["t"][0])
    per = round(float(run["t_cmd"][1] - run["t_cmd"][0]) / dt)
    first = round(skip / (per * dt))
    periods = np.arange(first, len(run["commands"]))
    steps = (periods[:, None] * per + np.arange(per)[None, :]).ravel()
    psi = jnp.asarray(x[steps, 2])
    # Body velocity with the chassis' own yaw rate Omega (MuJoCo's body-z rate) as its third entry.
    u = mj.world_to_body(psi, jnp.asarray(np.column_stack([x[steps, 3:5], x[steps, 6]])))
    torques = jnp.asarray(np.repeat(run["commands"][periods], per, axis=0))
    phid = jnp.asarray(x[steps, 11:15])
    turn = mj.body_to_world(psi, jnp.stack([-u[:, 1], u[:, 0], jnp.zeros_like(psi)], axis=-1))
    end, start = (periods + 1) * per, periods * per
    observed = jnp.asarray(np.column_stack([x[end, 3:5] - x[start, 3:5], x[end, 5] - x[start, 5]]))
    B = np.asarray(mj.wheel_matrix(truth)).T / float(truth.R)  # F = B M
    scaled = jnp.asarray(np.linalg.pinv(B) @ np.diag(np.asarray(force_scale, float)) @ B)
    weight = jnp.asarray([1.0, 1.0, YAW_LEVER])
    base = np.array([float(getattr(truth, n)) for n in free])

    def residual(theta):
        p = truth.replace(**dict(zip(free, theta * base)))
        effective = (torques - mj.friction_torques(p, phid)) @ scaled.T
        # d/dt (Rot(psi) u) = Rot(psi) u' + Omega Rot(psi) (-u2, u1), as mecanum_jax.accelerations turns it.
        world = mj.body_to_world(psi, accelerations_body(p, u, effective)) + u[:, 2:3] * turn
        change = dt * world.reshape(len(periods), per, 3).sum(axis=1)
        return ((change - observed) * weight[None, :]).ravel()

    theta = jnp.ones(len(free))
    for _ in range(iterations):
        J = jax.jacfwd(residual)(theta)
        theta = theta - jnp.linalg.lstsq(J, residual(theta))[0]
    out = {n: float(v - 1) for n, v in zip(free, theta)}
    out["rms"] = float(jnp.sqrt(jnp.mean(residual(theta) ** 2)))
    return out


# ---------------------------------------------------------------------------- main


def bundled_recording(run: dict, truth: mj.Params, seed: int, description: str, generator: str) -> mj.RunLog:
    """:func:`record` of ``run`` as the bundled file is recorded: the realistic sensors, the
    mocap body at the geometric centre G (3 cm ahead of C), as on a real robot, and the IMU
    at C, i.e. (rho1 - rho2) / 2 from G; the nominal NEXUS values as the vehicle metadata,
    ``truth`` as the truth (less ``b_roller``: the compiled model has no such parameter; its
    rollers' and contacts' losses are what ``mujoco_study.py``'s energy books measure)."""
    g = float(truth.rho2 - truth.rho1) / 2
    rec = record(run, mj.REALISTIC, seed=seed, pose_arm=(g, 0.0))
    rec.mounting = mj.Mounting(imu_x=-g)
    rec.vehicle = {k: float(v) for k, v in mj.nexus_params().to_dict().items()}
    rec.truth = {k: float(v) for k, v in truth.to_dict().items() if k != "b_roller"}
    rec.info = {"description": description, "generator": generator}
    return rec


def make_run(seed: int = SEED, log=print) -> tuple[mj.RunLog, dict]:
    """Build the vehicle, run the checks, drive the 40 s run and record it.  Returns the
    recording and what was measured (also passed, as lines of text, to ``log``)."""
    wall = time.perf_counter()
    model = build_model()
    truth = true_params(model)
    ripple = envelope(model)
    log(
        f"vehicle: {model.nbody - 1} bodies, {model.nv} dofs, timestep {model.opt.timestep * 1e3:g} ms; "
        f"envelope radius {ripple.min() * 1e3:.4f}..{ripple.max() * 1e3:.4f} mm"
    )
    log("true parameters: " + ", ".join(f"{k}={float(v):.6g}" for k, v in truth.to_dict().items()))
    factors = kinematic_factors()
    for name, f in factors.items():
        log(
            f"kinematic factor {name:9s} {f['factor']:.5f}  (u reached {np.round(f['u'], 4)} "
            f"for {np.round(f['u_cmd'], 4)})"
        )
    tows = {name: tow_test(motion=motion) for name, motion in TOW_MOTIONS.items()}
    for name, tow in tows.items():
        low = tow["torque"][:3] - truth.tau_c - truth.b * tow["rate"][:3]
        log(
            f"tow test {name:9s} torque = {tow['b']:.5f} |rate| + {tow['tau_c']:.5f} N m over "
            f"{tow['rate'].min():.0f}..{tow['rate'].max():.0f} rad/s (rms off the line {tow['residual']:.5f}); "
            f"{1e3 * low.mean():.2f} mN m above the axle's own at the lowest speeds"
        )
    run = closed_loop_run(model, seed=seed)
    speed = np.hypot(run["states"][:, 3], run["states"][:, 4])
    reach = np.abs(run["states"][:, :2]).max()
    if speed.max() >= 1.5 or reach >= 2.5:
        raise RuntimeError(f"the run left its envelope: top speed {speed.max():.3f} m/s, reach {reach:.3f} m")
    log(
        f"run: {run['t'][-1]:.2f} s, top speed {speed.max():.3f} m/s, top yaw rate "
        f"{np.abs(run['states'][:, 5]).max():.3f} rad/s, reach {reach:.3f} m, "
        f"|torque| <= {np.abs(run['commands']).max():.3f} N m"
    )
    scale = tuple(factors[k]["factor"] for k in ("forward", "sideways", "rotation"))
    for label, sc in (("", (1.0, 1.0, 1.0)), (" with the rollers' kinematic factors in the wheels' forces", scale)):
        errors = equation_error_fit(run, truth, force_scale=sc)
        log(
            f"equation-error fit on MuJoCo's noise-free motion{label}: "
            + ", ".join(f"{k} {v:+.2%}" for k, v in errors.items() if k != "rms")
        )
    drift = open_loop_drift(run, truth)
    log(
        f"open-loop drift of the reduced model at the true parameters from MuJoCo's state at "
        f"{len(next(iter(drift.values()))['position'])} starts:"
    )
    for h, d in drift.items():
        pos, head = 1e3 * d["position"], 1e3 * np.abs(d["heading"])
        log(
            f"  after {h:g} s: position median {np.median(pos):.1f} mm, mean {pos.mean():.1f}, max {pos.max():.1f}; "
            f"heading median {np.median(head):.1f} mrad, max {head.max():.1f}"
        )
    rec = bundled_recording(
        run,
        truth,
        seed,
        description="MuJoCo mecanum vehicle with 12 explicit passive rollers per wheel, compliant "
        "contacts and sprung suspension: 40 s closed-loop manoeuvres, off-centre mass, "
        "axle friction, realistic sensors (IMU from MuJoCo's accelerations, at C); pose of "
        "the geometric centre",
        generator="datasets/generate_mujoco.py",
    )
    measured = {
        "factors": factors,
        "tow": tows,
        "drift": drift,
        "duration": float(run["t"][-1]),
        "max_speed": float(speed.max()),
        "wall": time.perf_counter() - wall,
    }
    log(f"wall time {measured['wall']:.1f} s")
    return rec, measured


def require_mujoco(parser: argparse.ArgumentParser) -> None:
    """Exit with one line (code 2) where MuJoCo, an optional extra, is not installed."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        parser.error('needs MuJoCo, an optional extra: pip install -e ".[mujoco]"')


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(HERE), help="folder to write into (default: datasets/)")
    args = parser.parse_args(argv)
    if not Path(args.out).is_dir():  # before a minute of simulation, not after it
        parser.error(f"--out {args.out}: no such folder")
    require_mujoco(parser)
    rec, _ = make_run(log=lambda line: print(line, file=sys.stderr))
    path = Path(args.out) / OUT_NAME
    mj.save_run(path, rec)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
