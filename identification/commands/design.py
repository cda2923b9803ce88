"""``mecanum-jax design``: a programme a real robot can run that makes chosen parameters
identifiable, within its limits for every plausible vehicle."""

from __future__ import annotations

import sys

from ._common import (
    DEFAULT_FREE_TEXT,
    DEFAULT_SOURCE,
    UserError,
    add_quiet,
    add_rho_options,
    check_outputs,
    compile_note,
    examples,
    free_names,
    load_log,
    resolve_params,
    write_csv,
    write_npz,
)

HELP = "a programme within the robot's limits that makes chosen parameters identifiable"
DESCRIPTION = """\
Design an experiment to run before the parameters are known.  The design is made over a
set of parameter draws around the vehicle's values (each moved by its --spread, and a few
random combinations; friction the vehicle file does not give is assumed, and said so): the
expected information about the chosen parameters (D-optimal, for the stated sensors) is
maximised with the path inside the square arena and below --max-speed at every draw, as
constraints (augmented Lagrangian), not penalties.

--loop closed (default): a body-velocity reference with the excitation in it, tracked by a
wheel-velocity PI loop (--kp, --ki) that corrects what the prior got wrong; written for a
velocity controller (--out-velocity-bag: wheel rates; --out-cmd-vel: Twist).  --loop open:
a torque programme for an effort controller, played as it is.  --out-bag writes torques
(the closed-loop design's at the prior) only where they keep every draw within the limits
open loop; otherwise it refuses and says why.

Prints the worst path and speed over the draws and the predicted standard errors for the
sensors (--like RUN: the rates and noise of a recording you have; or --sensor).  Exit 1
where no programme within the limits was found, or none reaches --require.

Parameters (the vehicle the design expects): --rho1/--rho2 > --params > the NEXUS defaults."""
EPILOG = examples(
    "mecanum-jax design --duration 20 --out-velocity-bag programme",
    "mecanum-jax design --params robot.toml --like earlier_run --arena 1.5 --require J0=1e-3",
    "mecanum-jax design --loop open --duration 5 --out-bag effort_programme",
    "ros2 bag play programme    # then record the run and: mecanum-jax fit RECORDED_BAG",
)
SENSOR_KEYS = ("pose_rate", "pose_noise", "heading_noise", "encoder_rate", "encoder_noise", "encoder_counts")


def add_parser(subparsers):
    p = subparsers.add_parser("design", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("--params", metavar="TOML", help="the vehicle's (expected) parameters (default: the NEXUS values)")
    add_rho_options(p)
    p.add_argument("--free", metavar="NAMES", help=f"parameters to make identifiable (default: {DEFAULT_FREE_TEXT})")
    p.add_argument("--duration", type=float, default=10.0, metavar="SECONDS", help="length of the run [s]")
    p.add_argument(
        "--loop",
        choices=("closed", "open"),
        default="closed",
        help="closed (default): a velocity programme tracked by the wheels' PI loops; open: a torque programme",
    )
    p.add_argument("--max-torque", type=float, default=0.9, metavar="NM", help="torque limit per wheel [N m]")
    p.add_argument(
        "--arena", type=float, default=2.0, metavar="METRES", help="half-width of the square arena around the start [m]"
    )
    p.add_argument("--max-speed", type=float, default=1.5, metavar="M_PER_S", help="speed limit [m/s]")
    p.add_argument(
        "--max-yaw-rate", type=float, default=2.0, metavar="RAD_PER_S", help="yaw-rate limit of the reference [rad/s]"
    )
    p.add_argument(
        "--kp", type=float, default=0.2, metavar="NM_S_PER_RAD", help="wheel velocity loop's proportional gain"
    )
    p.add_argument("--ki", type=float, default=1.0, metavar="NM_PER_RAD", help="wheel velocity loop's integral gain")
    p.add_argument(
        "--spread",
        action="append",
        default=None,
        metavar="NAME=VALUE",
        help="spread of a parameter about the prior: relative (0.15: x1.15 and /1.15), "
        "metres for rho1 (default: m0 0.15, J0 0.15, J1 0.3, b 0.5, tau_c 1, rho1 0.03)",
    )
    p.add_argument("--like", metavar="RUN", help="take the sensors' rates and noise from this recording")
    p.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help=f"state a sensor's rate [Hz] or noise [m, rad] ({', '.join(SENSOR_KEYS)}); over --like's",
    )
    p.add_argument(
        "--require",
        action="append",
        default=[],
        metavar="NAME=STD",
        help="refuse (exit 1) unless the predicted standard error of NAME is at most STD",
    )
    p.add_argument(
        "--iterations",
        type=int,
        default=150,
        metavar="N",
        help="Adam steps of the optimisation (gradients through the simulator)",
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="N", help="seed of the starting programme and the random draws"
    )
    p.add_argument("--out", metavar="PATH", help="write .npz: programme, path, predicted standard errors")
    p.add_argument("--csv", metavar="PATH", help="write the programme as CSV (t, M1..M4[, w1..w4, u1, u2, Omega])")
    p.add_argument(
        "--out-bag",
        metavar="PATH",
        help="write the torque programme as a recording for `ros2 bag play`: a rosbag2 folder "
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
    p.add_argument(
        "--out-velocity-bag",
        metavar="PATH",
        help="closed loop: the wheel-rate commands [rad/s] as Float64MultiArray on "
        "--velocity-topic (same order and layout as --out-bag)",
    )
    p.add_argument(
        "--velocity-topic",
        default="/velocity_controller/commands",
        metavar="TOPIC",
        help="topic of --out-velocity-bag: ros2_control's velocity controller",
    )
    p.add_argument(
        "--out-cmd-vel",
        metavar="PATH",
        help="closed loop: the body-velocity commands as geometry_msgs/msg/Twist on /cmd_vel "
        "(of the wheels' geometric centre)",
    )
    p.add_argument("--plot", metavar="PATH", help="write an image of the programme and its path")
    add_quiet(p)
    p.set_defaults(handler=run)
    return p


def _pairs(items, flag, keys=None) -> dict[str, float]:
    out = {}
    for item in items:
        for part in item.split(","):
            name, sep, value = part.partition("=")
            name = name.strip()
            try:
                number = float(value)
            except ValueError:
                number = float("nan")
            if not sep or not number == number:
                raise UserError(f"{flag} {part!r}: give NAME=NUMBER")
            if keys is not None and name not in keys:
                raise UserError(f"{flag}: unknown name {name!r}; choose from {', '.join(keys)}")
            out[name] = number
    return out


def _sensors(args):
    import dataclasses
    import math

    from ..studies.design import DesignSensors

    sensors = DesignSensors()
    if args.like:
        try:
            sensors = DesignSensors.from_run(load_log(args.like, args=None))
        except ValueError as exc:
            raise UserError(f"--like {args.like}: {exc}") from None
    stated = _pairs(args.sensor, "--sensor", SENSOR_KEYS)
    if "encoder_counts" in stated:
        stated["encoder_noise"] = 2 * math.pi / stated.pop("encoder_counts") / math.sqrt(12.0)
    try:
        return dataclasses.replace(sensors, **stated)
    except (ValueError, ZeroDivisionError) as exc:
        raise UserError(f"--sensor: {exc}") from None


def run(args) -> int:
    import numpy as np

    import mecanum_jax as mj
    from mecanum_jax.logs import check_save_path

    from ..fit.problem import DEFAULT_FREE
    from ..studies.design import (
        WheelPI,
        check_command_topic,
        design_experiment,
        save_programme,
        save_velocity_programme,
    )

    bags = ("out_bag", "out_velocity_bag", "out_cmd_vel")
    check_outputs(args, ("out", "csv", "plot", *bags), [args.params, args.like])
    for name in ("duration", "arena", "max_torque", "max_speed", "max_yaw_rate", "kp", "ki"):
        if not getattr(args, name) > 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive")
    if args.iterations < 1:
        raise UserError("--iterations must be at least 1")
    if args.loop == "open" and (args.out_velocity_bag or args.out_cmd_vel):
        raise UserError("--out-velocity-bag and --out-cmd-vel are the closed-loop design's; drop --loop open")
    # Checked before the optimisation, which takes minutes: ROS 2 topic names, writable bags.
    for flag, topic in (("--command-topic", args.command_topic), ("--velocity-topic", args.velocity_topic)):
        try:
            check_command_topic(topic)
        except ValueError as exc:
            raise UserError(f"{flag} {exc}") from None
    for attr in bags:
        if getattr(args, attr):
            try:
                check_save_path(getattr(args, attr))
            except (ValueError, FileExistsError) as exc:
                raise UserError(f"--{attr.replace('_', '-')} {exc}") from None
    params, sources = resolve_params(args)
    free = free_names(args, DEFAULT_FREE)
    spread = _pairs(args.spread or [], "--spread", mj.PARAM_NAMES)
    require = _pairs(args.require, "--require", free)
    sensors = _sensors(args)
    given = [n for n, s in sources.items() if s != DEFAULT_SOURCE]
    try:
        with mj.CompileClock() as clock:
            d = design_experiment(
                params,
                free=free,
                duration=args.duration,
                m_max=args.max_torque,
                arena=args.arena,
                max_speed=args.max_speed,
                max_yaw_rate=args.max_yaw_rate,
                loop=args.loop,
                pi=WheelPI(kp=args.kp, ki=args.ki),
                sensors=sensors,
                spread=spread,
                given=given,
                iterations=args.iterations,
                seed=args.seed,
                progress=not args.quiet,
            )
    except (ValueError, mj.ParameterError) as exc:
        raise UserError(str(exc)) from None
    print_design(d, args, compile_note(clock.to_dict()))
    label_p, reach, label_s, speed = d.worst_case
    if not d.feasible:
        hint = "" if args.loop == "closed" else "; the closed-loop design (--loop closed) corrects the drift"
        print(
            f"mecanum-jax design: no programme found that keeps every draw within the limits "
            f"(worst |x|, |y| {reach:.2f} m at {label_p}, top speed {speed:.2f} m/s at {label_s}; "
            f"arena +-{args.arena:g} m, {args.max_speed:g} m/s){hint}: nothing written",
            file=sys.stderr,
        )
        return 1
    short = {n: (d.crb[n], v) for n, v in require.items() if not d.crb[n] <= v}
    if short:
        text = ", ".join(f"{n} {got:.3g} > {want:.3g}" for n, (got, want) in short.items())
        print(
            f"mecanum-jax design: no programme within the limits reaches --require ({text}, predicted); "
            "a longer --duration, wider limits or better sensors may: nothing written",
            file=sys.stderr,
        )
        return 1
    if args.out_bag and not d.open_loop_holds():
        worst = max(d.open_loop_worst, key=lambda k: d.open_loop_worst[k][0])
        r, s = d.open_loop_worst[worst]
        print(
            f"mecanum-jax design: refusing --out-bag: the torque programme played open loop by an "
            f"effort controller takes the vehicle at {worst} to |x|, |y| {r:.2f} m and {s:.2f} m/s, outside "
            f"the limits; play the closed-loop design's --out-velocity-bag (or --out-cmd-vel) to a velocity "
            "controller instead: nothing written",
            file=sys.stderr,
        )
        return 1
    if args.out:
        arrays = dict(
            time=d.time,
            torques=d.torques,
            path=d.path,
            free=np.array(d.free),
            crb=np.array([d.crb[n] for n in d.free]),
        )
        if d.wheel_ref is not None and d.body_ref is not None:
            arrays.update(wheel_ref=d.wheel_ref, body_ref=d.body_ref)
        write_npz(args.out, **arrays)
    if args.csv:
        header, columns = ["t", "M1", "M2", "M3", "M4"], [d.time, d.torques]
        if d.wheel_ref is not None and d.body_ref is not None:
            header += ["w1", "w2", "w3", "w4", "u1", "u2", "Omega"]
            columns += [d.wheel_ref, d.body_ref]
        write_csv(args.csv, header, np.column_stack(columns))
    rate = 1 / float(d.time[1] - d.time[0])
    order = "(front_left, front_right, rear_left, rear_right; the last one zeros)"
    try:
        if args.out_bag:
            save_programme(args.out_bag, d, topic=args.command_topic, params=params)
            print(
                f"wrote {args.out_bag}: {len(d.time) + 1} std_msgs/msg/Float64MultiArray on "
                f"{args.command_topic} at {rate:g} Hz {order}; play it with `ros2 bag play`"
            )
        if args.out_velocity_bag:
            save_velocity_programme(args.out_velocity_bag, d, topic=args.velocity_topic, params=params)
            print(
                f"wrote {args.out_velocity_bag}: {len(d.time) + 1} std_msgs/msg/Float64MultiArray [rad/s] on "
                f"{args.velocity_topic} at {rate:g} Hz {order}; play it with `ros2 bag play`"
            )
        if args.out_cmd_vel:
            save_velocity_programme(args.out_cmd_vel, d, twist=True, params=params)
            print(f"wrote {args.out_cmd_vel}: {len(d.time) + 1} geometry_msgs/msg/Twist on /cmd_vel at {rate:g} Hz")
    except (ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    if args.plot:
        from ..report.plots import plot_design

        plot_design(d, args.plot)
        print(f"wrote {args.plot}")
    return 0


def print_design(d, args, timing: str = "") -> None:
    kind = "closed-loop velocity programme (wheel PI)" if d.loop == "closed" else "open-loop torque programme"
    print(
        f"D-optimal {kind}, {args.duration:g} s, |M| <= {args.max_torque:g} N m, "
        f"arena +-{args.arena:g} m, {args.max_speed:g} m/s, over {len(d.worst)} parameter draws "
        f"({d.wall_time_s:.0f} s{timing})"
    )
    if d.assumed:
        text = ", ".join(f"{n} = {v:g}" for n, v in d.assumed.items())
        print(f"note: the vehicle gives no {', '.join(d.assumed)}; the design assumed {text} (drawn x/4 about it)")
    s = d.sensors
    if s is not None:
        print(
            f"sensors: pose {s.pose_rate:g} Hz, {s.pose_noise:.2g} m, {s.heading_noise:.2g} rad; "
            f"encoders {s.encoder_rate:g} Hz, {s.encoder_noise:.2g} rad"
        )
    label_p, reach, label_s, speed = d.worst_case
    print(
        f"expected log det of the Fisher information: {d.initial_log_det:.2f} (starting programme) -> "
        f"{d.log_det:.2f}; worst over the draws: |x|, |y| {reach:.2f} m ({label_p}), speed {speed:.2f} m/s ({label_s})"
    )
    if d.loop == "closed" and d.open_loop_worst:
        worst = max(d.open_loop_worst, key=lambda k: d.open_loop_worst[k][0])
        r, sp = d.open_loop_worst[worst]
        print(f"its torques played open loop instead: |x|, |y| up to {r:.2f} m, {sp:.2f} m/s ({worst})")
    print(f"{'parameter':<10} {'predicted std (start)':>22} {'predicted std (designed)':>25}")
    for n in d.free:
        print(f"{n:<10} {d.initial_crb[n]:>22.3g} {d.crb[n]:>25.3g}")
