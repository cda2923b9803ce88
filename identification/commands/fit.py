"""``mecanum-jax fit``: identify the vehicle's parameters from recorded runs."""

from __future__ import annotations

import shlex
import sys

from ._common import (
    DEFAULT_FREE_TEXT,
    FIT_ITERATIONS,
    FIT_STEP,
    PARAM_NAMES_TEXT,
    PRECEDENCE,
    UserError,
    add_log_options,
    add_quiet,
    check_output,
    check_outputs,
    compile_note,
    examples,
    free_names,
    load_log,
    log_error,
    log_options,
    log_spec,
    plot_paths,
    print_estimates,
    resolve_params,
    vehicle_mounting,
    write_json,
)

HELP = "identify parameters (mass, inertias, centre of mass, friction) from recorded runs"
DESCRIPTION = f"""\
Fit the free parameters of the vehicle model to one or more recorded runs (wheel torques,
wheel angles, pose, and an IMU where there is one; shared parameters, one start state per
run): multiple shooting over segments first, then single shooting over each whole run
where that fits every stream as well.  Prints estimates, standard errors and 95%
intervals (robust ones where the residuals say the model misses something, with a
model-form share where it cannot follow the whole run), the value and
origin of every fixed parameter, and residual levels.  Exit code 0 for a result, 1 when
it does not converge (the numbers are then not a result) or when the model cannot follow
the run at all (wheels that slip: one line, no result), 2 for a usage or input error (one
line naming it).

Fixed values and starting points: {PRECEDENCE}
(the vehicle file is --vehicle; log metadata is the first run's mecanum_jax.vehicle)."""
EPILOG = examples(
    "mecanum-jax fit datasets/nexus_run.mcap",
    "mecanum-jax fit my_bag/ --vehicle robot.toml --free m0,J0,rho1 --out fit.json --plot fit.png",
    "mecanum-jax fit datasets/nexus_run.mcap --report fit.html   # one file for the lab notebook",
    "mecanum-jax fit run1.mcap run2.mcap --starts 8 --estimate-delay   # one fit of both runs",
)


def add_parser(subparsers):
    p = subparsers.add_parser("fit", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("runs", nargs="+", metavar="RUN", help=".mcap, .db3 or .bag file, or rosbag2 folder")
    p.add_argument(
        "--free",
        metavar="NAMES",
        help=f"comma-separated free parameters, of {PARAM_NAMES_TEXT} (default: {DEFAULT_FREE_TEXT})",
    )
    p.add_argument(
        "--vehicle",
        metavar="TOML",
        help="vehicle file: known constants and starting values, mounting, topics and wheels, "
        "over the log's metadata (default: none)",
    )
    p.add_argument(
        "--method",
        choices=["lm", "adam", "lbfgs"],
        default="lm",
        help="lm: Levenberg-Marquardt; adam, lbfgs: the optax alternatives (one start, no --estimate-delay, slower)",
    )
    p.add_argument(
        "--shooting",
        choices=["auto", "single", "multiple"],
        default="auto",
        help="what gives the answer: auto (segments, then single shooting only where it fits every "
        "stream as well), multiple (the segments), single (each whole run from its start)",
    )
    p.add_argument(
        "--roller-loss",
        choices=["check", "auto", "held"],
        default="check",
        help="check and auto free the rollers' rolling loss b_roller once where the model cannot predict the "
        "whole run, and how far each estimate moves goes into its interval (a model-form share); check "
        "(default): the estimates are those with b_roller held at the vehicle's value (0 unless set); auto: "
        "those with it free (b nearer the axle's own damping, m0 and J1 further out), each interval widened to "
        "hold the held one too; held: "
        "no check; --free ...,b_roller frees it throughout (no check)",
    )
    p.add_argument(
        "--kinematic-factors",
        choices=["auto", "held"],
        default="auto",
        help="auto (default): where the model cannot predict the whole run, the rollers' kinematic factors "
        "k_y and k_psi (those at 1 and not in --free) are freed, and stay free where the data support them "
        "(a likelihood-ratio test); held: held at 1 or at the vehicle file's values",
    )
    p.add_argument(
        "--segment",
        type=float,
        default=None,
        metavar="SECONDS",
        help="multiple-shooting segment length [s] (default: chosen from the data, starting at 1 s)",
    )
    p.add_argument(
        "--dt",
        type=float,
        default=FIT_STEP,
        metavar="SECONDS",
        help="internal integration step [s]",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=1,
        metavar="N",
        help="starting points fitted at once: the given start, then random ones that scale each "
        "free parameter (a typical value where it is 0) by a factor drawn log-uniformly from "
        "[1/2, 2] (rho1, as a share of rho1 + rho2, moves by as much in its logit); the one with "
        "the lowest cost is polished",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        metavar="N",
        help="seed of the random starting points of --starts",
    )
    p.add_argument(
        "--max-iter",
        type=int,
        default=FIT_ITERATIONS,
        metavar="N",
        help="most Levenberg-Marquardt iterations per stage (adam and lbfgs have budgets of their own)",
    )
    p.add_argument(
        "--delay",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="known delay from the torque stamps to their action [s], rounded to whole --dt steps",
    )
    p.add_argument(
        "--estimate-delay",
        action="store_true",
        help="estimate that delay instead (a profile over [0, --max-delay]; slower)",
    )
    p.add_argument(
        "--max-delay",
        type=float,
        default=0.1,
        metavar="SECONDS",
        help="largest delay --estimate-delay searches [s]",
    )
    p.add_argument(
        "--imu",
        default=None,
        metavar="CHANNELS",
        help="IMU channels fitted where a run has an IMU: gyro, accel, gyro,accel or none (default: both, "
        "each left out where it disagrees with the other streams; named here, they are kept); their "
        "constant biases are estimated per run",
    )
    p.add_argument(
        "--keep",
        default="none",
        metavar="STREAMS",
        help="streams kept in the fit even where they disagree with the pose and the others: encoders, gyro, "
        "accel, comma-separated, or none (default: none): a stream that disagrees is then left out, with a "
        "warning that says why",
    )
    p.add_argument("--out", metavar="PATH", help="write the result as JSON (default: not written)")
    p.add_argument(
        "--plot",
        metavar="PATH",
        help="write an image of the fit (one per run: fit.png, fit-run2.png, ...)",
    )
    p.add_argument(
        "--report",
        metavar="PATH",
        help="write the fit as one self-contained HTML file: the runs, the estimates and where each "
        "fixed value came from, identifiability, residual diagnostics and the plots (default: not written)",
    )
    add_quiet(p)
    add_log_options(p)
    p.set_defaults(handler=run)
    return p


def parse_keep(text: str) -> tuple[str, ...]:
    """``--keep``: comma-separated streams of ``identification.fit.problem.CHECKED_STREAMS``."""
    from ..fit.problem import CHECKED_STREAMS

    keep = () if text.strip() == "none" else tuple(c.strip() for c in text.split(",") if c.strip())
    bad = [c for c in keep if c not in CHECKED_STREAMS]
    if bad:
        raise UserError(f"--keep: unknown stream(s) {bad}; give {', '.join(CHECKED_STREAMS)}, comma-separated")
    return keep


def parse_imu(text: str | None) -> tuple[str, ...]:
    """``--imu``: "none", or comma-separated channels of ``identification.fit.problem.IMU_CHANNELS``
    (None: all of them)."""
    from ..fit.problem import IMU_CHANNELS

    if text is None:
        return IMU_CHANNELS

    imu = () if text == "none" else tuple(c.strip() for c in text.split(","))
    bad = [c for c in imu if c not in IMU_CHANNELS]
    if bad:
        raise UserError(f"--imu: unknown channel(s) {bad}; give gyro, accel, gyro,accel or none")
    return imu


def run(args) -> int:
    import mecanum_jax as mj

    from ..fit.problem import DEFAULT_FREE
    from ..fit.run import FitFailure, fit_runs

    inputs = list(args.runs) + [args.vehicle]
    check_outputs(args, ("out", "plot", "report"), inputs)
    imu = parse_imu(args.imu)
    # IMU channels named on the command line are kept as asked, as --keep keeps a stream.
    keep = tuple(dict.fromkeys(parse_keep(args.keep) + (imu if args.imu is not None else ())))
    free = free_names(args, DEFAULT_FREE)
    runs = [load_log(path, args=args) for path in args.runs]
    for path, one in zip(args.runs, runs):
        if one.torques is None:
            if "torques" in one.suggestions:  # a topic of the log may hold them
                raise log_error(
                    mj.MissingTopicsError(
                        f"{path}: no wheel torques ({one.topics.get('torques')}); {one.hints['torques']}",
                        suggestions={"torques": one.suggestions["torques"]},
                    ),
                    args,
                )
            calibrate = shlex.join(["mecanum-jax", "calibrate", path, *log_options(args)])
            raise UserError(
                f"{path}: no wheel torques ({one.topics.get('torques')}); fitting the dynamics "
                f"needs torques. Kinematic calibration needs only wheel angles and pose: {calibrate}"
            )
    base, sources = resolve_params(args, runs[0], args.runs[0])
    try:
        result = fit_runs(
            runs,
            free=free,
            base=base,
            dt=args.dt,
            segment=args.segment,
            shooting=args.shooting,
            starts=args.starts,
            seed=args.seed,
            max_iter=args.max_iter,
            progress=not args.quiet,
            delay=args.delay,
            estimate_delay=args.estimate_delay,
            max_delay=args.max_delay,
            method=args.method,
            imu=imu,
            keep=keep,
            mounting=vehicle_mounting(args, runs),
            roller_loss=args.roller_loss,
            kinematic_factors=args.kinematic_factors,
        )
    except FitFailure as exc:
        # Not the user's mistake: an answer of its own (exit code 1), in one line.
        print(f"mecanum-jax fit: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except mj.LogError as exc:
        raise log_error(exc, args) from None
    except ValueError as exc:
        raise UserError(str(exc)) from None
    truth = runs[0].truth
    print_result(result, truth, sources, args.dt)
    payload = result.to_json(truth)
    payload["fixed_from"] = {n: sources[n] for n in result.fixed}
    write_json(args.out, payload)
    if args.report:
        from ..report.html import write_report

        write_report(
            result,
            runs,
            args.report,
            dt=args.dt,
            inputs=args.runs,
            sources=sources,
            truth=truth,
            counts_per_rev=log_spec(args).encoder_counts_per_rev,
        )
        print(f"wrote {args.report}")
    if args.plot:
        from ..report.plots import plot_fit

        for i, (path, one) in enumerate(zip(plot_paths(args.plot, len(runs)), runs)):
            check_output(path, inputs, "--plot")
            plot_fit(one, result, base, args.dt, path, index=i)
            print(f"wrote {path}")
    if not result.converged:
        print(
            "mecanum-jax: the fit did not converge; the numbers above are not a result",
            file=sys.stderr,
        )
        return 1
    return 0


def print_fixed(fixed: dict[str, float], sources: dict[str, str]) -> None:
    """The parameters the fit held, their values and where each came from."""
    if not fixed:
        return
    print(f"{'fixed':<12} {'value':>16}   fixed from ({PRECEDENCE})")
    for n, value in fixed.items():
        print(f"{n:<12} {value:>16.6g}   {sources.get(n, '')}")


def print_result(result, truth: dict[str, float], sources: dict[str, str], dt: float) -> None:
    """What a fit prints: how the answer was decided, the estimates, the fixed values and
    their origin, prediction error, delay, residual levels and IMU biases."""
    print(f"answer from: {result.decision}")
    print("intervals: " + ("robust (segment jackknife)" if result.covariance == "robust" else "from the information"))
    print_estimates(result, truth)
    print_fixed(result.fixed, sources)
    if result.prediction:
        pe = result.prediction
        print(
            "open-loop prediction error (pose, per axis): "
            + ", ".join(f"{h:g} s {e * 1e3:.2f} mm" for h, e in zip(pe["horizon_s"], pe["pose_xy_m"]) if e is not None)
        )
    if result.delay is not None:
        d = result.delay
        sd = f" ± {d['std'] * 1e3:.3g} ms" if d.get("std") else ""
        print(
            f"torque delay: {d['value'] * 1e3:.2f} ms{sd} (grid resolution {dt * 1e3:g} ms)"
            + (f"; {d['message']}" if d.get("message") else "")
        )
    rms = result.residual_rms
    wheels = rms.get("wheel_angles_rad")
    print(
        f"residual RMS: pose {rms['pose_xy_m'] * 1e3:.3f} mm, heading "
        f"{rms['pose_psi_rad'] * 1e3:.3f} mrad, wheel angles "
        + (f"{wheels * 1e3:.3f} mrad" if wheels is not None else "not fitted")
        + f"; condition number {result.condition_number:.3g}; {result.iterations} iterations, "
        f"{result.wall_time_s:.1f} s{compile_note(result.timing)}"
    )
    if result.imu_bias is not None:
        streams = [
            f"gyro {rms['imu_gyro_rad_s'] * 1e3:.3f} mrad/s" if "imu_gyro_rad_s" in rms else "",
            f"accelerometer {rms['imu_accel_m_s2']:.4f} m/s^2" if "imu_accel_m_s2" in rms else "",
        ]
        print(f"IMU residual RMS: {', '.join(x for x in streams if x)}")
        for k, bias in enumerate(result.imu_bias):
            parts = []
            if "gyro_rad_s" in bias:
                g = bias["gyro_rad_s"]
                parts.append(f"gyro {g['value'] * 1e3:.3f} ± {g['std'] * 1e3:.3f} mrad/s")
            if "accel_x_m_s2" in bias:
                ax, ay = bias["accel_x_m_s2"], bias["accel_y_m_s2"]
                parts.append(
                    f"accel x {ax['value']:.4f} ± {ax['std']:.4f}, y {ay['value']:.4f} ± {ay['std']:.4f} m/s^2"
                )
            label = f" (run {k + 1})" if len(result.imu_bias) > 1 else ""
            print(f"IMU biases{label}: {', '.join(parts)}")
