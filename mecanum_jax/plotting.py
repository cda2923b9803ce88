"""Plots of trajectories (matplotlib, imported only when a plot is asked for)."""

from __future__ import annotations

import os

import numpy as np

from ._atomic import atomic_path
from .kinematics import WHEEL_NAMES

__all__ = ["plot_trajectory", "pyplot", "save_figure"]


def pyplot():
    """matplotlib.pyplot on the Agg backend (no display needed), imported on first use."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_trajectory(trajectory, path: str | os.PathLike, title: str = "", n_arrows: int = 12):
    """Path of C with heading arrows, and the wheel angles over time, written to ``path``."""
    plt = pyplot()
    pose = np.asarray(trajectory.pose)
    time = np.asarray(trajectory.time)
    phi = np.asarray(trajectory.wheel_angles)
    fig, (ax_path, ax_phi) = plt.subplots(1, 2, figsize=(11, 4.8))
    ax_path.plot(pose[:, 0], pose[:, 1], color="C0", label="path of C")
    span = max(np.ptp(pose[:, 0]), np.ptp(pose[:, 1]), 0.1)
    idx = np.linspace(0, len(pose) - 1, n_arrows).round().astype(int)
    ax_path.quiver(
        pose[idx, 0],
        pose[idx, 1],
        np.cos(pose[idx, 2]),
        np.sin(pose[idx, 2]),
        angles="xy",
        scale_units="xy",
        scale=1 / (0.08 * span),
        color="C3",
        width=0.004,
        label="heading",
    )
    ax_path.plot(pose[0, 0], pose[0, 1], "ko", ms=4, label="start")
    ax_path.set_aspect("equal", adjustable="datalim")
    ax_path.set_xlabel("x [m]")
    ax_path.set_ylabel("y [m]")
    ax_path.legend(loc="best", fontsize=8)
    ax_path.grid(alpha=0.3)
    for i, name in enumerate(WHEEL_NAMES):
        ax_phi.plot(time, phi[:, i], label=f"phi{i + 1} ({name})")
    ax_phi.set_xlabel("t [s]")
    ax_phi.set_ylabel("wheel angle [rad]")
    ax_phi.legend(fontsize=8)
    ax_phi.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=110)


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> None:
    """Lay out, write atomically (temporary file, then rename) and close a figure.  A
    figure that has a layout engine of its own (``fig.set_layout_engine``) keeps it."""
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi)
    pyplot().close(fig)
