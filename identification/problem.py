"""The identification problem: free parameters, their transforms, and the residuals.

Free parameters are optimised in transformed coordinates ``z`` that keep them physical and
well scaled: ``value = start * exp(z)`` for masses, inertias and friction (positive; a zero
friction start uses a typical scale), and ``rho1 = S sigmoid(z)`` with ``S = rho1 + rho2``
held at its known value (so ``0 < rho1 < S``).  ``z = 0`` is the starting point.

Residuals compare a simulation driven by the logged torques (zero-order hold at their own
stamps, resampled onto a fixed internal grid aligned with the first torque stamp) with
every measured stream at its own stamps: pose x, y and heading (as an angle difference),
and wheel angles, each divided by its noise level (the IMU is not used yet).  The simulation's samples are interpolated linearly to the measurement
stamps; on the 1 ms default grid that adds < 1e-6 m, far below any mocap noise.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

__all__ = ["DEFAULT_FREE", "Transform", "Data", "prepare", "prepare_single", "stack_data", "segment_residuals", "measurement_tuple"]

DEFAULT_FREE = ("m0", "J0", "J1", "rho1", "b", "tau_c")
_TYPICAL = {"b": 1e-3, "tau_c": 1e-2}  # scales for a friction term that starts at zero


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
        v = float(getattr(self.base, name))
        return v if v > 0 else _TYPICAL.get(name, 1.0)

    def params(self, z) -> mj.Params:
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

    def values(self, z) -> dict[str, float]:
        p = self.params(jnp.asarray(z))
        return {n: float(getattr(p, n)) for n in self.free}

    def jacobian(self, z) -> np.ndarray:
        """d value / d z (diagonal), for turning a covariance of z into one of values."""
        return np.asarray(jax.jacfwd(lambda zz: jnp.stack([getattr(self.params(zz), n) for n in self.free]))(jnp.asarray(z)))


@dataclasses.dataclass
class Data:
    """A run laid out for fitting on a grid of ``dt``, cut into ``n_seg`` segments of ``seg``
    steps.  Measurement arrays are (n_seg, K) padded with zero weight."""

    dt: float
    seg: int
    n_seg: int
    t0: float
    torques: np.ndarray  # (n_seg, seg, 4)
    pose_idx: np.ndarray  # (n_seg, K) grid index within the segment (left neighbour)
    pose_frac: np.ndarray
    pose_val: np.ndarray  # (n_seg, K, 3)
    pose_w: np.ndarray  # (n_seg, K) 1 for real samples, 0 for padding
    enc_idx: np.ndarray
    enc_frac: np.ndarray
    enc_val: np.ndarray  # (n_seg, L, 4)
    enc_w: np.ndarray
    sigma: dict[str, float]  # noise levels: "xy", "psi", "phi"
    counts: dict[str, int]


def _segment_layout(t, t0, dt, seg, n_seg):
    pos = (t - t0) / dt
    seg_of = np.minimum((pos // seg).astype(int), n_seg - 1)
    local = pos - seg_of * seg
    idx = np.minimum(np.floor(local).astype(int), seg - 1)
    frac = local - idx
    return seg_of, idx, frac


def _pad(seg_of, n_seg, arrays):
    counts = np.bincount(seg_of, minlength=n_seg)
    K = max(int(counts.max()), 1)
    out = [np.zeros((n_seg, K) + a.shape[1:]) for a in arrays]
    w = np.zeros((n_seg, K))
    for s in range(n_seg):
        sel = np.nonzero(seg_of == s)[0]
        for o, a in zip(out, arrays):
            o[s, : len(sel)] = a[sel]
        w[s, : len(sel)] = 1.0
    return out, w


def prepare(run: mj.RunLog, dt: float = 1e-3, segment: float = 2.0,
            sigma: dict[str, float] | None = None, min_duration: float = 4.0, delay_steps: int = 0,
            t_start: float | None = None) -> Data:
    """Lay a run out on the fitting grid.  Needs torques, pose and wheel angles.

    ``delay_steps``: the torques act ``delay_steps * dt`` after their stamps (actuator and
    transport latency); before the first command is due, the first one is held.
    ``t_start``: start no earlier than this (default: the first pose and encoder sample)."""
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
    grid = t0 + dt * np.arange(n)
    # Each step holds the command in force at its midpoint: a command stamped off the grid
    # switches at the nearest grid point (timing error <= dt / 2).
    torques = mj.zoh_resample(run.torques.t, run.torques.values,
                              grid + (0.5 - delay_steps) * dt).reshape(n_seg, seg, 4)
    end = t0 + n * dt
    pm = (run.pose.t >= t0) & (run.pose.t < end)
    em = (run.joints.t >= t0) & (run.joints.t < end)
    ps, pi, pf = _segment_layout(run.pose.t[pm], t0, dt, seg, n_seg)
    es, ei, ef = _segment_layout(run.joints.t[em], t0, dt, seg, n_seg)
    (pidx, pfrac, pval), pw = _pad(ps, n_seg, [pi, pf, run.pose.values[pm]])
    (eidx, efrac, evals), ew = _pad(es, n_seg, [ei, ef, run.joints.values[em]])
    return Data(
        dt=dt, seg=seg, n_seg=n_seg, t0=float(t0), torques=torques,
        pose_idx=pidx.astype(int), pose_frac=pfrac, pose_val=pval, pose_w=pw,
        enc_idx=eidx.astype(int), enc_frac=efrac, enc_val=evals, enc_w=ew,
        sigma=dict(sigma or {"xy": 1e-3, "psi": 5e-3, "phi": 1e-3}),
        counts={"pose": int(pm.sum()), "joints": int(em.sum())},
    )


def prepare_single(run: mj.RunLog, dt: float = 1e-3, segment: float = 2.0, **kwargs) -> Data:
    """The span :func:`prepare` covers with ``segment``-long segments, as one segment
    (for single shooting over the same data)."""
    probe = prepare(run, dt=dt, segment=segment, **kwargs)
    return prepare(run, dt=dt, segment=probe.n_seg * probe.seg * dt, **kwargs)


def _interp(samples, idx, frac):
    a = samples[idx]
    b = samples[idx + 1]
    return a + frac[:, None] * (b - a)


def segment_residuals(params: mj.Params, x, torques, meas, sigma, dt: float):
    """Weighted residuals of one segment and its end state.

    Args:
        x: (10,) start state: pose (3), world velocity (3), wheel angles (4).
        torques: (seg, 4).
        meas: this segment's (pose_idx, pose_frac, pose_val, pose_w, enc_idx, enc_frac,
            enc_val, enc_w).
        sigma: noise levels ``{"xy", "psi", "phi"}`` (arrays or floats: an argument, so
            re-weighting does not recompile).
        dt: the grid step (static).

    Returns:
        (residuals (3K + 4L,), end state (10,)).
    """
    pidx, pfrac, pval, pw, eidx, efrac, evals, ew = meas
    state = mj.State(x[:3], x[3:6], x[6:])
    traj = mj.simulate(params, state, torques, dt)
    pose = _interp(traj.pose, pidx, pfrac)
    dxy = (pose[:, :2] - pval[:, :2]) / sigma["xy"]
    dpsi = jnp.arctan2(jnp.sin(pose[:, 2] - pval[:, 2]), jnp.cos(pose[:, 2] - pval[:, 2])) / sigma["psi"]
    phi = _interp(traj.wheel_angles, eidx, efrac)
    dphi = (phi - evals) / sigma["phi"]
    r = jnp.concatenate([(dxy * pw[:, None]).ravel(), dpsi * pw, (dphi * ew[:, None]).ravel()])
    end = jnp.concatenate([traj.pose[-1], traj.velocity[-1], traj.wheel_angles[-1]])
    return r, end


def measurement_tuple(data: Data, s: Sequence[int] | slice = slice(None)):
    return (data.pose_idx[s], data.pose_frac[s], data.pose_val[s], data.pose_w[s],
            data.enc_idx[s], data.enc_frac[s], data.enc_val[s], data.enc_w[s])


def stack_data(parts: Sequence[Data]) -> Data:
    """Segments of several :class:`Data` (several runs) as one, padded to common sizes:
    torques past a segment's end are zero and padded measurements have zero weight, so
    padding changes no residual.  The grid step must agree; noise levels are shared (the
    runs are taken to come from the same sensors) and taken from the first part."""
    if len({d.dt for d in parts}) != 1:
        raise ValueError("runs fitted together need the same grid step dt")
    seg = max(d.seg for d in parts)
    K = max(d.pose_idx.shape[1] for d in parts)
    L = max(d.enc_idx.shape[1] for d in parts)

    def pad(a, axis_len, axis):
        widths = [(0, 0)] * a.ndim
        widths[axis] = (0, axis_len - a.shape[axis])
        return np.pad(a, widths)

    cat = lambda name, n: np.concatenate([pad(getattr(d, name), n, 1) for d in parts])  # noqa: E731
    return Data(
        dt=parts[0].dt, seg=seg, n_seg=sum(d.n_seg for d in parts), t0=parts[0].t0,
        torques=cat("torques", seg),
        pose_idx=cat("pose_idx", K), pose_frac=cat("pose_frac", K), pose_val=cat("pose_val", K),
        pose_w=cat("pose_w", K),
        enc_idx=cat("enc_idx", L), enc_frac=cat("enc_frac", L), enc_val=cat("enc_val", L),
        enc_w=cat("enc_w", L),
        sigma=dict(parts[0].sigma),
        counts={k: sum(d.counts[k] for d in parts) for k in parts[0].counts},
    )

