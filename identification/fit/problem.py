"""The identification problem: free parameters, their transforms, and the residuals.

Free parameters are optimised in transformed coordinates ``z`` that keep them physical and
well scaled: ``value = start * exp(z)`` for masses, inertias and friction (positive; a zero
friction start uses a typical scale), and ``rho1 = S sigmoid(z)`` with ``S = rho1 + rho2``
held at its known value (so ``0 < rho1 < S``).  ``z = 0`` is the starting point.

Residuals compare a simulation driven by the logged torques (zero-order hold at their own
stamps, resampled onto a fixed internal grid aligned with the first torque stamp) with
every measured stream at its own stamps: pose x, y and heading (as an angle difference),
wheel angles, and, where the run has an IMU, the yaw rate and the body-frame acceleration
of the pose point; each is divided by its noise level.  The simulation's samples are
interpolated linearly to the measurement stamps; on the 1 ms default grid that adds
< 1e-6 m, far below any mocap noise.

The IMU's biases (gyro, accelerometer x and y) are constant unknowns of each run.  They are
part of each segment's start state (:class:`~identification.fit.types.SegmentState`, 13
entries packed instead of 10), so the solver eliminates them with the other states; a
weak prior (:data:`IMU_BIAS_PRIOR`, far wider than any real bias) keeps them defined
where a channel is not used.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .types import STATE_SIZE, STATE_SIZE_IMU, Array, Data, Measurements, Samples, SegmentState

__all__ = [
    "DEFAULT_FREE",
    "IMU_CHANNELS",
    "CHECKED_STREAMS",
    "Transform",
    "Data",
    "prepare",
    "prepare_single",
    "stack_data",
    "segment_residuals",
    "stream_rms",
    "stream_spans",
    "imu_prediction",
    "AT_C",
    "AT_G",
    "run_mounting",
    "runs_mounting",
    "guess_start_states",
    "STATE_SIZE",
    "STATE_SIZE_IMU",
    "TYPICAL_SCALE",
    "BUCKETS",
    "bucket",
    "FreeSet",
    "free_set_params",
    "mounting_arms",
    "host_lever_arm",
    "slot_count",
]

DEFAULT_FREE = ("m0", "J0", "J1", "rho1", "b", "tau_c")
#: The IMU channels a fit can use: the yaw rate and the body-frame acceleration (x, y).
IMU_CHANNELS = ("gyro", "accel")
#: The streams a fit may leave out, by the names users give them (``--keep``, ``--imu``),
#: and the key of each in the residuals ("phi" the wheel encoders, "acc" the
#: accelerometer); the pose is the reference and is always fitted.
CHECKED_STREAMS = {"encoders": "phi", "gyro": "gyro", "accel": "acc"}
#: Noise levels a fit starts from (then re-estimated from its residuals): pose x, y [m],
#: heading [rad], wheel angles [rad], gyro [rad/s], accelerometer [m/s^2].
DEFAULT_SIGMA = {"xy": 1e-3, "psi": 5e-3, "phi": 1e-3, "gyro": 1e-2, "acc": 0.1}
#: Standard deviations of the weak zero-mean prior on the IMU biases (gyro [rad/s], accel
#: [m/s^2]): 1e3 times wider than the biases of a consumer IMU, so it adds nothing
#: measurable where the data fix a bias and defines it where a channel is left out.
IMU_BIAS_PRIOR = (1.0, 10.0, 10.0)
#: Names of the IMU biases (:attr:`SegmentState.imu_bias`) in a fit's report.
IMU_BIAS_NAMES = ("gyro_rad_s", "accel_x_m_s2", "accel_y_m_s2")
#: Scales of the friction terms where they start at zero (no log coordinate there).
TYPICAL_SCALE = {"b": 1e-3, "tau_c": 1e-2, "b_roller": 0.1}
#: Pad the shapes a fit compiles for (samples per segment here, segments and the steps of
#: a whole-run segment in :mod:`identification.fit.stages`) up to :func:`bucket` sizes, so
#: that recordings of other lengths and slightly other sample counts reuse the compiled
#: programs.  The padding has zero weight and changes no result beyond rounding on the
#: tested fits.  Off by default: on a fit with an exactly unidentifiable pair (J0 and J2
#: both free) that rounding took LM another way (not converged, the pair not flagged),
#: which is not understood yet.  True turns it on (a second fit of another length then
#: compiles nothing, tests/test_fit.py).
BUCKETS = True


def bucket(n: int) -> int:
    """The smallest size of the form ``m 2^e`` (m in 4..7) that holds ``n``: 1..8, 10,
    12, 14, 16, 20, 24, 28, 32, 40, ...; four per octave, so padding adds under 25%.
    ``n`` itself where :data:`BUCKETS` is off."""
    n = int(n)
    if not BUCKETS or n <= 8:
        return n
    e = (n - 1).bit_length() - 3  # 2^(e+2) < n <= 2^(e+3)
    return -(-n // (1 << e)) << e


@dataclasses.dataclass(frozen=True)
class Transform:
    """Maps the unconstrained vector ``z`` (len(free),) to :class:`mecanum_jax.Params`."""

    base: mj.Params
    free: tuple[str, ...]

    def __post_init__(self):
        unknown = [n for n in self.free if n not in mj.PARAM_NAMES]
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
        if "rho1" in self.free and "rho2" in self.free:
            raise ValueError("free rho1 or rho2, not both: rho1 + rho2 is held at its known value")

    def scale(self, name: str) -> float:
        """The value at z = 0 of a positive parameter, or its typical scale where it starts
        at zero."""
        v = float(getattr(self.base, name))
        return v if v > 0 else TYPICAL_SCALE.get(name, 1.0)

    def params(self, z) -> mj.Params:
        """The parameters at ``z`` (traceable in ``z``; ``base`` is concrete)."""
        values = {}
        for i, name in enumerate(self.free):
            if name in ("rho1", "rho2"):
                total = self.base.rho1 + self.base.rho2
                start = float(getattr(self.base, name)) / float(total)
                offset = math.log(start / (1 - start))
                this = total * jax.nn.sigmoid(z[i] + offset)
                other = "rho2" if name == "rho1" else "rho1"
                values[name] = this
                values[other] = total - this
            else:
                values[name] = self.scale(name) * jnp.exp(z[i])
        return mj.Params(**{**self.base.to_dict(), **values})

    def z_of(self, values: dict[str, float]) -> np.ndarray:
        """The z of given parameter values (inverse transform)."""
        z = []
        for name in self.free:
            v = values[name]
            if name in ("rho1", "rho2"):
                total = float(self.base.rho1 + self.base.rho2)
                start = float(getattr(self.base, name)) / total
                z.append(math.log(v / (total - v)) - math.log(start / (1 - start)))
            else:
                z.append(math.log(v / self.scale(name)))
        return np.asarray(z)

    def free_set(self, slots: int) -> FreeSet:
        """This transform as data for ``slots`` slots (:class:`FreeSet`, numpy)."""
        names = mj.PARAM_NAMES
        if len(self.free) > slots:
            raise ValueError(f"{len(self.free)} free parameters do not fit in {slots} slots")
        base = np.array([float(getattr(self.base, n)) for n in names])
        scale = np.array([self.scale(n) if n not in ("rho1", "rho2") else 1.0 for n in names])
        total = base[_RHO1] + base[_RHO2]
        index = np.zeros(slots, np.int32)
        index[: len(self.free)] = [names.index(n) for n in self.free]
        mask = np.zeros(slots)
        mask[: len(self.free)] = 1.0
        free = np.isin(np.arange(len(names)), index[: len(self.free)])
        start = base[_RHO1] / total
        return FreeSet(base, scale, free, np.asarray(math.log(start / (1 - start))), index, mask)

    def values(self, z) -> dict[str, float]:
        """The free parameters' values at ``z`` (host-side numpy: no program dispatched)."""
        return {n: float(v) for n, v in zip(self.free, self._values_and_slopes(z)[0])}

    def all_values(self, z) -> dict[str, float]:
        """Every parameter's value at ``z`` (the free ones moved, the other of rho1, rho2
        with its partner), in numpy."""
        values = {n: float(v) for n, v in self.base.to_dict().items()}
        free = self._values_and_slopes(z)[0]
        for name, v in zip(self.free, free):
            values[name] = float(v)
            if name in ("rho1", "rho2"):
                other = "rho2" if name == "rho1" else "rho1"
                values[other] = float(self.base.rho1 + self.base.rho2) - float(v)
        return values

    def jacobian(self, z) -> np.ndarray:
        """d value / d z (diagonal), for turning a covariance of z into one of values."""
        return np.diag(self._values_and_slopes(z)[1])

    def _values_and_slopes(self, z) -> tuple[np.ndarray, np.ndarray]:
        """Each free parameter's value at ``z`` and its derivative in its own z (numpy,
        the same transforms as :meth:`params`)."""
        z = np.asarray(z, float)
        values, slopes = np.zeros(len(self.free)), np.zeros(len(self.free))
        for i, name in enumerate(self.free):
            if name in ("rho1", "rho2"):
                total = float(self.base.rho1 + self.base.rho2)
                start = float(getattr(self.base, name)) / total
                s = 1.0 / (1.0 + math.exp(-(z[i] + math.log(start / (1 - start)))))
                values[i], slopes[i] = total * s, total * s * (1 - s)
            else:
                values[i] = slopes[i] = self.scale(name) * math.exp(z[i])
        return values, slopes


class FreeSet(NamedTuple):
    """A :class:`Transform` as data (:meth:`Transform.free_set`), so that every free set
    runs the same compiled fit: ``z`` has a fixed number of slots, slot ``i`` moves
    parameter ``index[i]`` where ``mask[i]`` is 1, and a masked slot moves nothing (its
    Jacobian column is zero, so the LM step leaves it at zero).  Parameters in the order
    of :data:`mecanum_jax.PARAM_NAMES`."""

    base: Array  # (13,) known values and starting points
    scale: Array  # (13,) the value at z = 0 of a log-coordinate parameter (Transform.scale)
    free: Array  # (13,) bool: moved by a slot
    rho_offset: Array  # () logit(rho1 / (rho1 + rho2)) at the start
    index: Array  # (P,) int: the parameter each slot moves
    mask: Array  # (P,) 1.0 for a slot in use, 0.0 for padding


_RHO1, _RHO2 = mj.PARAM_NAMES.index("rho1"), mj.PARAM_NAMES.index("rho2")


def slot_count(p: int) -> int:
    """Slots of ``z`` for ``p`` free parameters: 8 (every default fit, ``b_roller`` freed
    included) or all of them, so that a fit's free sets share one compiled program."""
    return 8 if p <= 8 else len(mj.PARAM_NAMES)


def free_set_params(fs: FreeSet, z) -> mj.Params:
    """:meth:`Transform.params` of the transform ``fs`` describes, at slots ``z`` (P,):
    ``scale * exp(z)`` for a free positive parameter, ``rho1 = S sigmoid(z_rho1 - z_rho2
    + offset)`` and ``rho2 = S - rho1`` where either is free, the base value elsewhere."""
    zfull = jnp.zeros(len(mj.PARAM_NAMES), jnp.result_type(z)).at[fs.index].add(z * fs.mask)
    values = jnp.where(fs.free, fs.scale * jnp.exp(zfull), fs.base)
    total = fs.base[_RHO1] + fs.base[_RHO2]
    rho_free = fs.free[_RHO1] | fs.free[_RHO2]
    rho1 = jnp.where(rho_free, total * jax.nn.sigmoid(zfull[_RHO1] - zfull[_RHO2] + fs.rho_offset), fs.base[_RHO1])
    rho2 = jnp.where(rho_free, total - rho1, fs.base[_RHO2])
    values = values.at[_RHO1].set(rho1).at[_RHO2].set(rho2)
    return mj.Params(**{n: values[i] for i, n in enumerate(mj.PARAM_NAMES)})


def mounting_arms(mounting: mj.Mounting) -> np.ndarray:
    """A mounting as data (5,): the pose point's and the IMU's offsets (x, y each) and 1.0
    where they are from the geometric centre G (:func:`mecanum_jax.lever_arm`)."""
    m = mounting
    return np.array([m.pose_x, m.pose_y, m.imu_x, m.imu_y, 1.0 if m.reference == "G" else 0.0])


def host_lever_arm(params: mj.Params, mounting: mj.Mounting, sensor: str = "pose") -> np.ndarray:
    """:func:`mecanum_jax.lever_arm` in numpy, for host-side values (no program dispatched)."""
    x, y = (mounting.pose_x, mounting.pose_y) if sensor == "pose" else (mounting.imu_x, mounting.imu_y)
    g = (float(params.rho2) - float(params.rho1)) / 2 if mounting.reference == "G" else 0.0
    return np.array([g + x, y], float)


def arms_of(params: mj.Params, arms) -> tuple:
    """The pose point's and the IMU's lever arms (2,) each, from :func:`mounting_arms`."""
    g = arms[4] * (params.rho2 - params.rho1) / 2
    return jnp.stack([g + arms[0], arms[1]]), jnp.stack([g + arms[2], arms[3]])


def _layout(t, t0, dt, seg, n_seg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segment, grid step within it and fraction of that step of each stamp ``t``."""
    pos = (t - t0) / dt
    # A stamp within rounding (1e-6 of a step) of a grid point is on it: it then starts
    # the step there, and sees that step's command (the acceleration jumps at a switch).
    on_grid = np.abs(pos - np.round(pos)) < 1e-6
    pos = np.where(on_grid, np.round(pos), pos)
    seg_of = np.minimum((pos // seg).astype(int), n_seg - 1)
    local = pos - seg_of * seg
    idx = np.minimum(np.floor(local).astype(int), seg - 1)
    frac = local - idx
    return seg_of, idx, frac


def _pad(n_seg, seg_of, idx, frac, val) -> Samples:
    """Samples of segments ``seg_of``, padded with zero weight to the fullest segment's
    count, rounded up to a :func:`bucket` size."""
    counts = np.bincount(seg_of, minlength=n_seg)
    K = bucket(max(int(counts.max()), 1))
    out = [np.zeros((n_seg, K) + a.shape[1:]) for a in (idx, frac, val)]
    w = np.zeros((n_seg, K))
    for s in range(n_seg):
        sel = np.nonzero(seg_of == s)[0]
        for o, a in zip(out, (idx, frac, val)):
            o[s, : len(sel)] = a[sel]
        w[s, : len(sel)] = 1.0
    return Samples(out[0].astype(int), out[1], out[2], w)


def prepare(
    run: mj.RunLog,
    dt: float = 1e-3,
    segment: float = 2.0,
    sigma: dict[str, float] | None = None,
    min_duration: float = 4.0,
    delay_steps: int = 0,
    t_start: float | None = None,
    imu: Sequence[str] = IMU_CHANNELS,
    encoders: bool = True,
) -> Data:
    """Lay a run out on the fitting grid.  Needs torques, pose and wheel angles.

    ``delay_steps``: the torques act ``delay_steps * dt`` after their stamps (actuator and
    transport latency); before the first command is due, the first one is held.
    ``t_start``: start no earlier than this (default: the first pose and encoder sample).
    ``imu``: the IMU channels to fit where the run has an IMU (:data:`IMU_CHANNELS`).
    ``encoders``: fit the wheel angles (False: laid out with zero weight; the fit leaves
    them out where they disagree with the pose through the constraints)."""
    mj.require_x64("fitting a run")
    unknown = [c for c in imu if c not in IMU_CHANNELS]
    if unknown:
        raise ValueError(f"unknown IMU channel(s) {unknown}; choose from {', '.join(IMU_CHANNELS)}")
    run.require(["torques", "pose", "joints"], min_duration=min_duration)
    # The grid starts on the torque stamps' own grid (the first stamp plus whole steps),
    # so that commands switching at multiples of dt switch exactly on grid points.
    first = max(run.pose.t[0], run.joints.t[0], t_start if t_start is not None else -np.inf)
    t0 = run.torques.t[0] + dt * max(0.0, math.ceil((first - run.torques.t[0]) / dt - 1e-9))
    t1 = min(run.torques.t[-1] + np.median(np.diff(run.torques.t)), run.pose.t[-1], run.joints.t[-1])
    seg = max(1, int(round(segment / dt)))
    n_seg = int((t1 - t0) // (seg * dt))
    if n_seg < 1:
        raise mj.BadDataError(f"the run is shorter ({t1 - t0:.3f} s) than one segment ({segment} s)")
    n = n_seg * seg
    torques = mj.hold_on_grid(run.torques.t, run.torques.values, t0, dt, n, delay_steps)
    torques = torques.reshape(n_seg, seg, 4)
    end = t0 + n * dt
    pm = (run.pose.t >= t0) & (run.pose.t < end)
    em = (run.joints.t >= t0) & (run.joints.t < end)
    pose = _pad(n_seg, *_layout(run.pose.t[pm], t0, dt, seg, n_seg), run.pose.values[pm])
    enc = _pad(n_seg, *_layout(run.joints.t[em], t0, dt, seg, n_seg), run.joints.values[em])
    if not encoders:
        enc = dataclasses.replace(enc, w=np.zeros_like(enc.w))
    if run.imu is not None and imu:
        im = (run.imu.t >= t0) & (run.imu.t < end)
        acc = run.imu.extra.get("linear_acceleration")
        channels = np.array([1.0 if "gyro" in imu else 0.0] + [1.0 if "accel" in imu and acc is not None else 0.0] * 2)
        vals = np.column_stack([run.imu.values[:, :1], acc if acc is not None else np.zeros((len(run.imu), 2))])
        imu_samples = _pad(n_seg, *_layout(run.imu.t[im], t0, dt, seg, n_seg), vals[im])
        imu_samples = dataclasses.replace(imu_samples, w=imu_samples.w[:, :, None] * channels)
        n_imu = int(im.sum())
    else:
        # No IMU: one padded sample per segment, zero weight (the state stays 10 long).
        imu_samples = Samples(
            np.zeros((n_seg, 1), int), np.zeros((n_seg, 1)), np.zeros((n_seg, 1, 3)), np.zeros((n_seg, 1, 3))
        )
        n_imu = 0
    return Data(
        torques=torques,
        meas=Measurements(pose=pose, enc=enc, imu=imu_samples),
        sigma={**DEFAULT_SIGMA, **(sigma or {})},
        counts={"pose": int(pm.sum()), "joints": int(em.sum()), "imu": n_imu},
        dt=dt,
        t0=float(t0),
    )


def prepare_single(run: mj.RunLog, dt: float = 1e-3, segment: float = 2.0, **kwargs) -> Data:
    """The span :func:`prepare` covers with ``segment``-long segments, as one segment
    (for single shooting over the same data)."""
    probe = prepare(run, dt=dt, segment=segment, **kwargs)
    whole = prepare(run, dt=dt, segment=probe.n_seg * probe.seg * dt, **kwargs)
    return dataclasses.replace(whole, whole_runs=True)


def _interp(samples, idx, frac):
    a = samples[idx]
    b = samples[idx + 1]
    return a + frac[:, None] * (b - a)


def imu_prediction(params: mj.Params, traj, torques, idx, frac, bias, imu_arm=None):
    """Yaw rate and body-frame acceleration (M, 3) at stamps in steps ``idx``, biases added,
    of the IMU at body offset ``imu_arm`` (2,) from C (default: at C).

    Within a step the torque is that step's command, so the acceleration is linear between
    the step's ends with both evaluated with it (:func:`mecanum_jax.record` does the same);
    only the 2M states around the stamps are evaluated, in one call, not the whole grid."""
    M = idx.shape[0]
    ends = jnp.concatenate([idx, idx + 1])
    arm = jnp.zeros(2) if imu_arm is None else imu_arm
    acc = mj.point_acceleration(params, traj.body_velocity[ends], jnp.concatenate([torques[idx]] * 2), arm)
    acc_b = acc[:M] + frac[:, None] * (acc[M:] - acc[:M])
    rate = _interp(traj.velocity[:, 2:], idx, frac)[:, 0]
    return jnp.stack([rate, acc_b[:, 0], acc_b[:, 1]], axis=-1) + bias[None, :]


#: The mounting of recordings that carry the pose of C itself (format 1).
AT_C = mj.Mounting(reference="C")
#: The recorder's default: the pose point and the IMU at the geometric centre (format 2).
AT_G = mj.Mounting()


def segment_residuals(
    params: mj.Params, x, torques, meas: Measurements, sigma, dt: float, mounting: mj.Mounting = AT_G, arms=None
):
    """Weighted residuals of one segment and its end state.

    Args:
        x: the packed start state (:class:`~identification.fit.types.SegmentState`): (10,)
            C's pose, world velocity and wheel angles, or (13,) with the IMU biases.
        torques: (N, 4) [N m].
        meas: this segment's :class:`~identification.fit.types.Measurements` (no segment axis).
        sigma: noise levels ``{"xy", "psi", "phi", "gyro", "acc"}`` (arrays or floats: an
            argument, so re-weighting does not recompile).
        dt: the grid step (static).
        mounting: where the pose point and the IMU sit (:class:`mecanum_jax.Mounting`);
            the measured pose is compared with the pose point's, which moves with rho1
            and rho2 where the offsets are from the geometric centre.
        arms: the same as data instead (:func:`mounting_arms`, traced), where given.

    Returns:
        (residuals (3K + 4L [+ 3M + 3],), packed end state (same size as x)).  The IMU
        residuals and the bias prior are there only with the IMU biases in the state.
    """
    start = SegmentState.unpack(x)
    traj = mj.simulate(params, start.vehicle, torques, dt)
    pose_m, enc_m, imu_m = meas.pose, meas.enc, meas.imu
    if arms is None:
        pose_arm, imu_arm = mj.lever_arm(params, mounting, "pose"), mj.lever_arm(params, mounting, "imu")
    else:
        pose_arm, imu_arm = arms_of(params, arms)
    pose = mj.point_pose(_interp(traj.pose, pose_m.idx, pose_m.frac), pose_arm)
    dxy = (pose[:, :2] - pose_m.val[:, :2]) / sigma["xy"]
    dpsi = jnp.arctan2(jnp.sin(pose[:, 2] - pose_m.val[:, 2]), jnp.cos(pose[:, 2] - pose_m.val[:, 2])) / sigma["psi"]
    phi = _interp(traj.wheel_angles, enc_m.idx, enc_m.frac)
    dphi = (phi - enc_m.val) / sigma["phi"]
    parts = [(dxy * pose_m.w[:, None]).ravel(), dpsi * pose_m.w, (dphi * enc_m.w[:, None]).ravel()]
    end = SegmentState(traj.state(), start.imu_bias)
    if start.imu_bias is not None:
        bias = start.imu_bias
        scale = jnp.stack([sigma["gyro"], sigma["acc"], sigma["acc"]])
        predicted = imu_prediction(params, traj, torques, imu_m.idx, imu_m.frac, bias, imu_arm)
        d = (predicted - imu_m.val) / scale[None, :] * imu_m.w
        parts += [d[:, 0], d[:, 1:].ravel(), bias / jnp.asarray(IMU_BIAS_PRIOR)]
    return jnp.concatenate(parts), end.pack()


def stream_spans(data: Data) -> dict[str, tuple[int, int, float]]:
    """Where each stream sits in :func:`segment_residuals`' output: ``(first, end, count)``,
    the column span and the number of real (weighted) residuals, for the streams in use."""
    m = data.meas
    K, L, M = m.pose.w.shape[1], m.enc.w.shape[1], m.imu.w.shape[1]
    spans = {
        "xy": (0, 2 * K, 2 * m.pose.w.sum()),
        "psi": (2 * K, 3 * K, m.pose.w.sum()),
        "phi": (3 * K, 3 * K + 4 * L, 4 * m.enc.w.sum()),
    }
    if data.uses_imu:
        a = 3 * K + 4 * L
        spans["gyro"] = (a, a + M, m.imu.w[..., 0].sum())
        spans["acc"] = (a + M, a + 3 * M, m.imu.w[..., 1:].sum())
    return {k: (i, j, float(n)) for k, (i, j, n) in spans.items() if n > 0}


def stream_rms(r: np.ndarray, data: Data) -> dict[str, float]:
    """RMS of weighted residuals ``r`` (S, k) from :func:`segment_residuals` per stream
    (``"xy"``, ``"psi"``, ``"phi"`` and, with the IMU, ``"gyro"``, ``"acc"`` for channels
    in use), over real samples only: the factor each noise level is off by."""
    return {k: float(np.sqrt(np.sum(r[..., i:j] ** 2) / n)) for k, (i, j, n) in stream_spans(data).items()}


def stack_data(parts: Sequence[Data]) -> Data:
    """Segments of several :class:`Data` (several runs) as one, padded to common sizes:
    torques past a segment's end are zero and padded measurements have zero weight, so
    padding changes no residual.  The grid step must agree; noise levels are shared (the
    runs are taken to come from the same sensors) and taken from the first part."""
    if len({d.dt for d in parts}) != 1:
        raise ValueError("runs fitted together need the same grid step dt")

    def join(*arrays):
        # Every per-segment array is padded along its second axis (steps or samples) to
        # the longest of the parts, then the segments are concatenated.
        longest = max(a.shape[1] for a in arrays)
        return np.concatenate(
            [np.pad(a, [(0, 0), (0, longest - a.shape[1])] + [(0, 0)] * (a.ndim - 2)) for a in arrays]
        )

    torques, meas = jax.tree_util.tree_map(join, *[(d.torques, d.meas) for d in parts])
    return Data(
        torques=torques,
        meas=meas,
        sigma=dict(parts[0].sigma),
        counts={k: sum(d.counts[k] for d in parts) for k in parts[0].counts},
        dt=parts[0].dt,
        t0=parts[0].t0,
        whole_runs=all(d.whole_runs for d in parts),
    )


def run_mounting(run: mj.RunLog) -> mj.Mounting:
    """Where ``run``'s pose point and IMU sit (a log without the attribute: the pose of C)."""
    return getattr(run, "mounting", None) or AT_C


def runs_mounting(runs: Sequence[mj.RunLog]) -> mj.Mounting:
    """The one mounting several runs fitted together share (ValueError where they differ)."""
    mountings = {run_mounting(run) for run in runs}
    if len(mountings) > 1:
        raise ValueError(
            "runs fitted together need the same pose-point and IMU mounting; got "
            + "; ".join(str(m) for m in mountings)
        )
    return mountings.pop()


def guess_start_states(run: mj.RunLog, data: Data, base: mj.Params | None = None) -> np.ndarray:
    """Packed segment start states (S, data.state_size) from the measurements (a guess:
    they are unknowns): C's pose from the pose point's with ``base``'s geometry, the world
    velocity by central differences of the pose over +-50 ms, the wheel angles
    interpolated.  The IMU biases start at zero: the residuals are linear in them."""
    t = data.t0 + data.dt * data.seg * np.arange(data.n_seg)
    pose = np.column_stack([np.interp(t, run.pose.t, run.pose.values[:, j]) for j in range(3)])
    arm = host_lever_arm(base or mj.nexus_params(), run_mounting(run), "pose")
    # C = P - Rot(psi) r (mj.point_pose with -r, in numpy: no program compiled per run length)
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    pose = np.column_stack([pose[:, 0] - c * arm[0] + s * arm[1], pose[:, 1] - s * arm[0] - c * arm[1], pose[:, 2]])
    h = 0.05
    vel = np.column_stack(
        [
            (np.interp(t + h, run.pose.t, run.pose.values[:, j]) - np.interp(t - h, run.pose.t, run.pose.values[:, j]))
            / (2 * h)
            for j in range(3)
        ]
    )
    phi = np.column_stack([np.interp(t, run.joints.t, run.joints.values[:, j]) for j in range(4)])
    bias = np.zeros((len(t), 3)) if data.uses_imu else None
    return np.asarray(SegmentState(mj.State(pose, vel, phi), bias).pack())
