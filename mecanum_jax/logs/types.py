"""The data of a run log and its errors: :class:`RunLog` and its streams (:class:`Stream`), the
roles and their default topics, the :class:`LogError` family and :class:`LogWarning`, and
holding a stream's samples on a grid (:func:`zoh_resample`, :func:`hold_on_grid`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import numpy as np

from ..mounting import Mounting

#: Default topic names by role; every one can be remapped (``topics={"pose": "/vicon"}``).
DEFAULT_TOPICS = {
    "torques": "/wheel_torques",
    "joints": "/joint_states",
    "pose": "/mocap/pose",
    "imu": "/imu",
}

_TYPES = {
    "torques": "sensor_msgs/msg/JointState",
    "joints": "sensor_msgs/msg/JointState",
    "pose": "geometry_msgs/msg/PoseStamped",
    "imu": "sensor_msgs/msg/Imu",
}

#: What :attr:`RunLog.noise` may hold: key -> the standard deviation it is, with its unit.
NOISE_KEYS = {
    "pose_position": "mocap position, per axis [m]",
    "pose_heading": "mocap heading [rad]",
    "encoder_position": "wheel angle (quantisation: one count / sqrt 12) [rad]",
    "encoder_rate": "wheel rate [rad/s]",
    "gyro": "IMU angular velocity, per axis [rad/s]",
    "accel": "IMU linear acceleration, per axis [m/s^2]",
    "stamp": "timing jitter of every stamp [s]",
}


class LogError(Exception):
    """A recording cannot be used as it is; the message says what and where.

    Attributes:
        suggestions: role -> a topic of the recording that would do (``--topic`` form
            ``ROLE=TOPIC[:OPTION]``, no placeholders), for a command line to offer; set
            where a stream is missing or of the wrong type.
    """

    def __init__(self, message: str = "", suggestions: dict[str, str] | None = None):
        super().__init__(message)
        self.suggestions = dict(suggestions or {})


class NotMcapError(LogError):
    pass


class MissingTopicsError(LogError):
    """A stream the reader needs is not in the recording."""


class WrongTypeError(LogError):
    pass


class WheelNameError(LogError):
    pass


class BadDataError(LogError):
    pass


class DamagedLogError(LogError):
    pass


class SpecError(LogError):
    """What the user said about a recording (a :class:`LogSpec`) is inconsistent."""


class LogWarning(UserWarning):
    """Something in a recording was repaired (the message says what and how much)."""


@dataclasses.dataclass
class Stream:
    """One measured stream: ``t`` (n,) seconds from the start of the run, ``values`` (n, k).

    ``extra`` holds further per-sample arrays of the same stream (wheel rates of the
    encoders, linear acceleration of the IMU).
    """

    t: np.ndarray
    values: np.ndarray
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0


@dataclasses.dataclass
class RunLog:
    """A recorded (or simulated) run.

    Attributes:
        torques: wheel torques [N m], values (T, 4) in wheel order 1..4, each held until the
            next sample.
        joints: wheel angles [rad] (N, 4); ``extra["velocity"]`` wheel rates where logged.
        pose: x, y [m] and unwrapped heading psi [rad] of C, values (K, 3).
        imu: yaw rate [rad/s] (M, 1); ``extra["linear_acceleration"]`` (M, 2) body x, y.
        sim_pose: a simulated pose to show beside the measured one (written as ``/sim/pose``).
        vehicle: ``mecanum_jax.vehicle`` metadata as floats (parameter defaults).
        truth: ``mecanum_jax.truth`` metadata (synthetic logs only; fits never read it).
        info: ``mecanum_jax.run`` metadata.
        start_ns: absolute time of t = 0 [ns since the epoch].
        frame_id: world frame of the pose.
        problems: what was repaired while reading.
        topics: role -> the topic each stream was read from (or would have been).
        hints: role -> where a missing stream may be in the recording (a topic of a fitting
            type), for the errors that ask for it.
        suggestions: role -> the first such topic as ``ROLE=TOPIC[:OPTION]`` where it needs
            no placeholder (what :class:`MissingTopicsError` carries).
        noise: standard deviations of the sensors' noise where known (keys of
            :data:`NOISE_KEYS`, e.g. ``gyro`` [rad/s]); :func:`mecanum_jax.record` fills it
            from its sensor model.  The writer puts it in the IMU's covariances (variance =
            std squared; 0, "unknown", where it is not given); it is not read back.
    """

    torques: Stream | None = None
    joints: Stream | None = None
    pose: Stream | None = None
    imu: Stream | None = None
    sim_pose: Stream | None = None
    vehicle: dict[str, float] = dataclasses.field(default_factory=dict)
    truth: dict[str, float] = dataclasses.field(default_factory=dict)
    info: dict[str, str] = dataclasses.field(default_factory=dict)
    start_ns: int = 0
    frame_id: str = "world"
    problems: list[str] = dataclasses.field(default_factory=list)
    topics: dict[str, str] = dataclasses.field(default_factory=dict)
    hints: dict[str, str] = dataclasses.field(default_factory=dict)
    suggestions: dict[str, str] = dataclasses.field(default_factory=dict)
    noise: dict[str, float] = dataclasses.field(default_factory=dict)
    #: Where the pose point and the IMU sit (pose_x, pose_y, imu_x, imu_y from the
    #: geometric centre; from C for a format-1 recording).
    mounting: Mounting = dataclasses.field(default_factory=Mounting)

    def streams(self) -> dict[str, Stream]:
        return {
            k: getattr(self, k)
            for k in ("torques", "joints", "pose", "imu", "sim_pose")
            if getattr(self, k) is not None
        }

    @property
    def duration(self) -> float:
        ts = [s.t for s in self.streams().values() if len(s)]
        return float(max(t[-1] for t in ts) - min(t[0] for t in ts)) if ts else 0.0

    def require(self, roles: Iterable[str], min_duration: float = 0.0, source: str = "") -> None:
        """Raise :class:`MissingTopicsError` / :class:`BadDataError` unless the run has the
        given streams, overlapping for at least ``min_duration`` seconds."""
        where = f"{source}: " if source else ""
        missing = [r for r in roles if getattr(self, r) is None]
        if missing:
            names = ", ".join(f"{self.topics.get(r, DEFAULT_TOPICS.get(r, r))} ({_TYPES.get(r, '?')})" for r in missing)
            hints = "; ".join(self.hints[r] for r in missing if r in self.hints)
            raise MissingTopicsError(
                f"{where}this needs {names}, which the log does not have" + (f"; {hints}" if hints else ""),
                suggestions={r: self.suggestions[r] for r in missing if r in self.suggestions},
            )
        streams = [getattr(self, r) for r in roles]
        if streams:
            start = max(s.t[0] for s in streams)
            stop = min(s.t[-1] for s in streams)
            if stop - start < min_duration:
                raise BadDataError(
                    f"{where}the streams {', '.join(roles)} overlap for {max(stop - start, 0):.3f} s; "
                    f"at least {min_duration:g} s is needed"
                )


def zoh_resample(t_samples: np.ndarray, values: np.ndarray, t_grid: np.ndarray) -> np.ndarray:
    """Zero-order hold: at each ``t_grid`` the latest sample at or before it (the first
    sample before the stream starts)."""
    idx = np.searchsorted(t_samples, t_grid, side="right") - 1
    return values[np.clip(idx, 0, len(t_samples) - 1)]


def hold_on_grid(
    t_samples: np.ndarray, values: np.ndarray, t0: float, dt: float, n: int, delay_steps: int = 0
) -> np.ndarray:
    """Commands (stamps ``t_samples``, ``values`` (T, ...)) held on the grid of ``n`` steps
    of ``dt`` from ``t0``, (n, ...): each step holds the command in force at its midpoint,
    so a command stamped off the grid switches at the nearest grid point (timing error at
    most dt / 2).  ``delay_steps``: the commands act that many steps after their stamps
    (before the first one is due, the first is held)."""
    grid = t0 + dt * np.arange(n)
    return zoh_resample(t_samples, values, grid + (0.5 - delay_steps) * dt)
