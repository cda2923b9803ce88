"""``mecanum-jax calibrate``: wheel radius and lever arms from wheel angles and pose."""

from __future__ import annotations

import sys

from ._common import (
    UserError,
    add_log_options,
    add_quiet,
    check_outputs,
    compile_note,
    examples,
    load_log,
    log_error,
    print_estimates,
    resolve_params,
    write_json,
)

HELP = "kinematic calibration (R, l + rho1, l + rho2, k_y) from wheel angles and pose; no torques needed"
DESCRIPTION = """\
Fit the wheel radius R, the lever arms l + rho1, l + rho2 from the pose point to the
axles and the rollers' sideways factor k_y to a recording's wheel angles and pose alone:
the wheel odometry, integrated over windows from a free start pose each, against every
pose sample (Huber loss against mocap spikes).  Works on logs without torques.  Exit code
1 when it does not converge, or where an estimate lands far from any plausible value.

Starting values: the vehicle file over the log's metadata over the NEXUS defaults."""
EPILOG = examples(
    "mecanum-jax calibrate run.mcap",
    "mecanum-jax calibrate my_bag/ --vehicle robot.toml --out calib.json --plot calib.png",
    "mecanum-jax calibrate run.mcap --window 4 --encoder-scale   # also a scale on the encoders",
    "mecanum-jax calibrate run.mcap --hold-k-y     # k_y as the vehicle file says (no sideways runs)",
)


def add_parser(subparsers):
    p = subparsers.add_parser("calibrate", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("run", metavar="RUN", help=".mcap, .db3 or .bag file, or rosbag2 folder")
    p.add_argument(
        "--vehicle",
        metavar="TOML",
        help="vehicle file: starting values, mounting, topics and wheels, over the log's metadata (default: none)",
    )
    p.add_argument(
        "--window",
        type=float,
        default=2.0,
        metavar="SECONDS",
        help="length of the odometry windows [s]; each starts from a free pose",
    )
    p.add_argument(
        "--encoder-scale",
        action="store_true",
        help="also free a scale on the logged wheel angles (it enters only as R x scale, so "
        "the pair is reported unidentifiable)",
    )
    p.add_argument(
        "--hold-k-y",
        action="store_true",
        help="hold k_y, the rollers' sideways kinematic factor, at the vehicle file's value (else 1) "
        "instead of estimating it (default: estimated; discrete rollers turn the wheels k_y times "
        "as fast for sideways motion as the constraints say, and R held to k_y = 1 absorbs it)",
    )
    p.add_argument("--out", metavar="PATH", help="write the result as JSON (default: not written)")
    p.add_argument("--plot", metavar="PATH", help="write an image of the odometry against the pose")
    add_quiet(p)
    add_log_options(p)
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import mecanum_jax as mj

    from ..fit.calibrate import CalibrationFailure, calibrate_run, calibration_truth

    check_outputs(args, ("out", "plot"), [args.run, args.vehicle])
    if args.window <= 0:
        raise UserError("--window must be positive")
    log = load_log(args.run, args=args, roles=("joints", "pose"))
    try:
        log.require(["joints", "pose"], source=args.run)
    except mj.LogError as exc:
        raise log_error(exc, args) from None
    base, _ = resolve_params(args, log, args.run)
    try:
        with mj.CompileClock() as clock:
            result = calibrate_run(
                log,
                base=base,
                window=args.window,
                encoder_scale=args.encoder_scale,
                k_y=not args.hold_k_y,
                progress=not args.quiet,
            )
    except CalibrationFailure as exc:
        # Not the user's mistake as typed, but no answer either (exit code 1), in one line.
        print(f"mecanum-jax calibrate: {args.run}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 1
    except (mj.LogError, ValueError) as exc:
        raise log_error(exc, args, args.run) from None
    truth = calibration_truth(log)
    print_estimates(result, truth)
    point = pose_point(log, args)
    print(
        f"lever arms from {point}: l_plus_rho1 to the rear axle (wheels 3, 4), l_plus_rho2 to the "
        "front axle (wheels 1, 2), along the vehicle's x axis"
    )
    if args.encoder_scale:
        print("note: encoder_scale enters only as R * encoder_scale; the two are not separable")
    print(
        f"residual RMS: pose {result.residual_rms['pose_xy_m'] * 1e3:.3f} mm, heading "
        f"{result.residual_rms['pose_psi_rad'] * 1e3:.3f} mrad; {result.message}; "
        f"{result.iterations} iterations, {result.wall_time_s:.1f} s{compile_note(clock.to_dict())}"
    )
    write_json(args.out, calibration_json(result, truth, point))
    if args.plot:
        from ..report.plots import plot_calibration

        plot_calibration(log, result, args.window, args.plot)
        print(f"wrote {args.plot}")
    if not result.converged:
        print(
            "mecanum-jax: the calibration did not converge; the numbers above are not a result",
            file=sys.stderr,
        )
        return 1
    return 0


def pose_point(log, args) -> str:
    """Where the lever arms are measured from, in words: the pose point and where the
    vehicle file (or the log) puts it."""
    from ._common import vehicle_mounting

    m = vehicle_mounting(args, [log])
    ref = "C" if m.reference == "C" else "the geometric centre"
    where = f"{float(m.pose_x) * 100:+.3g} cm ahead, {float(m.pose_y) * 100:+.3g} cm left of {ref}"
    return f"the pose point ({where}; pose_x, pose_y)"


#: Fields of a fit's JSON that a calibration has no use for.
FIT_ONLY = ("timing", "starts", "formulation", "at_bound", "quantised_encoders", "streams", "model_form")


def calibration_json(result, truth: dict, point: str) -> dict:
    """The calibration's JSON: the fit's form without its fit-only fields, with what the
    lever arms are."""
    payload = result.to_json(truth)
    covariance = payload.get("formulation", {}).get("covariance")
    for key in FIT_ONLY:
        payload.pop(key, None)
    for key in ("segment_share", "prediction_error"):
        if not payload.get(key):
            payload.pop(key, None)
    payload["covariance"] = covariance
    payload["lever_arms"] = {
        "from": point,
        "l_plus_rho1": "the pose point to the rear axle (wheels 3, 4) [m]",
        "l_plus_rho2": "the pose point to the front axle (wheels 1, 2) [m]",
    }
    return payload
