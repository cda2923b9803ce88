"""``mecanum-jax sweep``: a 1-D or 2-D parameter grid, run as one batched computation."""

from __future__ import annotations

from ..studies import distributed
from ._common import (
    UserError,
    add_drive_options,
    add_quiet,
    check_outputs,
    examples,
    join_processes,
    study_drive,
    write_csv,
    write_npz,
)

HELP = "1-D or 2-D parameter grid as one batched computation"
DESCRIPTION = """\
Run the model at every point of a grid over one or two parameters (the others fixed) and
report, per point, where the run ends and how far its path strays from the nominal run
(final x, y, psi, final offset, largest and RMS deviation, peak speed), and with --fit-cost
the fit's cost against the recording --run.  All points are one batched computation,
--chunk-size at a time.  A swept rho1 (or rho2) keeps rho1 + rho2.

The run: a paper scenario (--scenario) or a recording's torques from its first pose (--run).
Parameters: the swept values > --rho1/--rho2 > --params > the run's metadata > the NEXUS
defaults.

Several processes (hosts) share a sweep with --coordinator, --num-processes and
--process-id on each (or, under srun, SLURM's environment): the same outputs, bit for bit,
written by process 0."""
EPILOG = examples(
    "mecanum-jax sweep --scenario forward --param m0=15:25:11 --csv sweep.csv",
    "mecanum-jax sweep --scenario complex --param rho1=0.1:0.3:41 --param m0=15:25:21 --plot s.png",
    "mecanum-jax sweep --run run.mcap --param J0=0.3:0.7:41 --fit-cost --out sweep.npz",
)


def add_parser(subparsers):
    p = subparsers.add_parser("sweep", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    add_drive_options(p)
    p.add_argument(
        "--param",
        action="append",
        required=True,
        metavar="NAME=LOW:HIGH:N",
        help="a swept parameter, N values from LOW to HIGH (once for a line, twice for a grid)",
    )
    p.add_argument(
        "--fit-cost",
        action="store_true",
        help="also the fit's single-shooting cost against the recording --run at each point",
    )
    p.add_argument(
        "--chunk-size",
        type=int,
        default=4096,
        metavar="N",
        help="grid points per compiled call (bounds the memory)",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        help="write .npz: the axes and every metric on the grid (default: not written)",
    )
    p.add_argument("--csv", metavar="PATH", help="write CSV: one row per grid point")
    p.add_argument("--plot", metavar="PATH", help="write an image (lines for 1-D, heat maps for 2-D)")
    add_quiet(p)
    distributed.add_arguments(p)
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import numpy as np

    from mecanum_jax import ParameterError

    from ..studies.sensitivity import parse_axis, run_sweep

    check_outputs(args, ("out", "csv", "plot"), [args.run, args.params])
    try:
        axes = [parse_axis(text) for text in args.param]
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.fit_cost and args.run is None:
        raise UserError("--fit-cost compares with a recording: give --run RUN.mcap")
    procs, code = join_processes(args)  # distributed: join the other processes
    if code is not None:  # distributed: this process watched the one that ran the sweep
        return code
    scenario, params, run_log, what = study_drive(args)
    try:
        res = run_sweep(
            params,
            axes,
            scenario.torques,
            scenario.dt,
            scenario.initial_state(),
            fit_run=run_log if args.fit_cost else None,
            chunk_size=args.chunk_size,
            progress=not args.quiet,
            processes=procs,
        )
    except (ParameterError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    print_sweep(res, what)
    header, rows = res.rows()
    if args.out:
        write_npz(
            args.out,
            names=np.array(res.names),
            **{f"axis_{n}": a for n, a in zip(res.names, res.axes)},
            **res.metrics,
        )
    if args.csv:
        write_csv(args.csv, header, rows)
    if args.plot:
        from ..report.plots import plot_sweep

        plot_sweep(res, args.plot, title=what)
        print(f"wrote {args.plot}")
    return 0


#: Rows of a sweep printed at most (evenly spaced over the grid; all of them go to --csv).
SHOWN_ROWS = 12


def print_sweep(res, what: str) -> None:
    import numpy as np

    header, rows = res.rows()
    print(f"sweep of {' x '.join(res.names)}: {len(rows)} runs ({what}) in {res.wall_time_s:.2f} s")
    show = rows if len(rows) <= SHOWN_ROWS else rows[np.linspace(0, len(rows) - 1, SHOWN_ROWS).astype(int)]
    print("  ".join(f"{h:>13}" for h in header))
    for row in show:
        print("  ".join(f"{v:>13.6g}" for v in row))
    if len(rows) > SHOWN_ROWS:
        print(f"({len(rows)} rows; all of them in --csv / --out)")
