"""``mecanum-jax sensitivity``: how strongly each parameter moves the trajectory."""

from __future__ import annotations

from ._common import (
    UserError,
    add_drive_options,
    add_quiet,
    check_outputs,
    examples,
    free_names,
    study_drive,
    write_csv,
    write_npz,
)

HELP = "derivatives of the trajectory with respect to every parameter, ranked"
DESCRIPTION = """\
Forward-mode derivatives of the pose and the wheel angles along a run with respect to
each parameter, raw (output units per parameter unit) and normalised (relative change per
relative change, against each output's RMS), and a ranking of the parameters by the RMS of
their normalised curves: a parameter at the bottom is one such a run hardly shows.

The run: a paper scenario (--scenario) or a recording's torques from its first pose (--run).
Parameters: --rho1/--rho2 > --params > the run's metadata > the NEXUS defaults."""
EPILOG = examples(
    "mecanum-jax sensitivity --scenario complex --plot sens.png",
    "mecanum-jax sensitivity --run run.mcap --params robot.toml --free m0,J0,rho1 --csv sens.csv",
    "mecanum-jax sensitivity --scenario forward-right --keep-wheelbase --out sens.npz",
)


def add_parser(subparsers):
    p = subparsers.add_parser("sensitivity", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    add_drive_options(p)
    p.add_argument("--free", metavar="NAMES", help="comma-separated parameters (default: all fifteen)")
    p.add_argument(
        "--keep-wheelbase",
        action="store_true",
        help="differentiate rho1 with rho1 + rho2 held (a centre-of-mass shift) instead of with rho2 held",
    )
    p.add_argument(
        "--out",
        metavar="PATH",
        help="write .npz: the raw and normalised curves (default: not written)",
    )
    p.add_argument(
        "--csv",
        metavar="PATH",
        help="write the raw curves as CSV (t, then dOUTPUT/dPARAMETER columns)",
    )
    p.add_argument("--plot", metavar="PATH", help="write an image of the normalised curves")
    add_quiet(p)
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import sys

    import numpy as np

    import mecanum_jax as mj

    from ..studies.sensitivity import OUTPUT_NAMES, ZERO_SCORE, trajectory_sensitivities

    check_outputs(args, ("out", "csv", "plot"), [args.run, args.params])
    scenario, params, _, what = study_drive(args)
    names = free_names(args, None)
    if not args.quiet:
        print(
            f"sensitivity: forward-mode derivatives over {len(scenario.torques)} steps (compiling first) ...",
            file=sys.stderr,
            flush=True,
        )
    try:
        with mj.CompileClock() as clock:
            sens = trajectory_sensitivities(
                params,
                scenario.torques,
                scenario.dt,
                scenario.initial_state(),
                names=names,
                keep_wheelbase=args.keep_wheelbase,
            )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if not args.quiet:
        print(f"sensitivity: done in {clock.summary()}", file=sys.stderr, flush=True)
    print(f"sensitivity of pose and wheel angles over {sens.time[-1]:.2f} s ({what})")
    print(f"{'rank':>4}  {'parameter':<10} {'value':>12} {'normalised RMS':>15}   largest in")
    for i, (n, score) in enumerate(sens.ranking(), 1):
        j = sens.names.index(n)
        note = (
            "   (value 0: normalised is 0 by definition; see the raw curves)"
            if sens.values[j] == 0
            else f"   (zero: at most {ZERO_SCORE:g} of the largest, rounding; the run does not excite it)"
            if not score
            else ""
        )
        print(
            f"{i:>4}  {n:<10} {sens.values[j]:>12.6g} {score:>15.4g}   {sens.largest_output(n) if score else '-'}{note}"
        )
    if args.out:
        write_npz(
            args.out,
            time=sens.time,
            names=np.array(sens.names),
            values=sens.values,
            outputs=sens.outputs,
            output_names=np.array(OUTPUT_NAMES),
            raw=sens.raw,
            normalised=sens.normalised,
        )
    if args.csv:
        header = ["t"] + [f"d{o}/d{n}" for o in OUTPUT_NAMES for n in sens.names]
        write_csv(args.csv, header, np.column_stack([sens.time, sens.raw.reshape(len(sens.time), -1)]))
    if args.plot:
        from ..report.plots import plot_sensitivities

        plot_sensitivities(sens, args.plot, title=what)
        print(f"wrote {args.plot}")
    return 0
