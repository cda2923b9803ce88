"""``mecanum-jax simulate``: one of the paper's scenarios, written as arrays or as a log."""

from __future__ import annotations

import math
from pathlib import Path

from ._common import (
    FIT_STEP,
    SCENARIOS_TEXT,
    UserError,
    add_rho_options,
    check_outputs,
    examples,
    resolve_params,
    write_npz,
)

HELP = "simulate one of the paper's scenarios"
DESCRIPTION = """\
Simulate one of the torque programmes of the paper's section 3 (ramp torques for the
standard motions, or the complex sequence) from rest at the origin, print where the
vehicle ends, and optionally write the run (.npz arrays, or a .mcap ROS 2 log with
simulated sensors that `fit` and `calibrate` read) and a plot.

Parameters: --rho1/--rho2 over --params over the NEXUS defaults."""
EPILOG = examples(
    "mecanum-jax simulate --scenario forward-right --rho1 0.15 --plot path.png",
    "mecanum-jax simulate --scenario complex --noise realistic --out run.mcap   # for fit",
    "mecanum-jax simulate --scenario left --params robot.toml --dt 0.02 --out left.npz",
)

#: The arrays of a trajectory that an .npz output holds.
NPZ_FIELDS = ("time", "pose", "velocity", "body_velocity", "wheel_angles", "wheel_rates")


def add_parser(subparsers):
    p = subparsers.add_parser("simulate", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--scenario", required=True, metavar="NAME", help=f"the torque programme: {SCENARIOS_TEXT}")
    add_rho_options(p)
    p.add_argument(
        "--params",
        metavar="TOML",
        help="vehicle parameters ([vehicle] table or top-level keys; default: the NEXUS values)",
    )
    p.add_argument(
        "--dt",
        type=float,
        default=0.01,
        metavar="SECONDS",
        help="sample interval of the torques and the output [s]",
    )
    p.add_argument(
        "--substeps",
        type=int,
        default=None,
        metavar="N",
        help="RK4 steps per sample (default: as many as make steps of 1 ms or less, the fit's step)",
    )
    p.add_argument(
        "--model",
        choices=["body", "inertial", "holonomized"],
        default="body",
        help="equations: the non-holonomic body form, its inertial form (2.43)-(2.45), or the holonomized model",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        help="write the run: .npz arrays or .mcap ROS 2 log (default: not written)",
    )
    p.add_argument(
        "--noise",
        choices=["ideal", "realistic"],
        default="ideal",
        help="sensors of a .mcap output: exact samples, or the realistic rates, noise and biases",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the sensor noise of a .mcap output",
    )
    p.add_argument(
        "--plot",
        metavar="PATH",
        help="write an image of the path and the wheel angles (.png, .pdf, .svg, ...)",
    )
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import numpy as np

    import mecanum_jax as mj

    if args.scenario not in mj.SCENARIOS:
        raise UserError(f"--scenario: unknown {args.scenario!r}; choose from {', '.join(mj.SCENARIOS)}")
    if args.dt <= 0:
        raise UserError(f"--dt must be positive, got {args.dt}")
    substeps = args.substeps
    if substeps is None:
        # The fit's internal step (1 ms) or finer, so that simulate-then-fit fits the
        # discretisation it was made with.
        substeps = max(1, math.ceil(args.dt / FIT_STEP - 1e-9))
    if substeps < 1:
        raise UserError(f"--substeps must be at least 1, got {substeps}")
    check_outputs(args, ("out", "plot"), [args.params])
    if args.out and Path(args.out).suffix not in (".npz", ".mcap"):
        raise UserError(f"--out {args.out}: use a .npz or .mcap file name")
    params, _ = resolve_params(args)
    try:
        scenario = mj.paper_scenario(args.scenario, dt=args.dt)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    model, form = ("holonomized", "body") if args.model == "holonomized" else ("nonholonomic", args.model)
    traj = mj.simulate(
        params,
        scenario.initial_state(),
        scenario.torques,
        scenario.dt,
        substeps=substeps,
        model=model,
        form=form,
    )
    final = np.asarray(traj.pose[-1])
    print(
        f"{scenario.name}: {scenario.duration:.2f} s, rho1 = {float(params.rho1):.4g} m, "
        f"rho2 = {float(params.rho2):.4g} m -> x = {final[0]:.4f} m, y = {final[1]:.4f} m, "
        f"psi = {final[2]:.4f} rad"
    )
    if args.out:
        if Path(args.out).suffix == ".mcap":
            log = mj.run_from_trajectory(
                traj,
                scenario.torques,
                params,
                noise=args.noise,
                seed=args.seed,
                description=scenario.description,
            )
            mj.save_run(args.out, log)
            print(f"wrote {args.out}")
        else:
            fields = {k: np.asarray(getattr(traj, k)) for k in NPZ_FIELDS}
            fields["torques"] = np.asarray(scenario.torques)
            for name, value in params.to_dict().items():
                fields[f"param_{name}"] = np.asarray(value)
            write_npz(args.out, **fields)
    if args.plot:
        from mecanum_jax.plotting import plot_trajectory

        plot_trajectory(
            traj,
            args.plot,
            title=f"{scenario.name} (rho1 = {float(params.rho1):.3g} m, rho2 = {float(params.rho2):.3g} m)",
        )
        print(f"wrote {args.plot}")
    return 0
