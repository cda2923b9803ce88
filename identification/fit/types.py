"""The identification's data types: a run laid out for fitting, its measurements, and the
start state of a segment.

All are frozen dataclass pytrees (:func:`jax.tree_util.register_dataclass`): arrays are
leaves, the grid step and the clock offset are static.  None is changed in place;
``dataclasses.replace`` (or a method here built on it) makes a changed copy.

Shapes below use these names (documentation only; nothing checks them at run time):

- ``S`` segments (of every run fitted together), ``N`` grid steps per segment;
- ``K``, ``L``, ``M`` the most pose, encoder and IMU samples in one segment (segments
  with fewer are padded with zero weight, so padding changes no residual);
- ``n`` entries of a packed segment start state: :data:`STATE_SIZE` (10) or
  :data:`STATE_SIZE_IMU` (13, with the IMU biases).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

__all__ = ["Array", "Samples", "Measurements", "Data", "SegmentState", "STATE_SIZE", "STATE_SIZE_IMU"]

#: An array the fit reads: numpy where it is laid out, jax inside compiled code.
Array = Any

#: Entries of a packed start state: C's pose (3), world velocity (3), wheel angles (4)
#: [, IMU biases (3)].
STATE_SIZE, STATE_SIZE_IMU = 10, 13


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Samples:
    """One measured stream laid out per segment: sample ``j`` of segment ``s`` lies a
    fraction ``frac[s, j]`` of the way through grid step ``idx[s, j]`` of that segment, and
    the model's value there is interpolated linearly between the step's ends.

    Attributes:
        idx: int (S, K): grid step within the segment that holds the stamp (its left end).
        frac: (S, K): the stamp's position within that step, in [0, 1].
        val: (S, K, C): the measured values (units: :class:`Measurements`).
        w: (S, K), or (S, K, C) per channel: 1 for a real sample, 0 for padding (and for
            a channel that is not fitted).
    """

    idx: Array
    frac: Array
    val: Array
    w: Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Measurements:
    """Every measured stream of a laid-out run.

    Attributes:
        pose: :class:`Samples` of the pose point, ``val`` (S, K, 3): x, y [m], heading
            [rad].
        enc: :class:`Samples` of the wheel encoders, ``val`` (S, L, 4): wheel angles [rad].
        imu: :class:`Samples` of the IMU, ``val`` (S, M, 3): yaw rate [rad/s], body-frame
            acceleration x, y [m/s^2]; ``w`` (S, M, 3) per channel.  A run without an IMU
            has one padded sample per segment (M = 1, zero weight).
    """

    pose: Samples
    enc: Samples
    imu: Samples


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Data:
    """A run (or several, :func:`identification.fit.problem.stack_data`) laid out for fitting
    on a grid of ``dt``, cut into ``S`` segments of ``N`` steps
    (:func:`identification.fit.problem.prepare`).

    Attributes:
        torques: (S, N, 4) wheel torques [N m], each held over its grid step (zero past a
            shorter segment's end).
        meas: the measured streams (:class:`Measurements`).
        sigma: noise levels ``{"xy" [m], "psi" [rad], "phi" [rad], "gyro" [rad/s], "acc"
            [m/s^2]}``, the residuals' divisors: leaves, so that re-weighting does not
            recompile.
        counts: ``{"pose", "joints", "imu"}``: samples of each stream inside the span.
        dt: the grid step [s] (static).
        t0: the first grid point on the run's clock [s] (static).
        whole_runs: each segment is a whole run (single shooting,
            :func:`identification.fit.problem.prepare_single`; static): its steps ``N`` grow
            with the recording, so the fit pads them to a bucket size as it does the
            segment count (:func:`identification.fit.stages.padded`).
    """

    torques: Array
    meas: Measurements
    sigma: dict[str, Any]
    counts: dict[str, int]
    dt: float = dataclasses.field(metadata=dict(static=True))
    t0: float = dataclasses.field(metadata=dict(static=True))
    whole_runs: bool = dataclasses.field(default=False, metadata=dict(static=True))

    @property
    def n_seg(self) -> int:
        """Segments, S."""
        return self.torques.shape[0]

    @property
    def seg(self) -> int:
        """Grid steps per segment, N (the longest, where runs of several lengths are stacked)."""
        return self.torques.shape[1]

    @property
    def uses_imu(self) -> bool:
        return bool(np.asarray(self.meas.imu.w).any())

    @property
    def state_size(self) -> int:
        """Entries of a segment's packed start state: 13 with IMU biases, else 10."""
        return STATE_SIZE_IMU if self.uses_imu else STATE_SIZE

    @property
    def n_residuals(self) -> int:
        """Real (unpadded) measurement residuals; the bias prior is not counted."""
        m = self.meas
        return int(3 * np.sum(m.pose.w) + 4 * np.sum(m.enc.w) + (np.sum(m.imu.w) if self.uses_imu else 0))

    def degrees_of_freedom(self, p: int) -> int:
        """Real residuals less ``p`` parameters and every segment's start state (at least 1)."""
        return max(self.n_residuals - p - self.state_size * self.n_seg, 1)

    def segments(self, s) -> Data:
        """Segments ``s`` (a slice or index array; an integer keeps its axis as a slice
        of one) as a :class:`Data` of their own."""
        if isinstance(s, (int, np.integer)):
            s = slice(int(s), int(s) + 1)
        torques, meas = jax.tree_util.tree_map(lambda a: a[s], (self.torques, self.meas))
        return dataclasses.replace(self, torques=torques, meas=meas, sigma=dict(self.sigma))

    def with_sigma(self, sigma: dict[str, Any]) -> Data:
        """The same data with the noise levels ``sigma`` (a changed copy)."""
        return dataclasses.replace(self, sigma=dict(sigma))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SegmentState:
    """The start state of a segment: the unknowns each segment adds to the parameters.

    Attributes:
        vehicle: C's state, :class:`mecanum_jax.State` (pose (..., 3), world velocity
            (..., 3), wheel angles (..., 4)).
        imu_bias: (..., 3) the IMU's constant biases, gyro [rad/s] and accelerometer x, y
            [m/s^2] (added to the true values); None where no IMU is fitted.

    The solver sees it as one vector (..., n): :meth:`pack` and :meth:`unpack` are the
    only places that know the order (pose, velocity, wheel angles [, biases]).
    """

    vehicle: mj.State
    imu_bias: Array | None = None

    def pack(self) -> Array:
        """(..., 10), or (..., 13) with the IMU biases: numpy where every part is (no
        compiled program per shape for a guess laid out in numpy), else jax."""
        v = self.vehicle
        parts = [v.pose, v.velocity, v.wheel_angles] + ([] if self.imu_bias is None else [self.imu_bias])
        xp = jnp if any(isinstance(a, jax.Array) for a in parts) else np
        return xp.concatenate([xp.asarray(a) for a in parts], axis=-1)

    @classmethod
    def unpack(cls, x) -> SegmentState:
        """The state of a packed vector ``x`` (..., 10 or 13)."""
        n = x.shape[-1]
        if n not in (STATE_SIZE, STATE_SIZE_IMU):
            raise ValueError(f"a packed segment state has {STATE_SIZE} or {STATE_SIZE_IMU} entries, got {n}")
        vehicle = mj.State(x[..., :3], x[..., 3:6], x[..., 6:STATE_SIZE])
        return cls(vehicle, x[..., STATE_SIZE:] if n == STATE_SIZE_IMU else None)
