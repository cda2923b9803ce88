"""Where does the robot end up as the payload moves?  A sweep of the centre of mass.

    python examples/payload_sweep.py [OUT_DIR] [--scenario forward-right] [--points 41]

Runs the paper's ``forward-right`` ramp (2 s; any of ``mecanum_jax.SCENARIOS``) for the
NEXUS robot with its centre of mass ``rho1`` = 0.10 ... 0.30 m ahead of the rear axle
(``rho1 + rho2`` = 0.4 m held: the payload moves, the axles do not), and for every payload
position at three chassis masses (a 2-D grid, one batched computation), and reports per
grid point the final pose, how far it ends from the nominal (centred, 20 kg) vehicle's end
point, the largest and RMS deviation from the nominal path and the peak speed.  Writes
``OUT_DIR/sweep.csv`` (one row per grid point) and ``OUT_DIR/sweep.png``.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import mecanum_jax as mj
from identification import run_sweep

mj.enable_x64()  # float64, as the command line computes (the fits need it)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", help="output folder (default: a new temporary folder)")
    parser.add_argument("--scenario", default="forward-right", choices=mj.SCENARIOS)
    parser.add_argument("--points", type=int, default=41, help="payload positions")
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="sweep-"))
    out.mkdir(parents=True, exist_ok=True)

    base = mj.nexus_params()  # rho1 = rho2 = 0.2 m: centred
    scenario = mj.paper_scenario(args.scenario)
    rho1 = np.linspace(0.10, 0.30, args.points)
    m0 = np.array([18.0, 20.0, 22.0])
    sweep = run_sweep(base, [("rho1", rho1), ("m0", m0)], scenario.torques, scenario.dt)

    offset = sweep.metrics["final_offset"]  # (points, 3) [m]
    print(f"{scenario.name} ({scenario.duration:g} s), {offset.size} grid points in {sweep.wall_time_s:.1f} s")
    print(
        f"{'rho1 [m]':>9} "
        + " ".join(f"{'offset, m0=' + format(m, 'g'):>15}" for m in m0)
        + f" {'final psi [rad]':>16}"
    )
    for i in range(0, len(rho1), max(1, len(rho1) // 10)):
        print(
            f"{rho1[i]:>9.3f} "
            + " ".join(f"{offset[i, j]:>13.4f} m" for j in range(len(m0)))
            + f" {sweep.metrics['final_psi'][i, 1]:>16.4f}"
        )
    worst = np.unravel_index(np.argmax(offset), offset.shape)
    print(f"largest offset {offset[worst]:.3f} m at rho1 = {rho1[worst[0]]:.3f} m, m0 = {m0[worst[1]]:g} kg")

    header, rows = sweep.rows()
    np.savetxt(out / "sweep.csv", rows, delimiter=",", header=",".join(header), comments="", fmt="%.9g")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), layout="constrained")
    for j, m in enumerate(m0):
        ax.plot(rho1, offset[:, j] * 100, label=f"m0 = {m:g} kg")
    ax.axvline(0.2, color="0.6", lw=0.8, ls="--")
    ax.set(
        xlabel="rho1 [m] (from the rear axle to the centre of mass)",
        ylabel="end point offset [cm]",
        title=f"{scenario.name}: offset from the centred 20 kg robot",
    )
    ax.legend()
    fig.savefig(out / "sweep.png", dpi=120)
    print(f"wrote {out / 'sweep.csv'} and {out / 'sweep.png'}")


if __name__ == "__main__":
    main()
