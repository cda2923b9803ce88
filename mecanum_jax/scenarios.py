"""The paper's simulation set-up (section 3): ramp torques for the standard motions.

Each standard motion applies ``M_i(t) = s_i M_max t / T`` (``T = 2 s``, ``M_max = 0.9 N m``)
with a sign pattern ``s`` chosen so that, for rho1 = rho2, the motion is the named one.
The patterns follow from the constraints (2.13)-(2.16): a wheel whose constraint row is
orthogonal to the wanted body velocity gets no torque.  With rho1 != rho2 the same torques
give curved paths (the paper's Fig. 8).

Torques are sampled for a zero-order hold at the midpoint of each interval, so that the
impulse of every interval equals that of the continuous ramp.

:func:`recorded_scenario` makes the same kind of programme from a recording's torques, on
the grid the fit uses (:func:`identification.fit.problem.prepare`), starting from its first pose.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .integrate import State
from .logs import hold_on_grid

__all__ = ["MOTIONS", "SCENARIOS", "Scenario", "paper_scenario", "ramp_torques", "recorded_scenario"]

#: Torque sign patterns (wheels 1..4) of the paper's standard motions.
MOTIONS: dict[str, tuple[int, int, int, int]] = {
    "forward": (1, 1, 1, 1),
    "backward": (-1, -1, -1, -1),
    "left": (-1, 1, 1, -1),
    "right": (1, -1, -1, 1),
    "forward-left": (0, 1, 1, 0),
    "forward-right": (1, 0, 0, 1),
    "backward-left": (-1, 0, 0, -1),
    "backward-right": (0, -1, -1, 0),
    "rotate-left": (-1, 1, -1, 1),
    "rotate-right": (1, -1, 1, -1),
}

#: Motion order of the ``complex`` scenario (a path like the paper's Fig. 9).
COMPLEX_SEQUENCE = (
    "forward",
    "left",
    "forward-right",
    "rotate-left",
    "backward",
    "right",
    "backward-left",
    "rotate-right",
)

SCENARIOS: tuple[str, ...] = tuple(MOTIONS) + ("complex",)


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A torque programme: ``torques`` (N, 4) in N m, held over intervals of ``dt`` seconds,
    from rest at ``start_pose`` (x, y, psi) [m, m, rad]."""

    name: str
    torques: np.ndarray
    dt: float
    description: str
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def initial_state(self) -> State:
        """At rest at :attr:`start_pose`, wheel angles zero."""
        return State(np.asarray(self.start_pose, dtype=float), np.zeros(3), np.zeros(4))

    @property
    def duration(self) -> float:
        return self.torques.shape[0] * self.dt


def ramp_torques(pattern, dt: float = 0.01, T: float = 2.0, M_max: float = 0.9) -> np.ndarray:
    """``M_i = pattern_i M_max t / T`` on [0, T], midpoint-sampled, shape (round(T/dt), 4)."""
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    n = int(round(T / dt))
    if n < 1 or not np.isclose(n * dt, T):
        raise ValueError(f"T = {T} s is not a whole number of steps dt = {dt} s")
    t_mid = (np.arange(n) + 0.5) * dt
    return np.outer(M_max * t_mid / T, np.asarray(pattern, dtype=float))


def _accelerate_brake(pattern, dt: float, T: float, M_max: float) -> np.ndarray:
    # Ramp up over T, then a mirrored ramp down to -M_max ... 0: zero net impulse, so a
    # translation without friction (rho1 = rho2) ends at rest.
    up = ramp_torques(pattern, dt, T, M_max)
    return np.concatenate([up, -up[::-1]], axis=0)


def paper_scenario(name: str, dt: float = 0.01, T: float = 2.0, M_max: float = 0.9) -> Scenario:
    """One of :data:`SCENARIOS`: a standard motion of section 3, or ``complex``.

    ``complex`` chains the motions of ``COMPLEX_SEQUENCE``, each as a ramp up over
    ``T / 2`` followed by a mirrored ramp down, like the paper's complex trajectory (Fig. 9).
    """
    if name in MOTIONS:
        return Scenario(
            name=name,
            torques=ramp_torques(MOTIONS[name], dt, T, M_max),
            dt=dt,
            description=f"paper section 3: {name}, M_i = {MOTIONS[name]} x {M_max} t / {T} N m",
        )
    if name == "complex":
        parts = [_accelerate_brake(MOTIONS[m], dt, T / 2, M_max) for m in COMPLEX_SEQUENCE]
        return Scenario(
            name=name,
            torques=np.concatenate(parts, axis=0),
            dt=dt,
            description="sequence " + ", ".join(COMPLEX_SEQUENCE) + f", each {T} s",
        )
    raise ValueError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIOS)}")


def recorded_scenario(run, dt: float, source: str = "") -> Scenario:
    """The torque programme of a recording (a :class:`mecanum_jax.RunLog` with torques
    and pose) on a grid of step ``dt``, as :func:`identification.fit.problem.prepare` builds it:
    the grid starts on the torque stamps at the first step at or after the first pose, the
    torques are held as sampled at each interval's midpoint, and the start pose is the pose
    interpolated at the grid's start.

    Raises:
        ValueError: ``dt`` is not positive.
        mecanum_jax.MissingTopicsError: the run has no torques or no pose (``source``,
            e.g. the file name, starts the message).
    """
    if not dt > 0:
        raise ValueError(f"dt must be positive, got {dt}")
    run.require(["torques", "pose"], source=source)
    tq, pose = run.torques, run.pose
    t0 = tq.t[0] + dt * max(0, int(np.ceil((pose.t[0] - tq.t[0]) / dt - 1e-9)))
    t1 = tq.t[-1] + float(np.median(np.diff(tq.t)))
    # Whole steps up to t1; the tolerance keeps a step that rounding puts a hair short.
    grid = t0 + dt * np.arange(int(np.floor((t1 - t0) / dt + 1e-9)))
    x0, y0, psi0 = (float(np.interp(t0, pose.t, pose.values[:, j])) for j in range(3))
    start = (x0, y0, psi0)
    name = source or "recording"
    return Scenario(
        name=name,
        torques=hold_on_grid(tq.t, tq.values, t0, dt, len(grid)),
        dt=dt,
        description=f"torques of {name} from t = {t0:.3f} s, {len(grid) * dt:.2f} s",
        start_pose=start,
    )
