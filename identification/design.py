"""Experiment design: a torque programme that makes chosen parameters identifiable.

The programme is a multisine per wheel through a smooth saturation,

    M_i(t) = M_max tanh( sum_k a_ik sin(2 pi f_k t + phi_ik) ),

with fixed frequencies ``f_k`` and the amplitudes ``a`` and phases ``phi`` as design
variables, so every programme respects the torque limit.  The criterion is D-optimal: the
log-determinant of the Fisher information of the chosen parameters (in log coordinates, so
relative precision counts), from the forward-mode sensitivities of the measured pose and
wheel angles (sampled at ``sample_dt`` with the given noise levels) along the simulated run.
The arena enters as a smooth penalty on the path leaving the square ``|x|, |y| <= arena``
and on speeds above ``max_speed``.  The programme is optimised by Adam with gradients
through the simulator (reverse mode over the forward-mode sensitivities).

The predicted standard errors are the Cramér-Rao bound of the designed run with the start
state known (at rest at the origin); a real fit also estimates the start state, so its
standard errors come out somewhat larger.

:func:`save_programme` writes the programme as a recording that ``ros2 bag play`` publishes
to ros2_control's effort controller (``std_msgs/msg/Float64MultiArray`` on
``/effort_controller/commands``, entries in the wheel order :data:`JOINT_ORDER`).
"""

from __future__ import annotations

import dataclasses
import functools
import re
import time
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj
from mecanum_jax.sensors import START_NS

from .problem import DEFAULT_FREE, TYPICAL_SCALE
from .stages import log_progress

__all__ = [
    "COMMAND_TOPIC",
    "JOINT_ORDER",
    "Design",
    "check_command_topic",
    "design_experiment",
    "multisine_torques",
    "save_programme",
]

#: Command topic of ros2_control's effort controller (``effort_controllers/
#: JointGroupEffortController`` named ``effort_controller``), where the programme is played.
COMMAND_TOPIC = "/effort_controller/commands"
#: The wheel of each entry of a command, in array order: the order in which the controller's
#: ``joints`` parameter must list the wheel joints.
JOINT_ORDER = tuple(mj.WHEEL_NAMES)


@dataclasses.dataclass
class Design:
    free: tuple[str, ...]
    time: np.ndarray  # (T,) torque stamps
    torques: np.ndarray  # (T, 4) the designed programme
    initial_torques: np.ndarray  # (T, 4) the programme the optimisation started from
    log_det: float
    initial_log_det: float
    crb: dict[str, float]  # predicted standard error of each parameter (designed run)
    initial_crb: dict[str, float]
    path: np.ndarray  # (T + 1, 3) the designed run's pose
    max_abs_position: float
    history: list[float]
    wall_time_s: float


def multisine_torques(a, phi, freqs, t, m_max):
    """(T, 4) torques: ``m_max tanh(sum_k a[i, k] sin(2 pi f_k t + phi[i, k]))``."""
    arg = jnp.sum(a[None] * jnp.sin(2 * jnp.pi * freqs[None, None] * t[:, None, None] + phi[None]), axis=-1)
    return m_max * jnp.tanh(arg)


@functools.cache
def _design_programs(
    values: tuple[float, ...],
    free: tuple[str, ...],
    T: int,
    dt: float,
    every: int,
    freqs: tuple[float, ...],
    sigmas: tuple[float, float, float],
    m_max: float,
    arena: float,
    max_speed: float,
):
    """The design's two compiled programs, built once per configuration (``values`` the
    vehicle's, in the order of :data:`mecanum_jax.PARAM_NAMES`; ``sigmas`` the pose, heading
    and wheel-angle noise levels), with everything but the programme ``theta = (a, phi)``
    a compile-time constant, as in the closures they replace:

    - ``evaluate(theta)`` -> the Fisher information (p, p) of ``free`` (log coordinates)
      from the pose and wheel angles sampled every ``every`` steps, the run's trajectory
      and its torques (T, 4);
    - ``objective_and_gradient(theta)`` -> ``((-log det F + penalties, log det F), grad)``:
      the arena and speed penalties on the path."""
    params = mj.Params(**dict(zip(mj.PARAM_NAMES, values)))
    sigma_pose, sigma_psi, sigma_phi = sigmas
    t = jnp.arange(T) * dt
    freqs_a = jnp.asarray(freqs, float)
    scale = jnp.concatenate([jnp.full(2, 1 / sigma_pose), jnp.ones(1) / sigma_psi, jnp.full(4, 1 / sigma_phi)])
    logv0 = jnp.log(jnp.asarray([getattr(params, n) for n in free]))

    def measured(logv, torques):
        p = params.replace(**dict(zip(free, jnp.exp(logv))))
        traj = mj.simulate(p, mj.rest_state(), torques, dt)
        y = jnp.concatenate([traj.pose, traj.wheel_angles], axis=1)[every::every]
        return y * scale[None], traj

    def info_and_path(theta):
        a, phi = theta
        torques = multisine_torques(a, phi, freqs_a, t, m_max)
        J = jax.jacfwd(lambda lv: measured(lv, torques)[0])(logv0)  # (S, 7, p)
        J = J.reshape(-1, len(free))
        _, traj = measured(logv0, torques)
        return J.T @ J, traj, torques

    def objective(theta):
        F, traj, _ = info_and_path(theta)
        logdet = jnp.linalg.slogdet(F + 1e-9 * jnp.eye(len(free)))[1]
        out = jnp.maximum(jnp.abs(traj.pose[:, :2]) - arena, 0.0)
        speed = jnp.sqrt(jnp.sum(traj.velocity[:, :2] ** 2, axis=-1))
        over = jnp.maximum(speed - max_speed, 0.0)
        penalty = 1e3 * (jnp.mean(out**2) * T + jnp.mean(over**2) * T)
        return -logdet + penalty, logdet

    return jax.jit(info_and_path), jax.jit(jax.value_and_grad(objective, has_aux=True))


def design_experiment(
    params: mj.Params,
    free: Sequence[str] = DEFAULT_FREE,
    duration: float = 10.0,
    dt: float = 0.01,
    m_max: float = 0.9,
    arena: float = 2.0,
    max_speed: float = 1.5,
    freqs: Sequence[float] = (0.1, 0.23, 0.41, 0.67, 1.1),
    sample_dt: float = 0.05,
    sigma_pose: float = 5e-4,
    sigma_psi: float = 3e-3,
    sigma_phi: float = 4.4e-4,
    iterations: int = 150,
    learning_rate: float = 0.05,
    seed: int = 0,
    progress: bool = False,
) -> Design:
    import optax

    mj.require_x64("design_experiment")
    t_begin = time.perf_counter()
    free = tuple(free)
    unknown = [n for n in free if n not in mj.PARAM_NAMES]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
    # Friction terms at zero have no log coordinate: give them a small typical value.
    values0 = {n: float(getattr(params, n)) or TYPICAL_SCALE.get(n, 1e-3) for n in free}
    params = params.replace(**values0)
    T = int(round(duration / dt))
    t = jnp.arange(T) * dt
    every = max(1, int(round(sample_dt / dt)))
    evaluate, objective_and_gradient = _design_programs(
        tuple(float(v) for v in params.to_dict().values()),
        free,
        T,
        float(dt),
        every,
        tuple(float(f) for f in freqs),
        (float(sigma_pose), float(sigma_psi), float(sigma_phi)),
        float(m_max),
        float(arena),
        float(max_speed),
    )

    rng = np.random.default_rng(seed)
    theta = (
        jnp.asarray(rng.normal(0.0, 0.5, (4, len(freqs)))),
        jnp.asarray(rng.uniform(0, 2 * np.pi, (4, len(freqs)))),
    )
    opt = optax.adam(learning_rate)
    state = opt.init(theta)
    F0, _, torques0 = evaluate(theta)
    history = []
    best = (np.inf, theta)
    for it in range(1, iterations + 1):
        (loss, logdet), g = objective_and_gradient(theta)
        if float(loss) < best[0]:
            best = (float(loss), theta)
        history.append(float(logdet))
        updates, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        if it % 10 == 0 or it == 1:
            log_progress(
                progress,
                f"  design iter {it:4d}  log det F {float(logdet):9.3f}  objective {float(loss):9.3f}  "
                f"({time.perf_counter() - t_begin:.0f} s)",
            )
    theta = best[1]
    F, traj, torques = evaluate(theta)

    def crb(F):
        cov = np.linalg.inv(np.asarray(F))
        return {n: float(values0[n] * np.sqrt(cov[i, i])) for i, n in enumerate(free)}

    logdet = float(np.linalg.slogdet(np.asarray(F))[1])
    return Design(
        free=free,
        time=np.asarray(t),
        torques=np.asarray(torques),
        initial_torques=np.asarray(torques0),
        log_det=logdet,
        initial_log_det=float(np.linalg.slogdet(np.asarray(F0))[1]),
        crb=crb(F),
        initial_crb=crb(F0),
        path=np.asarray(traj.pose),
        max_abs_position=float(np.max(np.abs(np.asarray(traj.pose[:, :2])))),
        history=history,
        wall_time_s=time.perf_counter() - t_begin,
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
