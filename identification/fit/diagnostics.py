"""Model-mismatch diagnostics of a fit: per-stream residual level and whiteness, and the
model's open-loop prediction error against horizon.

A model that follows the data leaves residuals at the sensors' noise and white (each
sample's error independent of the next).  A model that cannot follow a stream leaves
them correlated: a lag-1 autocorrelation ``r`` means about ``(1 - r) / (1 + r)`` as many
independent errors as samples, so intervals from the information alone are too narrow by
``sqrt((1 + r) / (1 - r))`` or more.  :data:`WHITENESS_LIMIT` is where that factor reaches
1.35; the fit then reports the robust covariance and warns, naming the stream and the
usual causes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mecanum_jax import WHEEL_NAMES

from .problem import Data

__all__ = [
    "WHITENESS_LIMIT",
    "NUMERICAL_FLOOR",
    "STREAM_LABELS",
    "STREAM_UNITS",
    "RESIDUAL_RMS_KEYS",
    "STATED_NOISE_KEYS",
    "StreamUnits",
    "mismatched",
    "stream_residuals",
    "whiteness",
    "series_lag1",
    "whiteness_verdict",
    "prediction_errors",
    "mismatch_warnings",
    "encoder_count",
    "rounding_lag1",
    "quantisation_lag1",
    "explained_by_quantisation",
    "quantisation_note",
    "SLIP_RATIO",
    "wheel_travel_ratio",
]

#: Lag-1 autocorrelation of a stream's residuals above which the model is taken not to
#: follow it (intervals from the information alone would be >= 1.35x too narrow).
WHITENESS_LIMIT = 0.3

#: A quantised encoder's errors are correlated where its wheel turns by much less than a
#: count (or by nearly whole counts) between samples: its correlation is then read as the
#: quantisation's, not as model mismatch, where the lag-1 autocorrelation is at most this
#: above what quantisation alone makes along the fitted motion (:func:`quantisation_lag1`)
#: and the residual RMS at most :data:`QUANTISATION_LEVEL` times a count's RMS, 1/sqrt(12).
QUANTISATION_MARGIN = 0.1
#: The largest encoder residual RMS, in counts' RMS (a count / sqrt(12)), that rounding
#: alone is taken to explain (see :data:`QUANTISATION_MARGIN`).
QUANTISATION_LEVEL = 1.5

#: Residual levels at which a stream is at the fit's own numerical precision (RK4 on a 1 ms
#: grid, linear interpolation to the stamps: about 1e-7 m on the pose), far below any real
#: sensor's noise (mocap 1e-4 m, 4096-count encoders 4e-4 rad).  Below them a stream's
#: whiteness says nothing about the model, and a factor on its level means nothing.
NUMERICAL_FLOOR = {"xy": 1e-6, "psi": 1e-5, "phi": 1e-5, "gyro": 1e-5, "acc": 1e-4}

#: How each residual stream is named in reports.
STREAM_LABELS = {
    "xy": "pose position",
    "psi": "pose heading",
    "phi": "wheel encoders",
    "gyro": "IMU gyro",
    "acc": "IMU accelerometer",
}


@dataclasses.dataclass(frozen=True)
class StreamUnits:
    """How a stream's residuals are shown: its channels, the SI unit the fit works in, and
    the unit tables and plots use with its factor from SI (those of the CLI's table)."""

    channels: tuple[str, ...]
    si: str
    unit: str
    scale: float


STREAM_UNITS = {
    "xy": StreamUnits(("pose x", "pose y"), "m", "mm", 1e3),
    "psi": StreamUnits(("pose heading psi",), "rad", "mrad", 1e3),
    "phi": StreamUnits(tuple(f"encoder phi{j + 1} ({name})" for j, name in enumerate(WHEEL_NAMES)), "rad", "mrad", 1e3),
    "gyro": StreamUnits(("gyro yaw rate",), "rad/s", "mrad/s", 1e3),
    "acc": StreamUnits(("accelerometer x", "accelerometer y"), "m/s^2", "m/s^2", 1.0),
}

#: The :attr:`identification.fit.run.FitResult.residual_rms` key of each stream.
RESIDUAL_RMS_KEYS = {
    "xy": "pose_xy_m",
    "psi": "pose_psi_rad",
    "phi": "wheel_angles_rad",
    "gyro": "imu_gyro_rad_s",
    "acc": "imu_accel_m_s2",
}
#: The :attr:`mecanum_jax.RunLog.noise` key (the sensors' stated noise) of each stream.
STATED_NOISE_KEYS = {
    "xy": "pose_position",
    "psi": "pose_heading",
    "phi": "encoder_position",
    "gyro": "gyro",
    "acc": "accel",
}

_CAUSES = {
    "xy": "the pose point is not where the fit assumes (a motion-capture body offset from C), roller or tyre "
    "effects, a torque delay, a torque scale (motor currents logged as torque: set torque_scale)",
    "psi": "roller or tyre effects (scrub in turns), a torque delay, a torque scale, yaw of the mocap body",
    "phi": "wheel slip, a wheel radius or encoder scale that is off (run mecanum-jax calibrate), encoder counts "
    "read as radians (set encoder_counts_per_rev in the vehicle file), a torque delay or torque scale",
    "gyro": "a gyro scale factor or misalignment, bias drift",
    "acc": "the IMU's lever arm or misalignment, vibration, bias drift",
}


def stream_residuals(r: np.ndarray, data: Data) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The weighted residuals ``r`` (S, k) of :func:`identification.fit.problem.segment_residuals`
    split per stream, as ``(values (S, n, c), weights (S, n, c))`` in time order within each
    segment (n samples, c channels), for the streams that hold data."""
    S, m = r.shape[0], data.meas
    K, L, M = m.pose.w.shape[1], m.enc.w.shape[1], m.imu.w.shape[1]
    pw = m.pose.w[..., None]
    out = {
        "xy": (r[:, : 2 * K].reshape(S, K, 2), np.broadcast_to(pw, (S, K, 2))),
        "psi": (r[:, 2 * K : 3 * K].reshape(S, K, 1), pw),
        "phi": (r[:, 3 * K : 3 * K + 4 * L].reshape(S, L, 4), np.broadcast_to(m.enc.w[..., None], (S, L, 4))),
    }
    if data.uses_imu:
        a = 3 * K + 4 * L
        out["gyro"] = (r[:, a : a + M].reshape(S, M, 1), m.imu.w[..., :1])
        out["acc"] = (r[:, a + M : a + 3 * M].reshape(S, M, 2), m.imu.w[..., 1:])
    return {k: v for k, v in out.items() if v[1].sum() > 0}


def whiteness(r: np.ndarray, data: Data) -> dict[str, float]:
    """Lag-1 autocorrelation of each stream's residuals (pairs of consecutive samples of
    one channel within one segment), about 0 +- 1/sqrt(n) for white noise."""
    out = {}
    for key, (e, w) in stream_residuals(r, data).items():
        e = e * w
        pair = w[:, 1:] * w[:, :-1]
        num = np.sum(e[:, 1:] * e[:, :-1] * pair)
        den = np.sum(e**2)
        out[key] = float(num / den) if den > 0 else 0.0
    return out


def series_lag1(e: np.ndarray) -> float:
    """Lag-1 autocorrelation of residual series ``e`` (n,) or (n, c) (channels pooled, as
    :func:`whiteness` pools them): ``sum e_i e_{i+1} / sum e_i^2``."""
    e = np.asarray(e, float).reshape(len(e), -1)
    den = float(np.sum(e**2))
    return float(np.sum(e[1:] * e[:-1]) / den) if den > 0 and len(e) > 1 else 0.0


def whiteness_verdict(key: str, lag1: float, rms: float) -> str:
    """One word on stream ``key``'s residuals, as :func:`mismatched` decides: "white",
    "correlated" (the model does not follow the stream) or, below :data:`NUMERICAL_FLOOR`,
    "at numerical precision" (the lag-1 says nothing there)."""
    if rms <= NUMERICAL_FLOOR[key]:
        return "at numerical precision"
    return "correlated" if lag1 > WHITENESS_LIMIT else "white"


def prediction_errors(times, predicted, measured_t, measured, horizons) -> dict[str, list]:
    """Open-loop prediction error against horizon.

    Args:
        times: (W + 1,) time since each prediction's start [s].
        predicted: (P, W + 1, 3) pose (x, y, heading) predicted from P start states.
        measured_t, measured: per start, the measured pose stamps (relative to that start)
            and values (n_p, 3) within the window.
        horizons: bin edges [s]; bin j holds the errors at horizons in (h_{j-1}, h_j].

    Returns ``{"horizon_s", "pose_xy_m", "pose_psi_rad", "samples"}``: RMS error per bin
    (the position RMS per axis, as the residual RMS is given), with the measurement noise
    in it.
    """
    edges = np.concatenate([[0.0], np.asarray(horizons, float)])
    sq_xy, sq_psi, n = np.zeros(len(horizons)), np.zeros(len(horizons)), np.zeros(len(horizons))
    for pred, tm, vm in zip(predicted, measured_t, measured):
        if len(tm) == 0:
            continue
        at = np.column_stack([np.interp(tm, times, pred[:, j]) for j in range(3)])
        bins = np.searchsorted(edges, tm, side="left") - 1
        ok = (bins >= 0) & (bins < len(horizons))
        dxy = at[ok, :2] - vm[ok, :2]
        dpsi = np.angle(np.exp(1j * (at[ok, 2] - vm[ok, 2])))
        np.add.at(sq_xy, bins[ok], np.sum(dxy**2, axis=1) / 2)
        np.add.at(sq_psi, bins[ok], dpsi**2)
        np.add.at(n, bins[ok], 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return {
            "horizon_s": [float(h) for h in horizons],
            "pose_xy_m": [float(v) if c else None for v, c in zip(np.sqrt(sq_xy / n), n)],
            "pose_psi_rad": [float(v) if c else None for v, c in zip(np.sqrt(sq_psi / n), n)],
            "samples": [int(c) for c in n],
        }


def mismatched(lag1: dict[str, float], rms: dict[str, float]) -> list[str]:
    """The streams the model does not follow: residuals correlated beyond
    :data:`WHITENESS_LIMIT` at a level above :data:`NUMERICAL_FLOOR`."""
    return [k for k, r in lag1.items() if r > WHITENESS_LIMIT and rms.get(k, 0.0) > NUMERICAL_FLOOR[k]]


def mismatch_warnings(lag1: dict[str, float], how: str, streams: list[str]) -> list[str]:
    """One plain sentence per stream of ``streams`` (:func:`mismatched`), with its lag-1
    autocorrelation from ``lag1``; ``how`` says what the fit did about it."""
    out = []
    for key, r in lag1.items():
        if key in streams:
            inflation = np.sqrt((1 + r) / max(1 - r, 1e-6))
            out.append(
                f"model mismatch in the {STREAM_LABELS[key]} stream: its residuals are correlated "
                f"(lag-1 autocorrelation {r:.2f}; intervals from the information alone would be "
                f"{inflation:.2g}x or more too narrow), so the model does not follow it. "
                f"Usual causes: {_CAUSES[key]}. {how}"
            )
    return out


def encoder_count(run) -> float | None:
    """One encoder count [rad] of ``run`` (a :class:`mecanum_jax.RunLog`): from the noise the
    recording states for its encoders (a count / sqrt(12), rounding to the nearest count),
    else from the readings where every wheel's steps are whole multiples of one smallest
    step (encoder counts converted to radians); None where neither says."""
    stated = (run.noise or {}).get(STATED_NOISE_KEYS["phi"])
    if stated:
        return float(stated) * np.sqrt(12.0)
    if run.joints is None or len(run.joints.values) < 3:
        return None
    steps = np.abs(np.diff(np.asarray(run.joints.values, float), axis=0)).ravel()
    steps = steps[steps > 1e-12]
    if len(steps) < 10:
        return None
    # The smallest step, refined over all steps; a hundredth of a count allows readings
    # converted to radians in float32 (a few ulps of a 100 rad angle).
    whole = np.round(steps / steps.min())
    count = float(np.sum(steps) / np.sum(whole))
    if np.max(np.abs(steps / count - whole)) > 0.01:
        return None  # not on a grid: filtered or interpolated readings
    return count


def rounding_lag1(angles: np.ndarray, weights: np.ndarray, count: float) -> float:
    """The lag-1 autocorrelation of the errors of rounding ``angles`` (S, n, c) [rad] (n
    samples in time order, c channels; ``weights`` (S, n) or (S, n, c), 0 for padding) to
    whole counts of ``count`` [rad] from an unknown zero, pooled over channels and
    segments as :func:`whiteness` pools them.

    For a reading rounded to the nearest count, the error is a sawtooth of the angle; over
    a uniformly distributed zero, two errors whose angles differ by ``d`` counts
    (fractional part ``f``) have correlation ``1 - 6 f (1 - f)``: 1 where the wheel has
    not moved (or moved whole counts), -0.5 at half a count."""
    angles = np.asarray(angles, float)
    w = np.broadcast_to(weights if np.ndim(weights) == 3 else np.asarray(weights)[..., None], angles.shape)
    steps = np.diff(angles, axis=1) / count
    f = steps - np.floor(steps)
    pair = w[:, 1:] * w[:, :-1]
    return float(np.sum((1 - 6 * f * (1 - f)) * pair) / max(np.sum(pair), 1.0))


def quantisation_lag1(r: np.ndarray, data: Data, count: float) -> float:
    """:func:`rounding_lag1` of the encoders along the fitted motion (weighted residuals
    ``r`` (S, k) of ``data``): the lag-1 autocorrelation their rounding to counts of
    ``count`` [rad] alone gives them.  The angles are the fitted model's, which follows the
    wheels to far below a count."""
    parts = stream_residuals(r, data)
    if "phi" not in parts:
        return 0.0
    e, w = parts["phi"]
    return rounding_lag1(np.asarray(data.meas.enc.val) + e * float(data.sigma["phi"]), w, count)


def explained_by_quantisation(lag1: float, rms: float, expected: float, count: float) -> bool:
    """Whether the encoders' residual correlation ``lag1`` at RMS ``rms`` [rad] is what
    their quantisation makes (``expected``, :func:`quantisation_lag1`; a count of
    ``count`` [rad]): see :data:`QUANTISATION_MARGIN`."""
    return lag1 <= expected + QUANTISATION_MARGIN and rms <= QUANTISATION_LEVEL * count / np.sqrt(12.0)


def quantisation_note(lag1: float, expected: float, count: float, how: str) -> str:
    """The sentence for encoders whose correlation their quantisation explains."""
    return (
        f"the wheel encoders' residuals are correlated (lag-1 autocorrelation {lag1:.2f}) as their "
        f"quantisation makes them where the wheels turn by less than a count between samples "
        f"(one count {count * 1e3:.3g} mrad; quantisation alone gives {expected:.2f} along this "
        f"motion): a sensor effect, not model mismatch. They are weighted at their effective "
        f"level, {np.sqrt((1 + lag1) / max(1 - lag1, 1e-6)):.2g}x their RMS. {how}"
    ).rstrip()


#: How many times as far as the pose's motion turns it a wheel may turn by its encoder
#: before the run counts as one the model cannot follow (:func:`wheel_travel_ratio`).
#: Wheels that roll give 1 to within the rollers' kinematics (MuJoCo's discrete rollers:
#: 1.01) and the pose's noise; a wheel radius off by a third (calibrate finds it) gives
#: 1.5, and so does a wheel that spins on the spot for a third of its travel.
SLIP_RATIO = 1.5
#: The window over which encoder and pose increments are compared [s]: long enough for
#: mocap noise to be small against the motion, short enough that rests do not dilute it.
TRAVEL_WINDOW = 0.1
#: Least travel [rad] the pose must turn a wheel by for the ratio to be read (a run that
#: hardly moves says nothing about slip).
MIN_TRAVEL = 2 * np.pi


def wheel_travel_ratio(run, params, mounting) -> np.ndarray | None:
    """(4,) how far each wheel turned by its encoder over how far the pose's motion turns
    it through the constraints (2.13)-(2.16): both summed as absolute increments over
    windows of :data:`TRAVEL_WINDOW`.  1 for wheels that roll; far above 1 where they slip
    (or where the encoders' scale is off).  None without both streams, or where the pose
    turns a wheel by under :data:`MIN_TRAVEL` in all."""
    if run.joints is None or run.pose is None:
        return None
    t0, t1 = max(run.joints.t[0], run.pose.t[0]), min(run.joints.t[-1], run.pose.t[-1])
    grid = np.arange(t0, t1, TRAVEL_WINDOW)
    if len(grid) < 3:
        return None
    pose = np.column_stack([np.interp(grid, run.pose.t, run.pose.values[:, k]) for k in range(3)])
    phi = np.column_stack([np.interp(grid, run.joints.t, run.joints.values[:, k]) for k in range(4)])
    d = np.diff(pose, axis=0)
    psi = 0.5 * (pose[1:, 2] + pose[:-1, 2])
    c, s = np.cos(psi), np.sin(psi)
    # numpy, not mecanum_jax's jnp kinematics: eager JAX operations compile for each new
    # shape, and a fit of a recording of another length compiles nothing.
    q = {n: float(getattr(params, n)) for n in ("rho1", "rho2", "l", "R", "k_y", "k_psi")}
    g = (q["rho2"] - q["rho1"]) / 2 if mounting.reference == "G" else 0.0
    arm = (g + float(mounting.pose_x), float(mounting.pose_y))  # mecanum_jax.lever_arm
    # The pose point's displacement in body axes, less its lever arm's swing: C's.
    u1 = c * d[:, 0] + s * d[:, 1] + d[:, 2] * arm[1]
    u2 = (-s * d[:, 0] + c * d[:, 1] - d[:, 2] * arm[0]) * q["k_y"]
    om = d[:, 2] * q["k_psi"]
    L1, L2 = q["l"] + q["rho1"], q["l"] + q["rho2"]
    # (2.13)-(2.16), as mecanum_jax.wheel_rates_from_body.
    turns = np.column_stack([u1 - u2 - L2 * om, u1 + u2 + L2 * om, u1 + u2 - L1 * om, u1 - u2 + L1 * om]) / q["R"]
    by_pose = np.abs(turns).sum(axis=0)
    by_encoder = np.abs(np.diff(phi, axis=0)).sum(axis=0)
    if by_pose.min() < MIN_TRAVEL:
        return None
    return by_encoder / by_pose
