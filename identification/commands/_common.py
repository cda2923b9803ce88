"""What the commands share: the error type, help layout, reading vehicle files and logs,
the one precedence rule for parameter values, checking and writing outputs, and JAX's
compilation cache.

Nothing here imports JAX at module level: ``mecanum-jax bench`` must choose the number of
CPU devices before JAX starts, and ``--help`` should not wait for it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tomllib
from pathlib import Path

#: The fit's default internal integration step [s] (``identification.fit.run.fit_runs``'s
#: ``dt``; a test keeps the two equal); simulate integrates at least this finely.
FIT_STEP = 1e-3
#: The fit's Levenberg-Marquardt iterations per stage (``identification.fit.stages.MAX_ITERATIONS``,
#: spelt out so that help does not import JAX; a test keeps the two equal).
FIT_ITERATIONS = 100

#: The free parameters when ``--free`` is not given (``identification.fit.problem.DEFAULT_FREE``,
#: spelt out so that help does not import JAX; a test keeps the two equal).
DEFAULT_FREE_TEXT = "m0,J0,J1,rho1,b,tau_c"
#: Every parameter ``--free`` may name (``mecanum_jax.PARAM_NAMES``, spelt out as above).
PARAM_NAMES_TEXT = "m0, m1, J0, J1, J2, rho1, rho2, l, R, b, tau_c, omega_s, b_roller, k_y, k_psi"

#: The paper scenarios (``mecanum_jax.SCENARIOS``, spelt out for help as above).
SCENARIOS_TEXT = (
    "forward, backward, left, right, forward-left, forward-right, backward-left, "
    "backward-right, rotate-left, rotate-right, complex"
)

#: File types a --plot can be written as (what matplotlib writes without extra packages).
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
#: File types a --report can be written as.
REPORT_SUFFIXES = (".html", ".htm")

#: Where a parameter value came from, in the order in which later ones win.
DEFAULT_SOURCE = "built-in default (NEXUS)"
PRECEDENCE = "command line > vehicle file > log metadata > built-in default"


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit code 2."""


# ---------------------------------------------------------------------------- parsers and help


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs as written (examples keep their lines), and every option
    with a value set shows it: `` (default: VALUE)`` unless its help already says."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        # None (not given) and False (a flag left off) say nothing the help has not said.
        shown = default is not None and default is not False and default is not argparse.SUPPRESS
        if shown and action.option_strings and "default" not in text:
            text += " (default: %(default)s)"
        return text


class Parser(argparse.ArgumentParser):
    """argparse's usual error form: the usage, then one line ``PROG: error: MESSAGE``,
    exit code 2."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def examples(*lines: str) -> str:
    """An epilog of example command lines, each with what it does (``"CMD  # WHY"``)."""
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


def add_log_options(p: argparse.ArgumentParser) -> None:
    """How a robot's recording names its streams (:class:`mecanum_jax.LogSpec`)."""
    p.add_argument(
        "--topic",
        action="append",
        metavar="ROLE=TOPIC",
        help="read a role (torques, joints, pose, imu) from TOPIC; pose=/tf:base_link picks "
        "a child frame, torques=TOPIC:J1,J2,J3,J4 the joints of a Float64MultiArray "
        "(repeatable; over the vehicle file's [topics]; default: the log's own "
        "topics, found by name and type)",
    )
    p.add_argument(
        "--wheel",
        action="append",
        metavar="WHEEL=JOINT",
        help="joint name of a wheel (front_left, front_right, rear_left, rear_right) "
        "(repeatable; over the vehicle file's [wheels]; default: joints named like "
        "front_left_wheel_joint)",
    )
    p.add_argument(
        "--encoder-counts",
        type=float,
        metavar="N",
        help="the logged joint positions are encoder counts, N per wheel revolution (counts per "
        "motor turn x gear ratio); over the vehicle file's encoder_counts_per_rev (default: "
        "radians, unless the vehicle file says otherwise)",
    )
    p.add_argument(
        "--reverse-wheels",
        metavar="WHEEL,...",
        help="wheels whose joint turns the other way round (positive rolls the vehicle backward, "
        "e.g. mirrored right-hand motors): their positions, rates and efforts are negated; "
        "over the vehicle file's reversed_wheels (default: none)",
    )


def add_rho_options(p: argparse.ArgumentParser) -> None:
    """--rho1 and --rho2, which win over the vehicle file (:func:`resolve_params`)."""
    for name, axle, other in (("rho1", "rear", "rho2"), ("rho2", "front", "rho1")):
        p.add_argument(
            f"--{name}",
            type=float,
            metavar="METRES",
            help=f"distance C to the {axle} axle [m], over --params ({other} follows so that rho1 + rho2 stays)",
        )


def add_quiet(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress lines on stderr (the results are printed all the same)",
    )


# ---------------------------------------------------------------------------- vehicle files


def read_toml(name: str, flag: str) -> dict:
    path = Path(name)
    if not path.is_file():
        raise UserError(f"{flag}: no such file: {path}")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{flag} {path}: not valid TOML ({exc})") from None


def read_vehicle_toml(name: str, flag: str) -> dict[str, float]:
    """Numeric parameter and mounting values from a TOML file (top level or a [vehicle]
    table); an unknown table or key is named."""
    from mecanum_jax import MOUNT_NAMES, PARAM_NAMES
    from mecanum_jax.logs import SPEC_VEHICLE_KEYS

    path = Path(name)
    data = read_toml(name, flag)
    if "vehicle" in data:
        unknown_tables = sorted(set(data) - {"vehicle", "topics", "wheels"})
        if unknown_tables:
            raise UserError(
                f"{flag} {path}: unknown table(s) or key(s) {', '.join(unknown_tables)}; "
                "a vehicle file has the tables [vehicle], [topics] and [wheels]"
            )
    values = data.get("vehicle", data)
    if isinstance(values, dict):
        known = set(PARAM_NAMES) | set(MOUNT_NAMES) | set(SPEC_VEHICLE_KEYS) | {"topics", "wheels"}
        unknown = sorted(k for k in values if k not in known)
        if unknown:
            tables = [k for k in unknown if isinstance(values[k], dict)]
            raise UserError(
                f"{flag} {path}: unknown key(s) {', '.join(unknown)}; known: "
                f"{', '.join(PARAM_NAMES + MOUNT_NAMES + tuple(SPEC_VEHICLE_KEYS))}"
                + (
                    f"; {', '.join(f'[{k}]' for k in tables)} is a table: a vehicle file has the tables "
                    "[vehicle], [topics] and [wheels]"
                    if tables
                    else ""
                )
            )
        # What describes the recording, not the vehicle, is read by log_spec.
        values = {k: v for k, v in values.items() if k not in ("topics", "wheels", *SPEC_VEHICLE_KEYS)}
    not_numbers = (
        [k for k, v in values.items() if not isinstance(v, (int, float)) or isinstance(v, bool)]
        if isinstance(values, dict)
        else None
    )
    if not_numbers is None or not_numbers:
        which = f" ({', '.join(f'{k} = {values[k]!r}' for k in not_numbers)} is not)" if not_numbers else ""
        raise UserError(
            f"{flag} {path}: expected numeric keys (m0 = 20.0, ...) at the top level or in a [vehicle] table{which}"
        )
    return {k: float(v) for k, v in values.items()}


def vehicle_file(args) -> tuple[str | None, str | None]:
    """The command's vehicle file and the flag that named it (``--vehicle`` or
    ``--params``), or (None, None)."""
    for flag, attr in (("--vehicle", "vehicle"), ("--params", "params")):
        name = getattr(args, attr, None)
        if name:
            return flag, name
    return None, None


def resolve_params(args, run=None, run_name: str = ""):
    """The vehicle's parameters by the one precedence rule of every command, and where
    each value came from.

    Command line (``--rho1``, ``--rho2``) > vehicle file (``--vehicle`` / ``--params``) >
    the log's ``mecanum_jax.vehicle`` metadata (``run``) > the NEXUS defaults.  A ``--rho1``
    (or ``--rho2``) alone keeps rho1 + rho2 of the layers below, so that it moves the centre
    of mass and not the axles.

    Returns:
        ``(params, sources)``: a :class:`mecanum_jax.Params` and, per parameter name, the
        layer that set it (e.g. ``"vehicle file robot.toml"``).
    """
    from mecanum_jax import PARAM_NAMES, ParameterError, Params, nexus_params, split_vehicle

    defaults = nexus_params().to_dict()
    values = {k: float(v) for k, v in defaults.items()}
    sources = dict.fromkeys(PARAM_NAMES, DEFAULT_SOURCE)

    def layer(given: dict, label: str) -> None:
        values.update(given)
        sources.update(dict.fromkeys(given, label))

    if run is not None and run.vehicle:
        layer(
            split_vehicle(run.vehicle)[0],
            f"log metadata ({run_name})" if run_name else "log metadata",
        )
    flag, name = vehicle_file(args)
    if flag and name:
        layer(split_vehicle(read_vehicle_toml(name, flag))[0], f"vehicle file {name}")
    typed = {k: getattr(args, k) for k in ("rho1", "rho2") if getattr(args, k, None) is not None}
    if len(typed) == 1:
        ((given, value),) = typed.items()
        other = "rho2" if given == "rho1" else "rho1"
        wheelbase = values["rho1"] + values["rho2"]
        layer({given: value}, f"command line --{given}")
        layer({other: wheelbase - value}, f"command line --{given} (keeping rho1 + rho2)")
    else:
        for key, value in typed.items():
            layer({key: value}, f"command line --{key}")
    try:
        return Params.from_dict(values, base=nexus_params()), sources
    except (ParameterError, TypeError, ValueError) as exc:
        raise UserError(str(exc)) from None


def vehicle_mounting(args, runs):
    """Where the pose point and the IMU sit: the vehicle file's pose_x, pose_y, imu_x,
    imu_y over each run's own (its metadata, or the geometric centre); one mounting for
    all runs."""
    from mecanum_jax import Mounting, split_vehicle

    from ..fit.run import runs_mounting

    try:
        mounting = runs_mounting(runs)
    except ValueError as exc:
        raise UserError(f"{exc}; fit them separately") from None
    flag, name = vehicle_file(args)
    if name:
        given = split_vehicle(read_vehicle_toml(name, flag))[1]
        if given:
            mounting = Mounting.from_dict({**mounting.to_dict(), **given}, reference=mounting.reference)
    return mounting


def free_names(args, default):
    """``--free`` as a tuple of parameter names (``default`` when not given), checked."""
    import mecanum_jax as mj

    if not args.free:
        return default
    free = tuple(n.strip() for n in args.free.split(","))
    unknown = [n for n in free if n not in mj.PARAM_NAMES]
    if unknown:
        raise UserError(f"--free: unknown parameter(s) {unknown}; choose from {', '.join(mj.PARAM_NAMES)}")
    return free


# ---------------------------------------------------------------------------- logs


def log_spec(args):
    """How the command's recordings are read: --topic and --wheel over the vehicle file's
    [topics] and [wheels] tables and torque_scale, encoder_counts_per_rev,
    joint_velocity_unit (over the log's own names and units)."""
    import mecanum_jax as mj

    flag, name = vehicle_file(args)
    try:
        if name:
            read_vehicle_toml(name, flag)  # names an unknown table or key before anything is read
        spec = mj.spec_from_toml(read_toml(name, flag), source=f"{flag} {name}") if name else mj.LogSpec()
        spec = spec.merged(mj.LogSpec.parse(getattr(args, "topic", None) or (), getattr(args, "wheel", None) or ()))
        counts = getattr(args, "encoder_counts", None)
        if counts is not None:
            try:
                spec = spec.merged(mj.LogSpec(encoder_counts_per_rev=counts))
            except mj.LogError as exc:
                raise UserError(f"--encoder-counts: {exc}") from None
        reverse = getattr(args, "reverse_wheels", None)
        if reverse is not None:
            try:
                wheels = tuple(w.strip() for w in reverse.split(",") if w.strip())
                spec = spec.merged(mj.LogSpec(reversed_wheels=wheels))
            except mj.LogError as exc:
                raise UserError(f"--reverse-wheels: {exc}") from None
        return spec
    except mj.LogError as exc:
        raise UserError(str(exc)) from None


def _without_topics(argv: list[str], roles) -> list[str]:
    """``argv`` less its ``--topic ROLE=...`` for ``roles``."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        item = argv[i]
        value: str | None
        if item == "--topic" and i + 1 < len(argv):
            pair, width = argv[i : i + 2], 2
            value = argv[i + 1]
        else:
            pair, width = [item], 1
            value = item[len("--topic=") :] if item.startswith("--topic=") else None
        if value is None or value.partition("=")[0].strip() not in roles:
            out += pair
        i += width
    return out


def suggest_command(args, suggestions: dict[str, str]) -> str:
    """The user's own command line (``args.argv``: everything typed, the vehicle file,
    --wheel and --encoder-counts included) with ``--topic ROLE=TOPIC`` for each of
    ``suggestions`` in place of the user's own for that role; "" where the command line is
    not known."""
    import shlex

    argv = getattr(args, "argv", None)
    if not argv or not suggestions:
        return ""
    kept = _without_topics(list(argv), set(suggestions))
    for use in suggestions.values():
        kept += ["--topic", use]
    return "mecanum-jax " + shlex.join(kept)


def log_options(args) -> list[str]:
    """The options by which the user said how to read a log (vehicle file, --topic,
    --wheel, --encoder-counts, --reverse-wheels), to carry into a command this one suggests."""
    out: list[str] = []
    flag, name = vehicle_file(args)
    if name:
        out += ["--vehicle", name]
    for item in getattr(args, "topic", None) or ():
        out += ["--topic", item]
    for item in getattr(args, "wheel", None) or ():
        out += ["--wheel", item]
    if getattr(args, "encoder_counts", None) is not None:
        out += ["--encoder-counts", f"{args.encoder_counts:g}"]
    if getattr(args, "reverse_wheels", None):
        out += ["--reverse-wheels", args.reverse_wheels]
    return out


def log_error(exc, args=None, where: str = "") -> UserError:
    """A :class:`mecanum_jax.LogError` as the :class:`UserError` the command prints: its
    message, and where it carries suggestions the whole command to paste with them."""
    text = f"{where}: {exc}" if where else str(exc)
    command = suggest_command(args, getattr(exc, "suggestions", {}) or {}) if args is not None else ""
    return UserError(f"{text}; try: {command}" if command else text)


def load_log(path: str, topics: dict | None = None, args=None, roles=None):
    """load_run with every LogError turned into a UserError and repairs printed; ``args``
    gives the command's --topic, --wheel and vehicle file (:func:`log_spec`); ``roles``
    the streams the command needs (default all), so that its errors and hints name only
    those."""
    import mecanum_jax as mj

    spec = log_spec(args) if args is not None else None
    try:
        run = mj.load_run(path, topics=topics, warn=False, spec=spec, roles=roles)  # repairs are printed below
    except mj.LogError as exc:
        raise log_error(exc, args) from None
    except OSError as exc:
        raise UserError(f"{path}: {exc.strerror or exc}") from None
    for problem in run.problems:
        print(f"warning: {problem}", file=sys.stderr)
    return run


# ---------------------------------------------------------------------------- studies' drive


def add_drive_options(p: argparse.ArgumentParser) -> None:
    """What drives a study (sensitivity, sweep): a paper scenario or a recording."""
    p.add_argument(
        "--scenario",
        metavar="NAME",
        help=f"drive the model with a paper scenario ({SCENARIOS_TEXT})",
    )
    p.add_argument(
        "--run",
        metavar="RUN",
        help="drive the model with a recording's torques from its first pose "
        "(its mecanum_jax.vehicle metadata gives the parameters)",
    )
    p.add_argument(
        "--params",
        metavar="TOML",
        help="TOML of vehicle parameters, over the run's metadata (default: the run's metadata, then the NEXUS values)",
    )
    add_rho_options(p)
    p.add_argument(
        "--dt",
        type=float,
        default=0.01,
        metavar="SECONDS",
        help="step of the torque grid and of the integration [s]",
    )
    add_log_options(p)


def study_drive(args):
    """A study's drive: ``(scenario, params, run, description)`` from --scenario or --run,
    with the parameters by :func:`resolve_params` (the run's metadata counting as a layer)."""
    import mecanum_jax as mj

    if (args.scenario is None) == (args.run is None):
        raise UserError("give exactly one of --scenario NAME or --run RUN.mcap")
    if args.dt <= 0:
        raise UserError("--dt must be positive")
    if args.scenario is not None:
        params, _ = resolve_params(args)
        try:
            return (
                mj.paper_scenario(args.scenario, dt=args.dt),
                params,
                None,
                f"scenario {args.scenario}",
            )
        except ValueError as exc:
            raise UserError(str(exc)) from None
    run = load_log(args.run, args=args)
    params, _ = resolve_params(args, run, args.run)
    try:
        scenario = mj.recorded_scenario(run, args.dt, source=args.run)
    except (mj.LogError, ValueError) as exc:
        raise UserError(str(exc)) from None
    return scenario, params, run, f"torques of {args.run}"


# ---------------------------------------------------------------------------- outputs


def check_output(out: str | None, inputs: list[str | None], flag: str) -> None:
    """Refuse an output that is an input, lies inside an input folder (a rosbag2 folder's
    files are the recording), sits in a folder that does not exist, or (``--plot``,
    ``--report``) is not an image or an HTML file; checked before any work is done."""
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
    if flag == "--report" and out_path.suffix.lower() not in REPORT_SUFFIXES:
        raise UserError(f"--report {out}: give an HTML file name ({', '.join(REPORT_SUFFIXES)})")


def check_outputs(args, attrs: tuple[str, ...], inputs: list[str | None]) -> None:
    """:func:`check_output` for each of the command's output options ``attrs``."""
    for attr in attrs:
        check_output(getattr(args, attr), inputs, f"--{attr.replace('_', '-')}")


def write_json(path: str | None, payload: dict) -> None:
    import json

    from mecanum_jax._atomic import atomic_path

    if path:
        with atomic_path(path) as tmp:
            Path(tmp).write_text(json.dumps(payload, indent=2))
        print(f"wrote {path}")


def write_npz(path, /, **arrays) -> None:  # positional: an array may be called "path"
    import numpy as np

    from mecanum_jax._atomic import atomic_path

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)
    print(f"wrote {path}")


def write_csv(path, header, rows) -> None:
    import numpy as np

    from mecanum_jax._atomic import atomic_path

    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=",".join(header), comments="", fmt="%.10g")
    print(f"wrote {path}")


def plot_paths(path: str, count: int) -> list[str]:
    """``fit.png`` for one run; ``fit.png``, ``fit-run2.png``, ... for several."""
    p = Path(path)
    return [path] + [str(p.with_name(f"{p.stem}-run{i + 1}{p.suffix}")) for i in range(1, count)]


def print_estimates(result, truth: dict[str, float]) -> None:
    """The table of a fit's (or calibration's) free parameters: estimate, standard error,
    95% interval (one-sided at a bound), truth where known; then its warnings."""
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


def significant(value, digits: int = 6) -> str:
    """A number to ``digits`` significant digits (``0.48266666666666674`` -> ``0.482667``);
    text that is not a number as it is."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        return str(value)
    if isinstance(value, str) and value.strip().lstrip("+-").isdigit():
        return value.strip()  # an integer (a format version, a count) stays exact
    return f"{x:.{digits}g}" if math.isfinite(x) else str(x)


# ---------------------------------------------------------------------------- compilation cache


def join_processes(args):
    """distributed: the processes a study runs as (--coordinator, --num-processes,
    --process-id, or SLURM's environment), joined before JAX computes anything.  Returns
    ``(processes, None)``, or ``(processes, exit code)`` in a process that only watched the
    one that ran the study (:func:`identification.studies.distributed.start`)."""
    from ..studies import distributed

    try:
        procs = distributed.from_args(args)
        return procs, distributed.start(procs, watch=True, prog=f"mecanum-jax {args.command}")
    except distributed.DistributedError as exc:
        raise UserError(str(exc)) from None


def enable_float64() -> None:
    """Every command computes in float64 (the identification needs it, and simulations then
    agree with the fits); a script that uses the library chooses for itself."""
    import mecanum_jax as mj

    mj.enable_x64()


def enable_compilation_cache() -> None:
    """The persistent compilation cache, where :func:`mecanum_jax.enable_compilation_cache`
    keeps it."""
    import mecanum_jax as mj

    mj.enable_compilation_cache()


def compile_note(timing: dict) -> str:
    """`` (compiling 27.5 s, 64 programs, 15 read from the compilation cache)``: how much of a
    command's time went to tracing and XLA (:class:`mecanum_jax.CompileClock`)."""
    if not timing:
        return ""
    cached = timing.get("programs_from_cache", 0)
    return (
        f" (compiling {timing['compile_s']:.1f} s, {timing['programs_compiled']} programs"
        + (f", {cached} read from the compilation cache" if cached else "")
        + ")"
    )
