"""Plots of a fit: measured and fitted paths, headings, wheel angles and residuals."""

from __future__ import annotations

import numpy as np

import mecanum_jax as mj
from mecanum_jax.plotting import _pyplot, save_figure

from .problem import IMU_BIAS_NAMES, STATE_SIZE, imu_prediction, prepare_single


def _fitted(run: mj.RunLog, result, dt: float, index: int):
    """The fitted model over the span the fit used: one rollout from the run's fitted
    initial state (single shooting), or each segment's rollout from its own fitted start
    state, joined (multiple shooting; the joins show where the model drifts)."""
    import jax

    params = mj.Params.from_dict({**result.fixed, **result.estimates})
    steps = result.delay["steps"] if result.delay else 0
    bias = result.imu_bias[index] if result.imu_bias else {}
    imu = tuple(c for c, key in zip(("gyro", "accel"), IMU_BIAS_NAMES[:2]) if key in bias)
    states = (np.asarray(result.segment_states[index]) if result.segment_states
              else np.asarray(result.initial_states[index])[None])
    data1 = prepare_single(run, dt=dt, segment=result.segment_s, delay_steps=steps, imu=imu)
    n_seg = len(states)
    seg = data1.seg // n_seg
    torques = data1.torques[0].reshape(n_seg, seg, 4)
    simulate = jax.vmap(lambda x, tq: mj.simulate(params, mj.State(x[:3], x[3:6], x[6:STATE_SIZE]), tq, dt))
    pieces = simulate(states, torques)

    def join(a):
        a = np.asarray(a)
        return np.concatenate([a[:, :-1].reshape((n_seg * seg,) + a.shape[2:]), a[-1, -1:]])

    traj = jax.tree_util.tree_map(join, pieces)
    traj = mj.Trajectory(time=dt * np.arange(n_seg * seg + 1), pose=traj.pose, velocity=traj.velocity,
                         body_velocity=traj.body_velocity, wheel_angles=traj.wheel_angles,
                         wheel_rates=traj.wheel_rates)
    return data1, params, traj


def _mounting(run: mj.RunLog, result) -> mj.Mounting:
    return getattr(result, "mounting", None) or getattr(run, "mounting", None) or mj.Mounting(reference="C")


def fitted_trajectory(run: mj.RunLog, result, dt: float, index: int = 0):
    """The fitted model over the span the fit used (``dt`` as in the fit): times [s] on the
    run's clock and a :class:`mecanum_jax.Trajectory` (see :func:`_fitted`)."""
    data1, _, traj = _fitted(run, result, dt, index)
    return data1.t0 + np.asarray(traj.time), traj


def plot_fit(run: mj.RunLog, result, base: mj.Params, dt: float, path, index: int = 0) -> None:
    """Panels for run ``index`` of a fit: paths, headings, wheel angles, pose residuals and,
    where the IMU was fitted, yaw rate and body acceleration (biases removed)."""
    plt = _pyplot()
    data1, params, traj = _fitted(run, result, dt, index)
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
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
    ax.set_title(("path of C (the chassis centre of mass)" if mounting.reference == "C" and not mounting.pose_x
                  and not mounting.pose_y else "path of the pose point (the tracked body)") + (
        f"; fitted in {len(result.segment_states[index])} segments of {result.segment_s:g} s"
        if result.shooting == "multiple" else ""), fontsize=9)
    ax = axes[0, 1]
    ax.plot(tm, pm[:, 2], ".", ms=1.5, color="0.5", label="measured")
    ax.plot(t, pose[:, 2], color="C0", lw=1.0, label="fitted")
    ax.set_xlabel("t [s]"); ax.set_ylabel("heading psi [rad]"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
    ax = axes[1, 0]
    ke = (run.joints.t >= t[0]) & (run.joints.t <= t[-1])
    for j, name in enumerate(mj.WHEEL_NAMES):
        ax.plot(run.joints.t[ke], run.joints.values[ke, j], ".", ms=1, color=f"C{j}", alpha=0.4)
        ax.plot(t, phi[:, j], color=f"C{j}", lw=1.0, label=f"phi{j + 1} {name}")
    ax.set_xlabel("t [s]"); ax.set_ylabel("wheel angle [rad] (dots: encoders)"); ax.legend(fontsize=7); ax.grid(alpha=0.3)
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
    ax.set_xlabel("t [s]"); ax.set_ylabel("pose position: measured - fitted [mm]"); ax.grid(alpha=0.3)
    if with_imu:
        _imu_panels(axes[2], data1, params, traj, result.initial_states[index][STATE_SIZE:],
                    mj.lever_arm(params, mounting, "imu"))
    lines = [f"{n} = {result.estimates[n]:.5g}" + (f" ± {result.std[n]:.2g}" if result.std[n] else
                                                   " (at bound)" if n in result.at_bound else " (not identifiable)")
             for n in result.free]
    fig.suptitle("fit: " + ", ".join(lines), fontsize=9)
    save_figure(fig, path)


def _imu_panels(axes, data1, params, traj, bias, arm) -> None:
    """Yaw rate and body acceleration, measured (dots) against the fitted model, both with
    the fitted biases removed."""
    real = data1.imu_w[0].any(axis=-1)
    idx, frac = data1.imu_idx[0][real], data1.imu_frac[0][real]
    ti = data1.t0 + (idx + frac) * data1.dt
    model = np.asarray(imu_prediction(params, traj, data1.torques[0], idx, frac, np.zeros(3), arm))
    meas = data1.imu_val[0][real] - np.asarray(bias)
    used = data1.imu_w[0][real].any(axis=0)
    ax = axes[0]
    ax.plot(ti, meas[:, 0], ".", ms=1, color="0.5", label="gyro" if used[0] else "gyro (not fitted)")
    ax.plot(ti, model[:, 0], color="C0", lw=0.8, label="fitted psi'")
    ax.set_xlabel("t [s]"); ax.set_ylabel("yaw rate [rad/s]"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
    ax = axes[1]
    for j, axis in ((1, "x"), (2, "y")):
        ax.plot(ti, meas[:, j], ".", ms=1, color=f"C{j + 1}", alpha=0.3, label=f"accelerometer {axis}")
        ax.plot(ti, model[:, j], color=f"C{j + 1}", lw=0.8, label=f"fitted {axis}")
    ax.set_xlabel("t [s]"); ax.set_ylabel("body acceleration [m/s^2]"); ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)


def plot_calibration(run: mj.RunLog, result, window: float, path) -> None:
    """Measured path with the fitted wheel odometry of every window, and the residuals."""
    import jax.numpy as jnp

    from .calibrate import _window_residuals, prepare_calibration

    plt = _pyplot()
    data = prepare_calibration(run, window)
    names = result.free
    scales = tuple(result.estimates[n] for n in names)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    ax = axes[0]
    ax.plot(run.pose.values[:, 0], run.pose.values[:, 1], ".", ms=1.2, color="0.6", label="measured pose")
    resid = []
    for w, x0 in enumerate(result.initial_states):
        meas = (data.pose_idx[w], data.pose_frac[w], data.pose_val[w], data.pose_w[w], np.ones_like(data.robust[w]))
        # Residuals at z = 0 with the estimates as scales: the fitted odometry.
        r = np.asarray(_window_residuals(jnp.zeros(len(names)), jnp.asarray(x0), jnp.asarray(data.dphi[w]), meas,
                                         {"xy": 1.0, "psi": 1.0}, scales, names)).reshape(-1, 3)
        real = data.pose_w[w] > 0
        pred = data.pose_val[w][real] + r[real]
        ax.plot(pred[:, 0], pred[:, 1], lw=1.0, color=f"C{w % 10}")
        resid.append(r[real])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.grid(alpha=0.3)
    ax.set_title(f"wheel odometry per {window:g} s window (colours) on the measured path")
    ax.legend(fontsize=8)
    ax = axes[1]
    r = np.concatenate(resid)
    ax.plot(r[:, 2] * 1e3, lw=0.5, color="C2", label="psi [mrad]")
    ax.plot(r[:, 0] * 1e3, lw=0.5, color="C0", label="x [mm]")
    ax.plot(r[:, 1] * 1e3, lw=0.5, color="C1", label="y [mm]")
    lim = 10 * max(result.residual_rms["pose_xy_m"] * 1e3, result.residual_rms["pose_psi_rad"] * 1e3)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("pose sample (windows in order)"); ax.set_ylabel("odometry - measured (spikes clipped)")
    ax.legend(fontsize=8); ax.grid(alpha=0.3)
    fig.suptitle("calibration: " + ", ".join(
        f"{n} = {result.estimates[n]:.5g}" + (f" ± {result.std[n]:.2g}" if result.std[n] else " (not identifiable)")
        for n in names), fontsize=9)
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
    plt = _pyplot()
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
        ax.plot(e[:, 0], e[:, 1], color="C3", lw=1.5,
                label=f"covariance ellipse of the spread, 2.45 sigma\n(95% of a normal spread{held};\n"
                      "not a confidence region of the mean)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.grid(alpha=0.3); ax.legend(fontsize=8)
    ax.set_title(f"where {result.n:,} variants end up")
    ax = axes[1]
    lo, mid, hi = result.band_paths()
    ax.fill(np.concatenate([lo[:, 0], hi[::-1, 0]]), np.concatenate([lo[:, 1], hi[::-1, 1]]), color="C3",
            alpha=0.18, lw=0, label=f"band of the paths: 5-95% of the {result.n:,} variants'\n"
                                    "sideways offsets from the nominal path")
    for p in result.sample_paths[:100]:
        ax.plot(p[:, 0], p[:, 1], color="0.6", lw=0.4, alpha=0.6)
    ax.plot(mid[:, 0], mid[:, 1], color="C3", lw=0.8, ls="--", label="median sideways offset")
    ax.plot(result.nominal_path[:, 0], result.nominal_path[:, 1], color="k", lw=1.5, label="nominal path")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.grid(alpha=0.3); ax.legend(fontsize=8)
    ax.set_title(f"paths (grey: the first {min(100, len(result.sample_paths))} variants)")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def plot_sensitivities(sens, path, title: str = "") -> None:
    """Normalised sensitivity curves over time, one panel per output group, and the ranking."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    groups = [("x, y (position)", [0, 1]), ("psi (heading)", [2]), ("wheel angles", [3, 4, 5, 6])]
    ranking = sens.ranking()
    order = [n for n, _ in ranking]
    for ax, (label, cols) in zip(axes.ravel()[:3], groups):
        for k, n in enumerate(order):
            j = sens.names.index(n)
            curve = np.sqrt(np.sum(sens.normalised[:, cols, j] ** 2, axis=1))
            ax.plot(sens.time, curve, lw=1.0, color=f"C{k % 10}", ls="-" if k < 10 else "--", label=n)
        ax.set_yscale("symlog", linthresh=1e-4)
        ax.set_xlabel("t [s]"); ax.set_ylabel("|normalised sensitivity|")
        ax.set_title(label); ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    ax = axes[1, 1]
    names, scores = zip(*ranking)
    ax.barh(range(len(names)), scores, color="C0")
    ax.set_yticks(range(len(names)), names)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("RMS normalised sensitivity (relative change per relative change)")
    ax.set_title("ranking: what the run's data see most and least"); ax.grid(alpha=0.3, axis="x")
    fig.suptitle(f"sensitivities of pose and wheel angles ({title})", fontsize=10)
    save_figure(fig, path)


def plot_sweep(res, path, title: str = "") -> None:
    """Line plots of every metric over a 1-D sweep, heat maps over a 2-D one."""
    plt = _pyplot()
    names = list(res.metrics)
    cols = 4
    rows = int(np.ceil(len(names) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.4 * rows), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        v = res.metrics[name]
        if len(res.names) == 1:
            ax.plot(res.axes[0], v, color="C0")
            ax.set_xlabel(res.names[0]); ax.grid(alpha=0.3)
        else:
            x, y = res.axes
            im = ax.pcolormesh(y, x, v, shading="nearest", cmap="viridis")
            fig.colorbar(im, ax=ax)
            ax.set_xlabel(res.names[1]); ax.set_ylabel(res.names[0])
        ax.set_title(name, fontsize=9)
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(f"sweep of {' x '.join(res.names)} ({title})", fontsize=10)
    save_figure(fig, path)


def plot_design(design, path) -> None:
    """The designed torque programme, its path in the arena, and the predicted precision."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ax = axes[0]
    for j in range(4):
        ax.plot(design.time, design.torques[:, j], lw=0.8, label=f"M{j + 1} {mj.WHEEL_NAMES[j]}")
    ax.set_xlabel("t [s]"); ax.set_ylabel("torque [N m]"); ax.legend(fontsize=7); ax.grid(alpha=0.3)
    ax.set_title("designed programme")
    ax = axes[1]
    ax.plot(design.path[:, 0], design.path[:, 1], color="C0")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.grid(alpha=0.3); ax.set_title("its path")
    ax = axes[2]
    names = list(design.free)
    x = np.arange(len(names))
    ax.bar(x - 0.2, [design.initial_crb[n] / abs(design.crb[n] or 1) for n in names], 0.4, label="start / designed")
    ax.set_xticks(x, names)
    ax.set_yscale("log")
    ax.set_ylabel("predicted std: starting / designed programme"); ax.grid(alpha=0.3, axis="y")
    ax.set_title(f"log det F {design.initial_log_det:.1f} -> {design.log_det:.1f}")
    save_figure(fig, path)
