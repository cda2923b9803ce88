"""Fit a recorded run and save the estimates as a vehicle file.

    python examples/fit_recording.py [OUT_DIR] [--run RUN.mcap] [--vehicle FILE.toml] [--auto] [--imu]

Reads a recording (default: the bundled ``datasets/nexus_run.mcap``, 60 s), fits the default
free parameters (m0, J0, J1, rho1, b, tau_c) with the known constants from the log's
metadata (and ``--vehicle``), prints the estimates with their standard errors and 95%
intervals and the fit's warnings, and writes

- ``OUT_DIR/vehicle.toml``: the known constants and the estimates, as a ``--vehicle`` file
  that ``mecanum-jax fit``, ``simulate --params`` and the next fit read;
- ``OUT_DIR/fit.json``: everything the fit reports (``FitResult.to_json``).

To keep it short it fits pose and wheel encoders (no IMU) in 1 s
segments with free start states (multiple shooting).  ``--auto`` lets the fit choose the
formulation as ``mecanum-jax fit`` does (single shooting where the model predicts the whole
run, longer segments where it predicts for a while) and ``--imu`` adds the gyro and the
accelerometer; both cost more compilation and iterations (``mecanum-jax fit`` with both on
this run: 64 s cold, 29 s with a warm cache, on two cores, as the README measured it).

Most of a first fit's time is compilation (about 45 of 60 CPU seconds on two cores).  Like
``mecanum-jax``, the script keeps JAX's persistent compilation cache in
``$MECANUM_JAX_CACHE`` (default ``~/.cache/mecanum-jax/jax``; ``off`` turns it off), so a
second fit of a run of the same length skips the compilation (about 15 CPU seconds in all).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import mecanum_jax as mj
from identification import fit_runs

mj.enable_x64()  # float64, as the command line computes (the fits need it)

BUNDLED = Path(__file__).resolve().parents[1] / "datasets" / "nexus_run.mcap"


def first_seconds(run: mj.RunLog, seconds: float) -> mj.RunLog:
    """The run cut to its first ``seconds`` (every stream, with its extra arrays)."""

    def cut(stream):
        if stream is None:
            return None
        keep = stream.t <= seconds
        return mj.Stream(stream.t[keep], stream.values[keep], {k: v[keep] for k, v in stream.extra.items()})

    return dataclasses.replace(
        run, **{name: cut(getattr(run, name)) for name in ("torques", "joints", "pose", "imu", "sim_pose")}
    )


def vehicle_toml(values: dict[str, float], mounting: mj.Mounting, comment: str) -> str:
    """A ``[vehicle]`` table in the paper's symbols (SI units) plus where the sensors sit."""
    lines = [f"# {comment}", "[vehicle]"]
    lines += [f"{name} = {values[name]!r}" for name in mj.PARAM_NAMES]
    lines += ["# where the pose point and the IMU sit, from the geometric centre [m]"]
    lines += [f"{name} = {value!r}" for name, value in mounting.to_dict().items()]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", nargs="?", help="output folder (default: a new temporary folder)")
    parser.add_argument("--run", default=str(BUNDLED), help="the recording (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=0.0, help="fit the first S seconds only (0: all)")
    parser.add_argument("--vehicle", help="a vehicle file whose [vehicle] constants override the log's")
    parser.add_argument("--auto", action="store_true", help="let the fit choose single or multiple shooting")
    parser.add_argument("--imu", action="store_true", help="fit the IMU's gyro and accelerometer too")
    args = parser.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fit-"))
    out.mkdir(parents=True, exist_ok=True)
    mj.enable_compilation_cache()  # where mecanum-jax keeps it; MECANUM_JAX_CACHE=off turns it off

    run = mj.load_run(args.run)
    if args.seconds > 0:
        run = first_seconds(run, args.seconds)
    # Known constants: the log's mecanum_jax.vehicle metadata over the NEXUS defaults (what
    # fit_runs does by itself when base is not given), then the user's file.
    base = mj.Params.from_dict(run.vehicle, base=mj.nexus_params()) if run.vehicle else mj.nexus_params()
    if args.vehicle:
        import tomllib

        table = tomllib.loads(Path(args.vehicle).read_text()).get("vehicle", {})
        base = mj.Params.from_dict({k: v for k, v in table.items() if k in mj.PARAM_NAMES}, base=base)

    formulation = {} if args.auto else {"shooting": "multiple", "segment": 1.0}
    result = fit_runs([run], base=base, imu=("gyro", "accel") if args.imu else (), **formulation)

    print(f"{run.duration:.1f} s of {args.run}; {result.iterations} iterations, {result.wall_time_s:.1f} s")
    print(f"answer from: {result.decision}")
    print(f"intervals: {'from the information' if result.covariance == 'model' else 'robust (segment jackknife)'}")
    print(f"{'parameter':<10} {'estimate':>14} {'std error':>10} {'95% interval':>30} {'truth':>10}")
    for name in result.free:
        value, std, ci = result.estimates[name], result.std[name], result.ci95[name]
        interval = (f"[{ci[0]:.6g}, {ci[1]:.6g}]" if ci else "none") + (" at bound" if name in result.at_bound else "")
        truth = f"{run.truth[name]:.6g}" if name in run.truth else ""  # synthetic runs only
        print(f"{name:<10} {value:>14.8g} {std if std is not None else float('nan'):>10.3g} {interval:>30} {truth:>10}")
    print("residual RMS: " + ", ".join(f"{k} {v:.4g}" for k, v in result.residual_rms.items()))
    for line in result.warnings:
        print(f"warning: {line}")
    if not result.converged:
        print("warning: the fit did not converge")

    fitted = {**base.to_dict(), **result.fixed, **result.estimates}
    values = {name: float(fitted[name]) for name in mj.PARAM_NAMES}
    (out / "vehicle.toml").write_text(
        vehicle_toml(
            values, result.mounting or run.mounting, f"fitted to {Path(args.run).name} by examples/fit_recording.py"
        )
    )
    (out / "fit.json").write_text(json.dumps(result.to_json(truth=run.truth), indent=2, default=float))
    print(f"wrote {out / 'vehicle.toml'} and {out / 'fit.json'}")


if __name__ == "__main__":
    main()
