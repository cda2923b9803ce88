"""Kinematic calibration: wheel radius, lever arms and k_y from wheel angles and pose alone.

No torques are needed, so this works on the many real logs that have none.  The constraints
(2.13)-(2.16), ``R phidot = W(L1, L2) u`` with ``L1 = l + rho1`` and ``L2 = l + rho2``, give
the body displacement for each encoder increment in closed form (the least-squares inverse
of :func:`mecanum_jax.body_velocity_from_wheel_rates`).  Differentiating a noisy pose to
regress (2.13)-(2.16) directly puts the noise in the regressors and biases R and the lever
arms low (``../shared/design/identification-notes.md``: 20% on a real robot).  Instead the
wheel odometry is integrated over windows (``window`` seconds) from an unknown start pose
per window and compared with every pose sample in the window, under a Huber loss
(iteratively re-weighted) that discounts mocap spikes.  Near-duplicate stamps (closer than
a quarter of the median interval) are dropped first; dropouts simply leave fewer samples in
a window, and a window with fewer than :data:`MIN_POSE_SAMPLES` is skipped.

Kinematics see only the motion of the pose point, never where the centre of mass C is:
``l_plus_rho1`` and ``l_plus_rho2`` are the lever arms from the pose point to the rear and
front axles (``l + rho1 + x_P`` and ``l + rho2 - x_P`` for a point ``x_P`` ahead of C; from
a pose point at the geometric centre both are ``l + (rho1 + rho2) / 2``).  Only a format-1
log, which carries the pose of C, gives them from C.

The free parameters are ``R``, ``l_plus_rho1``, ``l_plus_rho2``, ``k_y`` and, on request,
``encoder_scale`` (true angle = scale x logged angle).  ``k_y`` is the rollers' sideways
kinematic factor (``R phidot = W diag(1, k_y, k_psi) u``: a wheel of discrete rollers turns
``k_y`` times as fast for sideways motion as (2.13)-(2.16) say).  The scale enters only as
the product ``R * encoder_scale``, so with it free the pair is reported unidentifiable;
``k_y`` needs sideways motion in the run.  The rotation's factor ``k_psi`` scales both lever
arms alike, so kinematics see ``k_psi (l + rho)``: the arms reported are those, and equal
the geometry's only where ``k_psi`` is 1.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .diagnostics import mismatched
from .problem import run_mounting
from .run import FitFailure, FitResult
from .solver import SegmentLM, driver, information, segment_contributions, solve
from .stages import log_progress
from .types import Samples
from .uncertainty import length_share, uncertainty

__all__ = [
    "CALIBRATION_NAMES",
    "CalibrationFailure",
    "calibrate_run",
    "calibration_truth",
    "CalibrationData",
    "WindowMeasurements",
    "prepare_calibration",
    "window_residuals",
]

CALIBRATION_NAMES = ("R", "l_plus_rho1", "l_plus_rho2", "encoder_scale", "k_y")
#: Huber threshold in standard deviations (95% efficiency for Gaussian noise).
HUBER_C = 1.345
MIN_POSE_SAMPLES = 5
IRLS_PASSES = 6
#: Fewest windows a length must give to be one of the window-length share's (as the fit
#: asks four segments of a length).
MIN_WINDOWS_FOR_SHARE = 4


#: How far an estimate may land from its starting value before it is no answer but a sign
#: of a unit or set-up error: R within this factor either way, a lever arm at least
#: :data:`MIN_ARM_SHARE` of its starting value (and at most its inverse).
MAX_R_FACTOR = 3.0
MIN_ARM_SHARE = 0.2
#: What an implausible calibration usually is.
IMPLAUSIBLE_CAUSES = (
    "wheel angles not in radians (encoder counts: set encoder_counts_per_rev or --encoder-counts; degrees), "
    "a pose not in metres or of the wrong topic or frame, wheels mapped to the wrong joints or one counting "
    "backwards (reversed_wheels in the vehicle file, --reverse-wheels), or a vehicle file whose R, l, rho1, "
    "rho2 are far from the robot's"
)


class CalibrationFailure(FitFailure):
    """A calibration whose estimates are far from any plausible value (R more than
    :data:`MAX_R_FACTOR` times off its starting value, a lever arm under
    :data:`MIN_ARM_SHARE` of its own): not an answer but a unit or set-up error; the
    message names what landed where and the likely causes.  The command line reports it
    with exit code 1."""


def check_plausible(estimates: dict[str, float], starts: dict[str, float]) -> None:
    """Raise :class:`CalibrationFailure` where an estimate is implausible (see there)."""
    wrong = []
    for name, value in estimates.items():
        start = starts[name]
        if name == "encoder_scale" or not start > 0:
            continue
        ratio = value / start
        limit = MAX_R_FACTOR if name == "R" else 1.0 / MIN_ARM_SHARE
        if not (math.isfinite(ratio) and 1.0 / limit <= ratio <= limit):
            how = f"{1 / ratio:.3g} times below" if 0 < ratio < 1 else f"{ratio:.3g} times"
            wrong.append(f"{name} = {value:.4g} m is {how} its starting value {start:.4g} m")
    if "R" in estimates and "encoder_scale" in estimates:  # only the product is seen
        product = estimates["R"] * estimates["encoder_scale"]
        if not 1 / MAX_R_FACTOR <= product / starts["R"] <= MAX_R_FACTOR:
            wrong.append(f"R x encoder_scale = {product:.4g} m against R's starting value {starts['R']:.4g} m")
    if wrong:
        raise CalibrationFailure(
            f"the calibration is no answer: {'; '.join(wrong)}. The likely causes: {IMPLAUSIBLE_CAUSES}"
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WindowMeasurements:
    """What :func:`window_residuals` compares the odometry with, per window (leading
    axis W, dropped for one window).

    Attributes:
        pose: :class:`~identification.fit.types.Samples` of the pose point: ``idx``/``frac``
            (W, K) where each sample falls among the window's encoder samples, ``val``
            (W, K, 3) x, y [m], heading [rad], ``w`` (W, K) 1 for real samples.
        robust: (W, K, 3) the IRLS (Huber) weight of each residual.
    """

    pose: Samples
    robust: np.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class CalibrationData:
    """Windows of odometry increments and the pose samples inside them, padded.

    Attributes:
        dphi: (W, M, 4) encoder increments [rad].
        pose: the pose samples (:class:`WindowMeasurements`).
        robust: (W, K, 3) IRLS weights (a changed copy per pass, never changed in place).
        start_pose: (W, 3) measured pose at each window start: the initial guess.
        pose_t: (W, K) each pose sample's stamp [s] (zero for padding), for plots.
        dropped_duplicates, skipped_windows: what the layout left out (static).
    """

    dphi: np.ndarray
    pose: Samples
    robust: np.ndarray
    start_pose: np.ndarray
    pose_t: np.ndarray
    dropped_duplicates: int = dataclasses.field(metadata=dict(static=True))
    skipped_windows: int = dataclasses.field(metadata=dict(static=True))

    @property
    def meas(self) -> WindowMeasurements:
        return WindowMeasurements(self.pose, self.robust)


def _clean_pose(t: np.ndarray, values: np.ndarray):
    order = np.argsort(t, kind="stable")
    t, values = t[order], values[order]
    gap = np.median(np.diff(t)) if len(t) > 1 else 0.0
    keep = np.ones(len(t), bool)
    last = -np.inf
    for i, ti in enumerate(t):  # drop samples closer than gap/4 to the last one kept
        if ti - last < 0.25 * gap:
            keep[i] = False
        else:
            last = ti
    return t[keep], values[keep], int((~keep).sum())


def prepare_calibration(run: mj.RunLog, window: float = 2.0) -> CalibrationData:
    run.require(["joints", "pose"], min_duration=2 * window)
    te, phi = run.joints.t, run.joints.values
    tp, pose, duplicates = _clean_pose(run.pose.t, run.pose.values)
    t0, t1 = max(te[0], tp[0]), min(te[-1], tp[-1])
    n_win = int((t1 - t0) // window)
    if n_win < 1:
        raise mj.BadDataError(
            f"the overlap of pose and wheel angles ({t1 - t0:.3f} s) is shorter than one window ({window} s)"
        )
    windows = []
    skipped = 0
    for w in range(n_win):
        a_t, b_t = t0 + w * window, t0 + (w + 1) * window
        a = int(np.searchsorted(te, a_t, side="right") - 1)
        b = int(np.searchsorted(te, b_t, side="left"))
        a, b = max(a, 0), min(b, len(te) - 1)
        sel = np.nonzero((tp >= te[a]) & (tp <= te[b]))[0]
        if len(sel) < MIN_POSE_SAMPLES or b - a < 2:
            skipped += 1
            continue
        pos = np.interp(tp[sel], te[a : b + 1], np.arange(b - a + 1, dtype=float))
        idx = np.minimum(np.floor(pos).astype(int), b - a - 1)
        start = np.array([np.interp(te[a], tp, pose[:, j]) for j in range(2)] + [pose[sel[0], 2]])
        windows.append((np.diff(phi[a : b + 1], axis=0), idx, pos - idx, pose[sel], start, tp[sel]))
    if not windows:
        raise mj.BadDataError(
            f"no window of {window} s holds {MIN_POSE_SAMPLES} pose samples; the pose stream has too many dropouts"
        )
    M = max(len(w[0]) for w in windows)
    K = max(len(w[1]) for w in windows)
    W = len(windows)
    dphi = np.zeros((W, M, 4))
    pidx = np.zeros((W, K), int)
    pfrac = np.zeros((W, K))
    pval = np.zeros((W, K, 3))
    pw = np.zeros((W, K))
    pt = np.zeros((W, K))
    for i, (d, idx, frac, val, _, stamps) in enumerate(windows):
        dphi[i, : len(d)] = d
        pidx[i, : len(idx)], pfrac[i, : len(idx)], pval[i, : len(idx)], pw[i, : len(idx)] = idx, frac, val, 1.0
        pt[i, : len(idx)] = stamps
    return CalibrationData(
        dphi,
        Samples(pidx, pfrac, pval, pw),
        np.ones((W, K, 3)),
        np.array([w[4] for w in windows]),
        pt,
        duplicates,
        skipped,
    )


def body_increments(R, L1, L2, dphi):
    """Body-frame displacement (du1, du2, dpsi) for wheel-angle increments (..., 4): the
    least-squares solution of (2.13)-(2.16) (as :func:`mecanum_jax.body_velocity_from_wheel_rates`,
    written in the lever arms, with ``d = rho1 - rho2 = L1 - L2``)."""
    r = dphi * R
    r1, r2, r3, r4 = r[..., 0], r[..., 1], r[..., 2], r[..., 3]
    b1 = r1 + r2 + r3 + r4
    b2 = -r1 + r2 + r3 - r4
    b3 = -L2 * r1 + L2 * r2 - L1 * r3 + L1 * r4
    d = L1 - L2
    g = 2.0 * (L1**2 + L2**2)
    det = 4.0 * g - 4.0 * d**2
    return jnp.stack([b1 / 4.0, (g * b2 + 2.0 * d * b3) / det, (2.0 * d * b2 + 4.0 * b3) / det], axis=-1)


def window_residuals(z, x, dphi, meas: WindowMeasurements, sigma, scales, names, k_y: float = 1.0):
    """Weighted residuals (3K,) of one window: odometry of the pose point from its start
    pose ``x`` (3,) driven by the encoder increments ``dphi`` (M, 4), against ``meas``
    (one window's), with the lever arms measured from that point; the free values are
    ``scales * exp(z)`` for ``names``; ``k_y`` the rollers' sideways factor where it is
    not one of them."""
    values = dict(zip(names, [s * jnp.exp(zi) for s, zi in zip(scales, z)]))
    R = values["R"] * values.get("encoder_scale", 1.0)
    du = body_increments(R, values["l_plus_rho1"], values["l_plus_rho2"], dphi)  # (M, 3)
    # R phidot = W diag(1, k_y, k_psi) u: the sideways motion is 1 / k_y of W's inverse.
    du = du.at[:, 1].divide(values.get("k_y", k_y))
    # Heading before each increment and at the midpoint of it (the increment's own turn).
    psi = jnp.concatenate([jnp.zeros(1), jnp.cumsum(du[:, 2])])
    mid = psi[:-1] + 0.5 * du[:, 2]
    c, s = jnp.cos(mid), jnp.sin(mid)
    step_xy = jnp.stack([c * du[:, 0] - s * du[:, 1], s * du[:, 0] + c * du[:, 1]], axis=-1)
    xy = jnp.concatenate([jnp.zeros((1, 2)), jnp.cumsum(step_xy, axis=0)])
    idx, frac, val, w, robust = meas.pose.idx, meas.pose.frac, meas.pose.val, meas.pose.w, meas.robust
    rel_xy = xy[idx] + frac[:, None] * (xy[idx + 1] - xy[idx])
    rel_psi = psi[idx] + frac * (psi[idx + 1] - psi[idx])
    c0, s0 = jnp.cos(x[2]), jnp.sin(x[2])
    px = x[0] + c0 * rel_xy[:, 0] - s0 * rel_xy[:, 1]
    py = x[1] + s0 * rel_xy[:, 0] + c0 * rel_xy[:, 1]
    dpsi = x[2] + rel_psi - val[:, 2]
    r = jnp.stack(
        [
            (px - val[:, 0]) / sigma["xy"],
            (py - val[:, 1]) / sigma["xy"],
            jnp.arctan2(jnp.sin(dpsi), jnp.cos(dpsi)) / sigma["psi"],
        ],
        axis=-1,
    )
    return (r * jnp.sqrt(robust) * w[:, None]).ravel()


@dataclasses.dataclass(frozen=True)
class WindowResiduals:
    """:func:`window_residuals` as a :class:`~identification.fit.solver.SegmentLM` residual
    function of the parameters ``names`` with the starting values ``scales`` (frozen:
    equal ones share compiled programs)."""

    names: tuple[str, ...]
    scales: tuple[float, ...]
    k_y: float = 1.0

    def __call__(self, z, x, dphi, meas, sigma):
        return window_residuals(z, x, dphi, meas, sigma, self.scales, self.names, self.k_y)


def _lag1(r: np.ndarray, w: np.ndarray) -> dict[str, float]:
    """Lag-1 autocorrelation of the position and heading residuals ``r`` (W, K, 3) within
    windows (``w`` (W, K): 1 for real samples)."""
    pair = (w[:, 1:] * w[:, :-1])[..., None]
    out = {}
    for key, cols in (("xy", slice(0, 2)), ("psi", slice(2, 3))):
        e = r[..., cols] * w[..., None]
        den = np.sum(e**2)
        out[key] = float(np.sum(e[:, 1:] * e[:, :-1] * pair) / den) if den > 0 else 0.0
    return out


#: What correlated residuals of a calibration usually are, per stream: what the
#: odometry model can get wrong (a calibration has no torques to blame).
CALIBRATION_CAUSES = {
    "xy": (
        "wheel slip (hard accelerations, a slippery floor), the discrete rollers' bumps, a pose point that is "
        "not where the vehicle file puts it (pose_x, pose_y), a lever arm or R off in a way one window cannot "
        "show, or a wheel whose encoder counts backwards (set reversed_wheels) or is mapped to another wheel's joint"
    ),
    "psi": (
        "wheel slip while turning, lever arms that differ front to rear in a way the start values hide, a "
        "pose heading that lags or leads the position (a mocap body defined askew), or a wheel whose encoder "
        "counts backwards (set reversed_wheels) or is mapped to another wheel's joint"
    ),
}
_STREAM_LABELS = {"xy": "position", "psi": "heading"}


def calibration_warnings(lag1: dict[str, float], how: str, streams: list[str]) -> list[str]:
    """One sentence per mismatched stream (``streams``, :func:`~identification.fit.diagnostics.mismatched`),
    with its lag-1 autocorrelation, the causes a calibration can have, and ``how`` the
    intervals were made."""
    out = []
    for key, r in lag1.items():
        if key in streams:
            inflation = math.sqrt((1 + r) / max(1 - r, 1e-6))
            text = (
                f"the wheel odometry does not follow the {_STREAM_LABELS[key]} of the pose: its residuals "
                f"are correlated (lag-1 autocorrelation {r:.2f}; intervals from the information alone "
                f"would be {inflation:.2g}x or more too narrow). Usual causes: {CALIBRATION_CAUSES[key]}. {how}"
            )
            out.append(text.strip())
    return out


def _huber_weights(r_std):
    a = np.abs(r_std)
    return np.minimum(1.0, HUBER_C / np.maximum(a, 1e-12))


def _robust_solve(lm: SegmentLM, data: CalibrationData, z, sigma: dict, max_iter: int, progress: bool):
    """The windows solved under the Huber loss, iteratively re-weighted: each pass solves,
    re-estimates the noise levels (MAD of the unweighted residuals) and the weights, until
    the levels change by under 0.1%.  Returns ``(z, sigma, data, xs, iterations,
    converged)``, ``data`` with its final weights, ``xs`` (W, 3) the windows' start poses."""
    residuals = driver(lm).residuals
    xs = data.start_pose
    dphi = jnp.asarray(data.dphi)
    iterations = 0
    converged = False
    plain = dataclasses.replace(data, robust=np.ones_like(data.robust)).meas  # the residuals without Huber weights
    real = data.pose.w > 0
    for n_pass in range(IRLS_PASSES):
        carry = solve(lm, z, xs, dphi, data.meas, sigma, max_steps=max_iter, geodesic=False)
        state, it = carry.lm, int(carry.iterations)
        iterations += it
        converged = bool(state.done)
        z, xs = np.asarray(state.z), np.asarray(state.xs)
        # Robust noise levels (MAD) and Huber weights from the unweighted residuals.
        r = np.asarray(residuals(jnp.asarray(z), jnp.asarray(xs), dphi, plain, sigma))
        r = r.reshape(data.pose.w.shape + (3,))
        new_sigma = {
            "xy": sigma["xy"] * 1.4826 * float(np.median(np.abs(r[..., :2][real]))),
            "psi": sigma["psi"] * 1.4826 * float(np.median(np.abs(r[..., 2][real]))),
        }
        new_sigma = {k: max(v, 1e-12) for k, v in new_sigma.items()}
        scaled = r * np.array([sigma["xy"] / new_sigma["xy"]] * 2 + [sigma["psi"] / new_sigma["psi"]])
        weights = _huber_weights(scaled)
        change = max(abs(new_sigma[k] / sigma[k] - 1) for k in sigma)
        sigma = new_sigma
        data = dataclasses.replace(data, robust=weights)
        log_progress(
            progress,
            f"  robust pass {n_pass + 1}: noise {sigma['xy'] * 1e3:.3f} mm, "
            f"{sigma['psi'] * 1e3:.3f} mrad; {int((weights[real] < 1).sum())} residuals down-weighted",
        )
        if change < 1e-3 and n_pass > 0:
            break
    return z, sigma, data, xs, iterations, converged


def calibration_truth(run: mj.RunLog) -> dict[str, float]:
    """The calibration's quantities from a run's ``truth`` metadata, as calibration
    measures them (lever arms from the pose point, see the module docstring); empty where
    the truth lacks R, l, rho1 or rho2."""
    t = run.truth
    if not {"R", "l", "rho1", "rho2"} <= set(t):
        return {}
    x_point = float(mj.lever_arm(mj.Params.from_dict(t, base=mj.nexus_params()), run.mounting)[0])
    return {"R": t["R"], "l_plus_rho1": t["l"] + t["rho1"] + x_point, "l_plus_rho2": t["l"] + t["rho2"] - x_point}


def calibrate_run(
    run: mj.RunLog,
    base: mj.Params | None = None,
    window: float = 2.0,
    encoder_scale: bool = False,
    k_y: bool = True,
    max_iter: int = 50,
    progress: bool = False,
    check: bool = True,
) -> FitResult:
    """Fit R, l + rho1, l + rho2, the rollers' sideways factor ``k_y`` (held at ``base``'s
    with ``k_y=False``) and, asked for, the encoder scale to a run's wheel angles and pose.
    Held at 1, ``k_y`` would be taken up by R: on MuJoCo's 12-roller wheels (sideways factor
    1.012) R came out 0.8% short and the position residuals twice the noise and correlated;
    freed, R is within 0.01% and the residuals at the noise.

    Raises :class:`CalibrationFailure` (``check``) where an estimate lands far from any
    plausible value (R more than 3x off its starting value, a lever arm under 20% of its
    own): the sign of wheel angles in the wrong unit, a wrong pose or wheel mapping."""
    mj.require_x64("calibrate_run")
    t_begin = time.perf_counter()
    if base is None:
        base = mj.Params.from_dict(run.vehicle, base=mj.nexus_params()) if run.vehicle else mj.nexus_params()
    names = CALIBRATION_NAMES[:3] + ("encoder_scale",) * encoder_scale + ("k_y",) * k_y
    # Kinematics see the pose point's motion only: the lever arms are measured from it
    # (from C, which kinematics cannot locate, only in a format-1 log).  A point off the
    # centreline is first moved onto it by its known pose_y.
    mounting = run_mounting(run)
    x_point = float(mj.lever_arm(base, mounting, "pose")[0])
    starts = {
        "R": float(base.R),
        "l_plus_rho1": float(base.l + base.rho1) + x_point,
        "l_plus_rho2": float(base.l + base.rho2) - x_point,
        "encoder_scale": 1.0,
        "k_y": float(base.k_y),
    }
    scales = tuple(starts[n] for n in names)
    if mounting.pose_y:
        moved = np.asarray(mj.point_pose(jnp.asarray(run.pose.values), jnp.asarray([0.0, -float(mounting.pose_y)])))
        run = dataclasses.replace(run, pose=mj.Stream(run.pose.t, moved, run.pose.extra))
    data = prepare_calibration(run, window)
    log_progress(
        progress,
        f"calibrate: {len(data.dphi)} windows of {window:g} s "
        f"({data.skipped_windows} skipped for dropouts, {data.dropped_duplicates} "
        f"near-duplicate pose stamps dropped)",
    )
    lm = SegmentLM(WindowResiduals(tuple(names), tuple(float(s) for s in scales), float(base.k_y)))
    z, sigma, data, xs, iterations, converged = _robust_solve(
        lm, data, np.zeros(len(names)), {"xy": 1e-3, "psi": 5e-3}, max_iter, progress
    )
    residuals = driver(lm).residuals
    plain = dataclasses.replace(data, robust=np.ones_like(data.robust)).meas  # the residuals without Huber weights
    real = data.pose.w > 0
    dphi = jnp.asarray(data.dphi)
    # Final linearisation with the final weights, for the covariance.
    carry = solve(lm, z, xs, dphi, data.meas, sigma, max_steps=0)  # no step: the blocks and residuals at (z, xs)
    state, r = carry.lm, np.asarray(carry.r)
    n_res = 3 * int(data.pose.w.sum())
    dof = max(n_res - len(names) - 3 * len(xs), 1)
    s2 = float(np.sum(r**2)) / dof
    values = [s * math.exp(v) for s, v in zip(scales, z)]  # value = start * exp(z)
    if check:
        check_plausible(dict(zip(names, values)), starts)
    # The residual RMS of the fit itself, not of its Huber weights.
    rr = np.asarray(residuals(jnp.asarray(z), jnp.asarray(xs), dphi, plain, sigma))
    rr = rr.reshape(data.pose.w.shape + (3,))
    residual_rms = {
        "pose_xy_m": float(np.sqrt(np.mean(rr[..., :2][real] ** 2))) * sigma["xy"],
        "pose_psi_rad": float(np.sqrt(np.mean(rr[..., 2][real] ** 2))) * sigma["psi"],
    }
    # Where the odometry cannot follow the pose (correlated residuals: slip, roller
    # effects, a pose point that moves), the intervals are the jackknife over windows, as
    # the fit's are over segments (identification.fit.uncertainty), and they hold the
    # window-length share: the fit's rule for its segments (length_share).
    lag1 = _lag1(rr, data.pose.w)
    mismatch = mismatched(lag1, {"xy": residual_rms["pose_xy_m"], "psi": residual_rms["pose_psi_rad"]})
    segments = segment_contributions(state.blocks) if mismatch and len(xs) > 1 else None
    answer = dict(zip(names, values))
    share_record: dict | None = None
    if mismatch:
        estimates = {float(window): answer}
        for other in (window / 2, 2 * window):
            try:
                other_data = prepare_calibration(run, other)
            except mj.LogError:
                continue
            if len(other_data.start_pose) < MIN_WINDOWS_FOR_SHARE:
                continue
            log_progress(progress, f"calibrate: the same run in {len(other_data.start_pose)} windows of {other:g} s")
            other_z, _, _, _, other_it, other_converged = _robust_solve(lm, other_data, z, sigma, max_iter, progress)
            iterations += other_it
            if other_converged:
                estimates[float(other)] = {n: s * math.exp(v) for n, s, v in zip(names, scales, other_z)}
        if len(estimates) > 1:
            share_record = {
                "lengths": sorted(estimates),
                "estimates": {f"{length:g}": e for length, e in sorted(estimates.items())},
                "share": length_share(answer, estimates.values()),
            }
    unc = uncertainty(
        names,
        answer,
        np.diag(values),
        information(state.blocks),
        s2,
        segments=segments,
        systematic=None if share_record is None else np.array([share_record["share"][n] for n in names]),
    )
    if share_record is not None:
        share_record["statistical_std"] = unc.pop("statistical_std")
    how = f"The intervals are the robust ones (jackknife over the {len(xs)} windows)." if segments is not None else ""
    unc["unidentifiable"] = list(unc["unidentifiable"])
    warnings_ = calibration_warnings(lag1, how, mismatch) + unc["unidentifiable"]
    if share_record is not None:
        warnings_.append(
            "the odometry does not follow the pose within its noise, so the intervals also hold a window-length "
            "share: how far each estimate moves when the windows are "
            + ", ".join(f"{length:g}" for length in share_record["lengths"])
            + " s long ("
            + ", ".join(f"{n} {v / answer[n]:.2%}" for n, v in share_record["share"].items() if answer[n])
            + "), added in quadrature; it stands for what the odometry model cannot follow, whatever its cause"
        )
    fixed = {n: v for n, v in starts.items() if n not in names}
    return FitResult(
        free=names,
        fixed=fixed,
        residual_rms=residual_rms,
        sigma=sigma,
        converged=converged,
        iterations=iterations,
        wall_time_s=time.perf_counter() - t_begin,
        cost=float(np.sum(r**2)),
        initial_states=[x for x in xs],
        message=(
            f"{len(xs)} windows of {window:g} s; {data.skipped_windows} skipped (dropouts); "
            f"{data.dropped_duplicates} near-duplicate pose stamps dropped; Huber loss at "
            f"{HUBER_C} sigma"
        ),
        whiteness=lag1,
        warnings=warnings_,
        segment_share=share_record,
        **unc,
    )
