"""Plots of a fit: measured and fitted paths, headings, wheel angles and residuals."""

from __future__ import annotations

import numpy as np

import mecanum_jax as mj
from mecanum_jax._atomic import atomic_path
from mecanum_jax.plotting import _pyplot

from .problem import Transform, prepare_single


def fitted_trajectory(run: mj.RunLog, result, base: mj.Params, dt: float, segment: float = 2.0,
                      index: int = 0):
    """Simulate the fitted model from run ``index``'s fitted initial state over the span
    the fit used (``dt`` and ``segment`` as in the fit)."""
    transform = Transform(base, result.free)
    z = transform.z_of(result.estimates)
    data1 = prepare_single(run, dt=dt, segment=segment)
    x0 = result.initial_states[index]
    traj = mj.simulate(transform.params(np.asarray(z)), mj.State(x0[:3], x0[3:6], x0[6:]),
                       data1.torques[0], dt)
    return data1.t0 + np.asarray(traj.time), traj


def plot_fit(run: mj.RunLog, result, base: mj.Params, dt: float, path, segment: float = 2.0,
             index: int = 0) -> None:
    """Four panels for run ``index`` of a fit: paths, headings, wheel angles, residuals."""
    plt = _pyplot()
    t, traj = fitted_trajectory(run, result, base, dt, segment, index)
    pose = np.asarray(traj.pose)
    phi = np.asarray(traj.wheel_angles)
    keep = (run.pose.t >= t[0]) & (run.pose.t <= t[-1])
    tm, pm = run.pose.t[keep], run.pose.values[keep]
    fit_at = np.column_stack([np.interp(tm, t, pose[:, j]) for j in range(3)])
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    ax = axes[0, 0]
    ax.plot(pm[:, 0], pm[:, 1], ".", ms=1.5, color="0.5", label="measured (mocap)")
    ax.plot(pose[:, 0], pose[:, 1], color="C0", lw=1.2, label="fitted model")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]"); ax.set_ylabel("y [m]"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
    ax.set_title("path of C")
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
    ax.plot(tm, res[:, 0] * 1e3, lw=0.5, label="x [mm]")
    ax.plot(tm, res[:, 1] * 1e3, lw=0.5, label="y [mm]")
    ax.plot(tm, np.angle(np.exp(1j * res[:, 2])) * 1e3, lw=0.5, label="psi [mrad]")
    ax.set_xlabel("t [s]"); ax.set_ylabel("measured - fitted"); ax.legend(fontsize=8); ax.grid(alpha=0.3)
    lines = [f"{n} = {result.estimates[n]:.5g}" + (f" ± {result.std[n]:.2g}" if result.std[n] else " (not identifiable)")
             for n in result.free]
    fig.suptitle("fit: " + ", ".join(lines), fontsize=9)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
