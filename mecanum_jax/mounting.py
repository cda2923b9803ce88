"""Where the sensors sit on the chassis: the pose point and the IMU (run-log-format, "The
pose point").

A motion-capture system reports the pose of the rigid body its user defined on the
chassis, never of the centre of mass C (C is unknown: ``rho1`` is one of the things a fit
finds).  So the pose point P and the IMU are given relative to the wheel geometry: by
default the geometric centre G, midway between the axles on the centreline, which in the
body frame with origin C sits at ``((rho2 - rho1) / 2, 0)``; otherwise an offset from G
(``pose_x``, ``pose_y``, ``imu_x``, ``imu_y``: metres, x forward, y left).  Recordings of
format 1 carried the pose of C; for them the offsets are from C (``reference="C"``).

The world position of a point at body offset ``r`` from C is ``p_C + Rot(psi) r``; its
acceleration in body axes is ``a_C + Omega' (-r_y, r_x) - Omega^2 (r_x, r_y)`` (the
tangential and centripetal terms of the lever arm); a gyro reads the same yaw rate
anywhere on the chassis.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from .dynamics import accelerations_body, effective_torques
from .kinematics import wheel_rates_from_body
from .params import Params

__all__ = [
    "MOUNT_NAMES",
    "Mounting",
    "lever_arm",
    "point_pose",
    "point_velocity",
    "point_acceleration",
    "split_vehicle",
]

#: The mounting keys of a vehicle file or of ``mecanum_jax.vehicle`` metadata.
MOUNT_NAMES = ("pose_x", "pose_y", "imu_x", "imu_y")
#: What the offsets are measured from: the geometric centre (format 2) or C (format 1).
REFERENCES = ("G", "C")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Mounting:
    """Body-frame offsets [m] of the pose point and the IMU from ``reference`` (static):
    "G", the geometric centre (the default), or "C", the centre of mass (format-1 logs)."""

    pose_x: Any = 0.0
    pose_y: Any = 0.0
    imu_x: Any = 0.0
    imu_y: Any = 0.0
    reference: str = dataclasses.field(default="G", metadata=dict(static=True))

    def __post_init__(self) -> None:
        if self.reference not in REFERENCES:
            raise ValueError(f"mounting reference must be one of {REFERENCES}, got {self.reference!r}")

    @classmethod
    def from_dict(cls, values: dict[str, Any], reference: str = "G") -> Mounting:
        """The mounting keys of ``values`` (others ignored)."""
        return cls(**{k: float(values[k]) for k in MOUNT_NAMES if k in values}, reference=reference)

    def to_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in MOUNT_NAMES}


def split_vehicle(values: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``values`` split into parameter keys and mounting keys (:data:`MOUNT_NAMES`)."""
    return (
        {k: v for k, v in values.items() if k not in MOUNT_NAMES},
        {k: v for k, v in values.items() if k in MOUNT_NAMES},
    )


def lever_arm(params: Params, mounting: Mounting, sensor: str = "pose"):
    """Body-frame vector (2,) from C to the pose point (``sensor="pose"``) or the IMU."""
    x, y = (mounting.pose_x, mounting.pose_y) if sensor == "pose" else (mounting.imu_x, mounting.imu_y)
    g = (params.rho2 - params.rho1) / 2 if mounting.reference == "G" else 0.0
    return jnp.stack([jnp.asarray(g + x, dtype=jnp.result_type(float)), jnp.asarray(y, dtype=jnp.result_type(float))])


def point_pose(pose_C, r):
    """Pose (..., 3) of the point at body offset ``r`` (2,) from C, given C's pose (..., 3):
    position ``p_C + Rot(psi) r``, the same heading."""
    c, s = jnp.cos(pose_C[..., 2]), jnp.sin(pose_C[..., 2])
    x = pose_C[..., 0] + c * r[0] - s * r[1]
    y = pose_C[..., 1] + s * r[0] + c * r[1]
    return jnp.stack([x, y, pose_C[..., 2]], axis=-1)


def point_velocity(velocity_C, psi, r):
    """World velocity (..., 3) of the point at body offset ``r`` (2,) from C, from C's world
    velocity (..., 3) and the heading ``psi`` (...): ``v_C + Omega x (Rot(psi) r)``."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    om = velocity_C[..., 2]
    vx = velocity_C[..., 0] - om * (s * r[0] + c * r[1])
    vy = velocity_C[..., 1] + om * (c * r[0] - s * r[1])
    return jnp.stack([vx, vy, om], axis=-1)


def point_acceleration(p: Params, u, torques, r):
    """Body-axes acceleration (..., 2) of the point at body offset ``r`` (2,) from C, from
    body velocity ``u`` (..., 3) under wheel ``torques`` (friction from the wheel rates):
    ``(u1' - Omega u2, u2' + Omega u1) + Omega' (-r_y, r_x) - Omega^2 (r_x, r_y)``, with
    ``u'`` from the body form (model-notes section 4)."""
    ud = accelerations_body(p, u, effective_torques(p, torques, wheel_rates_from_body(p, u)))
    om, omd = u[..., 2], ud[..., 2]
    ax = ud[..., 0] - om * u[..., 1] - omd * r[1] - om**2 * r[0]
    ay = ud[..., 1] + om * u[..., 0] + omd * r[0] - om**2 * r[1]
    return jnp.stack([ax, ay], axis=-1)
