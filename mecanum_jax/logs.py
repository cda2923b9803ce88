"""Run logs: read and write ROS 2 recordings in MCAP (``../shared/design/run-log-format.md``).

A :class:`RunLog` holds, per stream, its own timestamps (seconds from the first sample of
the run) and values; nothing puts the streams on a common grid.  :func:`load_run` reads a
``.mcap`` file or a rosbag2 folder (split files included), and also what real robots record
as it is: rosbag2 sqlite3 (a ``.db3`` file, or a folder of split ``.db3`` files), ROS 1 bags
(``.bag`` v2.0, both through the ``rosbags`` package), poses in any of the usual message
types, torques in ``/joint_states`` or a ``Float64MultiArray``, motor currents, encoder
counts and joint names that follow no convention (a :class:`LogSpec` says which).  It checks
what it reads and says what it repaired; :func:`save_run` writes a log in the MCAP format
(one ``.mcap`` file, or a rosbag2 folder with ``metadata.yaml`` as ``ros2 bag record``
makes it), plus ``/tf``, a ``nav_msgs/msg/Path`` and a simulated-pose topic for viewing in
Foxglove; :func:`save_messages` writes any other messages the same way.

Every problem with an input raises a :class:`LogError` subclass whose message says what is
wrong and where; repairs (dropped NaNs, sorted stamps, normalised quaternions, salvaged
chunks) are listed in ``RunLog.problems`` and issued as :class:`LogWarning`.
"""

from __future__ import annotations

import dataclasses
import io
import math
import re
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_path
from .kinematics import WHEEL_NAMES
from .mounting import MOUNT_NAMES, Mounting
from .msgdefs import schema_text
from .params import PARAM_NAMES

__all__ = [
    "DEFAULT_TOPICS",
    "LogError",
    "LogWarning",
    "NotMcapError",
    "MissingTopicsError",
    "WrongTypeError",
    "WheelNameError",
    "BadDataError",
    "DamagedLogError",
    "SpecError",
    "LogSpec",
    "ROLE_TYPES",
    "SPEC_VEHICLE_KEYS",
    "JOINT_VELOCITY_UNITS",
    "spec_from_toml",
    "Stream",
    "RunLog",
    "describe_log",
    "load_run",
    "save_run",
    "save_messages",
    "check_save_path",
    "NOISE_KEYS",
    "STANDARD_GRAVITY",
    "wheel_index",
    "yaw_from_quaternion",
    "zoh_resample",
    "hold_on_grid",
]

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

#: Message types each role accepts (ROS 2 names; the ROS 1 names ``pkg/Type`` match too).
ROLE_TYPES = {
    "torques": ("sensor_msgs/msg/JointState", "std_msgs/msg/Float64MultiArray", "std_msgs/msg/Float32MultiArray"),
    "joints": ("sensor_msgs/msg/JointState",),
    "pose": (
        "geometry_msgs/msg/PoseStamped",
        "geometry_msgs/msg/PoseWithCovarianceStamped",
        "geometry_msgs/msg/TransformStamped",
        "nav_msgs/msg/Odometry",
        "tf2_msgs/msg/TFMessage",
        "tf/msg/tfMessage",
    ),
    "imu": ("sensor_msgs/msg/Imu",),
}
#: Units of logged wheel rates (``counts/s`` needs ``encoder_counts_per_rev``).
JOINT_VELOCITY_UNITS = ("rad/s", "rpm", "counts/s")
#: Keys of a vehicle file's ``[vehicle]`` table that describe the recording, not the vehicle.
SPEC_VEHICLE_KEYS = ("torque_scale", "encoder_counts_per_rev", "joint_velocity_unit")

_MAGIC = b"\x89MCAP0\r\n"
_SQLITE_MAGIC = b"SQLite format 3\x00"
_ROS1_MAGIC = b"#ROSBAG V"
_QOS = (
    "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 2\n"
    "  deadline:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  liveliness: 1\n  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n"
    "  avoid_ros_namespace_conventions: false\n"
)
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
#: Standard gravity [m/s^2]: an accelerometer at rest reads +g on its z axis (REP 145).
STANDARD_GRAVITY = 9.80665
#: ``version`` of the rosbag2 ``metadata.yaml`` written: that of rosbag2's own test
#: recordings (``../shared/fixtures/third_party/rosbag2``); older readers (Humble's, Iron's)
#: take it too, skipping the keys they do not know.
ROSBAG2_VERSION = 8
#: Endings that name a file, not a rosbag2 folder (``save_run`` refuses to make a folder of them).
_FILE_SUFFIXES = (".db3", ".bag", ".npz", ".csv", ".json", ".yaml", ".yml", ".png", ".zstd", ".toml")
#: Deviation of a quaternion's norm from 1 beyond which normalising it is reported.
QUATERNION_TOLERANCE = 1e-3
#: Fewest samples a stream may keep after cleaning.
MIN_SAMPLES = 2


class LogError(Exception):
    """A recording cannot be used as it is; the message says what and where."""


class NotMcapError(LogError):
    pass


class MissingTopicsError(LogError):
    pass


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
                f"{where}this needs {names}, which the log does not have" + (f"; {hints}" if hints else "")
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


# ---------------------------------------------------------------------------- what a recording is like


def _positive(name: str, value) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise SpecError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(float(value)) or float(value) <= 0:
        raise SpecError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class LogSpec:
    """How a robot's recording names, types and scales what :func:`load_run` reads.

    Every field is optional; what is not given follows ``run-log-format.md`` (the topics of
    :data:`DEFAULT_TOPICS`, wheel names by convention, N m, rad, rad/s).

    Attributes:
        topics: role -> topic, roles ``torques``, ``joints``, ``pose``, ``imu``.  A topic may
            carry its role's option after a colon (ROS names have no colons):
            ``"/tf:base_link"`` for a pose, the child frame (same as ``pose_frame``);
            ``"/effort_controller/commands:fl_joint,fr_joint,rl_joint,rr_joint"`` for
            torques in a ``Float64MultiArray``, the joints in array order (same as
            ``torque_joint_order``).  Torques and joints may be the same ``/joint_states``.
        pose_frame: child frame whose pose is read: required for ``tf2_msgs/TFMessage``
            (the transform parent -> this frame), a filter on ``child_frame_id`` for
            ``TransformStamped`` and ``nav_msgs/Odometry``.
        wheels: wheel (``front_left``, ``front_right``, ``rear_left``, ``rear_right``) ->
            joint name, for joint names that follow no convention; the others keep it.
        torque_joint_order: the joint name of each entry of a ``Float64MultiArray`` of
            torques, in array order (mapped to wheels like a JointState's names: through
            ``wheels``, else by convention); ``""`` for an entry that is no wheel's.
        torque_scale: N m per logged unit of effort (for drives that log motor current:
            N m per A at the wheel); default 1.
        encoder_counts_per_rev: the logged joint positions are encoder counts, this many per
            wheel revolution (a geared encoder: counts per motor turn times the gear
            ratio); the rates are then counts/s unless ``joint_velocity_unit`` says so.
        joint_velocity_unit: ``"rad/s"``, ``"rpm"`` or ``"counts/s"`` (default rad/s, or
            counts/s with ``encoder_counts_per_rev``).

    Raises :class:`SpecError` for an unknown role or wheel, a scale that is not positive,
    an unknown unit, an option on a role that takes none.
    """

    topics: dict[str, str] = dataclasses.field(default_factory=dict)
    pose_frame: str | None = None
    wheels: dict[str, str] = dataclasses.field(default_factory=dict)
    torque_joint_order: tuple[str, ...] | None = None
    torque_scale: float | None = None
    encoder_counts_per_rev: float | None = None
    joint_velocity_unit: str | None = None

    def __post_init__(self) -> None:
        pose_frame = self.pose_frame or None
        order = None if self.torque_joint_order is None else self._order(self.torque_joint_order)
        topics: dict[str, str] = {}
        for role, text in dict(self.topics or {}).items():
            if role not in DEFAULT_TOPICS:
                raise SpecError(f"unknown topic role {role!r}; roles are {', '.join(DEFAULT_TOPICS)}")
            if not isinstance(text, str) or not text.strip() or text.strip().startswith(":"):
                raise SpecError(f"the {role} topic must be a topic name such as {DEFAULT_TOPICS[role]}, got {text!r}")
            topic, colon, option = (part.strip() for part in text.strip().partition(":"))
            if colon and role == "pose":
                if not option:
                    raise SpecError(
                        f"pose topic {text!r}: give the child frame after the colon, e.g. {topic}:base_link"
                    )
                if pose_frame not in (None, option):
                    raise SpecError(f"pose topic {text!r} names child frame {option!r}, pose_frame {pose_frame!r}")
                pose_frame = option
            elif colon and role == "torques":
                names = self._order(option.split(","))
                if order not in (None, names):
                    raise SpecError(f"torques topic {text!r} and torque_joint_order {list(order)} differ")
                order = names
            elif colon:
                raise SpecError(
                    f"{role} topic {text!r}: the {role} role takes no ':' option "
                    "(a pose takes its child frame, torques their joint order)"
                )
            topics[role] = topic
        wheels: dict[str, str] = {}
        for wheel, joint in dict(self.wheels or {}).items():
            if wheel not in WHEEL_NAMES:
                raise SpecError(f"unknown wheel {wheel!r}; wheels are {', '.join(WHEEL_NAMES)}")
            if not isinstance(joint, str) or not joint.strip():
                raise SpecError(f"wheel {wheel} must map to a joint name, got {joint!r}")
            if joint.strip() in wheels.values():
                other = next(w for w, j in wheels.items() if j == joint.strip())
                raise SpecError(f"joint {joint.strip()!r} is mapped to two wheels, {other} and {wheel}")
            wheels[wheel] = joint.strip()
        unit = self.joint_velocity_unit
        if unit is not None:
            unit = str(unit).strip().lower().replace(" ", "")
            if unit not in JOINT_VELOCITY_UNITS:
                raise SpecError(
                    f"joint_velocity_unit {self.joint_velocity_unit!r}: use one of {', '.join(JOINT_VELOCITY_UNITS)}"
                )
        cpr = _positive("encoder_counts_per_rev", self.encoder_counts_per_rev)
        if unit == "counts/s" and cpr is None:
            raise SpecError("joint_velocity_unit counts/s needs encoder_counts_per_rev")
        for name, value in (
            ("topics", topics),
            ("pose_frame", pose_frame),
            ("wheels", wheels),
            ("torque_joint_order", order),
            ("joint_velocity_unit", unit),
            ("torque_scale", _positive("torque_scale", self.torque_scale)),
            ("encoder_counts_per_rev", cpr),
        ):
            object.__setattr__(self, name, value)

    @staticmethod
    def _order(names) -> tuple[str, ...]:
        if isinstance(names, str) or not all(isinstance(n, str) for n in names):
            raise SpecError(f"torque_joint_order must be a list of joint names, got {names!r}")
        out = tuple(n.strip() for n in names)
        if sum(1 for n in out if n) < 4:
            raise SpecError(f"torque joint order {list(out)} names fewer than the four wheels")
        return out

    @classmethod
    def parse(cls, topics: Iterable[str] = (), wheels: Iterable[str] = ()) -> LogSpec:
        """From ``ROLE=TOPIC[:OPTION]`` and ``WHEEL=JOINT`` strings (the command line's
        ``--topic`` and ``--wheel``); each role and wheel at most once."""

        def pairs(items, what, example):
            out: dict[str, str] = {}
            for item in items:
                key, eq, value = (part.strip() for part in str(item).partition("="))
                if not eq or not key or not value:
                    raise SpecError(f"expected {what}, e.g. {example}; got {item!r}")
                if key in out:
                    kind = "topic role" if what.startswith("ROLE") else "wheel"
                    raise SpecError(f"{kind} {key} is given twice ({out[key]} and {value})")
                out[key] = value
            return out

        return cls(
            topics=pairs(topics, "ROLE=TOPIC", "pose=/odom"),
            wheels=pairs(wheels, "WHEEL=JOINT", "front_left=wheel_fl_joint"),
        )

    def merged(self, over: LogSpec | None) -> LogSpec:
        """This spec with what ``over`` gives taking precedence (a role's option goes with
        its topic; wheels one by one)."""
        if over is None:
            return self

        def option(mine, theirs, role):
            if theirs is not None:
                return theirs
            return None if role in over.topics else mine

        return LogSpec(
            topics={**self.topics, **over.topics},
            pose_frame=option(self.pose_frame, over.pose_frame, "pose"),
            wheels={
                **{w: j for w, j in self.wheels.items() if w not in over.wheels and j not in over.wheels.values()},
                **over.wheels,
            },
            torque_joint_order=option(self.torque_joint_order, over.torque_joint_order, "torques"),
            torque_scale=over.torque_scale if over.torque_scale is not None else self.torque_scale,
            encoder_counts_per_rev=(
                over.encoder_counts_per_rev if over.encoder_counts_per_rev is not None else self.encoder_counts_per_rev
            ),
            joint_velocity_unit=over.joint_velocity_unit or self.joint_velocity_unit,
        )

    def role_topics(self) -> dict[str, str]:
        """role -> topic for every role (:data:`DEFAULT_TOPICS` where not given)."""
        return {**DEFAULT_TOPICS, **self.topics}

    def joint_factors(self) -> tuple[float, float]:
        """(rad per logged position unit, rad/s per logged rate unit)."""
        cpr = self.encoder_counts_per_rev
        unit = self.joint_velocity_unit or ("counts/s" if cpr else "rad/s")
        position = 2.0 * math.pi / cpr if cpr else 1.0
        rate = {"rad/s": 1.0, "rpm": 2.0 * math.pi / 60.0}.get(unit)
        if rate is None:  # counts/s: only with counts per revolution, checked where the spec is made
            assert cpr, "counts/s needs encoder_counts_per_rev"
            rate = 2.0 * math.pi / cpr
        return position, rate


def spec_from_toml(data: dict, source: str = "") -> LogSpec:
    """The :class:`LogSpec` of a parsed vehicle file: its ``[topics]`` table (role = topic,
    options as in :attr:`LogSpec.topics`), its ``[wheels]`` table (wheel = joint) and the
    keys :data:`SPEC_VEHICLE_KEYS` of its ``[vehicle]`` table (or its top level)."""
    where = f"{source}: " if source else ""
    tables = {}
    for name, example in (("topics", 'pose = "/odom"'), ("wheels", 'front_left = "wheel_fl_joint"')):
        table = data.get(name, {})
        if not isinstance(table, dict) or not all(isinstance(v, str) for v in table.values()):
            raise SpecError(f"{where}[{name}] must be a table of names ({example})")
        tables[name] = table
    vehicle = data.get("vehicle", data)
    values = {k: vehicle[k] for k in SPEC_VEHICLE_KEYS if isinstance(vehicle, dict) and k in vehicle}
    try:
        return LogSpec(topics=tables["topics"], wheels=tables["wheels"], **values)
    except SpecError as exc:
        raise SpecError(f"{where}{exc}") from None


def _type_key(name: str) -> str:
    """``pkg/msg/Type`` and ``pkg/Type`` alike, for comparing ROS 1 and ROS 2 type names."""
    return name.strip().replace("/msg/", "/")


_ACCEPTED = {role: {_type_key(t) for t in types} for role, types in ROLE_TYPES.items()}


def _expected(role: str) -> str:
    types = [t for t in ROLE_TYPES[role] if not t.startswith("tf/")]
    if role == "torques":
        return "sensor_msgs/msg/JointState (effort) or std_msgs/msg/Float64MultiArray"
    return types[0] if len(types) == 1 else ", ".join(types[:-1]) + " or " + types[-1]


# ---------------------------------------------------------------------------- helpers


def wheel_index(name: str) -> int | None:
    """The paper's wheel index 0..3 of a joint name, or None (run-log-format: wheel names)."""
    base = name.strip().lower()
    for suffix in ("_wheel_joint", "_joint", "_wheel"):
        if base.endswith(suffix):
            base = base[: -len(suffix)]
            break
    if base in WHEEL_NAMES:
        return WHEEL_NAMES.index(base)
    match = re.fullmatch(r"wheel_([1-4])", base)
    return int(match.group(1)) - 1 if match else None


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading from unit quaternions (..., 4) in (x, y, z, w) order; roll, pitch ignored."""
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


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


def _stamp_ns(header, log_time: int) -> int:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns != 0 else int(log_time)


def _is_mcap(path: Path) -> bool:
    with open(path, "rb") as fh:
        return fh.read(len(_MAGIC)) == _MAGIC


def _split_order(p: Path):
    m = re.search(r"_(\d+)\.[a-z0-9]+$", p.name)
    return (int(m.group(1)) if m else -1, p.name)


def _split_parts(folder: Path, files: list[Path], ext: str) -> list[Path]:
    """``files`` if they can be the parts of one split recording (one file, or names
    ``STEM_0``, ``STEM_1``, ... of one stem); a folder of unrelated recordings is refused
    rather than merged into one run."""
    if len(files) > 1:
        stems = {re.sub(r"_\d+$", "", f.stem) for f in files}
        if len(stems) > 1 or not all(re.search(r"_\d+$", f.stem) for f in files):
            raise NotMcapError(
                f"{folder}: {len(files)} {ext} files and no metadata.yaml that lists them, and they are not the "
                f"parts of one split recording (NAME_0{ext}, NAME_1{ext}, ...): give one file"
            )
    return files


def _log_files(path: Path) -> tuple[str, list[Path]]:
    """The storage of a recording (``mcap``, ``sqlite3``, ``rosbag2`` for a folder of .db3
    files with metadata.yaml, ``rosbag1``) and its files in order."""
    if path.is_dir():
        meta = path / "metadata.yaml"
        text = meta.read_text(errors="replace") if meta.is_file() else ""
        names = re.findall(r"^\s*-\s*(\S+\.mcap)\s*$", text, re.M)
        listed = [path / n for n in names if (path / n).is_file()]
        if not listed:
            listed = _split_parts(path, sorted(path.glob("*.mcap"), key=_split_order), ".mcap")
        if listed:
            return "mcap", listed
        names = re.findall(r"^\s*-\s*(\S+\.db3(?:\.zstd)?)\s*$", text, re.M)
        listed = [path / Path(n).name for n in names if (path / Path(n).name).is_file()]
        if not listed:
            listed = _split_parts(path, sorted(path.glob("*.db3"), key=_split_order), ".db3")
        if listed:
            return ("rosbag2" if text else "sqlite3"), listed
        listed = _split_parts(path, sorted(path.glob("*.bag"), key=_split_order), ".bag")
        if listed:
            return "rosbag1", listed
        raise NotMcapError(
            f"{path}: folder holds no recording (.mcap, .db3 or .bag files; a rosbag2 folder has "
            "metadata.yaml and *_0.mcap or *_0.db3)"
        )
    if not path.exists():
        raise LogError(f"{path}: no such file or folder")
    with open(path, "rb") as fh:
        head = fh.read(16)
    if head.startswith(_SQLITE_MAGIC):
        if path.suffix != ".db3":
            raise NotMcapError(f"{path}: an SQLite file; a rosbag2 sqlite3 recording is named *.db3")
        return "sqlite3", [path]
    if head.startswith(_ROS1_MAGIC):
        if not head.startswith(_ROS1_MAGIC + b"2.0"):
            version = head[len(_ROS1_MAGIC) :].split(b"\n")[0].decode(errors="replace")
            raise NotMcapError(f"{path}: a ROS 1 bag of format {version}; only format 2.0 can be read")
        return "rosbag1", [path]
    return "mcap", [path]  # _gather says so where it is not MCAP either


# ---------------------------------------------------------------------------- reading


@dataclasses.dataclass
class _Raw:
    """What one pass over the files gathered, before decoding."""

    channels: dict[str, tuple[str, str]] = dataclasses.field(default_factory=dict)  # topic -> (type, encoding)
    messages: dict[str, list[tuple[int, bytes, Any]]] = dataclasses.field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = dataclasses.field(default_factory=dict)
    notes: list[str] = dataclasses.field(default_factory=list)
    #: rosbags' type store for sqlite3 and ROS 1 storage (the third item of a message is
    #: then its connection); None for MCAP (a schema, decoded by mcap_ros2).
    typestore: Any = None
    ros1: bool = False


def _scan_indexed(fh, wanted: set[str], raw: _Raw) -> None:
    from mcap.reader import make_reader

    # CRCs catch a chunk that decompresses to garbage; the linear scan then skips it.
    reader = make_reader(fh, validate_crcs=True)
    summary = reader.get_summary()
    if summary is not None:
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            raw.channels[ch.topic] = (sc.name if sc else "", ch.message_encoding)
    if isinstance(wanted, _AllTopics):
        topics = None
    else:
        topics = [t for t in wanted if t in raw.channels] if summary is not None else list(wanted)
    found: dict[str, list] = {}
    if topics is None or topics:
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            raw.channels.setdefault(channel.topic, (schema.name if schema else "", channel.message_encoding))
            found.setdefault(channel.topic, []).append((message.log_time, message.data, schema))
    metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    for topic, items in found.items():
        raw.messages.setdefault(topic, []).extend(items)
    raw.metadata.update(metadata)


def _scan_linear(fh, wanted: set[str], raw: _Raw, name: str) -> None:
    """Record by record; skips chunks that fail to decompress, stops at the damage."""
    from mcap.records import Channel, Chunk, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    size = fh.seek(0, io.SEEK_END)
    fh.seek(0)
    schemas: dict[int, Any] = {}
    chan: dict[int, Any] = {}
    kept = skipped_chunks = 0

    def take(record) -> None:
        nonlocal kept
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            chan[record.id] = record
            sc = schemas.get(record.schema_id)
            raw.channels.setdefault(record.topic, (sc.name if sc else "", record.message_encoding))
        elif isinstance(record, Message):
            ch = chan.get(record.channel_id)
            if ch is not None and ch.topic in wanted:
                raw.messages.setdefault(ch.topic, []).append((record.log_time, record.data, schemas.get(ch.schema_id)))
                kept += 1
        elif isinstance(record, Metadata):
            raw.metadata[record.name] = dict(record.metadata)

    reader = StreamReader(fh, emit_chunks=True, record_size_limit=size)
    try:
        for record in reader.records:
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception:  # noqa: BLE001 -- any decompression or CRC failure
                    skipped_chunks += 1
                    continue
                for r in inner:
                    take(r)
            else:
                take(record)
    except Exception as exc:  # noqa: BLE001 -- truncation surfaces as many error types
        raw.notes.append(
            f"{name}: damaged at byte {fh.tell()} of {size} ({type(exc).__name__}); kept the {kept} messages before it"
        )
    if skipped_chunks:
        raw.notes.append(f"{name}: skipped {skipped_chunks} chunk(s) that would not decompress")


def _gather(files: list[Path], wanted: set[str]) -> _Raw:
    raw = _Raw()
    for path in files:
        if not _is_mcap(path):
            raise NotMcapError(
                f"{path}: not an MCAP file, rosbag2 .db3 or ROS 1 bag (it starts with none of their magic bytes)"
            )
        with open(path, "rb") as fh:
            attempt = _Raw()
            try:
                _scan_indexed(fh, wanted, attempt)
            except Exception as exc:  # noqa: BLE001 -- fall back to the linear scan
                attempt = _Raw()
                attempt.notes.append(f"{path}: indexed read failed ({type(exc).__name__}); read it linearly")
                fh.seek(0)
                _scan_linear(fh, wanted, attempt, str(path))
        for topic, value in attempt.channels.items():
            raw.channels.setdefault(topic, value)
        for topic, items in attempt.messages.items():
            raw.messages.setdefault(topic, []).extend(items)
        raw.metadata.update(attempt.metadata)
        raw.notes.extend(attempt.notes)
    return raw


def _register_types(raw: _Raw, connections) -> None:
    """Make the types of ``connections`` decodable: rosbags' store of the distribution
    (ROS 2 Humble, ROS 1 Noetic: the common messages) plus the definitions the recording
    carries for the others."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if raw.typestore is None:
        raw.typestore = get_typestore(Stores.ROS1_NOETIC if raw.ros1 else Stores.ROS2_HUMBLE)
    store = raw.typestore
    for conn in connections:
        if conn.msgtype in store.fielddefs or conn.msgdef.format != MessageDefinitionFormat.MSG:
            continue
        try:
            types = get_types_from_msg(conn.msgdef.data, conn.msgtype)
            store.register({k: v for k, v in types.items() if k not in store.fielddefs})
        except Exception:  # noqa: BLE001, S112 -- a definition rosbags cannot parse: not decodable
            continue


def _gather_rosbags(kind: str, path: Path, files: list[Path], wanted: set[str]) -> _Raw:
    """What :func:`_gather` does for MCAP, for sqlite3 and ROS 1 storage (through rosbags):
    channels, the raw messages of the wanted topics, and what went wrong."""
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag2 import Reader as Reader2

    what = "ROS 1 bag" if kind == "rosbag1" else "rosbag2 sqlite3 recording"

    def take(reader, raw: _Raw, name: str) -> None:
        for conn in reader.connections:
            encoding = "ros1" if raw.ros1 else conn.ext.serialization_format
            raw.channels.setdefault(conn.topic, (conn.msgtype, encoding))
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:  # an empty list would read every message
            return
        _register_types(raw, conns)
        kept = 0
        try:
            for conn, timestamp, data in reader.messages(connections=conns):
                raw.messages.setdefault(conn.topic, []).append((int(timestamp), bytes(data), conn))
                kept += 1
        except Exception as exc:  # noqa: BLE001 -- a damaged file: keep what came before
            raw.notes.append(f"{name}: damaged ({type(exc).__name__}: {exc}); kept the {kept} messages before it")

    def open_reader(target: Path):
        reader = (Reader1 if kind == "rosbag1" else Reader2)(target)
        reader.open()
        return reader

    def read(target: Path, raw: _Raw) -> None:
        try:
            reader = open_reader(target)
        except Exception as exc:  # noqa: BLE001 -- rosbags raises many kinds
            fix = "; `rosbag reindex` repairs a bag cut short" if kind == "rosbag1" else ""
            raise DamagedLogError(
                f"{target}: cannot be read as a {what} ({type(exc).__name__}: {str(exc).rstrip('.')}){fix}"
            ) from None
        try:
            take(reader, raw, str(target))
        finally:
            reader.close()

    raw = _Raw(ros1=kind == "rosbag1")
    if kind == "rosbag2":  # a folder with metadata.yaml: rosbags reads the split files in order
        try:
            read_whole = open_reader(path)
        except Exception as exc:  # noqa: BLE001 -- then each .db3 file on its own
            raw.notes.append(
                f"{path / 'metadata.yaml'}: not usable ({type(exc).__name__}: "
                f"{str(exc).rstrip('.')}); read the .db3 files on their own"
            )
        else:
            try:
                take(read_whole, raw, str(path))
            finally:
                read_whole.close()
            return raw
    for target in files:
        read(target, raw)
    return raw


def _floats(meta: dict[str, str], where: str) -> dict[str, float]:
    out = {}
    for key, text in meta.items():
        if key not in PARAM_NAMES and key not in MOUNT_NAMES:
            continue
        try:
            out[key] = float(text)
        except ValueError:
            raise BadDataError(f"{where}: metadata {key} = {text!r} is not a number") from None
    return out


def _clean(topic: str, t_ns: np.ndarray, cols: dict[str, np.ndarray], problems: list[str]):
    """Drop non-finite samples, sort, drop exact duplicate stamps; returns t_ns, cols."""
    where = topic
    finite = np.ones(len(t_ns), bool)
    for arr in cols.values():
        finite &= np.all(np.isfinite(arr.reshape(len(t_ns), -1)), axis=1)
    bad = int(np.sum(~finite))
    if bad:
        problems.append(f"{where}: dropped {bad} of {len(t_ns)} samples with NaN or infinite values")
        t_ns = t_ns[finite]
        cols = {k: v[finite] for k, v in cols.items()}
    backwards = int(np.sum(np.diff(t_ns) < 0))
    if backwards:
        order = np.argsort(t_ns, kind="stable")
        t_ns = t_ns[order]
        cols = {k: v[order] for k, v in cols.items()}
        problems.append(f"{where}: {backwards} timestamps went backwards; sorted by stamp")
    dup = np.concatenate([[False], np.diff(t_ns) == 0]) if len(t_ns) else np.zeros(0, bool)
    if dup.any():
        problems.append(f"{where}: dropped {int(dup.sum())} samples with a repeated timestamp")
        t_ns = t_ns[~dup]
        cols = {k: v[~dup] for k, v in cols.items()}
    if len(t_ns) < MIN_SAMPLES:
        raise BadDataError(
            f"{where}: only {len(t_ns)} usable sample(s) left after cleaning; need at least {MIN_SAMPLES}"
        )
    return t_ns, cols


def _decoder(raw: _Raw, topic: str):
    """A function (data, schema or connection) -> message for ``topic``'s messages."""
    dtype, encoding = raw.channels[topic]
    if raw.typestore is not None:
        store = raw.typestore
        if dtype not in store.fielddefs:
            raise WrongTypeError(
                f"topic {topic}: the recording carries no definition of {dtype}, and rosbags' type store has none"
            )
        if raw.ros1:
            return lambda data, conn: store.deserialize_ros1(data, conn.msgtype)
        if encoding != "cdr":
            raise WrongTypeError(f"topic {topic}: cannot decode message encoding {encoding!r}")
        return lambda data, conn: store.deserialize_cdr(data, conn.msgtype)
    from mcap_ros2.decoder import DecoderFactory

    factory = DecoderFactory()
    decoders: dict[int, Any] = {}

    def decode(data, schema):
        key = id(schema)
        if key not in decoders:
            try:
                decoders[key] = factory.decoder_for(encoding, schema)
            except Exception as exc:  # noqa: BLE001 -- a schema mcap_ros2 cannot parse
                raise WrongTypeError(f"topic {topic}: cannot parse the schema of {dtype} ({exc})") from None
            if decoders[key] is None:
                raise WrongTypeError(f"topic {topic}: cannot decode message encoding {encoding!r}")
        return decoders[key](data)

    return decode


def _messages(raw: _Raw, topic: str, problems: list[str], cache: dict) -> list[tuple[int, Any]]:
    """(log time, decoded message) of every message of ``topic`` that decodes; cached, for
    roles that share a topic (torques and joints in one ``/joint_states``)."""
    if topic not in cache:
        decode = _decoder(raw, topic)
        out, undecodable = [], 0
        for log_time, data, schema in raw.messages.get(topic, []):
            try:
                out.append((int(log_time), decode(data, schema)))
            except LogError:
                raise
            except Exception:  # noqa: BLE001 -- a corrupt payload
                undecodable += 1
        if undecodable:
            problems.append(f"{topic}: {undecodable} message(s) could not be decoded and were dropped")
        cache[topic] = out
    return cache[topic]


def _peek(raw: _Raw, topic: str):
    """The first message of ``topic`` if it was read and decodes, else None."""
    items = raw.messages.get(topic)
    try:
        return _decoder(raw, topic)(items[0][1], items[0][2]) if items else None
    except Exception:  # noqa: BLE001 -- only a hint: a message that does not decode gives none
        return None


def _wheel_order(names, wheels: dict[str, str], topic: str, what: str) -> np.ndarray:
    """Index into ``names`` of wheels 1..4: the user's mapping, the convention for the rest."""
    names = [str(n) for n in names]
    wrong = [f"{w} = {j!r}" for w, j in wheels.items() if j not in names]
    if wrong:
        raise WheelNameError(
            f"topic {topic}: the wheel mapping {', '.join(wrong)} names no joint it has; its joints are {names}"
        )
    order = np.full(4, -1)
    for wheel, joint in wheels.items():
        order[WHEEL_NAMES.index(wheel)] = names.index(joint)
    for j, n in enumerate(names):
        w = wheel_index(n)
        if w is not None and order[w] < 0 and n not in wheels.values():
            order[w] = j
    missing = [WHEEL_NAMES[i] for i in range(4) if order[i] < 0]
    if missing:
        raise WheelNameError(
            f"topic {topic}: {what} {names} do not name all four wheels "
            f"(expected {', '.join(WHEEL_NAMES)}, optionally with _wheel, _joint or "
            "_wheel_joint, or wheel_1 ... wheel_4; or map each wheel to its joint, e.g. "
            f"--wheel {missing[0]}=JOINT or a [wheels] table)"
        )
    return order


def _joint_columns(topic: str, msgs, fields, spec: LogSpec):
    """Stamps, (n, 4) columns of the JointState ``fields`` mapped to wheels by name, and per
    field which messages carry it."""
    orders: dict[tuple, np.ndarray] = {}
    stamps: list[int] = []
    cols: dict[str, list] = {f: [] for f in fields}
    present: dict[str, list] = {f: [] for f in fields}
    for log_time, msg in msgs:
        names = tuple(msg.name)
        if names not in orders:
            orders[names] = _wheel_order(names, spec.wheels, topic, "JointState names")
        stamps.append(_stamp_ns(msg.header, log_time))
        for f in fields:
            arr = np.asarray(getattr(msg, f), dtype=float).reshape(-1)
            present[f].append(len(arr) > 0)
            if len(arr) == 0:
                arr = np.full(len(names), np.nan)
            elif len(arr) != len(names):
                raise BadDataError(f"topic {topic}: JointState has {len(names)} names but {len(arr)} {f} values")
            cols[f].append(arr[orders[names]])
    out = {f: np.asarray(v, dtype=float).reshape(-1, 4) for f, v in cols.items()}
    return np.asarray(stamps, dtype=np.int64), out, {f: np.asarray(v, bool) for f, v in present.items()}


def _array_columns(topic: str, dtype: str, msgs, spec: LogSpec):
    """Stamps (log times: a MultiArray has no header) and (n, 4) torques of a
    ``Float64MultiArray`` whose entries are the joints of ``spec.torque_joint_order``."""
    joints = spec.torque_joint_order
    if joints is None:
        raise SpecError(
            f"topic {topic} is {dtype}, whose entries name no joints: give their order, "
            f"e.g. --topic torques={topic}:front_left,front_right,rear_left,rear_right"
        )
    order = _wheel_order(joints, spec.wheels, topic, "torque joint order")
    stamps, rows = [], []
    for log_time, msg in msgs:
        data = np.asarray(msg.data, dtype=float).reshape(-1)
        if len(data) != len(joints):
            raise BadDataError(
                f"topic {topic}: a message has {len(data)} values but the torque joint "
                f"order names {len(joints)} joints ({', '.join(joints)})"
            )
        stamps.append(int(log_time))
        rows.append(data[order])
    return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=float).reshape(-1, 4)


def _tf_pairs(items) -> str:
    pairs = sorted({f"{parent or '?'} -> {child}" for parent, child in items})
    return ", ".join(pairs[:8]) + (f" and {len(pairs) - 8} more" if len(pairs) > 8 else "") or "none"


def _pose_columns(topic: str, dtype: str, msgs, frame: str | None):
    """Stamps, positions (n, 2), quaternions (n, 4) and world frames of a pose topic of any
    accepted type; ``frame`` picks (TFMessage) or checks the child frame."""
    kind = _type_key(dtype).split("/")[-1]
    tf = kind.lower() == "tfmessage"
    if frame is not None and kind in ("PoseStamped", "PoseWithCovarianceStamped"):
        raise SpecError(f"topic {topic} is {dtype}, which names no child frame; drop the pose frame {frame!r}")
    if frame is None and tf:
        seen = {(tr.header.frame_id, tr.child_frame_id) for _, m in msgs[:50] for tr in m.transforms}
        example = next((c for _, c in sorted(seen) if "base" in c), min(seen)[1] if seen else "base_link")
        raise SpecError(
            f"topic {topic} is {dtype}: name the child frame whose pose it is, e.g. "
            f"--topic pose={topic}:{example} (its transforms: {_tf_pairs(seen)})"
        )
    want = frame.lstrip("/") if frame else None
    stamps, pos, quat, frames, others = [], [], [], set(), set()
    for log_time, msg in msgs:
        if tf:
            items = [
                (tr.header, tr.child_frame_id, tr.transform.translation, tr.transform.rotation) for tr in msg.transforms
            ]
        elif kind == "TransformStamped":
            items = [(msg.header, msg.child_frame_id, msg.transform.translation, msg.transform.rotation)]
        elif kind == "Odometry":
            items = [(msg.header, msg.child_frame_id, msg.pose.pose.position, msg.pose.pose.orientation)]
        elif kind == "PoseWithCovarianceStamped":
            items = [(msg.header, None, msg.pose.pose.position, msg.pose.pose.orientation)]
        else:
            items = [(msg.header, None, msg.pose.position, msg.pose.orientation)]
        for header, child, p, q in items:
            if want is not None and str(child).lstrip("/") != want:
                others.add((header.frame_id, child))
                continue
            stamps.append(_stamp_ns(header, log_time))
            pos.append((p.x, p.y))
            quat.append((q.x, q.y, q.z, q.w))
            frames.add(header.frame_id)
    if not stamps and want is not None:
        raise MissingTopicsError(f"topic {topic} has no pose of child frame {frame!r}; it has {_tf_pairs(others)}")
    return (
        np.asarray(stamps, dtype=np.int64),
        np.asarray(pos, dtype=float).reshape(-1, 2),
        np.asarray(quat, dtype=float).reshape(-1, 4),
        frames,
    )


def _decode(
    raw: _Raw, role: str, topic: str, problems: list[str], spec: LogSpec | None = None, cache: dict | None = None
):
    spec = spec or LogSpec()
    cache = {} if cache is None else cache
    dtype, _ = raw.channels[topic]
    kind = _type_key(dtype)
    if kind not in _ACCEPTED[role]:
        raise WrongTypeError(f"topic {topic} has type {dtype or 'unknown'}, expected {_expected(role)}")
    if not raw.messages.get(topic):
        raise BadDataError(f"topic {topic} ({dtype}) has no messages")
    msgs = _messages(raw, topic, problems, cache)
    frame = None
    if role == "torques" and kind != "sensor_msgs/JointState":
        t_ns, effort = _array_columns(topic, dtype, msgs, spec)
        out = {"effort": effort * (spec.torque_scale or 1.0)}
        main = "effort"
    elif role in ("torques", "joints"):
        fields = ("effort",) if role == "torques" else ("position", "velocity")
        main = fields[0]
        t_ns, out, present = _joint_columns(topic, msgs, fields, spec)
        if len(t_ns) and not present[main].any():
            raise BadDataError(
                f"topic {topic}: its JointState messages carry no {main} values"
                + (", so no torques" if role == "torques" else "")
            )
        keep = present[main]
        if not keep.all():
            problems.append(f"{topic}: dropped {int((~keep).sum())} of {len(keep)} messages without {main} values")
            t_ns = t_ns[keep]
            out = {f: v[keep] for f, v in out.items()}
        if role == "torques":
            out["effort"] = out["effort"] * (spec.torque_scale or 1.0)
        else:
            if not present["velocity"][keep].all():
                del out["velocity"]
            to_rad, to_rad_s = spec.joint_factors()
            out["position"] = out["position"] * to_rad
            if "velocity" in out:
                out["velocity"] = out["velocity"] * to_rad_s
    elif role == "pose":
        t_ns, pos, quat, frames = _pose_columns(topic, dtype, msgs, spec.pose_frame)
        norm = np.linalg.norm(quat, axis=1)
        zero = norm < 1e-9
        if zero.any():
            problems.append(f"{topic}: dropped {int(zero.sum())} samples with a zero quaternion")
            quat[zero] = np.nan
            norm[zero] = 1.0
        off = np.abs(norm - 1.0) > QUATERNION_TOLERANCE
        off &= np.isfinite(norm) & ~zero
        if off.any():
            problems.append(
                f"{topic}: normalised {int(off.sum())} quaternions whose norm was off 1 by up to "
                f"{float(np.max(np.abs(norm[off] - 1))):.3g}"
            )
        quat = quat / norm[:, None]
        out = {"position": pos, "quaternion": quat}
        main = "position"
        frame = min(frames) if frames else "world"
    else:  # imu
        t_ns = np.asarray([_stamp_ns(m.header, lt) for lt, m in msgs], dtype=np.int64)
        gyro = np.array([m.angular_velocity.z for _, m in msgs], dtype=float).reshape(-1, 1)
        acc = np.array([[m.linear_acceleration.x, m.linear_acceleration.y] for _, m in msgs], dtype=float).reshape(
            -1, 2
        )
        out = {"angular_velocity": gyro, "linear_acceleration": acc}
        main = "angular_velocity"
    t_ns, out = _clean(topic, t_ns, out, problems)
    return t_ns, main, out, frame


def _offers(raw: _Raw, role: str, names: dict[str, str], present) -> list[str]:
    """Topics of the recording that could be ``role``'s: 'TOPIC is TYPE: use --topic ...'."""
    used = {names[r] for r in present if not (role == "torques" and r == "joints")}
    offers = []
    for topic, (dtype, _) in sorted(raw.channels.items()):
        kind = _type_key(dtype)
        if topic in used or topic == "/sim/pose" or kind not in _ACCEPTED[role]:
            continue
        use = f"{role}={topic}"
        first = _peek(raw, topic)
        if role == "torques" and kind == "sensor_msgs/JointState":
            if first is not None and len(first.effort) == 0:
                continue  # no effort in it
        elif role == "torques":
            use += ":JOINT,JOINT,... (its entries' joints, in order)"
        elif role == "pose" and kind.lower().endswith("tfmessage"):
            if first is None:  # not read: only `mecanum-jax inspect` reads every topic
                use += ":CHILD_FRAME (inspect lists its frames)"
            else:
                children = sorted({tr.child_frame_id for tr in first.transforms}) or ["CHILD_FRAME"]
                use += ":" + next((c for c in children if "base" in c), children[0])
        offers.append(f"{topic} is {dtype}: use --topic {use}")
    return offers


def _hints(raw: _Raw, names: dict[str, str], present) -> dict[str, str]:
    hints = {}
    for role in DEFAULT_TOPICS:
        if role not in present:
            offers = _offers(raw, role, names, present)
            if offers:
                hints[role] = f"no {names[role]}, but " + ", ".join(offers[:4])
    return hints


def _read(path: Path, wanted) -> tuple[list[Path], _Raw]:
    kind, files = _log_files(path)
    if kind == "mcap":
        return files, _gather(files, wanted)
    return files, _gather_rosbags(kind, path, files, wanted)


def load_run(path, topics: dict[str, str] | None = None, warn: bool = True, spec: LogSpec | None = None) -> RunLog:
    """Read a recorded run: a ``.mcap`` file or rosbag2 folder (MCAP or sqlite3 storage,
    split files included), a rosbag2 ``.db3`` file, or a ROS 1 ``.bag``.

    Args:
        path: the file or folder.
        topics: role -> topic remapping, roles ``torques``, ``joints``, ``pose``, ``imu``
            (defaults :data:`DEFAULT_TOPICS`); over ``spec.topics``.
        warn: issue each repair as a :class:`LogWarning` (they are in ``problems`` too).
        spec: how the recording names, types and scales its streams (:class:`LogSpec`).

    Raises:
        LogError: what cannot be used, as one of its subclasses :class:`NotMcapError`,
            :class:`MissingTopicsError`, :class:`WrongTypeError`, :class:`WheelNameError`,
            :class:`BadDataError`, :class:`DamagedLogError` or :class:`SpecError`.
    """
    path = Path(path)
    spec = (spec or LogSpec()).merged(LogSpec(topics=topics) if topics else None)
    _, raw = _read(path, set(spec.role_topics().values()) | {"/sim/pose"})
    run = _run_from_raw(path, raw, spec)
    if warn:
        for p in run.problems:
            warnings.warn(p, LogWarning, stacklevel=2)
    return run


def _run_from_raw(path: Path, raw: _Raw, spec: LogSpec) -> RunLog:
    """Decode, clean and check what :func:`_read` read (the body of :func:`load_run`)."""
    names = spec.role_topics()
    problems = list(raw.notes)
    have = ", ".join(f"{t} ({ty or 'no schema'})" for t, (ty, _) in sorted(raw.channels.items())) or "no topics"
    for role in spec.topics:  # named by the user: must be there
        if names[role] not in raw.channels:
            offers = _offers(raw, role, names, [r for r, t in names.items() if t in raw.channels])
            raise MissingTopicsError(
                f"{path}: the {role} topic {names[role]} is not in the log; "
                + ("; ".join(offers) if offers else f"it has {have}")
            )
    present = [r for r, t in names.items() if t in raw.channels]
    hints = _hints(raw, names, present)
    if not any(r in present for r in ("torques", "joints", "pose")):
        damaged = f" ({'; '.join(raw.notes)})" if raw.notes else ""
        hint = "".join(f"; {hints[r]}" for r in ("torques", "joints", "pose", "imu") if r in hints)
        raise MissingTopicsError(
            f"{path}: none of the needed topics {names['torques']}, {names['joints']}, "
            f"{names['pose']} is there; it has {have}{damaged}{hint}"
        )
    decoded: dict[str, tuple] = {}
    cache: dict[str, list] = {}
    for role in ("torques", "joints", "pose", "imu"):
        if role in present:
            if not raw.messages.get(names[role]) and raw.notes:
                problems.append(f"{names[role]}: no messages survived the damage")
                continue
            decoded[role] = _decode(raw, role, names[role], problems, spec, cache)
    if "/sim/pose" in raw.channels and raw.messages.get("/sim/pose") and names["pose"] != "/sim/pose":
        decoded["sim_pose"] = _decode(raw, "pose", "/sim/pose", problems, LogSpec(), cache)
    if not decoded:
        raise DamagedLogError(f"{path}: nothing usable remains ({'; '.join(raw.notes)})")
    start_ns = min(int(v[0][0]) for v in decoded.values())
    run = RunLog(problems=problems, start_ns=start_ns, topics=names, hints=hints)
    if spec.pose_frame:
        run.topics["pose"] = f"{names['pose']}:{spec.pose_frame}"
    for role, (t_ns, main, cols, frame) in decoded.items():
        t = (t_ns - start_ns).astype(np.float64) * 1e-9
        if role in ("pose", "sim_pose"):
            psi = np.unwrap(yaw_from_quaternion(cols["quaternion"]))
            values = np.column_stack([cols["position"], psi])
            extra = {}
            if role == "pose" and frame:
                run.frame_id = frame
        else:
            values = cols.pop(main)
            extra = cols
        setattr(run, role, Stream(t=t, values=values, extra=extra))
    # Streams that do not overlap in time cannot describe one run.
    spans = {r: (s.t[0], s.t[-1]) for r, s in run.streams().items() if r != "sim_pose"}
    for a, (a0, a1) in spans.items():
        for b, (b0, b1) in spans.items():
            if a < b and (a1 < b0 or b1 < a0):
                raise BadDataError(
                    f"{path}: streams {names[a]} ({a0:.3f}-{a1:.3f} s) and {names[b]} "
                    f"({b0:.3f}-{b1:.3f} s) do not overlap in time"
                )
    vehicle = _floats(raw.metadata.get("mecanum_jax.vehicle", {}), f"{path}: mecanum_jax.vehicle")
    run.vehicle = {k: v for k, v in vehicle.items() if k not in MOUNT_NAMES}
    run.truth = _floats(raw.metadata.get("mecanum_jax.truth", {}), f"{path}: mecanum_jax.truth")
    run.info = dict(raw.metadata.get("mecanum_jax.run", {}))
    # Format 1 carried the pose of C; format 2, and any recording without our metadata (a
    # real robot's), the pose of a point given from the geometric centre.
    run.mounting = Mounting.from_dict(vehicle, reference="C" if run.info.get("format_version") == "1" else "G")
    return run


def describe_log(path, spec: LogSpec | None = None) -> dict[str, Any]:
    """What a recording holds, like ``ros2 bag info``: per topic its type, message count,
    time span, mean rate and longest gap (from log times), plus metadata and the problems
    :func:`load_run` finds (with ``spec``), and where a missing stream may be.  Raises
    :class:`LogError` for what is not a readable recording."""
    path = Path(path)
    files, raw = _read(path, _AllTopics())
    topics = {}
    for topic, (dtype, _) in sorted(raw.channels.items()):
        times = np.sort(np.asarray([lt for lt, _, _ in raw.messages.get(topic, [])], dtype=np.int64))
        span = float(times[-1] - times[0]) * 1e-9 if len(times) > 1 else 0.0
        topics[topic] = {
            "type": dtype,
            "count": int(len(times)),
            "start_s": float(times[0]) * 1e-9 if len(times) else None,
            "duration_s": span,
            "rate_hz": (len(times) - 1) / span if span > 0 else None,
            "max_gap_s": float(np.max(np.diff(times))) * 1e-9 if len(times) > 1 else None,
        }
    # The same checks as load_run, on what was already read (not a second pass over the file).
    spec = spec or LogSpec()
    try:
        run = _run_from_raw(path, raw, spec)
        problems = run.problems + list(run.hints.values())
    except LogError as exc:
        names = spec.role_topics()
        hints = _hints(raw, names, [r for r, t in names.items() if t in raw.channels])
        problems = list(raw.notes) + [str(exc)] + [h for h in hints.values() if h not in str(exc)]
    return {
        "path": str(path),
        "files": [str(f) for f in files],
        "topics": topics,
        "metadata": raw.metadata,
        "problems": problems,
    }


class _AllTopics(set):
    def __contains__(self, item) -> bool:  # every topic is wanted
        return True


# ---------------------------------------------------------------------------- writing


def _time_msg(ns: int) -> dict:
    return {"sec": int(ns // 1_000_000_000), "nanosec": int(ns % 1_000_000_000)}


def _quat(psi: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2.0), "w": math.cos(psi / 2.0)}


def _ns(run: RunLog, t: np.ndarray) -> np.ndarray:
    return run.start_ns + np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _covariance(run: RunLog, key: str) -> list[float]:
    """Diagonal 3x3 covariance (row-major) of a noise std of ``run.noise``; all 0 (unknown,
    as sensor_msgs says) where the std is not given."""
    std = run.noise.get(key)
    var = float(std) ** 2 if std is not None and math.isfinite(float(std)) and float(std) > 0 else 0.0
    return [var, 0.0, 0.0, 0.0, var, 0.0, 0.0, 0.0, var]


def save_run(path, run: RunLog, path_rate_hz: float = 10.0) -> Path:
    """Write ``run`` as a ROS 2 recording in MCAP storage, atomically; returns ``path``.

    A ``path`` ending in ``.mcap`` is one MCAP file (a temporary file, then renamed).  Any
    other path is a rosbag2 folder as ``ros2 bag record -s mcap`` makes it: ``path/``
    holding ``<folder name>_0.mcap`` and ``metadata.yaml`` (see :func:`save_messages`),
    which ``ros2 bag info``, ``ros2 bag play`` and the ``rosbags`` package open.

    Writes the measured streams on the default topics, ``/sim/pose`` if present, ``/tf``
    (``world`` -> ``base_link`` at every pose sample) and ``/path`` (a ``nav_msgs/msg/Path``
    of the pose, decimated to ``path_rate_hz``).  ``log_time`` equals the header stamp.  The
    IMU follows REP 145: ``linear_acceleration.z`` is +g (the accelerometer at rest reads
    +9.80665 m/s^2 up), the covariances are diagonal with the variances of ``run.noise``
    (``gyro``, ``accel``; 0, unknown, where not given), ``orientation_covariance[0]`` is -1
    (no orientation).
    """
    topics: dict[str, str] = {}
    queue: list[tuple[int, str, dict]] = []

    def channel(topic: str, datatype: str) -> None:
        topics.setdefault(topic, datatype)

    def header(ns: int, frame: str = "") -> dict:
        return {"stamp": _time_msg(ns), "frame_id": frame}

    def joint_rows(topic, stream, fields):
        channel(topic, "sensor_msgs/msg/JointState")
        for i, ns in enumerate(_ns(run, stream.t)):
            msg = {"header": header(int(ns)), "name": list(WHEEL_NAMES), "position": [], "velocity": [], "effort": []}
            for f, arr in fields.items():
                msg[f] = [float(v) for v in arr[i]]
            queue.append((int(ns), topic, msg))

    if run.torques is not None:
        joint_rows(DEFAULT_TOPICS["torques"], run.torques, {"effort": run.torques.values})
    if run.joints is not None:
        fields = {"position": run.joints.values}
        if "velocity" in run.joints.extra:
            fields["velocity"] = run.joints.extra["velocity"]
        joint_rows(DEFAULT_TOPICS["joints"], run.joints, fields)
    for topic, stream in ((DEFAULT_TOPICS["pose"], run.pose), ("/sim/pose", run.sim_pose)):
        if stream is None:
            continue
        channel(topic, "geometry_msgs/msg/PoseStamped")
        for ns, (x, y, psi) in zip(_ns(run, stream.t), stream.values):
            queue.append(
                (
                    int(ns),
                    topic,
                    {
                        "header": header(int(ns), run.frame_id),
                        "pose": {
                            "position": {"x": float(x), "y": float(y), "z": 0.0},
                            "orientation": _quat(float(psi)),
                        },
                    },
                )
            )
    if run.imu is not None:
        channel(DEFAULT_TOPICS["imu"], "sensor_msgs/msg/Imu")
        acc = run.imu.extra.get("linear_acceleration", np.zeros((len(run.imu), 2)))
        gyro_cov, acc_cov = _covariance(run, "gyro"), _covariance(run, "accel")
        for i, ns in enumerate(_ns(run, run.imu.t)):
            queue.append(
                (
                    int(ns),
                    DEFAULT_TOPICS["imu"],
                    {
                        "header": header(int(ns), "base_link"),
                        "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                        "orientation_covariance": [-1.0] + [0.0] * 8,  # orientation not provided
                        "angular_velocity": {"x": 0.0, "y": 0.0, "z": float(run.imu.values[i, 0])},
                        "angular_velocity_covariance": gyro_cov,
                        "linear_acceleration": {"x": float(acc[i, 0]), "y": float(acc[i, 1]), "z": STANDARD_GRAVITY},
                        "linear_acceleration_covariance": acc_cov,
                    },
                )
            )
    view = run.pose if run.pose is not None else run.sim_pose
    if view is not None:
        channel("/tf", "tf2_msgs/msg/TFMessage")
        poses = []
        step = max(1, int(round(1.0 / (path_rate_hz * max(np.median(np.diff(view.t)), 1e-9)))))
        for i, (ns, (x, y, psi)) in enumerate(zip(_ns(run, view.t), view.values)):
            queue.append(
                (
                    int(ns),
                    "/tf",
                    {
                        "transforms": [
                            {
                                "header": header(int(ns), run.frame_id),
                                "child_frame_id": "base_link",
                                "transform": {
                                    "translation": {"x": float(x), "y": float(y), "z": 0.0},
                                    "rotation": _quat(float(psi)),
                                },
                            }
                        ]
                    },
                )
            )
            if i % step == 0 or i == len(view.t) - 1:
                poses.append(
                    {
                        "header": header(int(ns), run.frame_id),
                        "pose": {
                            "position": {"x": float(x), "y": float(y), "z": 0.0},
                            "orientation": _quat(float(psi)),
                        },
                    }
                )
        channel("/path", "nav_msgs/msg/Path")
        last = int(_ns(run, view.t[-1:])[0])
        queue.append((last, "/path", {"header": header(last, run.frame_id), "poses": poses}))
    version = "1" if run.mounting.reference == "C" else "2"
    metadata = [
        (
            "mecanum_jax.run",
            {"format_version": version, **{k: str(v) for k, v in run.info.items() if k != "format_version"}},
        )
    ]
    vehicle = {**run.vehicle, **(run.mounting.to_dict() if version == "2" else {})}
    if vehicle:
        metadata.append(("mecanum_jax.vehicle", {k: repr(float(v)) for k, v in vehicle.items()}))
    if run.truth:
        metadata.append(("mecanum_jax.truth", {k: repr(float(v)) for k, v in run.truth.items()}))
    return _save(Path(path), topics, queue, metadata)


def save_messages(
    path, messages: Iterable[tuple[int, str, str, dict]], metadata: dict[str, dict[str, str]] | None = None
) -> Path:
    """Write any messages as a ROS 2 recording in MCAP storage, atomically, as
    :func:`save_run` writes a run (a ``.mcap`` file, or a rosbag2 folder for any other path).

    Args:
        path: ``NAME.mcap``, or a folder ``NAME`` that is made to hold ``NAME_0.mcap`` and
            the rosbag2 ``metadata.yaml`` (``version`` :data:`ROSBAG2_VERSION`,
            ``storage_identifier: mcap``, ``relative_file_paths``, ``duration``,
            ``starting_time``, ``message_count``, ``topics_with_message_count`` with each
            topic's name, type, ``serialization_format: cdr`` and ``offered_qos_profiles``,
            and ``files``), written in a temporary folder beside it and then renamed.  An
            existing folder is replaced only if it holds nothing but such a recording.
        messages: ``(stamp_ns, topic, datatype, message)``, the message a dict of the type's
            fields; each is logged at its stamp (``log_time`` = ``publish_time``), in time
            order.  The types are those of :mod:`mecanum_jax.msgdefs`.
        metadata: MCAP metadata records, name -> {key: value}.

    Raises ``ValueError`` for a path that names another kind of file (``.db3``, ``.npz``,
    ...) or a topic given two types, ``FileExistsError`` for a path that is a file where a
    folder is meant (or the reverse) or a folder holding anything else.
    """
    topics: dict[str, str] = {}
    queue: list[tuple[int, str, dict]] = []
    for ns, topic, datatype, msg in messages:
        if topics.setdefault(topic, datatype) != datatype:
            raise ValueError(f"topic {topic} is given two types, {topics[topic]} and {datatype}")
        queue.append((int(ns), topic, msg))
    return _save(Path(path), topics, queue, list((metadata or {}).items()))


def check_save_path(path) -> Path:
    """``path`` if :func:`save_run` / :func:`save_messages` can write there, else raise
    ``ValueError`` (it names another kind of file) or ``FileExistsError`` (a file where a
    folder is meant or the reverse, or a folder holding more than a recording)."""
    path = Path(path)
    if not path.name or path.name in (".", ".."):
        raise ValueError(f"{path}: give the recording a name (NAME.mcap, or a folder NAME)")
    if path.suffix == ".mcap":
        if path.is_dir():
            raise FileExistsError(f"{path}: is a folder; a .mcap recording is a file")
        return path
    if path.suffix.lower() in _FILE_SUFFIXES:
        raise ValueError(
            f"{path}: a recording is written as NAME.mcap or as a rosbag2 folder NAME (no {path.suffix} ending)"
        )
    if path.exists():
        if not path.is_dir():
            raise FileExistsError(f"{path}: a file is there; a rosbag2 recording is a folder")
        mine = {"metadata.yaml", f"{path.name}_0.mcap"}
        other = sorted(p.name for p in path.iterdir() if p.name not in mine)
        if other:
            raise FileExistsError(
                f"{path}: the folder exists and holds {', '.join(other[:3])}"
                + (f" and {len(other) - 3} more" if len(other) > 3 else "")
                + f"; only a folder holding just metadata.yaml and {path.name}_0.mcap is replaced"
            )
    return path


def _save(
    path: Path, topics: dict[str, str], queue: list[tuple[int, str, dict]], metadata: list[tuple[str, dict[str, str]]]
) -> Path:
    import os
    import secrets
    import shutil
    import tempfile

    check_save_path(path)
    queue.sort(key=lambda item: item[0])  # stable: equal stamps keep their order
    if path.suffix == ".mcap":
        with atomic_path(path) as tmp:
            _write_mcap(tmp, topics, queue, metadata)
        return path
    name, parent = path.name, path.parent
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=parent))
    try:
        files = [f"{name}_0.mcap"]
        _write_mcap(tmp / files[0], topics, queue, metadata)
        (tmp / "metadata.yaml").write_text(_rosbag2_metadata(topics, queue, files))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; give the usual mode
        if path.exists():  # a recording of ours (checked): swap, then remove the old one
            old = parent / f".{name}.{secrets.token_hex(6)}.old"
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def _write_mcap(
    file: Path, topics: dict[str, str], queue: list[tuple[int, str, dict]], metadata: list[tuple[str, dict[str, str]]]
) -> None:
    from mcap.writer import CompressionType, Writer
    from mcap_ros2._dynamic import serialize_dynamic

    with open(file, "wb") as fh:
        # Small chunks: a recording cut short keeps all but its last 64 KiB.
        writer = Writer(fh, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
        writer.start(profile="ros2", library="mecanum-jax")
        schemas: dict[str, tuple[int, Any]] = {}
        encoders: dict[str, Any] = {}
        channels: dict[str, int] = {}
        for topic, datatype in topics.items():
            if datatype not in schemas:  # one schema per type, as rosbag2 writes
                text = schema_text(datatype)
                schemas[datatype] = (
                    writer.register_schema(datatype, "ros2msg", text.encode()),
                    serialize_dynamic(datatype, text)[datatype],
                )
            schema_id, encoders[topic] = schemas[datatype]
            channels[topic] = writer.register_channel(topic, "cdr", schema_id, metadata={"offered_qos_profiles": _QOS})
        for ns, topic, msg in queue:
            writer.add_message(channels[topic], log_time=ns, data=encoders[topic](msg), publish_time=ns)
        for name, data in metadata:
            writer.add_metadata(name, data)
        writer.finish()


def _yaml_text(text: str) -> str:
    """A YAML scalar of ``text``: plain where that reads back as the same string, else a
    double-quoted (JSON) string."""
    import json

    if re.fullmatch(r"[A-Za-z_/][A-Za-z0-9_/.\-]*", text) and text.lower() not in (
        "true",
        "false",
        "yes",
        "no",
        "on",
        "off",
        "null",
    ):
        return text
    return json.dumps(text)


def _rosbag2_metadata(topics: dict[str, str], queue: list[tuple[int, str, dict]], files: list[str]) -> str:
    """rosbag2's ``metadata.yaml`` of a recording in one MCAP file, laid out as ``ros2 bag``
    writes it (keys in its order, two-space indents)."""
    counts = {topic: 0 for topic in topics}
    for _, topic, _ in queue:
        counts[topic] += 1
    start = queue[0][0] if queue else 0
    duration = queue[-1][0] - start if queue else 0
    qos = _yaml_text(_QOS.rstrip("\n"))
    lines = [
        "rosbag2_bagfile_information:",
        f"  version: {ROSBAG2_VERSION}",
        "  storage_identifier: mcap",
        "  duration:",
        f"    nanoseconds: {duration}",
        "  starting_time:",
        f"    nanoseconds_since_epoch: {start}",
        f"  message_count: {len(queue)}",
        "  topics_with_message_count:" + ("" if topics else " []"),
    ]
    for topic in sorted(topics):
        lines += [
            "    - topic_metadata:",
            f"        name: {_yaml_text(topic)}",
            f"        type: {_yaml_text(topics[topic])}",
            "        serialization_format: cdr",
            f"        offered_qos_profiles: {qos}",
            '        type_description_hash: ""',
            f"      message_count: {counts[topic]}",
        ]
    lines += ['  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:"]
    lines += [f"    - {_yaml_text(f)}" for f in files]
    lines += ["  files:"]
    for f in files:
        lines += [
            f"    - path: {_yaml_text(f)}",
            "      starting_time:",
            f"        nanoseconds_since_epoch: {start}",
            "      duration:",
            f"        nanoseconds: {duration}",
            f"      message_count: {len(queue)}",
        ]
    lines += ["  custom_data: ~", '  ros_distro: ""']
    return "\n".join(lines) + "\n"
