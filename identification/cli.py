"""The ``mecanum-jax`` command line.

Every mistake a user can make (a missing file, a bad option value, a damaged log) ends in
one readable line on stderr and exit code 2, never a traceback.  Outputs are written
atomically and never over an input.
"""

from __future__ import annotations

import argparse
import os
import sys
import tomllib
from pathlib import Path


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


def _load_params(args):
    from mecanum_jax import ParameterError, Params, nexus_params

    try:
        if args.params:
            path = Path(args.params)
            if not path.is_file():
                raise UserError(f"--params: no such file: {path}")
            try:
                data = tomllib.loads(path.read_text())
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
                raise UserError(f"--params {path}: not valid TOML ({exc})") from None
            values = data.get("vehicle", data)
            if not isinstance(values, dict) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in values.values()
            ):
                raise UserError(
                    f"--params {path}: expected numeric keys (m0 = 20.0, ...) at the top level "
                    "or in a [vehicle] table"
                )
            params = Params.from_dict({k: float(v) for k, v in values.items()}, base=nexus_params())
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


def _check_output(out: str | None, inputs: list[str], flag: str) -> None:
    if out is None:
        return
    out_path = Path(out)
    for inp in inputs:
        if inp and Path(inp).exists() and out_path.exists() and os.path.samefile(inp, out_path):
            raise UserError(f"{flag} {out} is an input of this command; refusing to overwrite it")
    parent = out_path.parent if str(out_path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{flag} {out}: folder {parent} does not exist")


def cmd_simulate(args) -> int:
    import numpy as np

    import mecanum_jax as mj
    from mecanum_jax._atomic import atomic_path

    if args.scenario not in mj.SCENARIOS:
        raise UserError(f"--scenario: unknown {args.scenario!r}; choose from {', '.join(mj.SCENARIOS)}")
    if args.dt <= 0:
        raise UserError(f"--dt must be positive, got {args.dt}")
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
            from mecanum_jax.logs import run_from_trajectory, save_run

            run = run_from_trajectory(
                traj, scenario.torques, params, noise=args.noise, seed=args.seed,
                description=scenario.description,
            )
            save_run(args.out, run)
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


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit code 2, as for every user mistake
        raise UserError(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="mecanum-jax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", parser_class=_Parser)

    sim = sub.add_parser("simulate", help="simulate one of the paper's scenarios")
    sim.add_argument("--scenario", required=True, help="forward, left, forward-right, ..., complex")
    sim.add_argument("--rho1", type=float, help="distance C to the rear axle [m]")
    sim.add_argument("--rho2", type=float, help="distance C to the front axle [m]")
    sim.add_argument("--params", help="TOML file of vehicle parameters (NEXUS defaults otherwise)")
    sim.add_argument("--dt", type=float, default=0.01, help="sample interval [s] (default 0.01)")
    sim.add_argument("--substeps", type=int, default=1, help="RK4 steps per sample")
    sim.add_argument("--model", choices=["body", "inertial", "holonomized"], default="body",
                     help="equations: non-holonomic body form (default), inertial form (2.43)-(2.45), or the holonomized model")
    sim.add_argument("--out", help="write the run: .npz arrays or .mcap ROS 2 log")
    sim.add_argument("--noise", choices=["ideal", "realistic"], default="ideal",
                     help="sensors for .mcap output (default ideal)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    sim.add_argument("--plot", help="write a PNG of the path and wheel angles")
    sim.set_defaults(func=cmd_simulate)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        return args.func(args)
    except UserError as exc:
        print(f"mecanum-jax: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mecanum-jax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
