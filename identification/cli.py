"""The ``mecanum-jax`` command line.

Every mistake a user can make (a missing file, a bad option value, a damaged log) ends in
one readable line on stderr and exit code 2, never a traceback.  Outputs are written
atomically and never over an input.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tomllib
from pathlib import Path


#: The fit's default internal integration step [s]; simulate integrates at least this finely.
FIT_STEP = 1e-3


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


def _read_toml(name: str, flag: str) -> dict:
    path = Path(name)
    if not path.is_file():
        raise UserError(f"{flag}: no such file: {path}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{flag} {path}: not valid TOML ({exc})") from None


def _read_vehicle_toml(name: str, flag: str) -> dict[str, float]:
    """Numeric parameter values from a TOML file (top level or a [vehicle] table)."""
    from mecanum_jax.logs import SPEC_VEHICLE_KEYS

    from mecanum_jax import MOUNT_NAMES, PARAM_NAMES

    path = Path(name)
    data = _read_toml(name, flag)
    if "vehicle" in data:
        unknown_tables = sorted(set(data) - {"vehicle", "topics", "wheels"})
        if unknown_tables:
            raise UserError(f"{flag} {path}: unknown table(s) or key(s) {', '.join(unknown_tables)}; "
                            "a vehicle file has the tables [vehicle], [topics] and [wheels]")
    values = data.get("vehicle", data)
    if isinstance(values, dict):
        known = set(PARAM_NAMES) | set(MOUNT_NAMES) | set(SPEC_VEHICLE_KEYS) | {"topics", "wheels"}
        unknown = sorted(k for k in values if k not in known)
        if unknown:
            raise UserError(f"{flag} {path}: unknown key(s) {', '.join(unknown)}; known: "
                            f"{', '.join(PARAM_NAMES + MOUNT_NAMES + tuple(SPEC_VEHICLE_KEYS))}")
    if isinstance(values, dict):  # what describes the recording, not the vehicle (_log_spec)
        values = {k: v for k, v in values.items() if k not in ("topics", "wheels", *SPEC_VEHICLE_KEYS)}
    if not isinstance(values, dict) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in values.values()
    ):
        raise UserError(
            f"{flag} {path}: expected numeric keys (m0 = 20.0, ...) at the top level or in a "
            "[vehicle] table"
        )
    return {k: float(v) for k, v in values.items()}


def _load_params(args):
    from mecanum_jax import ParameterError, Params, nexus_params, split_vehicle

    try:
        if args.params:
            params = Params.from_dict(split_vehicle(_read_vehicle_toml(args.params, "--params"))[0],
                                      base=nexus_params())
        else:
            params = nexus_params()
        overrides = {k: getattr(args, k) for k in ("rho1", "rho2") if getattr(args, k) is not None}
        if overrides:
            if "rho1" in overrides and "rho2" not in overrides:
                # Keep the axle spacing rho1 + rho2 of the base vehicle.
                overrides["rho2"] = float(params.rho1 + params.rho2) - overrides["rho1"]
            elif "rho2" in overrides and "rho1" not in overrides:
                overrides["rho1"] = float(params.rho1 + params.rho2) - overrides["rho2"]
            params = params.replace(**overrides)
    except ParameterError as exc:
        raise UserError(str(exc)) from None
    return params


#: File types a --plot can be written as (what matplotlib writes without extra packages).
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")


def _check_output(out: str | None, inputs: list[str], flag: str) -> None:
    """Refuse an output that is an input, lies inside an input folder (a rosbag2 folder's
    files are the recording), sits in a folder that does not exist, or (``--plot``) is not
    an image type; checked before any work is done."""
    if out is None:
        return
    out_path = Path(out)
    resolved = out_path.resolve()
    for inp in inputs:
        if not inp or not Path(inp).exists():
            continue
        if out_path.exists() and os.path.samefile(inp, out_path):
            raise UserError(f"{flag} {out} is an input of this command; refusing to overwrite it")
        if Path(inp).is_dir() and Path(inp).resolve() in resolved.parents:
            raise UserError(f"{flag} {out} is inside the input folder {inp}; refusing to write into a recording")
    parent = out_path.parent if str(out_path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{flag} {out}: folder {parent} does not exist")
    if flag == "--plot" and out_path.suffix.lower() not in PLOT_SUFFIXES:
        raise UserError(f"--plot {out}: give an image file name ({', '.join(PLOT_SUFFIXES)})")


def cmd_simulate(args) -> int:
    import numpy as np

    import mecanum_jax as mj
    from mecanum_jax._atomic import atomic_path

    if args.scenario not in mj.SCENARIOS:
        raise UserError(f"--scenario: unknown {args.scenario!r}; choose from {', '.join(mj.SCENARIOS)}")
    if args.dt <= 0:
        raise UserError(f"--dt must be positive, got {args.dt}")
    if args.substeps is None:
        # The fit's internal step (1 ms) or finer, so that simulate-then-fit fits the
        # discretisation it was made with.
        args.substeps = max(1, math.ceil(args.dt / FIT_STEP - 1e-9))
    if args.substeps < 1:
        raise UserError(f"--substeps must be at least 1, got {args.substeps}")
    for flag, value in (("--out", args.out), ("--plot", args.plot)):
        _check_output(value, [args.params], flag)
    if args.out and Path(args.out).suffix not in (".npz", ".mcap"):
        raise UserError(f"--out {args.out}: use a .npz or .mcap file name")
    params = _load_params(args)
    try:
        scenario = mj.paper_scenario(args.scenario, dt=args.dt)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    model, form = ("holonomized", "body") if args.model == "holonomized" else ("nonholonomic", args.model)
    traj = mj.simulate(
        params, mj.rest_state(), scenario.torques, scenario.dt, substeps=args.substeps,
        model=model, form=form,
    )
    final = np.asarray(traj.pose[-1])
    print(
        f"{scenario.name}: {scenario.duration:.2f} s, rho1 = {float(params.rho1):.4g} m, "
        f"rho2 = {float(params.rho2):.4g} m -> x = {final[0]:.4f} m, y = {final[1]:.4f} m, "
        f"psi = {final[2]:.4f} rad"
    )
    if args.out:
        if Path(args.out).suffix == ".mcap":
            run = mj.run_from_trajectory(
                traj, scenario.torques, params, noise=args.noise, seed=args.seed,
                description=scenario.description,
            )
            mj.save_run(args.out, run)
        else:
            fields = {k: np.asarray(getattr(traj, k)) for k in
                      ("time", "pose", "velocity", "body_velocity", "wheel_angles", "wheel_rates")}
            fields["torques"] = np.asarray(scenario.torques)
            for name, value in params.to_dict().items():
                fields[f"param_{name}"] = np.asarray(value)
            with atomic_path(args.out) as tmp:
                with open(tmp, "wb") as fh:
                    np.savez(fh, **fields)
        print(f"wrote {args.out}")
    if args.plot:
        from mecanum_jax.plotting import plot_trajectory

        plot_trajectory(traj, args.plot, title=f"{scenario.name} (rho1 = {float(params.rho1):.3g} m, rho2 = {float(params.rho2):.3g} m)")
        print(f"wrote {args.plot}")
    return 0


def _log_spec(args):
    """How the command's recordings are read: --topic and --wheel over the vehicle file's
    [topics] and [wheels] tables and torque_scale, encoder_counts_per_rev,
    joint_velocity_unit (over the log's own names and units)."""
    import mecanum_jax as mj

    flag, name = next(((f, getattr(args, a, None)) for f, a in (("--vehicle", "vehicle"), ("--params", "params"))
                       if getattr(args, a, None)), (None, None))
    try:
        if name:
            _read_vehicle_toml(name, flag)  # names an unknown table or key before anything is read
        spec = mj.spec_from_toml(_read_toml(name, flag), source=f"{flag} {name}") if name else mj.LogSpec()
        return spec.merged(mj.LogSpec.parse(getattr(args, "topic", None) or (), getattr(args, "wheel", None) or ()))
    except mj.LogError as exc:
        raise UserError(str(exc)) from None


def _load_log(path: str, topics: dict | None = None, args=None):
    """load_run with every LogError turned into a UserError and repairs printed; ``args``
    gives the command's --topic, --wheel and vehicle file (:func:`_log_spec`)."""
    import mecanum_jax as mj

    spec = _log_spec(args) if args is not None else None
    try:
        run = mj.load_run(path, topics=topics, warn=False, spec=spec)  # repairs are printed below
    except mj.LogError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{path}: {exc.strerror or exc}") from None
    for problem in run.problems:
        print(f"warning: {problem}", file=sys.stderr)
    return run


def cmd_inspect(args) -> int:
    import mecanum_jax as mj

    try:
        info = mj.describe_log(args.log, spec=_log_spec(args))
    except mj.LogError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{args.log}: {exc.strerror or exc}") from None
    if args.json:
        import json

        print(json.dumps(info, indent=2))
        return 0
    print(f"Files:     {', '.join(info['files'])}")
    starts = [t["start_s"] for t in info["topics"].values() if t["start_s"] is not None]
    ends = [t["start_s"] + t["duration_s"] for t in info["topics"].values() if t["start_s"] is not None]
    if starts:
        print(f"Duration:  {max(ends) - min(starts):.3f} s")
    print(f"Messages:  {sum(t['count'] for t in info['topics'].values())}")
    print("Topics:")
    width = max([len(k) for k in info["topics"]] + [5])
    for name, t in info["topics"].items():
        rate = f"{t['rate_hz']:8.2f} Hz" if t["rate_hz"] else "       - Hz"
        gap = f"max gap {t['max_gap_s'] * 1e3:8.2f} ms" if t["max_gap_s"] is not None else ""
        print(f"  {name:<{width}}  {t['type']:<32} {t['count']:7d} msgs  {t['duration_s']:8.3f} s  {rate}  {gap}")
    for name in ("mecanum_jax.vehicle", "mecanum_jax.truth", "mecanum_jax.run"):
        if name in info["metadata"]:
            items = ", ".join(f"{k} = {v}" for k, v in info["metadata"][name].items())
            print(f"{name}: {items}")
    if info["problems"]:
        print("Problems:")
        for p in info["problems"]:
            print(f"  - {p}")
    else:
        print("Problems:  none found")
    return 0


def _vehicle_base(args, run):
    """Known constants: --vehicle over the log's metadata over the NEXUS defaults (what the
    user typed wins over what a file says)."""
    from mecanum_jax import ParameterError, Params, nexus_params, split_vehicle

    base = nexus_params()
    try:
        if run.vehicle:
            base = Params.from_dict(split_vehicle(run.vehicle)[0], base=base)
        if getattr(args, "vehicle", None):
            base = Params.from_dict(split_vehicle(_read_vehicle_toml(args.vehicle, "--vehicle"))[0], base=base)
    except (ParameterError, TypeError, ValueError) as exc:
        raise UserError(str(exc)) from None
    return base


def _vehicle_mounting(args, runs):
    """Where the pose point and the IMU sit: --vehicle's pose_x, pose_y, imu_x, imu_y over
    each run's own (its metadata, or the geometric centre); one mounting for all runs."""
    from mecanum_jax import Mounting, split_vehicle

    from .fit import runs_mounting

    try:
        mounting = runs_mounting(runs)
    except ValueError as exc:
        raise UserError(f"{exc}; fit them separately") from None
    if getattr(args, "vehicle", None):
        given = split_vehicle(_read_vehicle_toml(args.vehicle, "--vehicle"))[1]
        if given:
            mounting = Mounting.from_dict({**mounting.to_dict(), **given}, reference=mounting.reference)
    return mounting


def _print_table(result, truth: dict[str, float]) -> None:
    import math

    at_bound = getattr(result, "at_bound", {}) or {}
    print(f"{'parameter':<12} {'estimate':>16} {'std error':>10} {'95% interval':>36} {'truth':>12}")
    for n in result.free:
        ci, value, sd = result.ci95[n], result.estimates[n], result.std[n]
        # Enough digits that the interval's ends differ.
        digits = 6 if not sd or not value else min(15, max(3, int(math.ceil(math.log10(abs(value) / sd))) + 2))
        if n in at_bound:
            ci_text = f"at bound, one-sided [{ci[0]:.3g}, {ci[1]:.3g}]"
        else:
            ci_text = f"[{ci[0]:.{digits}g}, {ci[1]:.{digits}g}]" if ci else "not identifiable"
        sd_text = f"{sd:.3g}" if sd is not None else "-"
        tr = f"{truth[n]:.6g}" if n in truth else ""
        print(f"{n:<12} {value:>16.{digits}g} {sd_text:>10} {ci_text:>36} {tr:>12}")
    for line in getattr(result, "warnings", None) or result.unidentifiable:
        print(f"warning: {line}")


def _free_names(args, default):
    """``--free`` as a tuple of parameter names (``default`` when not given), checked."""
    import mecanum_jax as mj

    if not args.free:
        return default
    free = tuple(n.strip() for n in args.free.split(","))
    unknown = [n for n in free if n not in mj.PARAM_NAMES]
    if unknown:
        raise UserError(f"--free: unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
    return free


def _write_json(path: str | None, payload: dict) -> None:
    import json

    from mecanum_jax._atomic import atomic_path

    if path:
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(payload, indent=2))
        print(f"wrote {path}")


def cmd_calibrate(args) -> int:
    import mecanum_jax as mj

    from .calibrate import calibrate_run

    _check_output(args.out, [args.run, args.vehicle], "--out")
    _check_output(args.plot, [args.run, args.vehicle], "--plot")
    if args.window <= 0:
        raise UserError("--window must be positive")
    run = _load_log(args.run, args=args)
    base = _vehicle_base(args, run)
    try:
        result = calibrate_run(run, base=base, window=args.window, encoder_scale=args.encoder_scale,
                               progress=not args.quiet)
    except (mj.LogError, ValueError) as exc:
        raise UserError(f"{args.run}: {exc}") from None
    t = run.truth
    truth = {}
    if {"R", "l", "rho1", "rho2"} <= set(t):
        # The lever arms as calibrate measures them: from the pose point (identification.calibrate).
        x_point = float(mj.lever_arm(mj.Params.from_dict(t, base=mj.nexus_params()), run.mounting)[0])
        truth = {"R": t["R"], "l_plus_rho1": t["l"] + t["rho1"] + x_point, "l_plus_rho2": t["l"] + t["rho2"] - x_point}
    _print_table(result, truth)
    if args.encoder_scale:
        print("note: encoder_scale enters only as R * encoder_scale; the two are not separable")
    print(f"residual RMS: pose {result.residual_rms['pose_xy_m'] * 1e3:.3f} mm, heading "
          f"{result.residual_rms['pose_psi_rad'] * 1e3:.3f} mrad; {result.message}; "
          f"{result.iterations} iterations, {result.wall_time_s:.1f} s")
    _write_json(args.out, result.to_json(truth))
    if args.plot:
        from .report import plot_calibration

        plot_calibration(run, result, args.window, args.plot)
        print(f"wrote {args.plot}")
    if not result.converged:
        print("mecanum-jax: the calibration did not converge; the numbers above are not a result", file=sys.stderr)
        return 1
    return 0


def cmd_fit(args) -> int:
    import mecanum_jax as mj

    from .fit import fit_runs
    from .problem import DEFAULT_FREE, IMU_CHANNELS

    if args.starts < 1:
        raise UserError(f"--starts must be at least 1, got {args.starts}")
    for flag, value in (("--out", args.out), ("--plot", args.plot)):
        _check_output(value, list(args.runs) + [args.vehicle], flag)
    if (args.segment is not None and args.segment <= 0) or args.dt <= 0:
        raise UserError("--segment and --dt must be positive")
    if args.delay < 0 or args.max_delay <= 0:
        raise UserError("--delay must be non-negative and --max-delay positive")
    imu = () if args.imu == "none" else tuple(c.strip() for c in args.imu.split(","))
    bad = [c for c in imu if c not in IMU_CHANNELS]
    if bad:
        raise UserError(f"--imu: unknown channel(s) {bad}; give gyro, accel, gyro,accel or none")
    runs = [_load_log(path, args=args) for path in args.runs]
    for path, run in zip(args.runs, runs):
        if run.torques is None:
            raise UserError(
                f"{path}: no wheel torques ({mj.DEFAULT_TOPICS['torques']}); fitting the dynamics "
                f"needs torques. Kinematic calibration needs only wheel angles and pose: "
                f"mecanum-jax calibrate {path}"
            )
    run = runs[0]
    free = _free_names(args, DEFAULT_FREE)
    base = _vehicle_base(args, run)
    try:
        result = fit_runs(runs, free=free, base=base, dt=args.dt, segment=args.segment,
                          shooting=args.shooting, starts=args.starts, seed=args.seed,
                          max_iter=args.max_iter, progress=not args.quiet, delay=args.delay,
                          estimate_delay=args.estimate_delay, max_delay=args.max_delay, method=args.method,
                          imu=imu, mounting=_vehicle_mounting(args, runs))
    except (mj.LogError, ValueError) as exc:
        raise UserError(str(exc)) from None
    truth = run.truth
    print(f"answer from: {result.decision}")
    print(f"intervals: {'robust (segment jackknife)' if result.covariance == 'robust' else 'from the information'}")
    _print_table(result, truth)
    if result.prediction:
        pe = result.prediction
        print("open-loop prediction error (pose, per axis): " + ", ".join(
            f"{h:g} s {e * 1e3:.2f} mm" for h, e in zip(pe["horizon_s"], pe["pose_xy_m"]) if e is not None))
    if result.delay is not None:
        d = result.delay
        sd = f" ± {d['std'] * 1e3:.3g} ms" if d.get("std") else ""
        print(f"torque delay: {d['value'] * 1e3:.2f} ms{sd} (grid resolution {args.dt * 1e3:g} ms)"
              + (f"; {d['message']}" if d.get("message") else ""))
    wheels = result.residual_rms.get("wheel_angles_rad")
    print(f"residual RMS: pose {result.residual_rms['pose_xy_m'] * 1e3:.3f} mm, heading "
          f"{result.residual_rms['pose_psi_rad'] * 1e3:.3f} mrad, wheel angles "
          + (f"{wheels * 1e3:.3f} mrad" if wheels is not None else "not fitted")
          + f"; condition number {result.condition_number:.3g}; {result.iterations} iterations, "
            f"{result.wall_time_s:.1f} s")
    rms = result.residual_rms
    if result.imu_bias is not None:
        streams = [f"gyro {rms['imu_gyro_rad_s'] * 1e3:.3f} mrad/s" if "imu_gyro_rad_s" in rms else "",
                   f"accelerometer {rms['imu_accel_m_s2']:.4f} m/s^2" if "imu_accel_m_s2" in rms else ""]
        print(f"IMU residual RMS: {', '.join(x for x in streams if x)}")
        for k, bias in enumerate(result.imu_bias):
            parts = []
            if "gyro_rad_s" in bias:
                g = bias["gyro_rad_s"]
                parts.append(f"gyro {g['value'] * 1e3:.3f} ± {g['std'] * 1e3:.3f} mrad/s")
            if "accel_x_m_s2" in bias:
                ax, ay = bias["accel_x_m_s2"], bias["accel_y_m_s2"]
                parts.append(f"accel x {ax['value']:.4f} ± {ax['std']:.4f}, y {ay['value']:.4f} ± {ay['std']:.4f} m/s^2")
            label = f" (run {k + 1})" if len(result.imu_bias) > 1 else ""
            print(f"IMU biases{label}: {', '.join(parts)}")
    _write_json(args.out, result.to_json(truth))
    if args.plot:
        from .report import plot_fit

        for i, (path, one) in enumerate(zip(_plot_paths(args.plot, len(runs)), runs)):
            _check_output(path, list(args.runs) + [args.vehicle], "--plot")
            plot_fit(one, result, base, args.dt, path, index=i)
            print(f"wrote {path}")
    if not result.converged:
        print("mecanum-jax: the fit did not converge; the numbers above are not a result", file=sys.stderr)
        return 1
    return 0


def _drive(args):
    """Torques, grid step, initial state and base parameters of a study: a paper scenario
    (--scenario) or a recording's torques and start (--run)."""
    import numpy as np

    import mecanum_jax as mj

    if (args.scenario is None) == (args.run is None):
        raise UserError("give exactly one of --scenario NAME or --run RUN.mcap")
    if args.dt <= 0:
        raise UserError("--dt must be positive")
    params = _load_params(args)
    if args.scenario is not None:
        try:
            sc = mj.paper_scenario(args.scenario, dt=args.dt)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        return sc.torques, args.dt, mj.rest_state(), params, None, f"scenario {args.scenario}"
    run = _load_log(args.run, args=args)
    if run.torques is None:
        raise UserError(f"{args.run}: no wheel torques ({mj.DEFAULT_TOPICS['torques']}) to drive the model with")
    if run.pose is None:
        raise UserError(f"{args.run}: no pose ({mj.DEFAULT_TOPICS['pose']}) to start the model from")
    if run.vehicle and not args.params:
        params = mj.Params.from_dict(run.vehicle, base=params)
    # As in identification.problem.prepare: a grid on the torque stamps, midpoint hold.
    t0 = run.torques.t[0] + args.dt * max(0, int(np.ceil((run.pose.t[0] - run.torques.t[0]) / args.dt - 1e-9)))
    t1 = run.torques.t[-1] + float(np.median(np.diff(run.torques.t)))
    grid = t0 + args.dt * np.arange(int((t1 - t0) / args.dt))
    torques = mj.zoh_resample(run.torques.t, run.torques.values, grid + 0.5 * args.dt)
    pose0 = np.array([np.interp(t0, run.pose.t, run.pose.values[:, j]) for j in range(3)])
    state = mj.State(pose0, np.zeros(3), np.zeros(4))
    return torques, args.dt, state, params, run, f"torques of {args.run}"


def _write_npz(path, **arrays):
    import numpy as np

    from mecanum_jax._atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    print(f"wrote {path}")


def _write_csv(path, header, rows):
    import numpy as np

    from mecanum_jax._atomic import atomic_path

    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(header), comments="", fmt="%.10g")
    print(f"wrote {path}")


def _study_inputs(args):
    return [getattr(args, "run", None), getattr(args, "params", None), getattr(args, "spec", None)]


def cmd_sensitivity(args) -> int:
    import numpy as np

    from .sensitivity import OUTPUT_NAMES, trajectory_sensitivities

    for flag in ("out", "csv", "plot"):
        _check_output(getattr(args, flag), _study_inputs(args), f"--{flag}")
    torques, dt, x0, params, _, what = _drive(args)
    names = _free_names(args, None)
    try:
        sens = trajectory_sensitivities(params, torques, dt, x0, names=names, keep_wheelbase=args.keep_wheelbase)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(f"sensitivity of pose and wheel angles over {sens.time[-1]:.2f} s ({what})")
    print(f"{'rank':>4}  {'parameter':<10} {'value':>12} {'normalised RMS':>15}   largest in")
    for i, (n, score) in enumerate(sens.ranking(), 1):
        j = sens.names.index(n)
        out = OUTPUT_NAMES[int(np.argmax(np.sqrt(np.mean(sens.normalised[:, :, j] ** 2, axis=0))))]
        note = "   (value 0: normalised is 0 by definition; see the raw curves)" if sens.values[j] == 0 else ""
        print(f"{i:>4}  {n:<10} {sens.values[j]:>12.6g} {score:>15.4g}   {out}{note}")
    if args.out:
        _write_npz(args.out, time=sens.time, names=np.array(sens.names), values=sens.values,
                   outputs=sens.outputs, output_names=np.array(OUTPUT_NAMES), raw=sens.raw,
                   normalised=sens.normalised)
    if args.csv:
        header = ["t"] + [f"d{o}/d{n}" for o in OUTPUT_NAMES for n in sens.names]
        _write_csv(args.csv, header, np.column_stack([sens.time, sens.raw.reshape(len(sens.time), -1)]))
    if args.plot:
        from .report import plot_sensitivities

        plot_sensitivities(sens, args.plot, title=what)
        print(f"wrote {args.plot}")
    return 0


def cmd_sweep(args) -> int:
    import numpy as np

    from mecanum_jax import ParameterError

    from .sensitivity import parse_axis, run_sweep

    for flag in ("out", "csv", "plot"):
        _check_output(getattr(args, flag), _study_inputs(args), f"--{flag}")
    try:
        axes = [parse_axis(text) for text in args.param]
    except ValueError as exc:
        raise UserError(str(exc)) from None
    procs, code = _processes(args)  # distributed: join the other processes
    if code is not None:  # distributed: this process watched the one that ran the sweep
        return code
    torques, dt, x0, params, run, what = _drive(args)
    try:
        res = run_sweep(params, axes, torques, dt, x0, fit_run=run if args.fit_cost else None,
                        chunk_size=args.chunk_size, progress=not args.quiet, processes=procs)
    except (ParameterError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    n = int(np.prod([len(a) for a in res.axes]))
    print(f"sweep of {' x '.join(res.names)}: {n} runs ({what}) in {res.wall_time_s:.2f} s")
    header, rows = res.rows()
    show = rows if len(rows) <= 12 else rows[np.linspace(0, len(rows) - 1, 12).astype(int)]
    print("  ".join(f"{h:>13}" for h in header))
    for row in show:
        print("  ".join(f"{v:>13.6g}" for v in row))
    if len(rows) > 12:
        print(f"({len(rows)} rows; all of them in --csv / --out)")
    if args.out:
        _write_npz(args.out, names=np.array(res.names), **{f"axis_{n}": a for n, a in zip(res.names, res.axes)},
                   **res.metrics)
    if args.csv:
        _write_csv(args.csv, header, rows)
    if args.plot:
        from .report import plot_sweep

        plot_sweep(res, args.plot, title=what)
        print(f"wrote {args.plot}")
    return 0


def _processes(args):
    """distributed: the processes a study runs as (flags or SLURM), joined; returns
    ``(processes, None)``, or ``(processes, exit code)`` in a process that only watched."""
    from . import distributed

    try:
        procs = distributed.from_args(args)
        return procs, distributed.start(procs)
    except distributed.DistributedError as exc:
        raise UserError(str(exc)) from None


def _identification_monte_carlo(args, procs) -> int:
    """K noise realisations of a run (its torques, its truth or vehicle parameters as the
    truth, realistic sensors), fitted at once: bias, spread, coverage, Cramér-Rao bound."""
    import mecanum_jax as mj

    from .coverage import identification_monte_carlo
    from .problem import DEFAULT_FREE

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    run = _load_log(args.identify, args=args)
    if run.torques is None:
        raise UserError(f"{args.identify}: no wheel torques to drive the realisations with")
    values = run.truth or run.vehicle
    truth = mj.Params.from_dict(values, base=mj.nexus_params()) if values else mj.nexus_params()
    free = _free_names(args, DEFAULT_FREE)
    duration = float(run.torques.t[-1] - run.torques.t[0])
    try:
        res = identification_monte_carlo(truth, run.torques.t - run.torques.t[0], run.torques.values, duration,
                                         n=args.n, seed=args.seed, free=free, progress=not args.quiet,
                                         processes=procs)
    except (mj.LogError, mj.ParameterError, ValueError) as exc:
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    summary = res.summary()
    print(f"{args.n} noise realisations of {args.identify} ({duration:.1f} s), realistic sensors, "
          f"{res.wall_time_s:.0f} s; {int(res.converged.sum())} converged")
    print(f"{'parameter':<10} {'truth':>11} {'bias/std':>9} {'spread':>10} {'mean std':>10} {'CRB':>10} {'coverage95':>11}")
    for n, s in summary.items():
        print(f"{n:<10} {s['truth']:>11.5g} {s['bias_in_std']:>9.2f} {s['spread']:>10.3g} "
              f"{s['mean_reported_std']:>10.3g} {s['crb']:>10.3g} {s['coverage_95']:>11.2f}")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(str(out / "identification.json"), {"run": str(args.identify), "n": args.n, "seed": args.seed,
                                                    "parameters": summary, "wall_time_s": res.wall_time_s})
    _write_npz(str(out / "identification.npz"), names=list(res.free), estimates=res.estimates, std=res.std,
               crb=res.crb, converged=res.converged)
    return 0


def cmd_montecarlo(args) -> int:
    from .montecarlo import METRICS, MonteCarloSpec, SpecError, run_monte_carlo

    if args.n < 1:
        raise UserError(f"--n must be at least 1, got {args.n}")
    procs, code = _processes(args)  # distributed: join the other processes
    if code is not None:  # distributed: this process watched the one that ran the study
        return code
    if args.identify:
        return _identification_monte_carlo(args, procs)
    if args.spec is None:
        raise UserError("give --spec FILE.toml (a study) or --identify RUN (fits of noisy copies of a run)")
    if args.chunk_size is not None and args.chunk_size < 1:
        raise UserError(f"--chunk-size must be positive, got {args.chunk_size}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    spec_path = Path(args.spec)
    if not spec_path.is_file():
        raise UserError(f"--spec: no such file: {spec_path}")
    try:
        spec = MonteCarloSpec.from_toml(spec_path)
    except SpecError as exc:
        raise UserError(str(exc)) from None
    except Exception as exc:  # a run named in the spec that cannot be read
        import mecanum_jax as mj

        if isinstance(exc, (mj.LogError, OSError)):
            raise UserError(f"--spec {spec_path}: {exc}") from None
        raise
    out.mkdir(parents=True, exist_ok=True)
    try:
        res = run_monte_carlo(spec, args.n, seed=args.seed, chunk_size=args.chunk_size, progress=not args.quiet,
                              processes=procs)
    except ValueError as exc:  # distributed.DistributedError: the processes disagree
        raise UserError(str(exc)) from None
    if not procs.writes:  # distributed: process 0 prints and writes
        return 0
    summary = res.summary()
    summary["spec"] = str(spec_path)
    summary["drive"] = spec.name
    print(f"{args.n} variants of {spec.name} ({spec.torques.shape[0] * spec.dt:.2f} s each), seed {args.seed}, "
          f"{res.wall_time_s:.2f} s")
    print(f"{'metric':<15} {'mean':>11} {'std':>11} {'p5':>11} {'p50':>11} {'p95':>11}")
    for name in METRICS:
        s = summary[name]
        print(f"{name:<15} {s['mean']:>11.5g} {s['std']:>11.4g} {s['p5']:>11.5g} {s['p50']:>11.5g} {s['p95']:>11.5g}")
    for line in res.drivers_lines():
        print(line)
    _write_json(str(out / "summary.json"), summary)
    _write_npz(str(out / "variants.npz"), **res.arrays())
    _write_csv(str(out / "variants.csv"), *res.table())
    from .report import plot_monte_carlo

    plot_monte_carlo(res, out / "montecarlo.png", title=f"{args.n} variants, spec {spec_path.name}, seed {args.seed}")
    print(f"wrote {out / 'montecarlo.png'}")
    return 0


def cmd_bench(args) -> int:
    """`mecanum-jax bench`; on CPU one XLA host device per core (set before JAX starts), so that
    the batched rows use every core."""
    if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
        n = args.devices or os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()
    _check_output(args.json, [], "--json")
    from .bench import format_table, run_bench

    sizes = (1, 64, 4096) if args.quick else (1, 64, 4096, 65536)
    res = run_bench(sizes=sizes, reps=3 if args.quick else args.reps, quick=args.quick, fit=args.fit,
                    progress=not args.quiet)
    print(format_table(res))
    if args.json:
        _write_json(args.json, res)
    return 0


def cmd_design(args) -> int:
    import re

    import numpy as np

    from mecanum_jax.logs import check_save_path

    from .design import design_experiment, save_programme
    from .problem import DEFAULT_FREE

    for flag in ("out", "csv", "plot", "out_bag"):
        _check_output(getattr(args, flag), [args.params], f"--{flag.replace('_', '-')}")
    for name in ("duration", "arena", "max_torque", "max_speed"):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be positive")
    # Checked before the optimisation, which takes minutes: a ROS 2 topic name, a writable bag.
    name_ok = re.fullmatch(r"/?[A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*", args.command_topic)
    if not name_ok or "__" in args.command_topic:
        raise UserError(f"--command-topic {args.command_topic!r} is not a ROS 2 topic name "
                        "(e.g. /effort_controller/commands)")
    if args.out_bag:
        try:
            check_save_path(args.out_bag)
        except (ValueError, FileExistsError) as exc:
            raise UserError(f"--out-bag {exc}") from None
    params = _load_params(args)
    free = _free_names(args, DEFAULT_FREE)
    try:
        d = design_experiment(params, free=free, duration=args.duration, m_max=args.max_torque, arena=args.arena,
                              max_speed=args.max_speed, iterations=args.iterations, seed=args.seed,
                              progress=not args.quiet)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    print(f"D-optimal multisine programme, {args.duration:g} s, |M| <= {args.max_torque:g} N m, "
          f"arena +-{args.arena:g} m ({d.wall_time_s:.0f} s)")
    print(f"log det of the Fisher information: {d.initial_log_det:.2f} (starting programme) -> {d.log_det:.2f}; "
          f"largest |x|, |y| {d.max_abs_position:.2f} m")
    print(f"{'parameter':<10} {'predicted std (start)':>22} {'predicted std (designed)':>25}")
    for n in d.free:
        print(f"{n:<10} {d.initial_crb[n]:>22.3g} {d.crb[n]:>25.3g}")
    if args.out:
        _write_npz(args.out, time=d.time, torques=d.torques, path=d.path, free=np.array(d.free),
                   crb=np.array([d.crb[n] for n in d.free]))
    if args.csv:
        _write_csv(args.csv, ["t", "M1", "M2", "M3", "M4"], np.column_stack([d.time, d.torques]))
    if args.out_bag:
        try:
            save_programme(args.out_bag, d, topic=args.command_topic, params=params)
        except (ValueError, OSError) as exc:
            raise UserError(f"--out-bag {exc}") from None
        print(f"wrote {args.out_bag}: {len(d.time) + 1} std_msgs/msg/Float64MultiArray on {args.command_topic} "
              f"at {1 / float(d.time[1] - d.time[0]):g} Hz (front_left, front_right, rear_left, rear_right; "
              "the last one zeros); play it with `ros2 bag play`")
    if args.plot:
        from .report import plot_design

        plot_design(d, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _plot_paths(path: str, count: int) -> list[str]:
    """``fit.png`` for one run; ``fit.png``, ``fit-run2.png``, ... for several."""
    p = Path(path)
    return [path] + [str(p.with_name(f"{p.stem}-run{i + 1}{p.suffix}")) for i in range(1, count)]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2, as for every user mistake
        raise UserError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    from . import distributed

    try:
        installed = version("mecanum-jax")
    except PackageNotFoundError:  # run from a source tree that was never installed
        installed = "unknown"
    parser = _Parser(prog="mecanum-jax",
                     description="Simulate four-wheel mecanum vehicles (Becker et al. 2014) and identify their "
                                 "mass, inertias, centre of mass and wheel friction from recorded runs "
                                 "(ROS 2 bags in MCAP or sqlite3, ROS 1 bags).")
    parser.add_argument("--version", action="version", version=f"mecanum-jax {installed}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    def log_options(p):  # how a robot's recording names its streams (mecanum_jax.LogSpec)
        p.add_argument("--topic", action="append", metavar="ROLE=TOPIC",
                       help="read a role (torques, joints, pose, imu) from TOPIC; pose=/tf:base_link picks "
                            "a child frame, torques=TOPIC:J1,J2,J3,J4 the joints of a Float64MultiArray "
                            "(repeatable; over the vehicle file's [topics])")
        p.add_argument("--wheel", action="append", metavar="WHEEL=JOINT",
                       help="joint name of a wheel (front_left, front_right, rear_left, rear_right) "
                            "(repeatable; over the vehicle file's [wheels])")

    sim = sub.add_parser("simulate", help="simulate one of the paper's scenarios")
    sim.add_argument("--scenario", required=True, help="forward, left, forward-right, ..., complex")
    sim.add_argument("--rho1", type=float, help="distance C to the rear axle [m]")
    sim.add_argument("--rho2", type=float, help="distance C to the front axle [m]")
    sim.add_argument("--params", help="TOML file of vehicle parameters (NEXUS defaults otherwise)")
    sim.add_argument("--dt", type=float, default=0.01, help="sample interval [s] (default 0.01)")
    sim.add_argument("--substeps", type=int, default=None,
                     help="RK4 steps per sample (default: as many as make steps of 1 ms or less, the fit's step)")
    sim.add_argument("--model", choices=["body", "inertial", "holonomized"], default="body",
                     help="equations: non-holonomic body form (default), inertial form (2.43)-(2.45), or the holonomized model")
    sim.add_argument("--out", help="write the run: .npz arrays or .mcap ROS 2 log")
    sim.add_argument("--noise", choices=["ideal", "realistic"], default="ideal",
                     help="sensors for .mcap output (default ideal)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    sim.add_argument("--plot", help="write a PNG of the path and wheel angles")
    sim.set_defaults(func=cmd_simulate)

    ins = sub.add_parser("inspect", help="what a recording holds (like ros2 bag info)")
    ins.add_argument("log", help=".mcap, .db3 or .bag file, or rosbag2 folder")
    ins.add_argument("--json", action="store_true", help="print the same as JSON")
    ins.add_argument("--vehicle", help="TOML whose [topics], [wheels] and log keys say how to read the log")
    log_options(ins)
    ins.set_defaults(func=cmd_inspect)

    fit = sub.add_parser("fit", help="identify parameters from a recorded run")
    fit.add_argument("runs", nargs="+", metavar="RUN", help=".mcap file or rosbag2 folder")
    fit.add_argument("--free", help="comma-separated free parameters (default m0,J0,J1,rho1,b,tau_c)")
    fit.add_argument("--vehicle", help="TOML of known constants, mounting, topics and wheels (it wins over the log's metadata)")
    fit.add_argument("--method", choices=["lm", "adam", "lbfgs"], default="lm",
                     help="Levenberg-Marquardt (default) or the optax alternatives (slower; see the README)")
    fit.add_argument("--shooting", choices=["auto", "single", "multiple"], default="auto",
                     help="what gives the answer: auto (segments, then single shooting only where it fits every "
                          "stream as well; the default), multiple (segments), single (each whole run)")
    fit.add_argument("--segment", type=float, default=None,
                     help="multiple-shooting segment [s] (default: chosen from the data, starting at 1 s)")
    fit.add_argument("--dt", type=float, default=FIT_STEP, help="internal integration step [s]")
    fit.add_argument("--starts", type=int, default=1,
                     help="starting points fitted at once (the given start, then random ones up to 50%% off)")
    fit.add_argument("--seed", type=int, default=0, help="seed of the random starting points")
    fit.add_argument("--max-iter", type=int, default=40)
    fit.add_argument("--delay", type=float, default=0.0, help="known delay from torque stamps to action [s]")
    fit.add_argument("--estimate-delay", action="store_true",
                     help="estimate that delay (profile over [0, --max-delay]; slower)")
    fit.add_argument("--max-delay", type=float, default=0.1, help="largest delay searched [s] (default 0.1)")
    fit.add_argument("--imu", default="gyro,accel",
                     help="IMU channels fitted where a run has an IMU: gyro, accel, gyro,accel (default) or none; "
                          "their constant biases are estimated per run")
    fit.add_argument("--out", help="write the result as JSON")
    fit.add_argument("--plot", help="write a PNG of the fit")
    fit.add_argument("--quiet", action="store_true", help="no progress lines")
    log_options(fit)
    fit.set_defaults(func=cmd_fit)

    cal = sub.add_parser("calibrate", help="kinematic calibration (R, l + rho1, l + rho2) from wheel angles and pose; no torques needed")
    cal.add_argument("run", metavar="RUN", help=".mcap file or rosbag2 folder")
    cal.add_argument("--vehicle", help="TOML of known constants, the starting values, mounting, topics and wheels (it wins over the log's metadata)")
    cal.add_argument("--window", type=float, default=2.0, help="odometry window [s] (default 2)")
    cal.add_argument("--encoder-scale", action="store_true",
                     help="also free a scale on the logged wheel angles (not separable from R)")
    cal.add_argument("--out", help="write the result as JSON")
    cal.add_argument("--plot", help="write a PNG of odometry against pose")
    cal.add_argument("--quiet", action="store_true", help="no progress lines")
    log_options(cal)
    cal.set_defaults(func=cmd_calibrate)

    def study_drive(p):
        p.add_argument("--scenario", help="a paper scenario (forward, ..., complex)")
        p.add_argument("--run", help="a recording whose torques (and start pose) drive the model")
        p.add_argument("--params", help="TOML of vehicle parameters (NEXUS defaults; a run's metadata otherwise)")
        p.add_argument("--rho1", type=float, help=argparse.SUPPRESS)
        p.add_argument("--rho2", type=float, help=argparse.SUPPRESS)
        p.add_argument("--dt", type=float, default=0.01, help="step [s] (default 0.01)")
        log_options(p)

    sen = sub.add_parser("sensitivity", help="derivatives of the trajectory with respect to every parameter")
    study_drive(sen)
    sen.add_argument("--free", help="comma-separated parameters (default all)")
    sen.add_argument("--keep-wheelbase", action="store_true", help="differentiate rho1 with rho1 + rho2 held")
    sen.add_argument("--out", help="write .npz (raw and normalised curves)")
    sen.add_argument("--csv", help="write the raw curves as CSV")
    sen.add_argument("--plot", help="write a PNG of the normalised curves")
    sen.set_defaults(func=cmd_sensitivity)

    swp = sub.add_parser("sweep", help="1-D or 2-D parameter grid as one batched computation")
    study_drive(swp)
    swp.add_argument("--param", action="append", required=True, metavar="NAME=LOW:HIGH:N",
                     help="a swept parameter (once or twice)")
    swp.add_argument("--fit-cost", action="store_true", help="also the fit cost against --run")
    swp.add_argument("--chunk-size", type=int, default=4096)
    swp.add_argument("--out", help="write .npz")
    swp.add_argument("--csv", help="write CSV")
    swp.add_argument("--plot", help="write a PNG (lines for 1-D, heat maps for 2-D)")
    swp.add_argument("--quiet", action="store_true")
    distributed.add_arguments(swp)
    swp.set_defaults(func=cmd_sweep)

    mc = sub.add_parser("montecarlo", help="vectorised Monte Carlo study from a TOML spec")
    mc.add_argument("--spec", help="TOML: drive, distributions (see the README)")
    mc.add_argument("--identify", metavar="RUN",
                    help="instead: fit N noisy copies of RUN (its torques and truth) at once; bias, spread, coverage")
    mc.add_argument("--free", help="with --identify: free parameters (default m0,J0,J1,rho1,b,tau_c)")
    mc.add_argument("--n", type=int, required=True, help="number of variants")
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument("--out", required=True, help="folder for summary.json, variants.npz/.csv, montecarlo.png")
    mc.add_argument("--chunk-size", type=int, default=4096, help="variants per compiled call (memory bound)")
    mc.add_argument("--quiet", action="store_true")
    log_options(mc)
    distributed.add_arguments(mc)
    mc.set_defaults(func=cmd_montecarlo)

    ds = sub.add_parser("design", help="a torque programme that makes chosen parameters identifiable (D-optimal)")
    ds.add_argument("--params", help="TOML of the vehicle's (expected) parameters (NEXUS defaults)")
    ds.add_argument("--rho1", type=float, help=argparse.SUPPRESS)
    ds.add_argument("--rho2", type=float, help=argparse.SUPPRESS)
    ds.add_argument("--free", help="parameters to make identifiable (default m0,J0,J1,rho1,b,tau_c)")
    ds.add_argument("--duration", type=float, default=10.0, help="length of the run [s] (default 10)")
    ds.add_argument("--max-torque", type=float, default=0.9, help="torque limit per wheel [N m]")
    ds.add_argument("--arena", type=float, default=2.0, help="half-width of the square arena [m]")
    ds.add_argument("--max-speed", type=float, default=1.5, help="speed limit [m/s]")
    ds.add_argument("--iterations", type=int, default=150)
    ds.add_argument("--seed", type=int, default=0, help="seed of the starting programme")
    ds.add_argument("--out", help="write .npz (torques, path, predicted standard errors)")
    ds.add_argument("--csv", help="write the torque programme as CSV (t, M1..M4)")
    ds.add_argument("--out-bag", metavar="PATH",
                    help="write the programme as a recording for `ros2 bag play`: a rosbag2 folder "
                         "(PATH/PATH_0.mcap and metadata.yaml) or PATH.mcap, holding "
                         "std_msgs/msg/Float64MultiArray commands [N m] on --command-topic at the "
                         "programme's rate, entries in the wheel order front_left, front_right, "
                         "rear_left, rear_right (list the wheel joints in that order in the effort "
                         "controller's joints parameter), then one command of zeros")
    ds.add_argument("--command-topic", default="/effort_controller/commands", metavar="TOPIC",
                    help="topic of --out-bag's commands: ros2_control's effort controller "
                         "(default /effort_controller/commands)")
    ds.add_argument("--plot", help="write a PNG of the programme and its path")
    ds.add_argument("--quiet", action="store_true")
    ds.set_defaults(func=cmd_design)

    bn = sub.add_parser("bench", help="throughput and cost against numpy, scipy and C, measured side by side")
    bn.add_argument("--quick", action="store_true", help="fewer sizes and repetitions, no scipy row")
    bn.add_argument("--reps", type=int, default=5, help="timed repetitions per row (median)")
    bn.add_argument("--fit", action="store_true", help="also the nexus_run fit against scipy least_squares (more than 10 minutes)")
    bn.add_argument("--devices", type=int, help="CPU devices to split batches over (default: one per core)")
    bn.add_argument("--json", help="write the numbers as JSON")
    bn.add_argument("--quiet", action="store_true")
    bn.set_defaults(func=cmd_bench)
    return parser


#: Environment variable naming the folder of JAX's persistent compilation cache; "off"
#: (or "0", "") turns it off.  Default: a per-user cache folder.
CACHE_ENV = "MECANUM_JAX_CACHE"


def compilation_cache_dir() -> Path | None:
    """Where the command line keeps compiled programs between runs (None: off):
    ``$MECANUM_JAX_CACHE``, else ``$XDG_CACHE_HOME/mecanum-jax/jax`` (``~/.cache/...``).
    A fit compiles for tens of seconds; a second fit of the same shapes then starts at once."""
    value = os.environ.get(CACHE_ENV)
    if value is not None:
        return None if value.strip().lower() in ("", "0", "off", "none") else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "mecanum-jax" / "jax"


def _enable_compilation_cache() -> None:
    folder = compilation_cache_dir()
    if folder is None:
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home: run without the cache rather than fail
    import jax

    jax.config.update("jax_compilation_cache_dir", str(folder))
    # Keep every program that took a noticeable time to compile.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        if args.func is not cmd_bench:  # the bench measures compile times itself
            _enable_compilation_cache()
        return args.func(args)
    except UserError as exc:
        print(f"mecanum-jax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mecanum-jax: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the output was piped into head or the like, which closed it
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
