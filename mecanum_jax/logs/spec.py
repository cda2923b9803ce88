"""What a recording is like: :class:`LogSpec` (which topic holds each role, in which
message type, which joint is which wheel, what units), read from the command line
(:meth:`LogSpec.parse`) or a vehicle file (:func:`spec_from_toml`); the message types each
role accepts; joint names mapped to wheels (:func:`wheel_index`, :func:`wheel_order`)."""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Iterable

import numpy as np

from ..kinematics import WHEEL_NAMES
from .types import DEFAULT_TOPICS, SpecError, WheelNameError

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
SPEC_VEHICLE_KEYS = ("torque_scale", "encoder_counts_per_rev", "joint_velocity_unit", "reversed_wheels")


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
        reversed_wheels: wheels whose joint turns the other way round from the model's
            convention (positive rolls the vehicle forward): a motor mounted mirrored, as
            right-hand wheels often are.  Their positions, rates and efforts are all
            negated as they are read, since one joint axis carries all three.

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
    reversed_wheels: tuple[str, ...] = ()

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
        reversed_wheels = self.reversed_wheels
        if isinstance(reversed_wheels, str) or not all(isinstance(w, str) for w in reversed_wheels):
            raise SpecError(
                f'reversed_wheels must be a list of wheel names such as ["front_right", "rear_right"], '
                f"got {reversed_wheels!r}"
            )
        reversed_wheels = tuple(w.strip() for w in reversed_wheels)
        for wheel in reversed_wheels:
            if wheel not in WHEEL_NAMES:
                raise SpecError(f"reversed_wheels: unknown wheel {wheel!r}; wheels are {', '.join(WHEEL_NAMES)}")
        if len(set(reversed_wheels)) < len(reversed_wheels):
            raise SpecError(f"reversed_wheels names a wheel twice: {list(reversed_wheels)}")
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
            ("reversed_wheels", tuple(w for w in WHEEL_NAMES if w in reversed_wheels)),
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
            reversed_wheels=over.reversed_wheels or self.reversed_wheels,
        )

    def role_topics(self) -> dict[str, str]:
        """role -> topic for every role (:data:`DEFAULT_TOPICS` where not given)."""
        return {**DEFAULT_TOPICS, **self.topics}

    def wheel_signs(self) -> np.ndarray:
        """(4,) +1 per wheel, -1 for each of :attr:`reversed_wheels`, in wheel order."""
        return np.array([-1.0 if w in self.reversed_wheels else 1.0 for w in WHEEL_NAMES])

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


def type_key(name: str) -> str:
    """``pkg/msg/Type`` and ``pkg/Type`` alike, for comparing ROS 1 and ROS 2 type names."""
    return name.strip().replace("/msg/", "/")


#: The types of :data:`ROLE_TYPES` as :func:`type_key` gives them, per role.
ACCEPTED = {role: {type_key(t) for t in types} for role, types in ROLE_TYPES.items()}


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


def wheel_order(names, wheels: dict[str, str], topic: str, what: str) -> np.ndarray:
    """Index into ``names`` of wheels 1..4: the user's mapping, the convention for the rest."""
    names = [str(n) for n in names]
    wrong = [f"{w} = {j!r}" for w, j in wheels.items() if j not in names]
    if wrong:
        raise WheelNameError(
            f"topic {topic}: the wheel mapping {', '.join(wrong)} names no joint it has; its joints are {names}"
        )
    shared = sorted({j for j in wheels.values() if list(wheels.values()).count(j) > 1})
    if shared:
        both = [f"{w} = {j!r}" for w, j in wheels.items() if j in shared]
        raise WheelNameError(f"topic {topic}: the wheel mapping {', '.join(both)} gives one joint to two wheels")
    order = np.full(4, -1)
    for wheel, joint in wheels.items():
        order[WHEEL_NAMES.index(wheel)] = names.index(joint)
    for j, n in enumerate(names):
        w = wheel_index(n)
        if w is not None and order[w] < 0 and n not in wheels.values():
            order[w] = j
    missing = [WHEEL_NAMES[i] for i in range(4) if order[i] < 0]
    # A joint named like a wheel that the mapping gave to another wheel: say so, not only
    # that a wheel is missing.
    named = {w: wheel_index(n) for w, n in wheels.items()}
    taken = [
        f"{WHEEL_NAMES[i]}'s joint {wheels[w]!r} is mapped to {w}"
        for w, i in named.items()
        if i is not None and WHEEL_NAMES[i] in missing and WHEEL_NAMES[i] != w
    ]
    if missing and taken:
        raise WheelNameError(
            f"topic {topic}: the wheel mapping leaves {', '.join(missing)} without a joint ({'; '.join(taken)}): "
            f"map {missing[0]} to its joint too (--wheel {missing[0]}=JOINT or in the [wheels] table)"
        )
    if missing:
        raise WheelNameError(
            f"topic {topic}: {what} {names} do not name all four wheels "
            f"(expected {', '.join(WHEEL_NAMES)}, optionally with _wheel, _joint or "
            "_wheel_joint, or wheel_1 ... wheel_4; or map each wheel to its joint, e.g. "
            f"--wheel {missing[0]}=JOINT or a [wheels] table)"
        )
    return order
