r"""Experiment design: a programme a real robot can run before its parameters are known.

Before identification the parameters are known only roughly, so a programme is designed
over a set of *draws* around the prior (:func:`prior_draws`: the vehicle's values, each
moved by its stated spread, plus a few random combinations), batched with ``jax.vmap``:

- **Objective**: the expected D-optimal criterion over the draws,
  :math:`\bar\ell = \frac1K \sum_k \log\det F_k`, with :math:`F_k` the Fisher information
  of the free parameters (log coordinates, so relative precision counts) at draw k from
  the forward-mode sensitivities of the measured pose and wheel angles, each sensor
  weighted by its rate and noise (:class:`DesignSensors`):
  :math:`F = \sum_t J_t^\top W J_t\,\Delta t`, :math:`W = \mathrm{diag}(r/\sigma^2)`.
- **Limits as constraints that hold**: the path inside the square ``|x|, |y| <= arena``
  and the speed below ``max_speed`` at every draw and every step, imposed by an augmented
  Lagrangian (Powell-Hestenes-Rockafellar, for inequalities
  :math:`c \le 0`: :math:`\frac{1}{2\mu}\sum(\max(0, \lambda + \mu c)^2 - \lambda^2)`,
  multipliers updated :math:`\lambda \leftarrow \max(0, \lambda + \mu c)` between rounds
  of Adam steps), not a penalty traded against the information.  The programme returned
  is the most informative one found that satisfies the limits at every draw; where none
  does, :attr:`Design.feasible` is False and the command line refuses it.

Two kinds of programme (``loop``):

- ``"closed"`` (default): a body-velocity reference :math:`u_{ref}(t) = w(t)\,(v_{max}
  \tanh(\sum_k a_{ik} \sin(2\pi f_k t + \phi_{ik})))_i` (forward, sideways speed [m/s] and
  yaw rate [rad/s]; :math:`w` a 1 s sin^2 ramp at each end, so the run starts and ends at
  rest), turned into wheel-rate commands with the prior's kinematics (2.13)-(2.16)
  (:func:`mecanum_jax.wheel_rates_from_body`) and tracked by a wheel-velocity PI at the
  programme's rate (:class:`WheelPI`, as a ros2_control velocity loop runs):
  :math:`M_i = \mathrm{clip}(K_p e_i + K_i \sum e_i \Delta t, \pm M_{max})`,
  :math:`e_i = \dot\varphi_{ref,i} - \dot\varphi_i`.  The feedback corrects what the
  prior got wrong, so the path is nearly the same at every draw; the torques (logged on
  the robot) carry the information, and the fit reads them as any run's.
- ``"open"``: a torque multisine :math:`M_i(t) = w(t) M_{max}\tanh(\sum_k a_{ik}\sin(\cdot))`
  played as it is (an effort controller).  At draws a little off the prior an open-loop
  programme drifts, so within the limits it can carry little motion; where the limits
  cannot be held the design says so.

The predicted standard errors (:func:`predicted_std`) are the Cramér-Rao bound of the run
for the stated sensors with the start state unknown (as a single-shooting fit estimates
it: pose, velocity and wheel angles, eliminated by a Schur complement).

Writers: :func:`save_programme` (torques for ros2_control's effort controller),
:func:`save_velocity_programme` (wheel rates for a velocity controller, or
``geometry_msgs/msg/Twist`` on ``/cmd_vel``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from ..fit.problem import DEFAULT_FREE, TYPICAL_SCALE
from ..fit.stages import log_progress
from .programme import (
    CMD_VEL_TOPIC,
    COMMAND_TOPIC,
    JOINT_ORDER,
    VELOCITY_TOPIC,
    Design,
    DesignSensors,
    WheelPI,
    check_command_topic,
    save_programme,
    save_velocity_programme,
)

__all__ = [
    "COMMAND_TOPIC",
    "CMD_VEL_TOPIC",
    "JOINT_ORDER",
    "PRIOR_SPREAD",
    "VELOCITY_TOPIC",
    "Design",
    "DesignSensors",
    "Draws",
    "WheelPI",
    "arcs_reference",
    "check_command_topic",
    "closed_loop",
    "design_experiment",
    "multisine_torques",
    "predicted_std",
    "prior_draws",
    "save_programme",
    "save_velocity_programme",
]

#: Spread of each parameter about the prior where none is stated: relative (a draw at
#: value x (1 + s) and at value / (1 + s)) except ``rho1``, the centre of mass, in metres
#: (moved with rho1 + rho2 held).  Friction the vehicle file does not give is assumed at
#: :data:`identification.fit.problem.TYPICAL_SCALE` with a spread of x/4 (``ASSUMED_FRICTION_SPREAD``).
PRIOR_SPREAD = {"m0": 0.15, "J0": 0.15, "J1": 0.3, "J2": 0.3, "b": 0.5, "tau_c": 1.0, "rho1": 0.03, "rho2": 0.03}
ASSUMED_FRICTION_SPREAD = 3.0
_ABSOLUTE = ("rho1", "rho2")
_FRICTION = ("b", "tau_c", "b_roller")


@dataclasses.dataclass(frozen=True)
class Draws:
    """Parameter draws around the prior: ``params`` a :class:`mecanum_jax.Params` whose
    leaves have shape (K,), draw 0 the prior itself; ``labels`` (K,) what each is
    (``"prior"``, ``"b x1.5"``, ``"rho1 +0.03 m"``, ``"random 1"``); ``assumed`` the
    values the prior took that the vehicle did not give (friction), with what was said."""

    params: mj.Params
    labels: tuple[str, ...]
    assumed: dict[str, float]

    def __len__(self) -> int:
        return len(self.labels)

    def at(self, k: int) -> mj.Params:
        return jax.tree_util.tree_map(lambda v: float(v[k]), self.params)


def prior_draws(
    params: mj.Params,
    names: Sequence[str] = DEFAULT_FREE,
    spread: dict[str, float] | None = None,
    given: Sequence[str] | None = None,
    random: int = 3,
    seed: int = 0,
) -> Draws:
    """The prior (draw 0), ``random`` draws with every parameter of ``names``
    log-uniform (uniform for rho) within its spread (draws 1..random), then each parameter
    moved up and down by its spread (2 per name: value x (1 + s) and / (1 + s), or +-s
    metres for rho1 and rho2 with rho1 + rho2 held).

    ``spread`` overrides :data:`PRIOR_SPREAD` per name.  ``given``: the parameters the
    user stated (None: all); a friction term at 0 that was not given is put at
    :data:`identification.fit.problem.TYPICAL_SCALE` with spread
    :data:`ASSUMED_FRICTION_SPREAD`, and listed in :attr:`Draws.assumed`."""
    stated = dict(spread or {})
    spread = {**PRIOR_SPREAD, **stated}
    names = tuple(dict.fromkeys(names))
    values = {k: float(v) for k, v in params.to_dict().items()}
    assumed: dict[str, float] = {}
    for n in names:
        if n in _FRICTION and values[n] == 0.0 and (given is None or n not in given):
            # Not given: a typical value, with a wide spread unless one was stated.
            values[n] = TYPICAL_SCALE[n]
            assumed[n] = values[n]
            spread[n] = stated.get(n, ASSUMED_FRICTION_SPREAD)
    missing = [n for n in names if n not in spread]
    if missing:
        raise ValueError(f"no spread for {missing}; give one (spread={{name: value}})")
    for n in names:
        if not (math.isfinite(spread[n]) and spread[n] >= 0):
            raise ValueError(f"spread of {n} must be non-negative, got {spread[n]!r}")
        if n not in _ABSOLUTE and values[n] <= 0:
            raise ValueError(f"{n} is 0 in the prior; a relative spread needs a positive value")
    base = mj.Params(**values)

    def moved(n, sign_or_unit):
        """Values with parameter n moved by ``sign_or_unit`` in [-1, 1] of its spread."""
        if n in _ABSOLUTE:
            return mj.hold_wheelbase(base, {n: values[n] + sign_or_unit * spread[n]})
        return {n: values[n] * (1 + spread[n]) ** sign_or_unit}

    rows, labels = [dict(values)], ["prior"]
    rng = np.random.default_rng(seed)
    for j in range(random):
        row = dict(values)
        for n in names:
            row.update(moved(n, rng.uniform(-1, 1)))
        rows.append(row)
        labels.append(f"random {j + 1}")
    for n in names:
        if spread[n] == 0:
            continue
        for sign in (1.0, -1.0):
            rows.append({**values, **moved(n, sign)})
            if n in _ABSOLUTE:
                labels.append(f"{n} {sign * spread[n]:+g} m")
            else:
                labels.append(f"{n} x{(1 + spread[n]) ** sign:.3g}")
    for row in rows:
        if row["rho1"] < 0 or row["rho2"] < 0:
            raise ValueError("the spread of rho1 moves the centre of mass past an axle; give a smaller one")
        mj.Params(**row)  # validates each draw
    stacked = mj.Params(**{k: np.array([r[k] for r in rows]) for k in mj.PARAM_NAMES})
    return Draws(params=stacked, labels=tuple(labels), assumed=assumed)


def _window(t, duration, ramp: float = 1.0):
    """sin^2 ramps over the first and last ``ramp`` seconds (shorter runs: a third each)."""
    ramp = min(ramp, duration / 3)
    up = jnp.clip(t / ramp, 0, 1)
    down = jnp.clip((duration - t) / ramp, 0, 1)
    return jnp.sin(0.5 * jnp.pi * up) ** 2 * jnp.sin(0.5 * jnp.pi * down) ** 2


def multisine_torques(a, phi, freqs, t, m_max):
    """(T, 4) torques: ``m_max tanh(sum_k a[i, k] sin(2 pi f_k t + phi[i, k]))``."""
    arg = jnp.sum(a[None] * jnp.sin(2 * jnp.pi * freqs[None, None] * t[:, None, None] + phi[None]), axis=-1)
    return m_max * jnp.tanh(arg)


def body_reference(a, phi, freqs, t, duration, limits):
    """(T, 3) body-velocity reference u1, u2 [m/s], Omega [rad/s]: per channel
    ``w(t) limits[i] tanh(sum_k a[i, k] sin(2 pi f_k t + phi[i, k]))``, ``a``, ``phi`` (3, F)."""
    return _window(t, duration)[:, None] * multisine_torques(a, phi, freqs, t, 1.0) * jnp.asarray(limits)[None]


def closed_loop(params: mj.Params, wheel_ref, dt, m_max, pi: WheelPI = WheelPI()):
    """The vehicle ``params`` from rest tracking the wheel-rate commands ``wheel_ref``
    (T, 4) [rad/s] with the PI loop ``pi`` (:class:`WheelPI`), each command and each torque
    held over one step ``dt`` [s] (one RK4 step of the model per step).

    Returns ``(states, torques)``: a :class:`mecanum_jax.State` with leaves (T + 1, ...)
    (the start first) and the (T, 4) torques the loop applied [N m], which are what the
    robot logs.  A ``lax.scan``; ``vmap`` over ``params`` for the draws."""

    def step(carry, w_ref):
        state, integral = carry
        w = mj.wheel_rates_from_world(params, state.pose[2], state.velocity)
        e = w_ref - w
        integral = jnp.clip(integral + e * dt, -pi.i_clamp, pi.i_clamp)
        M = jnp.clip(pi.kp * e + pi.ki * integral, -m_max, m_max)
        state = mj.final_state(params, state, M[None], dt)
        return (state, integral), (state, M)

    start = mj.rest_state(dtype=jnp.asarray(wheel_ref).dtype)
    _, (states, torques) = jax.lax.scan(step, (start, jnp.zeros(4, start.pose.dtype)), wheel_ref)
    states = jax.tree_util.tree_map(lambda s0, s: jnp.concatenate([s0[None], s]), start, states)
    return states, torques


def _information(params: mj.Params, torques, free, dt, weights, every: int, start_free: bool):
    """Fisher information (P, P) of ``free`` (log coordinates) [and of the start state,
    the last 10 entries, where ``start_free``] for the torques ``torques`` (T, 4) played
    from rest; samples every ``every`` steps, ``weights`` (7,) from
    :meth:`DesignSensors.weights` at ``every * dt``."""
    logv0 = jnp.log(jnp.stack([getattr(params, n) for n in free]))
    p = len(free)

    def measured(z):
        values = dict(zip(free, jnp.exp(z[:p])))
        # rho1 + rho2 (the axle spacing) is known: a new rho1 moves C, as the fit has it.
        if "rho1" in values:
            values["rho2"] = params.rho1 + params.rho2 - values["rho1"]
        elif "rho2" in values:
            values["rho1"] = params.rho1 + params.rho2 - values["rho2"]
        q = params.replace(**values)
        start = mj.rest_state(dtype=torques.dtype)
        if start_free:
            s = z[p:]
            start = mj.State(start.pose + s[:3], start.velocity + s[3:6], start.wheel_angles + s[6:10])
        traj = mj.simulate(q, start, torques, dt)
        # The pose is measured at the wheels' geometric centre (mecanum_jax.record's
        # default mounting), at body x = (rho2 - rho1) / 2 from C.
        arm = (q.rho2 - q.rho1) / 2
        psi = traj.pose[:, 2]
        centre = traj.pose[:, :2] + arm * jnp.stack([jnp.cos(psi), jnp.sin(psi)], axis=-1)
        pose = jnp.concatenate([centre, psi[:, None]], axis=1)
        y = jnp.concatenate([pose, traj.wheel_angles], axis=1)[every::every]
        return y * weights[None]

    z0 = jnp.concatenate([logv0, jnp.zeros(10 if start_free else 0, logv0.dtype)])
    J = jax.jacfwd(measured)(z0).reshape(-1, len(z0))
    return J.T @ J


def predicted_std(
    params: mj.Params,
    torques,
    free: Sequence[str] = DEFAULT_FREE,
    dt: float = 0.01,
    sensors: DesignSensors = DesignSensors(),
    sample_dt: float = 0.02,
    start_free: bool = True,
) -> dict[str, float]:
    """Predicted standard error [the parameter's unit] of each of ``free`` from a run of
    ``torques`` (T, 4) [N m] held over steps of ``dt`` [s] from rest: the Cramér-Rao bound
    :math:`\\sqrt{(F^{-1})_{ii}}` for ``sensors``, the start state (pose, velocity, wheel
    angles) unknown and eliminated where ``start_free``:
    :math:`F_{pp} - F_{ps} F_{ss}^{-1} F_{sp}`.  Sensitivities on a grid of ``sample_dt``."""
    free = tuple(free)
    every = max(1, int(round(sample_dt / dt)))
    weights = jnp.asarray(DesignSensors.weights(sensors, every * dt))
    torques = jnp.asarray(torques, float)
    F = np.asarray(_information_program(free, float(dt), every, start_free)(params, torques, weights))
    p = len(free)
    if start_free:
        Fpp, Fps, Fss = F[:p, :p], F[:p, p:], F[p:, p:]
        F = Fpp - Fps @ np.linalg.solve(Fss, Fps.T)
    cov = np.linalg.pinv(F)
    return {n: float(abs(float(getattr(params, n))) * math.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(free)}


@functools.cache
def _information_program(free, dt, every, start_free):
    """:func:`_information` compiled once per configuration (params, torques, weights as arguments)."""
    return jax.jit(lambda params, torques, weights: _information(params, torques, free, dt, weights, every, start_free))


@functools.cache
def _open_loop_extent_program(dt):
    """Largest |x|, |y| and top speed (K,) of draws (K,) playing one torque programme open loop."""
    return jax.jit(lambda draws, torques: _extent(jax.vmap(_states_of_open_loop, (0, None, None))(draws, torques, dt)))


def _states_of_open_loop(params, torques, dt):
    traj = mj.simulate(params, mj.rest_state(dtype=torques.dtype), torques, dt)
    return mj.State(traj.pose, traj.velocity, traj.wheel_angles)


def _extent(states):
    """Largest |x| or |y| [m] and top speed [m/s] along states (leading axes kept)."""
    reach = jnp.max(jnp.abs(states.pose[..., :2]), axis=(-2, -1))
    speed = jnp.max(jnp.sqrt(jnp.sum(states.velocity[..., :2] ** 2, axis=-1)), axis=-1)
    return reach, speed


@functools.cache
def _design_programs(loop, free, T, dt, every, freqs, weights, m_max, limits, pi, n_info):
    """The design's compiled programs for one static configuration (draws, multipliers,
    the programme and ``bounds``, the (2,) arena half-width [m] and speed limit [m/s] the
    constraints hold, are arguments, so other limits reuse them):
    ``evaluate(theta, draws, bounds)`` -> per draw (states, torques), the expected log det
    over the first ``n_info`` draws and the constraints; ``limits`` (3,) the reference's
    bounds; ``step_value_and_grad(theta, draws, lam, mu, bounds)`` -> ((augmented
    Lagrangian, (mean log det, constraints (K, T + 1, 3))), gradient)."""
    t = jnp.arange(T) * dt
    duration = T * dt
    freqs_a = jnp.asarray(freqs, float)
    w = jnp.asarray(weights)
    window = _window(t, duration)

    def rollout(theta, p, prior):
        a, phi = theta
        if loop == "closed":
            u = body_reference(a, phi, freqs_a, t, duration, limits)
            w_ref = mj.wheel_rates_from_body(prior, u)
            return closed_loop(p, w_ref, dt, m_max, pi)
        M = window[:, None] * multisine_torques(a, phi, freqs_a, t, m_max)
        return _states_of_open_loop(p, M, dt), M

    def run_all(theta, draws):
        prior = jax.tree_util.tree_map(lambda v: v[0], draws)
        states, M = jax.vmap(rollout, in_axes=(None, 0, None))(theta, draws, prior)
        info_draws = jax.tree_util.tree_map(lambda v: v[:n_info], draws)
        F = jax.vmap(lambda p, m: _information(p, m, free, dt, w, every, False))(info_draws, M[:n_info])
        logdet = jnp.linalg.slogdet(F + 1e-9 * jnp.eye(len(free))[None])[1]
        return states, M, jnp.mean(logdet)

    def constraints(states, bounds):
        # Normalised so that 1 is the limit itself: (K, T + 1, 3), <= 0 where within.
        arena, max_speed = bounds[0], bounds[1]
        c_xy = jnp.abs(states.pose[..., :2]) / arena - 1.0
        v2 = jnp.sum(states.velocity[..., :2] ** 2, axis=-1) / max_speed**2 - 1.0
        return jnp.concatenate([c_xy, v2[..., None]], axis=-1)

    def lagrangian(theta, draws, lam, mu, bounds):
        states, _, ell = run_all(theta, draws)
        c = constraints(states, bounds)
        al = jnp.sum(jnp.maximum(0.0, lam + mu * c) ** 2 - lam**2) / (2 * mu)
        return -ell / len(free) + al, (ell, c)

    def evaluate(theta, draws, bounds):
        states, M, ell = run_all(theta, draws)
        return states, M, ell, constraints(states, bounds)

    return jax.jit(evaluate), jax.jit(jax.value_and_grad(lagrangian, has_aux=True))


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
    sensors: DesignSensors | None = None,
    loop: str = "closed",
    pi: WheelPI = WheelPI(),
    max_yaw_rate: float = 2.0,
    spread: dict[str, float] | None = None,
    given: Sequence[str] | None = None,
    random_draws: int = 3,
    draws: Draws | None = None,
    margin: float = 0.95,
    iterations: int = 150,
    rounds: int = 6,
    learning_rate: float = 0.05,
    seed: int = 0,
    progress: bool = False,
) -> Design:
    """Design a programme of ``duration`` [s] at steps of ``dt`` [s] that maximises the
    expected information about ``free`` over parameter draws (module docstring) with the
    path within ``|x|, |y| <= arena`` [m] and the speed within ``max_speed`` [m/s] at every
    draw; torques within ``m_max`` [N m] (open loop: by construction; closed loop: the PI
    loop's saturation), yaw-rate reference within ``max_yaw_rate`` [rad/s].

    The constraints are imposed at ``margin`` times the limits (headroom for vehicles
    between the draws); ``iterations`` Adam steps in ``rounds`` rounds of the augmented
    Lagrangian.  ``draws`` (default :func:`prior_draws` of ``params`` over ``free``, with
    ``spread``, ``given``, ``random_draws`` and ``seed``); the expected information is over
    the prior and the random draws, the limits over all.  ``sensors`` (default
    :class:`DesignSensors`) weights the information and gives the predicted standard errors
    (:func:`predicted_std`, start state unknown, at the prior)."""
    import optax

    mj.require_x64("design_experiment")
    t_begin = time.perf_counter()
    free = tuple(free)
    unknown = [n for n in free if n not in mj.PARAM_NAMES]
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
    if loop not in ("closed", "open"):
        raise ValueError(f"loop must be 'closed' or 'open', got {loop!r}")
    for name, value in (("duration", duration), ("dt", dt), ("m_max", m_max), ("arena", arena)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive, got {value!r}")
    for name, value in (("max_speed", max_speed), ("max_yaw_rate", max_yaw_rate)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be positive, got {value!r}")
    if not 0 < margin <= 1:
        raise ValueError(f"margin must be in (0, 1], got {margin!r}")
    sensors = sensors or DesignSensors()
    if draws is None:
        # Over the free parameters and those a prior is usually unsure of (friction included).
        uncertain = tuple(dict.fromkeys(free + DEFAULT_FREE))
        draws = prior_draws(params, uncertain, spread=spread, given=given, random=random_draws, seed=seed)
    prior = draws.at(0)
    T = int(round(duration / dt))
    if T < 3:
        raise ValueError(f"duration {duration} s is under 3 steps of {dt} s")
    every = max(1, int(round(sample_dt / dt)))
    n_info = 1 + sum(label.startswith("random") for label in draws.labels)
    n_channels = 3 if loop == "closed" else 4
    evaluate, value_and_grad = _design_programs(
        loop,
        free,
        T,
        float(dt),
        every,
        tuple(float(f) for f in freqs),
        tuple(float(x) for x in sensors.weights(every * dt)),
        float(m_max),
        # The reference's own bounds (u1, u2, Omega), the same in the programme written out.
        (float(max_speed), float(max_speed), float(max_yaw_rate)),
        pi,
        n_info,
    )
    draw_params = jax.tree_util.tree_map(jnp.asarray, draws.params)
    bounds = jnp.array([float(arena) * margin, float(max_speed) * margin])
    rng = np.random.default_rng(seed)
    theta = (
        jnp.asarray(rng.normal(0.0, 0.3, (n_channels, len(freqs)))),
        jnp.asarray(rng.uniform(0, 2 * np.pi, (n_channels, len(freqs)))),
    )
    _, M0, ell0, _ = evaluate(theta, draw_params, bounds)
    torques0 = np.asarray(M0[0])
    K = len(draws)
    lam = jnp.zeros((K, T + 1, 3))
    mu = 10.0
    opt = optax.adam(learning_rate)
    state = opt.init(theta)
    history: list[float] = []
    best = None  # (expected log det, theta) of the best programme within the limits
    per_round = max(1, -(-iterations // rounds))
    for it in range(1, iterations + 1):
        (loss, (ell, c)), g = value_and_grad(theta, draw_params, lam, mu, bounds)
        worst = float(jnp.max(c))
        history.append(float(ell))
        if worst <= 0.0 and (best is None or float(ell) > best[0]):
            best = (float(ell), theta)
        updates, state = opt.update(g, state, theta)
        theta = optax.apply_updates(theta, updates)
        if it % per_round == 0:
            # Multiplier update of the augmented Lagrangian; a tighter mu where still outside.
            lam = jnp.maximum(0.0, lam + mu * c)
            if worst > 0:
                mu = min(mu * 3.0, 1e5)
        if it % 10 == 0 or it == 1:
            log_progress(
                progress,
                f"  design iter {it:4d}  E log det F {float(ell):9.3f}  worst constraint {worst:+.3f} "
                f"(<= 0 within the limits)  ({time.perf_counter() - t_begin:.0f} s)",
            )
    (_, (ell, c)), _ = value_and_grad(theta, draw_params, lam, mu, bounds)
    if float(jnp.max(c)) <= 0.0 and (best is None or float(ell) > best[0]):
        best = (float(ell), theta)
    feasible = best is not None
    if best is None:
        # None within the limits: report the last (the one nearest to them).
        best = (float(ell), theta)
    theta = best[1]
    states, M, ell, _ = evaluate(theta, draw_params, bounds)
    reach, speed = (np.asarray(v) for v in _extent(states))
    worst_by_draw = {label: (float(reach[k]), float(speed[k])) for k, label in enumerate(draws.labels)}
    torques = np.asarray(M[0])
    open_worst = worst_by_draw
    wheel_ref = body_ref = None
    if loop == "closed":
        t = jnp.arange(T) * dt
        body_ref = np.asarray(
            body_reference(*theta, jnp.asarray(freqs, float), t, T * dt, (max_speed, max_speed, max_yaw_rate))
        )
        wheel_ref = np.asarray(mj.wheel_rates_from_body(prior, jnp.asarray(body_ref)))
        # The torques at the prior, played open loop by an effort controller: where would
        # the other draws go?
        r_open, s_open = (
            np.asarray(v) for v in _open_loop_extent_program(float(dt))(draw_params, jnp.asarray(torques))
        )
        open_worst = {label: (float(r_open[k]), float(s_open[k])) for k, label in enumerate(draws.labels)}
    log_progress(progress, "  predicted standard errors for the stated sensors (start state unknown)")
    crb = predicted_std(prior, torques, free, dt, sensors)
    crb0 = predicted_std(prior, torques0, free, dt, sensors)
    path = np.asarray(states.pose[0])
    return Design(
        free=free,
        time=np.arange(T) * dt,
        torques=torques,
        initial_torques=torques0,
        log_det=float(ell),
        initial_log_det=float(ell0),
        crb=crb,
        initial_crb=crb0,
        path=path,
        max_abs_position=float(np.max(np.abs(path[:, :2]))),
        history=history,
        wall_time_s=time.perf_counter() - t_begin,
        loop=loop,
        wheel_ref=wheel_ref,
        body_ref=body_ref,
        worst=worst_by_draw,
        feasible=feasible,
        limits={"arena": float(arena), "max_speed": float(max_speed), "max_torque": float(m_max)},
        assumed=dict(draws.assumed),
        sensors=sensors,
        pi=pi if loop == "closed" else None,
        open_loop_worst=open_worst,
    )


def arcs_reference(duration: float, dt: float, max_speed: float = 1.5, arena: float = 2.0, speed: float = 0.8):
    """(T, 3) body-velocity reference of the hand-made run the design is compared with:
    arcs, a figure of eight driven forward at ``speed x max_speed`` [m/s] on circles of
    radius 0.4 ``arena`` [m] centred at (0, +-r) (so |y| <= 0.8 arena), the turn switching
    side after each full circle (smoothed over 0.3 s), with the same 1 s ramps at the ends
    as a designed programme."""
    T = int(round(duration / dt))
    t = jnp.arange(T) * dt
    v = speed * max_speed
    r = 0.4 * arena
    lap = 2 * math.pi * r / v
    side = jnp.tanh(jnp.sin(jnp.pi * t / lap) / 0.05)  # +1 on the first circle, -1 on the next, ...
    w = _window(t, T * dt)
    return jnp.stack([w * v, jnp.zeros_like(t), w * side * v / r], axis=-1)
