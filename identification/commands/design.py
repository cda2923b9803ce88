"""``mecanum-jax design``: a torque programme that makes chosen parameters identifiable."""

from __future__ import annotations

from ._common import (
    DEFAULT_FREE_TEXT,
    UserError,
    add_quiet,
    add_rho_options,
    check_outputs,
    compile_note,
    examples,
    free_names,
    resolve_params,
    write_csv,
    write_npz,
)

HELP = "a torque programme that makes chosen parameters identifiable (D-optimal)"
DESCRIPTION = """\
Design a torque programme (a multisine per wheel through a smooth saturation, so that every
programme respects --max-torque) that maximises the information the run's pose and wheel
angles carry about the chosen parameters (D-optimal: the log-determinant of their Fisher
information), while the path stays inside the square arena and below --max-speed.  Prints
the predicted standard errors (Cramer-Rao bound) before and after; optionally writes the
programme as arrays, as CSV, and as a recording for `ros2 bag play` to an effort controller.

Parameters (the vehicle the design expects): --rho1/--rho2 > --params > the NEXUS defaults."""
EPILOG = examples(
    "mecanum-jax design --free m0,J0,rho1 --duration 20 --csv programme.csv --plot design.png",
    "mecanum-jax design --params robot.toml --arena 1.5 --max-torque 0.5 --out-bag programme",
    "ros2 bag play programme    # then record the run and: mecanum-jax fit RECORDED_BAG",
)


def add_parser(subparsers):
    p = subparsers.add_parser("design", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument(
        "--params",
        metavar="TOML",
        help="the vehicle's (expected) parameters (default: the NEXUS values)",
    )
    add_rho_options(p)
    p.add_argument(
        "--free",
        metavar="NAMES",
        help=f"parameters to make identifiable (default: {DEFAULT_FREE_TEXT})",
    )
    p.add_argument("--duration", type=float, default=10.0, metavar="SECONDS", help="length of the run [s]")
    p.add_argument("--max-torque", type=float, default=0.9, metavar="NM", help="torque limit per wheel [N m]")
    p.add_argument(
        "--arena",
        type=float,
        default=2.0,
        metavar="METRES",
        help="half-width of the square arena around the start [m]",
    )
    p.add_argument("--max-speed", type=float, default=1.5, metavar="M_PER_S", help="speed limit [m/s]")
    p.add_argument(
        "--iterations",
        type=int,
        default=150,
        metavar="N",
        help="Adam steps of the optimisation (gradients through the simulator)",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="seed of the starting programme")
    p.add_argument(
        "--out",
        metavar="PATH",
        help="write .npz: torques, path, predicted standard errors (default: not written)",
    )
    p.add_argument("--csv", metavar="PATH", help="write the torque programme as CSV (t, M1..M4)")
    p.add_argument(
        "--out-bag",
        metavar="PATH",
        help="write the programme as a recording for `ros2 bag play`: a rosbag2 folder "
        "(PATH/PATH_0.mcap and metadata.yaml) or PATH.mcap, holding "
        "std_msgs/msg/Float64MultiArray commands [N m] on --command-topic at the "
        "programme's rate, entries in the wheel order front_left, front_right, "
        "rear_left, rear_right (list the wheel joints in that order in the effort "
        "controller's joints parameter), then one command of zeros",
    )
    p.add_argument(
        "--command-topic",
        default="/effort_controller/commands",
        metavar="TOPIC",
        help="topic of --out-bag's commands: ros2_control's effort controller",
    )
    p.add_argument("--plot", metavar="PATH", help="write an image of the programme and its path")
    add_quiet(p)
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import numpy as np

    import mecanum_jax as mj
    from mecanum_jax.logs import check_save_path

    from ..design import check_command_topic, design_experiment, save_programme
    from ..problem import DEFAULT_FREE

    check_outputs(args, ("out", "csv", "plot", "out_bag"), [args.params])
    for name in ("duration", "arena", "max_torque", "max_speed"):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive")
    # Checked before the optimisation, which takes minutes: a ROS 2 topic name, a writable bag.
    try:
        check_command_topic(args.command_topic)
    except ValueError as exc:
        raise UserError(f"--command-topic {exc}") from None
    if args.out_bag:
        try:
            check_save_path(args.out_bag)
        except (ValueError, FileExistsError) as exc:
            raise UserError(f"--out-bag {exc}") from None
    params, _ = resolve_params(args)
    free = free_names(args, DEFAULT_FREE)
    try:
        with mj.CompileClock() as clock:
            d = design_experiment(
                params,
                free=free,
                duration=args.duration,
                m_max=args.max_torque,
                arena=args.arena,
                max_speed=args.max_speed,
                iterations=args.iterations,
                seed=args.seed,
                progress=not args.quiet,
            )
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print_design(d, args, compile_note(clock.to_dict()))
    if args.out:
        write_npz(
            args.out,
            time=d.time,
            torques=d.torques,
            path=d.path,
            free=np.array(d.free),
            crb=np.array([d.crb[n] for n in d.free]),
        )
    if args.csv:
        write_csv(args.csv, ["t", "M1", "M2", "M3", "M4"], np.column_stack([d.time, d.torques]))
    if args.out_bag:
        try:
            save_programme(args.out_bag, d, topic=args.command_topic, params=params)
        except (ValueError, OSError) as exc:
            raise UserError(f"--out-bag {exc}") from None
        print(
            f"wrote {args.out_bag}: {len(d.time) + 1} std_msgs/msg/Float64MultiArray on "
            f"{args.command_topic} at {1 / float(d.time[1] - d.time[0]):g} Hz "
            "(front_left, front_right, rear_left, rear_right; "
            "the last one zeros); play it with `ros2 bag play`"
        )
    if args.plot:
        from ..report import plot_design

        plot_design(d, args.plot)
        print(f"wrote {args.plot}")
    return 0


def print_design(d, args, timing: str = "") -> None:
    print(
        f"D-optimal multisine programme, {args.duration:g} s, |M| <= {args.max_torque:g} N m, "
        f"arena +-{args.arena:g} m ({d.wall_time_s:.0f} s{timing})"
    )
    print(
        f"log det of the Fisher information: {d.initial_log_det:.2f} (starting programme) -> "
        f"{d.log_det:.2f}; "
        f"largest |x|, |y| {d.max_abs_position:.2f} m"
    )
    print(f"{'parameter':<10} {'predicted std (start)':>22} {'predicted std (designed)':>25}")
    for n in d.free:
        print(f"{n:<10} {d.initial_crb[n]:>22.3g} {d.crb[n]:>25.3g}")
