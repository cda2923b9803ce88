"""Turn a simulated trajectory into the recording a real robot would produce.

Each sensor samples the trajectory at its own rate with its own timing jitter: motion
capture (pose of C with position and heading noise), wheel encoders (angles quantised to a
number of counts per revolution, rates with noise), an optional IMU (yaw rate and body
accelerations with noise and constant bias).  Values are taken at the (jittered) stamps
themselves by cubic Hermite interpolation of the trajectory, which uses the velocities the
trajectory carries; on a 1 ms grid its error is far below any sensor noise.  Everything is
drawn from one seed, so a recording is reproducible bit for bit.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from .integrate import Trajectory
from .logs import RunLog, Stream, zoh_resample
from .mounting import Mounting, lever_arm, point_acceleration, point_pose, point_velocity
from .params import Params

__all__ = [
    "SensorModel",
    "IDEAL",
    "REALISTIC",
    "START_NS",
    "record",
    "hermite",
    "run_from_trajectory",
    "jittered_stamps",
    "sample_pose_and_encoders",
    "sensor_noise",
]

#: Absolute time of t = 0 of every simulated recording [ns since the epoch]:
#: 2026-01-01T12:00:00Z, fixed so that a recording is reproducible bit for bit.
START_NS = 1_767_268_800 * 1_000_000_000


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """Rates [Hz], noise standard deviations and biases of the simulated sensors."""

    pose_rate: float = 120.0
    pose_noise: float = 5e-4  # m, per axis
    heading_noise: float = 3e-3  # rad
    encoder_rate: float = 100.0
    counts_per_rev: int | None = 4096  # None: no quantisation
    encoder_rate_noise: float = 0.02  # rad/s on the reported wheel rates
    imu_rate: float | None = 200.0  # None: no IMU
    gyro_noise: float = 2e-3  # rad/s
    gyro_bias: float = 4e-3  # rad/s
    accel_noise: float = 0.03  # m/s^2
    accel_bias: float = 0.05  # m/s^2
    jitter: float = 2e-4  # s, standard deviation of each stamp about its nominal time
    #: Draw each encoder's zero uniformly within one count (from a stream of its own, so
    #: the other draws stay as they are).  Without it, two recordings of one trajectory at
    #: the same stamps share their quantisation errors exactly, which a Monte Carlo over
    #: noise realisations must not have.
    encoder_phase: bool = False


#: Ideal sensors: every trajectory sample, exact values, no IMU.
IDEAL = None
#: The realistic default: mocap 120 Hz, 0.5 mm, 3 mrad; encoders 100 Hz, 4096 counts/rev.
REALISTIC = SensorModel()


def hermite(t_grid: np.ndarray, y: np.ndarray, dy: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples ``y`` (n, k) with derivatives ``dy`` at ``t``."""
    i = np.clip(np.searchsorted(t_grid, t, side="right") - 1, 0, len(t_grid) - 2)
    h = (t_grid[i + 1] - t_grid[i])[:, None]
    s = ((t - t_grid[i])[:, None]) / h
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


def jittered_stamps(rng, rate: float, t_end: float, jitter: float) -> np.ndarray:
    """A sensor's stamps over [0, t_end]: the nominal grid at ``rate`` with Gaussian
    ``jitter`` [s] drawn from ``rng``, sorted and clipped to the span."""
    t = np.arange(0.0, t_end + 1e-12, 1.0 / rate)
    if jitter > 0:
        t = t + rng.normal(scale=jitter, size=t.shape)
    return np.sort(np.clip(t, 0.0, t_end))


def sensor_noise(sensors: SensorModel | None) -> dict[str, float]:
    """The noise standard deviations of ``sensors`` as :attr:`RunLog.noise` holds them
    (keys of :data:`mecanum_jax.logs.NOISE_KEYS`); all 0 for :data:`IDEAL`."""
    if sensors is None:
        return {"pose_position": 0.0, "pose_heading": 0.0, "encoder_position": 0.0, "encoder_rate": 0.0, "stamp": 0.0}
    noise = {
        "pose_position": float(sensors.pose_noise),
        "pose_heading": float(sensors.heading_noise),
        # Rounding to the nearest count: uniform over one count.
        "encoder_position": float(2 * np.pi / sensors.counts_per_rev / np.sqrt(12.0))
        if sensors.counts_per_rev
        else 0.0,
        "encoder_rate": float(sensors.encoder_rate_noise),
        "stamp": float(sensors.jitter),
    }
    if sensors.imu_rate:
        noise.update(gyro=float(sensors.gyro_noise), accel=float(sensors.accel_noise))
    return noise


def sample_pose_and_encoders(tg, pose, vel, phi, phid, sensors: SensorModel, rng, seed: int):
    """The mocap and encoder streams of a sampled trajectory (grid ``tg`` (n,); pose and
    world velocity of the pose point (n, 3); wheel angles and rates (n, 4)): each sensor at
    its own jittered stamps, by cubic Hermite interpolation with the rates, then noise and
    quantisation; draws from ``rng`` in a fixed order (the encoder zero from a stream of its
    own, ``[seed, 1]``).  Returns ``(pose, joints)`` :class:`Stream` s."""
    t_end = float(tg[-1])
    tp = jittered_stamps(rng, sensors.pose_rate, t_end, sensors.jitter)
    p = hermite(tg, pose, vel, tp)
    p[:, :2] += rng.normal(scale=sensors.pose_noise, size=(len(tp), 2))
    p[:, 2] += rng.normal(scale=sensors.heading_noise, size=len(tp))
    te = jittered_stamps(rng, sensors.encoder_rate, t_end, sensors.jitter)
    # Wheel angles are smooth: Hermite with the rates; rates themselves linearly.
    angles = hermite(tg, phi, phid, te)
    if sensors.counts_per_rev:
        tick = 2 * np.pi / sensors.counts_per_rev
        offset = np.random.default_rng([seed, 1]).uniform(0, tick, 4) if sensors.encoder_phase else 0.0
        angles = np.round((angles + offset) / tick) * tick - offset
    rates = np.column_stack([np.interp(te, tg, phid[:, j]) for j in range(4)])
    rates = rates + rng.normal(scale=sensors.encoder_rate_noise, size=rates.shape)
    return Stream(t=tp, values=p), Stream(t=te, values=angles, extra={"velocity": rates})


def record(
    trajectory: Trajectory,
    torque_t: np.ndarray,
    torque_values: np.ndarray,
    params: Params,
    sensors: SensorModel | None = REALISTIC,
    seed: int = 0,
    mounting: Mounting | None = None,
) -> RunLog:
    """A :class:`RunLog` of what the sensors would have measured along ``trajectory``.

    ``torque_t``/``torque_values`` are the commands that drove it (logged as they are).
    ``mounting``: where the pose point and the IMU sit (:class:`mecanum_jax.Mounting`;
    default the geometric centre, as a motion-capture body on a real robot would be):
    the pose is of that point, the accelerometer reads that point's acceleration.
    With ``sensors=None`` (:data:`IDEAL`) every stream is the trajectory itself at its own
    samples: no noise, no quantisation, no jitter.
    """
    mounting = Mounting() if mounting is None else mounting
    tg = np.asarray(trajectory.time, dtype=float)
    pose_arm = lever_arm(params, mounting, "pose")
    pose = np.asarray(point_pose(jnp.asarray(trajectory.pose), pose_arm))
    # The pose point's world velocity, for the Hermite interpolation of its pose.
    vel = np.asarray(point_velocity(jnp.asarray(trajectory.velocity), jnp.asarray(trajectory.pose[:, 2]), pose_arm))
    phi = np.asarray(trajectory.wheel_angles)
    phid = np.asarray(trajectory.wheel_rates)
    torques = Stream(t=np.asarray(torque_t, float), values=np.asarray(torque_values, float))
    if sensors is None:
        return RunLog(
            torques=torques,
            joints=Stream(t=tg, values=phi, extra={"velocity": phid}),
            pose=Stream(t=tg, values=pose),
            noise=sensor_noise(sensors),
            start_ns=START_NS,
            mounting=mounting,
        )
    rng = np.random.default_rng(seed)
    t_end = float(tg[-1])
    pose_stream, joints = sample_pose_and_encoders(tg, pose, vel, phi, phid, sensors, rng, seed)
    run = RunLog(
        torques=torques,
        joints=joints,
        pose=pose_stream,
        noise=sensor_noise(sensors),
        start_ns=START_NS,
        mounting=mounting,
    )
    if sensors.imu_rate:
        ti = jittered_stamps(rng, sensors.imu_rate, t_end, sensors.jitter)
        # Within a step the torque is that step's command: the body-frame acceleration is
        # taken linear between the step's ends, both evaluated with it (it jumps only
        # where the command does, on the grid).  A stamp within rounding (1e-6 of a step)
        # of a grid point counts as on it, so a stamp at a switch sees the new command, as
        # the fit's layout has it.
        i = np.clip(np.searchsorted(tg, ti + 1e-6 * (tg[1] - tg[0]), side="right") - 1, 0, len(tg) - 2)
        frac = np.clip((ti - tg[i]) / (tg[i + 1] - tg[i]), 0.0, 1.0)[:, None]
        step_torque = jnp.asarray(zoh_resample(torques.t, torques.values, 0.5 * (tg[i] + tg[i + 1])))
        u = np.asarray(trajectory.body_velocity)
        imu_arm = lever_arm(params, mounting, "imu")
        a0, a1 = (np.asarray(point_acceleration(params, jnp.asarray(u[k]), step_torque, imu_arm)) for k in (i, i + 1))
        acc_b = (1 - frac) * a0 + frac * a1
        gyro = np.interp(ti, tg, vel[:, 2])
        gyro = gyro + sensors.gyro_bias + rng.normal(scale=sensors.gyro_noise, size=len(ti))
        acc_b = acc_b + sensors.accel_bias + rng.normal(scale=sensors.accel_noise, size=acc_b.shape)
        run.imu = Stream(t=ti, values=gyro[:, None], extra={"linear_acceleration": acc_b})
    return run


def run_from_trajectory(
    trajectory: Trajectory,
    torques: np.ndarray,
    params: Params,
    noise: str = "ideal",
    seed: int = 0,
    description: str = "",
) -> RunLog:
    """A simulated run as a log: the commands at the trajectory's sample times, sensors
    ``"ideal"`` or ``"realistic"``, the simulated pose as ``sim_pose``, and the parameters
    as both ``vehicle`` and ``truth`` metadata."""
    if noise not in ("ideal", "realistic"):
        raise ValueError(f"noise must be 'ideal' or 'realistic', got {noise!r}")
    t = np.asarray(trajectory.time)
    run = record(trajectory, t[:-1], torques, params, IDEAL if noise == "ideal" else REALISTIC, seed)
    run.sim_pose = Stream(t=t, values=np.asarray(trajectory.pose))
    values = {k: float(v) for k, v in params.to_dict().items()}
    run.vehicle = dict(values)
    run.truth = dict(values)
    run.info = {"description": description, "generator": "mecanum-jax simulate", "sensors": noise}
    return run
