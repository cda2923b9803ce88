"""Plots of a fit (measured and fitted paths, headings, wheel angles; residuals per
stream with their whitened histograms; parameter correlations; open-loop prediction error)
and of the studies (calibration, Monte Carlo, sensitivities, sweeps, experiment design).

Each fit figure has a builder that returns the matplotlib figure (``*_figure``, for
:mod:`identification.report.html`) and a ``plot_*`` that writes it to a file.
"""

from __future__ import annotations

import dataclasses

import numpy as np

import mecanum_jax as mj
from mecanum_jax.plotting import pyplot, save_figure

from ..fit.diagnostics import RESIDUAL_RMS_KEYS, STREAM_LABELS, STREAM_UNITS, StreamUnits, series_lag1
from ..fit.problem import IMU_BIAS_NAMES, imu_prediction, prepare_single, run_mounting
from ..fit.types import SegmentState


def fitted_run(run: mj.RunLog, result, dt: float, index: int):
    """The fitted model over the span the fit used: one rollout from the run's fitted
    initial state (single shooting), or each segment's rollout from its own fitted start
    state, joined (multiple shooting; the joins show where the model drifts)."""
    import jax

    params = mj.Params.from_dict({**result.fixed, **result.estimates})
    steps = result.delay["steps"] if result.delay else 0
    bias = result.imu_bias[index] if result.imu_bias else {}
    imu = tuple(c for c, key in zip(("gyro", "accel"), IMU_BIAS_NAMES[:2]) if key in bias)
    states = (
        np.asarray(result.segment_states[index])
        if result.segment_states
        else np.asarray(result.initial_states[index])[None]
    )
    data1 = prepare_single(run, dt=dt, segment=result.segment_s, delay_steps=steps, imu=imu)
    n_seg = len(states)
    seg = data1.seg // n_seg
    torques = data1.torques[0].reshape(n_seg, seg, 4)
    simulate = jax.vmap(lambda x, tq: mj.simulate(params, x, tq, dt))
    pieces = simulate(SegmentState.unpack(states).vehicle, torques)

    def join(a):
        a = np.asarray(a)
        return np.concatenate([a[:, :-1].reshape((n_seg * seg,) + a.shape[2:]), a[-1, -1:]])

    traj = jax.tree_util.tree_map(join, pieces)
    traj = mj.Trajectory(
        time=dt * np.arange(n_seg * seg + 1),
        pose=traj.pose,
        velocity=traj.velocity,
        body_velocity=traj.body_velocity,
        wheel_angles=traj.wheel_angles,
        wheel_rates=traj.wheel_rates,
    )
    return data1, params, traj


def _mounting(run: mj.RunLog, result) -> mj.Mounting:
    return getattr(result, "mounting", None) or run_mounting(run)


def fitted_trajectory(run: mj.RunLog, result, dt: float, index: int = 0):
    """The fitted model over the span the fit used (``dt`` as in the fit): times [s] on the
    run's clock and a :class:`mecanum_jax.Trajectory` (see :func:`fitted_run`)."""
    data1, _, traj = fitted_run(run, result, dt, index)
    return data1.t0 + np.asarray(traj.time), traj


def plot_fit(run: mj.RunLog, result, base: mj.Params, dt: float, path, index: int = 0) -> None:
    """Panels for run ``index`` of a fit (:func:`fit_figure`) written to ``path``; ``base``
    is not used (the fitted parameters are the result's)."""
    save_figure(fit_figure(run, result, dt, index), path)


def fit_figure(run: mj.RunLog, result, dt: float, index: int = 0, fitted=None):
    """Panels for run ``index`` of a fit: paths, headings, wheel angles, pose residuals and,
    where the IMU was fitted, yaw rate and body acceleration (biases removed).  ``fitted``:
    :func:`fitted_run`'s answer where the caller has it already."""
    plt = pyplot()
    data1, params, traj = fitted or fitted_run(run, result, dt, index)
    t = data1.t0 + np.asarray(traj.time)
    mounting = _mounting(run, result)
    # The pose point's path (where the mocap body is), as measured.
    pose = np.asarray(mj.point_pose(traj.pose, mj.lever_arm(params, mounting, "pose")))
    phi = np.asarray(traj.wheel_angles)
    keep = (run.pose.t >= t[0]) & (run.pose.t <= t[-1])
    tm, pm = run.pose.t[keep], run.pose.values[keep]
    fit_at = np.column_stack([np.interp(tm, t, pose[:, j]) for j in range(3)])
    with_imu = result.imu_bias is not None and data1.uses_imu
    fig, axes = plt.subplots(3 if with_imu else 2, 2, figsize=(12, 12.5 if with_imu else 8.5))
    ax = axes[0, 0]
    ax.plot(pm[:, 0], pm[:, 1], ".", ms=1.5, color="0.5", label="measured (mocap)")
    ax.plot(pose[:, 0], pose[:, 1], color="C0", lw=1.2, label="fitted model")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax.set_title(
        (
            "path of C (the chassis centre of mass)"
            if mounting.reference == "C" and not mounting.pose_x and not mounting.pose_y
            else "path of the pose point (the tracked body)"
        )
        + (
            f"; fitted in {len(result.segment_states[index])} segments of {result.segment_s:g} s"
            if result.shooting == "multiple"
            else ""
        ),
        fontsize=9,
    )
    ax = axes[0, 1]
    ax.plot(tm, pm[:, 2], ".", ms=1.5, color="0.5", label="measured")
    ax.plot(t, pose[:, 2], color="C0", lw=1.0, label="fitted")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("heading psi [rad]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1, 0]
    ke = (run.joints.t >= t[0]) & (run.joints.t <= t[-1])
    for j, name in enumerate(mj.WHEEL_NAMES):
        ax.plot(run.joints.t[ke], run.joints.values[ke, j], ".", ms=1, color=f"C{j}", alpha=0.4)
        ax.plot(t, phi[:, j], color=f"C{j}", lw=1.0, label=f"phi{j + 1} {name}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("wheel angle [rad] (dots: encoders)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax = axes[1, 1]
    res = pm - fit_at
    # Heading [mrad] on its own axis, behind the position [mm]: one scale hid the other.
    ax_psi = ax.twinx()
    ax_psi.plot(tm, np.angle(np.exp(1j * res[:, 2])) * 1e3, lw=0.5, color="0.6", label="heading [mrad], right axis")
    ax_psi.set_ylabel("heading: measured - fitted [mrad]", color="0.4")
    ax.set_zorder(ax_psi.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.plot(tm, res[:, 0] * 1e3, lw=0.5, color="C0", label="x [mm]")
    ax.plot(tm, res[:, 1] * 1e3, lw=0.5, color="C1", label="y [mm]")
    handles = ax.get_legend_handles_labels()
    extra = ax_psi.get_legend_handles_labels()
    ax.legend(handles[0] + extra[0], handles[1] + extra[1], fontsize=8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("pose position: measured - fitted [mm]")
    ax.grid(alpha=0.3)
    if with_imu:
        bias = SegmentState.unpack(np.asarray(result.initial_states[index])).imu_bias
        _imu_panels(axes[2], data1, params, traj, bias, mj.lever_arm(params, mounting, "imu"))
    lines = [
        f"{n} = {result.estimates[n]:.5g}"
        + (
            f" ± {result.std[n]:.2g}"
            if result.std[n]
            else " (at bound)"
            if n in result.at_bound
            else " (not identifiable)"
        )
        for n in result.free
    ]
    fig.suptitle("fit: " + ", ".join(lines), fontsize=9)
    return fig


@dataclasses.dataclass
class StreamResiduals:
    """One stream's residuals over the span a fit used (:func:`fit_residuals`)."""

    key: str  # "xy", "psi", "phi", "gyro" or "acc" (diagnostics.STREAM_LABELS)
    t: np.ndarray  # (n,) stamps [s] on the run's clock
    values: np.ndarray  # (n, c) measured - fitted, in the stream's SI unit (diagnostics.STREAM_UNITS)
    sigma: float  # the noise level the fit weighted the stream with [SI unit]
    fitted: bool  # False where the fit left the stream out (the wheel encoders, at times)

    @property
    def whitened(self) -> np.ndarray:
        """Residuals over the stream's noise level, (n, c): about N(0, 1) where the model
        follows the stream and the noise level is right."""
        return self.values / self.sigma

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.values**2)))


def fit_residuals(run: mj.RunLog, result, dt: float, index: int = 0, fitted=None) -> dict[str, StreamResiduals]:
    """Measured minus fitted for every stream of run ``index`` at its own stamps, as the fit
    compares them (:func:`identification.fit.problem.segment_residuals`, without the weights):
    the pose point's x, y and heading (the angle difference), the wheel angles and, where
    the IMU was fitted, the yaw rate and body acceleration less each segment's fitted
    biases.  The wheel angles are there even where the fit left them out (``fitted``
    False).  Multiple shooting: each segment from its own fitted start state
    (:func:`fitted_run`)."""
    import jax.numpy as jnp

    data1, params, traj = fitted or fitted_run(run, result, dt, index)
    sigma = result.sigma
    out = {}
    w = data1.meas.pose.w[0] > 0
    idx, frac = data1.meas.pose.idx[0][w], data1.meas.pose.frac[0][w]
    t = data1.t0 + (idx + frac) * data1.dt
    pose_c = _lerp(np.asarray(traj.pose), idx, frac)
    arm = mj.lever_arm(params, _mounting(run, result), "pose")
    model = np.asarray(mj.point_pose(jnp.asarray(pose_c), arm))
    meas = data1.meas.pose.val[0][w]
    out["xy"] = StreamResiduals("xy", t, meas[:, :2] - model[:, :2], sigma["xy"], True)
    out["psi"] = StreamResiduals("psi", t, np.angle(np.exp(1j * (meas[:, 2:] - model[:, 2:]))), sigma["psi"], True)
    w = data1.meas.enc.w[0] > 0
    if w.any():
        idx, frac = data1.meas.enc.idx[0][w], data1.meas.enc.frac[0][w]
        phi = _lerp(np.asarray(traj.wheel_angles), idx, frac)
        out["phi"] = StreamResiduals(
            "phi",
            data1.t0 + (idx + frac) * data1.dt,
            data1.meas.enc.val[0][w] - phi,
            sigma["phi"],
            RESIDUAL_RMS_KEYS["phi"] in result.residual_rms,
        )
    real = data1.meas.imu.w[0].any(axis=-1)
    if result.imu_bias is not None and data1.uses_imu and real.any():
        idx, frac = data1.meas.imu.idx[0][real], data1.meas.imu.frac[0][real]
        states = (
            np.asarray(result.segment_states[index])
            if result.segment_states
            else np.asarray(result.initial_states[index])[None]
        )
        seg_len = data1.seg // len(states)
        bias = SegmentState.unpack(states[np.minimum(idx // seg_len, len(states) - 1)]).imu_bias  # each segment's own
        arm = mj.lever_arm(params, _mounting(run, result), "imu")
        model = np.asarray(imu_prediction(params, traj, data1.torques[0], idx, frac, np.zeros(3), arm))
        res = data1.meas.imu.val[0][real] - bias - model
        used = data1.meas.imu.w[0][real].any(axis=0)
        ti = data1.t0 + (idx + frac) * data1.dt
        if used[0]:
            out["gyro"] = StreamResiduals("gyro", ti, res[:, :1], sigma["gyro"], True)
        if used[1:].any():
            out["acc"] = StreamResiduals("acc", ti, res[:, 1:], sigma["acc"], True)
    return out


def _lerp(samples: np.ndarray, idx: np.ndarray, frac: np.ndarray) -> np.ndarray:
    """Grid samples (N, k) at fractional steps ``idx + frac`` (linear, as the fit does)."""
    return samples[idx] + frac[:, None] * (samples[idx + 1] - samples[idx])


def _units(key: str, counts_per_rev: float | None) -> StreamUnits:
    """The stream's display units; wheel angles in encoder counts where their count per
    revolution is known."""
    units = STREAM_UNITS[key]
    if key == "phi" and counts_per_rev:
        return dataclasses.replace(units, unit="counts", scale=float(counts_per_rev) / (2 * np.pi))
    return units


#: The layout of :func:`residuals_figure`: pairs of (stream, channel) side by side.
_RESIDUAL_LAYOUT = (
    (("xy", 0), ("xy", 1)),
    (("psi", 0), ("gyro", 0)),
    (("phi", 0), ("phi", 1)),
    (("phi", 2), ("phi", 3)),
    (("acc", 0), ("acc", 1)),
)
_STREAM_COLOURS = {"xy": "C0", "psi": "C2", "phi": "C4", "gyro": "C3", "acc": "C1"}
#: The histograms span +-this many of the larger of 1 and the whitened residuals' own
#: standard deviation; what lies beyond is counted, not drawn.
_HIST_RANGE = 5.0


def residuals_figure(
    residuals: dict[str, StreamResiduals], result, title: str = "", counts_per_rev: float | None = None
):
    """One panel per channel of every stream (pose x, y, heading, each wheel's encoder,
    gyro, accelerometer x, y): measured - fitted over time in the stream's unit with the
    fit's +-2 sigma, and beside it the histogram of the whitened residuals (residual /
    sigma) against the unit normal density (and, where their spread is off by more than
    20%, the normal density of that spread)."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    rows = [row for row in _RESIDUAL_LAYOUT if any(k in residuals for k, _ in row)]
    fig = plt.figure(figsize=(15, 2.9 * len(rows) + 0.7))
    grid = fig.add_gridspec(len(rows), 4, width_ratios=[3.2, 1, 3.2, 1])
    handles = {}
    for r, row in enumerate(rows):
        for c, (key, ch) in enumerate(row):
            if key not in residuals:
                continue
            s = residuals[key]
            units = _units(key, counts_per_rev)
            v = s.values[:, ch]
            lag1 = result.whiteness.get(key) if s.fitted else None
            lag1 = series_lag1(s.values) if lag1 is None else lag1
            ax = fig.add_subplot(grid[r, 2 * c])
            ax.plot(
                s.t,
                v * units.scale,
                "o",
                ms=1.8,
                mew=0,
                alpha=0.8 if len(v) < 5000 else 0.45,
                color=_STREAM_COLOURS[key],
                rasterized=True,
            )
            # The data set the scale; the +-2 sigma lines join it unless they would squash it.
            spread = float(np.percentile(np.abs(v), 99.9)) if len(v) else 0.0
            two_sigma = 2 * s.sigma
            shown = two_sigma <= 3 * spread or spread == 0
            lim = 1.15 * max(spread, two_sigma if shown else 0.0, 1e-300) * units.scale
            ax.set_ylim(-lim, lim)
            if shown:
                for sign in (1, -1):
                    line = ax.axhline(sign * two_sigma * units.scale, color="0.3", lw=0.8, ls="--")
                handles["±2σ (the noise level the fit weighted the stream with)"] = line
            ax.set_xlabel("t [s]")
            ax.set_ylabel(f"measured - fitted [{units.unit}]")
            ax.grid(alpha=0.3)
            rms = float(np.sqrt(np.mean(v**2)))
            ax.set_title(
                f"{units.channels[ch]}{'' if s.fitted else ' (left out of the fit)'}\nRMS "
                f"{rms * units.scale:.3g} {units.unit}, σ {s.sigma * units.scale:.3g} {units.unit}"
                f"{'' if shown else ' (±2σ off scale)'}, lag-1 {lag1:.2f}",
                fontsize=8.5,
            )
            ax = fig.add_subplot(grid[r, 2 * c + 1])
            wv = v / s.sigma
            std = float(np.std(wv))
            span = _HIST_RANGE * max(std, 1.0) if std >= 0.5 else _HIST_RANGE * std
            inside = np.abs(wv) <= span
            ax.hist(wv[inside], bins=50, range=(-span, span), density=True, color="0.65")
            handles["histogram of the whitened residuals (residual / σ)"] = ax.patches[0]
            z = np.linspace(-span, span, 201)
            (handles["unit normal density N(0, 1)"],) = ax.plot(
                z, np.exp(-0.5 * z**2) / np.sqrt(2 * np.pi), color="C3", lw=1.2
            )
            if abs(std - 1) > 0.2 and std > 0:
                (handles["normal density of the residuals' own spread"],) = ax.plot(
                    z, np.exp(-0.5 * (z / std) ** 2) / (std * np.sqrt(2 * np.pi)), color="C3", lw=0.9, ls=":"
                )
            ax.set_ylim(0, 1.45 * max(ax.get_ylim()[1], 0.4))
            text = f"std {std:.2f}\nbeyond 3σ {np.mean(np.abs(wv) > 3) * 100:.2g}%\n(normal: 0.27%)"
            if (~inside).any():
                text += f"\n{int((~inside).sum())} beyond ±{span:.3g}σ, not drawn"
            ax.text(0.03, 0.97, text, transform=ax.transAxes, va="top", fontsize=6.5)
            ax.xaxis.set_major_locator(MaxNLocator(nbins=3, symmetric=True))
            ax.set_xlabel("residual / σ [-]")
            ax.set_ylabel("density [-]")
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="upper center",
        ncol=len(handles),
        fontsize=8,
        bbox_to_anchor=(0.5, 0.985),
        frameon=False,
    )
    fig.suptitle(
        title or "residuals per stream (measured - fitted) and their whitened histograms", fontsize=10, y=0.998
    )
    fig.set_layout_engine("tight", rect=(0, 0, 1, 1 - 0.38 / fig.get_figheight()))
    return fig


def plot_residuals(
    run: mj.RunLog, result, dt: float, path, index: int = 0, counts_per_rev: float | None = None
) -> None:
    """:func:`residuals_figure` of run ``index`` of a fit, written to ``path``."""
    fig = residuals_figure(fit_residuals(run, result, dt, index), result, counts_per_rev=counts_per_rev)
    save_figure(fig, path)


def correlation_figure(result):
    """The estimates' correlation matrix as a heat map (parameters held at a bound have
    none: grey), each cell with its value."""
    plt = pyplot()
    names = list(result.free)
    corr = np.ma.masked_invalid(np.asarray(result.correlation, float))
    p = len(names)
    size = 1.6 + 0.75 * p
    fig, ax = plt.subplots(figsize=(size + 1.4, size))
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.85")
    im = ax.imshow(corr, cmap=cmap, vmin=-1, vmax=1)
    labels = [n + (" (at bound)" if n in result.at_bound else "") for n in names]
    ax.set_xticks(range(p), labels, rotation=45, ha="right")
    ax.set_yticks(range(p), labels)
    for i in range(p):
        for j in range(p):
            v = corr[i, j]
            # Enough digits that a correlation near +-1 does not read as exactly 1.
            digits = (
                2 if np.ma.is_masked(v) or abs(v) < 0.99 else min(6, int(np.ceil(-np.log10(max(1 - abs(v), 1e-6)))) + 1)
            )
            text = "held" if np.ma.is_masked(v) else "1" if i == j else f"{v:.{digits}f}"
            ax.text(
                j,
                i,
                text,
                ha="center",
                va="center",
                fontsize=8,
                color="white" if not np.ma.is_masked(v) and abs(v) > 0.6 else "black",
            )
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="correlation coefficient [-]")
    ax.set_title(
        f"correlation of the estimates ({'robust' if result.covariance == 'robust' else 'model'} covariance)",
        fontsize=10,
    )
    return fig


def plot_correlation(result, path) -> None:
    """:func:`correlation_figure` written to ``path``."""
    save_figure(correlation_figure(result), path)


def prediction_figure(result, tolerance: float | None = None):
    """Open-loop prediction error against horizon (:attr:`FitResult.prediction`): the
    fitted model run from each segment's fitted start, position (per axis) and heading,
    against the residual level of the fit and ``tolerance`` times it (the fit's
    "predicts within the noise")."""
    from ..fit.procedure import HORIZON_TOLERANCE

    plt = pyplot()
    tolerance = HORIZON_TOLERANCE if tolerance is None else tolerance
    pe = result.prediction
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    for ax, key, rms_key in ((axes[0], "pose_xy_m", "xy"), (axes[1], "pose_psi_rad", "psi")):
        units = STREAM_UNITS[rms_key]
        h = np.array([hh for hh, e in zip(pe["horizon_s"], pe[key]) if e is not None])
        e = np.array([e for e in pe[key] if e is not None]) * units.scale
        ax.plot(h, e, "o-", color="C0", label="open-loop prediction error (RMS)")
        noise = result.residual_rms.get(RESIDUAL_RMS_KEYS[rms_key])
        if noise is not None:
            ax.axhline(noise * units.scale, color="0.3", lw=1, label="residual RMS of the fit (the noise)")
            ax.axhline(
                tolerance * noise * units.scale,
                color="C3",
                lw=1,
                ls="--",
                label=f"{tolerance:g}x that: within the noise below",
            )
        ax.set_xscale("log")
        ax.set_xticks(h, [f"{v:g}" for v in h])
        ax.minorticks_off()
        ax.set_xlabel("prediction horizon [s]")
        ax.set_ylabel(f"{STREAM_LABELS[rms_key]} error{' per axis' if rms_key == 'xy' else ''} [{units.unit}]")
        top = max([float(e.max())] + ([tolerance * noise * units.scale] if noise is not None else []))
        ax.set_ylim(0, 1.15 * top)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("open-loop prediction error against horizon (from each segment's fitted start state)", fontsize=10)
    return fig


def plot_prediction(result, path) -> None:
    """:func:`prediction_figure` written to ``path``."""
    save_figure(prediction_figure(result), path)


def _imu_panels(axes, data1, params, traj, bias, arm) -> None:
    """Yaw rate and body acceleration, measured (dots) against the fitted model, both with
    the fitted biases removed."""
    real = data1.meas.imu.w[0].any(axis=-1)
    idx, frac = data1.meas.imu.idx[0][real], data1.meas.imu.frac[0][real]
    ti = data1.t0 + (idx + frac) * data1.dt
    model = np.asarray(imu_prediction(params, traj, data1.torques[0], idx, frac, np.zeros(3), arm))
    meas = data1.meas.imu.val[0][real] - np.asarray(bias)
    used = data1.meas.imu.w[0][real].any(axis=0)
    ax = axes[0]
    ax.plot(ti, meas[:, 0], ".", ms=1, color="0.5", label="gyro" if used[0] else "gyro (not fitted)")
    ax.plot(ti, model[:, 0], color="C0", lw=0.8, label="fitted psi'")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("yaw rate [rad/s]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for j, axis in ((1, "x"), (2, "y")):
        ax.plot(ti, meas[:, j], ".", ms=1, color=f"C{j + 1}", alpha=0.3, label=f"accelerometer {axis}")
        ax.plot(ti, model[:, j], color=f"C{j + 1}", lw=0.8, label=f"fitted {axis}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("body acceleration [m/s^2]")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)


def plot_calibration(run: mj.RunLog, result, window: float, path) -> None:
    """The measured path with the fitted wheel odometry of every window, and the odometry's
    position and heading errors against time, each on its own axis with the noise level
    marked (the recording's stated noise where it states one, else the residual RMS): the
    path panel alone cannot judge a calibration, as R absorbs a scale."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from ..fit.calibrate import prepare_calibration, window_residuals

    plt = pyplot()
    data = prepare_calibration(run, window)
    names = result.free
    scales = tuple(result.estimates[n] for n in names)
    fig = plt.figure(figsize=(14, 6.5))
    grid = fig.add_gridspec(2, 2, width_ratios=(1, 1.4))
    ax = fig.add_subplot(grid[:, 0])
    ax.plot(run.pose.values[:, 0], run.pose.values[:, 1], ".", ms=1.2, color="0.6", label="measured pose")
    resid, stamps = [], []
    plain = dataclasses.replace(data, robust=np.ones_like(data.robust)).meas  # no Huber weights
    for w, x0 in enumerate(result.initial_states):
        meas = jax.tree_util.tree_map(lambda a: a[w], plain)
        # Residuals at z = 0 with the estimates as scales: the fitted odometry.
        r = np.asarray(
            window_residuals(
                jnp.zeros(len(names)),
                jnp.asarray(x0),
                jnp.asarray(data.dphi[w]),
                meas,
                {"xy": 1.0, "psi": 1.0},
                scales,
                names,
            )
        ).reshape(-1, 3)
        real = data.pose.w[w] > 0
        pred = data.pose.val[w][real] + r[real]
        ax.plot(pred[:, 0], pred[:, 1], lw=1.0, color=f"C{w % 10}")
        resid.append(r[real])
        stamps.append(data.pose_t[w][real])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.set_title(f"wheel odometry per {window:g} s window (colours) on the measured path", fontsize=9)
    ax.legend(fontsize=8)
    r, t = np.concatenate(resid), np.concatenate(stamps)
    t = t - t[0]
    stated = run.noise or {}
    noise_xy = stated.get("pose_position") or result.residual_rms["pose_xy_m"]
    noise_psi = stated.get("pose_heading") or result.residual_rms["pose_psi_rad"]
    where = "stated" if stated.get("pose_position") else "residual RMS"
    for row, (series, labels, noise, unit) in enumerate(
        (
            ((r[:, 0], r[:, 1]), ("x", "y"), noise_xy, "mm"),
            ((r[:, 2],), ("heading",), noise_psi, "mrad"),
        )
    ):
        ax = fig.add_subplot(grid[row, 1])
        for k, (values, label) in enumerate(zip(series, labels)):
            ax.plot(t, values * 1e3, ".", ms=1.5, color=f"C{k if row == 0 else 2}", label=f"{label} error")
        for sign in (1, -1):
            ax.axhline(sign * noise * 1e3, color="k", lw=0.8, ls="--", label=f"noise ({where})" if sign > 0 else None)
        spread = max(np.percentile(np.abs(np.concatenate(series)), 99.5) * 1e3, 3 * noise * 1e3)
        ax.set_ylim(-1.2 * spread, 1.2 * spread)
        ax.set_ylabel(f"odometry - measured [{unit}]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        if row == 1:
            ax.set_xlabel("time since the first window [s]")
    fig.suptitle(
        "calibration: "
        + ", ".join(
            f"{n} = {result.estimates[n]:.5g}" + (f" ± {result.std[n]:.2g}" if result.std[n] else " (not identifiable)")
            for n in names
        ),
        fontsize=9,
    )
    save_figure(fig, path)


def _ellipse(mean, cov, n_sigma_sq=5.991):
    """Points of the ellipse (x - mean)^T cov^-1 (x - mean) = n_sigma_sq (95% for 2 dof)."""
    vals, vecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(t), np.sin(t)])
    return (mean[:, None] + vecs @ (np.sqrt(np.maximum(vals, 0) * n_sigma_sq)[:, None] * circle)).T


def plot_monte_carlo(result, path, title: str = "") -> None:
    """Final-position scatter with the covariance ellipse of that spread, and the band of
    the paths (5-95% of their sideways offsets from the nominal path at each instant)."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    ax = axes[0]
    xy = result.metrics[:, :2]
    show = xy[: min(len(xy), 20000)]
    ax.plot(show[:, 0], show[:, 1], ".", ms=1.5, alpha=0.4, color="C0", label=f"final positions ({len(show):,} shown)")
    ax.plot(*result.nominal_path[-1, :2], "k+", ms=14, mew=2, label="nominal")
    if len(xy) > 2:
        mean, cov = xy.mean(axis=0), np.cov(xy.T)
        e = _ellipse(mean, cov)
        d = xy - mean
        try:
            inside = float(np.mean(np.sum(d @ np.linalg.inv(cov) * d, axis=1) <= 5.991))
            held = f", {100 * inside:.1f}% of these variants inside"
        except np.linalg.LinAlgError:  # a spread along a line: no inverse
            held = ""
        ax.plot(
            e[:, 0],
            e[:, 1],
            color="C3",
            lw=1.5,
            label=f"covariance ellipse of the spread, 2.45 sigma\n(95% of a normal spread{held};\n"
            "not a confidence region of the mean)",
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"where {result.n:,} variants end up")
    ax = axes[1]
    lo, mid, hi = result.band_paths()
    ax.fill(
        np.concatenate([lo[:, 0], hi[::-1, 0]]),
        np.concatenate([lo[:, 1], hi[::-1, 1]]),
        color="C3",
        alpha=0.18,
        lw=0,
        label=f"band of the paths: 5-95% of the {result.n:,} variants'\nsideways offsets from the nominal path",
    )
    for p in result.sample_paths[:100]:
        ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.4, alpha=0.6)
    ax.plot(mid[:, 0], mid[:, 1], color="C3", lw=0.8, ls="--", label="median sideways offset")
    ax.plot(result.nominal_path[:, 0], result.nominal_path[:, 1], color="k", lw=1.5, label="nominal path")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"paths (grey: the first {min(100, len(result.sample_paths))} variants)")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def plot_sensitivities(sens, path, title: str = "") -> None:
    """Normalised sensitivity curves over time, one panel per output group, and the ranking.

    Parameters the run does not excite at all (:attr:`Sensitivities.zero`: a score at or
    below :data:`identification.studies.sensitivity.ZERO_SCORE` of the largest, which is rounding)
    are called zero: named in the curve panels, not drawn, and marked "0" in the ranking."""
    from ..studies.sensitivity import ZERO_SCORE

    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    groups = [("x, y (position)", [0, 1]), ("psi (heading)", [2]), ("wheel angles phi1..phi4", [3, 4, 5, 6])]
    ranking = sens.ranking()
    zero = set(sens.zero)
    order = [n for n, _ in ranking if n not in zero]
    for ax, (label, cols) in zip(axes.ravel()[:3], groups):
        for k, n in enumerate(order):
            j = sens.names.index(n)
            curve = np.sqrt(np.sum(sens.normalised[:, cols, j] ** 2, axis=1))
            ax.plot(sens.time, curve, lw=1.0, color=f"C{k % 10}", ls="-" if k < 10 else "--", label=n)
        ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("|normalised sensitivity| [-]")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(
        fontsize=7,
        ncol=2,
        title=(f"zero, not drawn: {', '.join(n for n in sens.names if n in zero)}" if zero else None),
        title_fontsize=7,
    )
    ax = axes[1, 1]
    names, scores = zip(*ranking)
    positive = [v for v in scores if v > 0]
    floor = min(positive) / 10 if positive else 1e-3
    ax.barh(range(len(names)), [v if v > 0 else np.nan for v in scores], color="C0")
    for i, (n, v) in enumerate(ranking):
        if v == 0:
            why = (
                "value 0: normalised is 0; see the raw curves"
                if sens.values[sens.names.index(n)] == 0
                else "the run does not excite it"
            )
            ax.text(floor * 1.3, i, f"0 ({why})", va="center", fontsize=8, color="0.3")
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(len(names) - 0.4, -0.6)  # top to bottom, largest first
    ax.set_xscale("log")
    ax.set_xlim(left=floor)
    ax.set_xlabel("RMS normalised sensitivity [-] (relative change per relative change)")
    ax.set_title(
        "ranking: what the run's data see most and least"
        + (f"\n(zero: at or below {ZERO_SCORE:g} of the largest, float64 rounding)" if zero else ""),
        fontsize=10,
    )
    ax.grid(alpha=0.3, axis="x")
    fig.suptitle(f"sensitivities of pose and wheel angles ({title})", fontsize=10)
    save_figure(fig, path)


def _with_unit(name: str, units: dict[str, str]) -> str:
    return f"{name} [{units[name]}]" if name in units else name


def plot_sweep(res, path, title: str = "") -> None:
    """Line plots of every metric over a 1-D sweep, heat maps over a 2-D one; axes and
    colour bars in the parameters' and metrics' units."""
    from ..studies.montecarlo import METRIC_UNITS

    plt = pyplot()
    names = list(res.metrics)
    cols = 4
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        v = res.metrics[name]
        label = _with_unit(name, METRIC_UNITS)
        if len(res.names) == 1:
            ax.plot(res.axes[0], v, color="C0")
            ax.set_xlabel(_with_unit(res.names[0], mj.PARAM_UNITS))
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
        else:
            x, y = res.axes
            im = ax.pcolormesh(y, x, v, shading="nearest", cmap="viridis")
            fig.colorbar(im, ax=ax, label=label)
            ax.set_xlabel(_with_unit(res.names[1], mj.PARAM_UNITS))
            ax.set_ylabel(_with_unit(res.names[0], mj.PARAM_UNITS))
        ax.set_title(name, fontsize=9)
    for ax in axes.ravel()[len(names) :]:
        ax.axis("off")
    fig.suptitle(f"sweep of {' x '.join(res.names)} ({title})", fontsize=10)
    save_figure(fig, path)


def plot_design(design, path) -> None:
    """The designed torque programme, its path in the arena, and the predicted precision."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ax = axes[0]
    for j in range(4):
        ax.plot(design.time, design.torques[:, j], lw=0.8, label=f"M{j + 1} {mj.WHEEL_NAMES[j]}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("torque [N m]")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    ax.set_title("designed programme")
    ax = axes[1]
    ax.plot(design.path[:, 0], design.path[:, 1], color="C0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.set_title("its path")
    ax = axes[2]
    names = list(design.free)
    x = np.arange(len(names))
    ax.bar(x - 0.2, [design.initial_crb[n] / abs(design.crb[n] or 1) for n in names], 0.4, label="start / designed")
    ax.set_xticks(x, names)
    ax.set_yscale("log")
    ax.set_ylabel("predicted std: starting / designed programme")
    ax.grid(alpha=0.3, axis="y")
    ax.set_title(f"log det F {design.initial_log_det:.1f} -> {design.log_det:.1f}")
    save_figure(fig, path)
