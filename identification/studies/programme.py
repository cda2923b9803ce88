"""A designed programme: the feedback law it is tracked with (:class:`WheelPI`), the
sensors it is designed for (:class:`DesignSensors`), the design and what it predicts
(:class:`Design`), and the writers that turn it into a recording ``ros2 bag play``
publishes to the robot's controller (:func:`save_programme` for an effort controller,
:func:`save_velocity_programme` for a velocity controller or ``/cmd_vel``).
:mod:`identification.studies.design` makes it (and re-exports these names).
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import numpy as np

import mecanum_jax as mj
from mecanum_jax.sensors import START_NS

__all__ = [
    "COMMAND_TOPIC",
    "CMD_VEL_TOPIC",
    "JOINT_ORDER",
    "VELOCITY_TOPIC",
    "Design",
    "DesignSensors",
    "WheelPI",
    "check_command_topic",
    "save_programme",
    "save_velocity_programme",
]

#: Command topic of ros2_control's effort controller (``effort_controllers/
#: JointGroupEffortController`` named ``effort_controller``), where the programme is played.
COMMAND_TOPIC = "/effort_controller/commands"
#: Command topic of ros2_control's velocity controller (``velocity_controllers/
#: JointGroupVelocityController`` named ``velocity_controller``): wheel rates [rad/s].
VELOCITY_TOPIC = "/velocity_controller/commands"
#: Topic of a body-velocity command (``geometry_msgs/msg/Twist``), e.g. for a mecanum drive
#: controller.
CMD_VEL_TOPIC = "/cmd_vel"
#: The wheel of each entry of a command, in array order: the order in which the controller's
#: ``joints`` parameter must list the wheel joints.
JOINT_ORDER = tuple(mj.WHEEL_NAMES)


@dataclasses.dataclass(frozen=True)
class WheelPI:
    """The wheel-velocity loop the closed-loop design assumes runs on the robot: a discrete
    PI per wheel at the programme's rate, ``M = clip(kp e + ki I, +-M_max)``,
    ``I <- clip(I + e dt, +-i_clamp)``, ``e`` the commanded minus the measured wheel rate.

    kp [N m s/rad], ki [N m/rad], i_clamp [rad] (anti-windup, as ros2_control's PID
    ``i_clamp``).  The defaults give the NEXUS wheel (about 0.014 kg m^2 of the vehicle's
    inertia per wheel) a loop bandwidth of about 15 rad/s."""

    kp: float = 0.2
    ki: float = 1.0
    i_clamp: float = 1.0

    def __post_init__(self):
        for name in ("kp", "ki", "i_clamp"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"WheelPI.{name} must be positive, got {value!r}")


@dataclasses.dataclass(frozen=True)
class DesignSensors:
    """The sensors the design counts on: rates [Hz] and noise standard deviations.

    pose_rate, pose_noise [m] (x, y each), heading_noise [rad]; encoder_rate,
    encoder_noise [rad] on the wheel angles (a 4096-count encoder's rounding,
    2 pi / 4096 / sqrt 12 = 4.4e-4 rad).  The defaults are those of
    :data:`mecanum_jax.REALISTIC`.  An IMU is not counted (the predicted standard errors
    are then an upper bound for a run that has one)."""

    pose_rate: float = 120.0
    pose_noise: float = 5e-4
    heading_noise: float = 3e-3
    encoder_rate: float = 100.0
    encoder_noise: float = 2 * math.pi / 4096 / math.sqrt(12.0)

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"sensor {f.name} must be positive, got {value!r}")

    @classmethod
    def from_model(cls, model: mj.SensorModel) -> DesignSensors:
        """The design's view of a simulator's :class:`mecanum_jax.SensorModel`."""
        noise = mj.sensors.sensor_noise(model)
        return cls(
            pose_rate=model.pose_rate,
            pose_noise=model.pose_noise,
            heading_noise=model.heading_noise,
            encoder_rate=model.encoder_rate,
            encoder_noise=noise["encoder_position"] or cls.encoder_noise,
        )

    @classmethod
    def from_run(cls, run: mj.RunLog) -> DesignSensors:
        """Rates and noise levels of a recording the user already has (``--like RUN``).

        Rates: the median stamp interval of the pose and joint streams.  Noise: the
        recording's own where it states them (:attr:`mecanum_jax.RunLog.noise`); else the
        pose noise from the second differences of the samples
        (:math:`\\mathrm{std}(y_{i+1} - 2y_i + y_{i-1})/\\sqrt 6`, white noise dominating
        the motion's curvature at mocap rates), and the encoders' from their count (the
        smallest step between angles, rounding uniform over it)."""
        if run.pose is None or run.joints is None:
            raise ValueError("the recording needs a pose and a joint (wheel angle) stream to take its sensors from")

        def rate(t):
            dt = np.diff(np.asarray(t, float))
            dt = dt[dt > 0]
            if len(dt) < 2:
                raise ValueError("the recording has too few samples to read its sensor rates")
            return float(1.0 / np.median(dt))

        def second_difference_std(y):
            d2 = y[2:] - 2 * y[1:-1] + y[:-2]
            return float(np.std(d2) / math.sqrt(6.0))

        noise = run.noise or {}
        pose = np.asarray(run.pose.values, float)
        angles = np.asarray(run.joints.values, float)
        pose_noise = noise.get("pose_position") or float(np.mean([second_difference_std(pose[:, i]) for i in (0, 1)]))
        heading_noise = noise.get("pose_heading") or second_difference_std(pose[:, 2])
        encoder_noise = noise.get("encoder_position")
        if not encoder_noise:
            steps = np.abs(np.diff(angles, axis=0)).ravel()
            steps = steps[steps > 1e-12]
            tick = float(np.min(steps)) if len(steps) else 0.0
            encoder_noise = tick / math.sqrt(12.0) if tick > 0 else cls.encoder_noise
        return cls(
            pose_rate=rate(run.pose.t),
            pose_noise=max(float(pose_noise), 1e-6),
            heading_noise=max(float(heading_noise), 1e-6),
            encoder_rate=rate(run.joints.t),
            encoder_noise=float(encoder_noise),
        )

    def weights(self, dt: float) -> np.ndarray:
        """(7,) square roots of the information weights per second of samples taken every
        ``dt`` [s] (x, y, psi, phi1..phi4): ``sqrt(rate dt) / sigma``, so that summing the
        squared weighted sensitivities over a grid of step ``dt`` counts ``rate`` samples
        per second."""
        wp = math.sqrt(self.pose_rate * dt)
        we = math.sqrt(self.encoder_rate * dt)
        return np.array([wp / self.pose_noise] * 2 + [wp / self.heading_noise] + [we / self.encoder_noise] * 4)


@dataclasses.dataclass
class Design:
    """A designed programme and what the design predicts of it.

    ``time`` (T,) command stamps [s]; ``torques`` (T, 4) [N m]: the programme for an
    effort controller (open loop), or, closed loop, the torques the PI loop applies at the
    prior; ``path`` (T + 1, 3) the pose at the prior.  Closed loop also ``wheel_ref``
    (T, 4) [rad/s] and ``body_ref`` (T, 3) (u1, u2 [m/s], Omega [rad/s]), the velocity
    programme.  ``worst`` per draw label: largest |x| or |y| [m] and top speed [m/s] of
    the path at that draw; ``feasible``: every draw within the limits."""

    free: tuple[str, ...]
    time: np.ndarray
    torques: np.ndarray
    initial_torques: np.ndarray
    log_det: float
    initial_log_det: float
    crb: dict[str, float]
    initial_crb: dict[str, float]
    path: np.ndarray
    max_abs_position: float
    history: list[float]
    wall_time_s: float
    loop: str = "open"
    wheel_ref: np.ndarray | None = None
    body_ref: np.ndarray | None = None
    worst: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)
    feasible: bool = True
    limits: dict[str, float] = dataclasses.field(default_factory=dict)
    assumed: dict[str, float] = dataclasses.field(default_factory=dict)
    sensors: DesignSensors | None = None
    pi: WheelPI | None = None
    open_loop_worst: dict[str, tuple[float, float]] = dataclasses.field(default_factory=dict)

    @property
    def worst_case(self) -> tuple[str, float, str, float]:
        """(label, largest |x| or |y| [m], label, top speed [m/s]) over the draws."""
        if not self.worst:
            return "prior", self.max_abs_position, "prior", float("nan")
        lp = max(self.worst, key=lambda k: self.worst[k][0])
        ls = max(self.worst, key=lambda k: self.worst[k][1])
        return lp, self.worst[lp][0], ls, self.worst[ls][1]

    def open_loop_holds(self) -> bool:
        """Whether :attr:`torques` played open loop keeps every draw within the limits."""
        if not self.open_loop_worst:
            return self.feasible
        return all(
            p <= self.limits["arena"] and s <= self.limits["max_speed"] for p, s in self.open_loop_worst.values()
        )


def check_command_topic(topic: str) -> None:
    """Raise ValueError unless ``topic`` is a ROS 2 topic name (``/effort_controller/commands``):
    slash-separated tokens of letters, digits and underscores, each starting with a letter,
    no double underscore."""
    ok = re.fullmatch(r"/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*", topic)
    if not ok or "__" in topic:
        raise ValueError(f"{topic!r} is not a ROS 2 topic name (e.g. {COMMAND_TOPIC})")


def save_programme(
    path, design: Design, topic: str = COMMAND_TOPIC, params: mj.Params | None = None, start_ns: int = START_NS
) -> Path:
    """Write ``design``'s torque programme as a recording that ``ros2 bag play`` publishes
    to the robot's effort controller; returns ``path``.

    One ``std_msgs/msg/Float64MultiArray`` on ``topic`` per step of the programme, at its
    rate (stamps ``start_ns`` + the programme's times), ``data`` the four wheel torques [N m]
    in the order :data:`JOINT_ORDER` (front_left, front_right, rear_left, rear_right), the
    layout empty, as a controller command is; then one command of zeros at the programme's
    end, since the controller holds the last command it gets.  The ``mecanum_jax.run``
    metadata says so (``joint_order``, ``command_topic``, ``rate_hz``, ``unit``); the
    parameters the design assumed are ``mecanum_jax.vehicle`` (``params``, if given) and its
    predicted standard errors ``mecanum_jax.design``.

    ``path``: ``NAME.mcap`` or a rosbag2 folder ``NAME`` (``NAME_0.mcap`` and
    ``metadata.yaml``), as :func:`mecanum_jax.save_run` writes them.  ``mecanum-jax inspect``
    and ``fit`` read it back with ``--topic torques=TOPIC:front_left,front_right,rear_left,rear_right``.
    """
    from mecanum_jax.logs import save_messages

    check_command_topic(topic)
    t = np.asarray(design.time, dtype=np.float64)
    torques = np.asarray(design.torques, dtype=np.float64)
    if t.ndim != 1 or len(t) < 2 or torques.shape != (len(t), 4):
        raise ValueError(f"a programme needs at least 2 stamps and (T, 4) torques; got {t.shape}, {torques.shape}")
    dt = float(np.median(np.diff(t)))
    stamps = int(start_ns) + np.round(np.append(t, t[-1] + dt) * 1e9).astype(np.int64)
    rows = np.vstack([torques, np.zeros((1, 4))])
    messages = [
        (
            int(ns),
            topic,
            "std_msgs/msg/Float64MultiArray",
            {"layout": {"dim": [], "data_offset": 0}, "data": [float(v) for v in row]},
        )
        for ns, row in zip(stamps, rows)
    ]
    metadata = {
        "mecanum_jax.run": {
            "description": f"D-optimal torque programme for {', '.join(design.free)}: "
            f"{len(t) * dt:g} s at {1 / dt:g} Hz, then a command of zeros",
            "generator": "mecanum-jax design",
            "command_topic": topic,
            "joint_order": ",".join(JOINT_ORDER),
            "rate_hz": repr(1 / dt),
            "unit": "N m",
        },
        "mecanum_jax.design": {
            "free": ",".join(design.free),
            "log_det": repr(float(design.log_det)),
            **{f"std_{n}": repr(float(design.crb[n])) for n in design.free},
        },
    }
    if params is not None:
        metadata["mecanum_jax.vehicle"] = {k: repr(float(v)) for k, v in params.to_dict().items()}
    return save_messages(path, messages, metadata)


def save_velocity_programme(
    path,
    design: Design,
    topic: str = VELOCITY_TOPIC,
    twist: bool = False,
    params: mj.Params | None = None,
    start_ns: int = START_NS,
) -> Path:
    """Write a closed-loop design's velocity programme as a recording for ``ros2 bag play``;
    returns ``path``.

    ``twist=False``: one ``std_msgs/msg/Float64MultiArray`` on ``topic`` (default
    :data:`VELOCITY_TOPIC`) per step, ``data`` the four wheel-rate commands [rad/s] in the
    order :data:`JOINT_ORDER`, for ros2_control's ``JointGroupVelocityController`` (whose
    wheels' velocity loops the design assumed to be :attr:`Design.pi`).  ``twist=True``:
    one ``geometry_msgs/msg/Twist`` per step (default topic :data:`CMD_VEL_TOPIC`),
    ``linear.x``, ``linear.y`` [m/s] the velocity of the wheels' geometric centre in the
    body frame (which a mecanum drive controller's kinematics take) and ``angular.z``
    [rad/s].  Then one command of zeros, as :func:`save_programme` ends.  ``path`` as
    there; metadata ``mecanum_jax.run`` says which, and ``mecanum_jax.design`` the
    predicted standard errors and the PI loop assumed."""
    from mecanum_jax.logs import save_messages

    if design.wheel_ref is None or design.body_ref is None:
        raise ValueError("an open-loop design has no velocity programme; design it closed loop")
    topic = topic if topic != VELOCITY_TOPIC or not twist else CMD_VEL_TOPIC
    check_command_topic(topic)
    t = np.asarray(design.time, dtype=np.float64)
    dt = float(np.median(np.diff(t)))
    stamps = int(start_ns) + np.round(np.append(t, t[-1] + dt) * 1e9).astype(np.int64)
    if twist:
        # The reference is of C; a Twist is of the wheels' geometric centre, at body x =
        # (rho2 - rho1) / 2 from C: v = u + Omega z x r.
        p = params if params is not None else mj.nexus_params()
        offset = float(p.rho2 - p.rho1) / 2
        u = np.asarray(design.body_ref, dtype=np.float64)
        rows = np.column_stack([u[:, 0], u[:, 1] + u[:, 2] * offset, u[:, 2]])
        rows = np.vstack([rows, np.zeros((1, 3))])
        datatype = "geometry_msgs/msg/Twist"
        messages: list[tuple[int, str, str, dict]] = [
            (
                int(ns),
                topic,
                datatype,
                {
                    "linear": {"x": float(r[0]), "y": float(r[1]), "z": 0.0},
                    "angular": {"x": 0.0, "y": 0.0, "z": float(r[2])},
                },
            )
            for ns, r in zip(stamps, rows)
        ]
        unit, what = "m/s, rad/s", "body velocity of the geometric centre (Twist)"
    else:
        rows = np.vstack([np.asarray(design.wheel_ref, dtype=np.float64), np.zeros((1, 4))])
        datatype = "std_msgs/msg/Float64MultiArray"
        layout: dict = {"dim": [], "data_offset": 0}
        messages = [
            (int(ns), topic, datatype, {"layout": layout, "data": [float(v) for v in r]}) for ns, r in zip(stamps, rows)
        ]
        unit, what = "rad/s", "wheel-rate commands"
    pi = design.pi or WheelPI()
    metadata = {
        "mecanum_jax.run": {
            "description": f"closed-loop design for {', '.join(design.free)}: {what}, "
            f"{len(t) * dt:g} s at {1 / dt:g} Hz, then a command of zeros",
            "generator": "mecanum-jax design",
            "command_topic": topic,
            "joint_order": ",".join(JOINT_ORDER),
            "rate_hz": repr(1 / dt),
            "unit": unit,
        },
        "mecanum_jax.design": {
            "free": ",".join(design.free),
            "log_det": repr(float(design.log_det)),
            "wheel_pi": f"kp={pi.kp!r},ki={pi.ki!r},i_clamp={pi.i_clamp!r}",
            **{f"std_{n}": repr(float(design.crb[n])) for n in design.free},
        },
    }
    if params is not None:
        metadata["mecanum_jax.vehicle"] = {k: repr(float(v)) for k, v in params.to_dict().items()}
    return save_messages(path, messages, metadata)
