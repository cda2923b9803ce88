"""The command line as a whole: help that stands on its own, errors in the usual form,
one precedence rule for parameter values, and numbers printed to meaningful precision."""

import argparse
import inspect
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.commands import COMMANDS, build_parser
from identification.commands._common import (
    DEFAULT_FREE_TEXT,
    DEFAULT_SOURCE,
    FIT_ITERATIONS,
    FIT_STEP,
    PARAM_NAMES_TEXT,
    SCENARIOS_TEXT,
    resolve_params,
    significant,
    study_drive,
)

DATASETS = Path(__file__).resolve().parent.parent / "datasets"
NAMES = [c.__name__.rsplit(".", 1)[1] for c in COMMANDS]


def _subparsers(parser):
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


# ---------------------------------------------------------------------------- help


@pytest.mark.parametrize("name", NAMES)
def test_every_command_help_has_a_description_defaults_and_examples(name, capsys):
    assert main([name, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: mecanum-jax {name} ")
    command = COMMANDS[NAMES.index(name)]
    assert command.DESCRIPTION.splitlines()[0] in out
    assert "(default: " in out
    examples = out.split("examples:\n", 1)[1].splitlines()
    assert len([line for line in examples if line.strip().startswith(f"mecanum-jax {name} ")]) >= 2


def test_the_command_list_says_what_each_command_does(capsys):
    assert main(["--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())  # help wraps the lines
    for command, name in zip(COMMANDS, NAMES):
        assert f"{name} {' '.join(command.HELP.split())}" in out, name
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("mecanum-jax ")


def test_every_option_has_help_and_shows_the_default_it_has():
    for name, sub in _subparsers(build_parser()).items():
        formatter = sub._get_formatter()
        for action in sub._actions:
            if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
                continue
            flag = action.option_strings[0] if action.option_strings else action.dest
            assert action.help and action.help is not argparse.SUPPRESS, (name, flag)
            text = formatter._expand_help(action)
            if action.option_strings and action.default is not None and action.default is not False:
                assert _says_default(text, action.default), (name, flag, action.default, text)


def _says_default(text: str, default) -> bool:
    """Whether a help text names ``default`` as the default: "(default: X)" or "(default X)"
    with X that value (a number read as a number), or a choice marked "X (default)"."""
    import re

    said = re.findall(r"\(default:? ([^)]*)\)", text) + re.findall(r"([\w.-]+) \(default\)", text)
    for value in said:
        if value.strip() == str(default):
            return True
        if isinstance(default, (int, float)) and not isinstance(default, bool):
            try:
                if float(value) == float(default):
                    return True
            except ValueError:
                pass
    return False


def test_a_help_text_without_its_default_is_caught():
    assert _says_default("steps per run (default: 5)", 5) and _says_default("wait (default 120)", 120.0)
    assert _says_default("check (default): held", "check")
    assert not _says_default("steps per run, as the default says", 5)
    assert not _says_default("steps per run (default: 6)", 5)
    assert not _says_default("auto (default): free", "check")


def test_help_texts_say_what_the_library_does():
    from identification.fit.problem import DEFAULT_FREE, Transform
    from identification.fit.run import fit_runs, start_points

    assert DEFAULT_FREE_TEXT == ",".join(DEFAULT_FREE)
    assert PARAM_NAMES_TEXT == ", ".join(mj.PARAM_NAMES)
    assert SCENARIOS_TEXT == ", ".join(mj.SCENARIOS)
    assert FIT_STEP == inspect.signature(fit_runs).parameters["dt"].default
    assert FIT_ITERATIONS == inspect.signature(fit_runs).parameters["max_iter"].default
    # fit --starts: "scale each free parameter by a factor drawn log-uniformly from [1/2, 2]".
    base = mj.nexus_params()
    transform = Transform(base, ("m0", "J0"))
    factors = np.array(
        [
            [v / float(getattr(base, n)) for n, v in transform.values(z).items()]
            for z in start_points(transform, 400, seed=3)
        ]
    )
    assert np.all(factors[0] == 1.0)  # the given start first
    assert factors.min() >= 0.5 - 1e-12 and factors.max() <= 2.0 + 1e-12
    assert factors.min() < 0.52 and factors.max() > 1.9  # the whole range, not a narrower one


# ---------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    "argv, prog, words",
    [
        (["fit"], "mecanum-jax fit", "the following arguments are required: RUN"),
        (["simulate"], "mecanum-jax simulate", "required: --scenario"),
        (["frobnicate"], "mecanum-jax", "invalid choice"),
        (
            ["sweep", "--scenario", "forward", "--param", "m0=1:2:3", "--dt", "fast"],
            "mecanum-jax sweep",
            "argument --dt: invalid float value: 'fast'",
        ),
    ],
)
def test_command_line_mistakes_print_the_usage_then_one_error_line(argv, prog, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert lines[0].startswith(f"usage: {prog} ")
    assert lines[-1].startswith(f"{prog}: error: ") and words in lines[-1], err
    assert sum("error" in line for line in lines) == 1 and "Traceback" not in err


def test_user_errors_are_one_line_named_by_the_command(capsys):
    assert main(["simulate", "--scenario", "forward", "--dt", "0"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "mecanum-jax simulate: error: --dt must be positive, got 0.0"


def test_fit_checks_its_numbers_once_in_the_library(tmp_path, capsys):
    from identification.fit.run import fit_runs

    with pytest.raises(ValueError, match="dt must be positive"):
        fit_runs([mj.RunLog()], dt=0.0)
    with pytest.raises(ValueError, match="delay must be non-negative"):
        fit_runs([mj.RunLog()], delay=-0.01)
    log = mj.save_run(tmp_path / "tiny.mcap", _tiny_run())
    assert main(["fit", str(log), "--starts", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "mecanum-jax fit: error: starts must be at least 1, got 0"


# ---------------------------------------------------------------------------- precedence


def _tiny_run(vehicle=None) -> mj.RunLog:
    """A 1 s run with torques and pose (the content does not matter to these tests)."""
    t = np.arange(51) * 0.02
    torques = mj.Stream(t, np.full((51, 4), 0.1))
    pose = mj.Stream(t + 0.005, np.column_stack([0.1 * t, 0.0 * t, 0.0 * t]))
    return mj.RunLog(torques=torques, pose=pose, vehicle=dict(vehicle or {}))


def test_parameter_values_follow_one_precedence_rule(tmp_path):
    """command line > vehicle file > log metadata > built-in default, with the source of each."""
    vehicle = tmp_path / "robot.toml"
    vehicle.write_text("[vehicle]\nm0 = 23.0\nrho1 = 0.22\n")
    run = _tiny_run({"m0": 21.0, "J0": 0.5, "rho1": 0.25, "rho2": 0.15})
    args = argparse.Namespace(vehicle=str(vehicle), rho1=None, rho2=None)
    params, sources = resolve_params(args, run, "run.mcap")
    assert float(params.m0) == 23.0 and sources["m0"] == f"vehicle file {vehicle}"
    assert float(params.J0) == 0.5 and sources["J0"] == "log metadata (run.mcap)"
    assert float(params.rho2) == 0.15 and sources["rho2"] == "log metadata (run.mcap)"
    assert float(params.m1) == float(mj.nexus_params().m1) and sources["m1"] == DEFAULT_SOURCE
    # --rho1 on the command line wins, and keeps rho1 + rho2 of the layers below (0.22 + 0.15).
    args = argparse.Namespace(params=str(vehicle), rho1=0.1, rho2=None)
    params, sources = resolve_params(args, run, "run.mcap")
    assert float(params.rho1) == 0.1 and float(params.rho2) == pytest.approx(0.27)
    assert sources["rho1"] == "command line --rho1" and "--rho1" in sources["rho2"]
    assert float(params.m0) == 23.0 and float(params.J0) == 0.5


def test_studies_read_the_run_metadata_under_the_vehicle_file_and_the_command_line(tmp_path):
    """sensitivity and sweep with --run: once the vehicle file replaced the run's metadata
    and the run's metadata replaced --rho1; now both follow the rule."""
    run_path = mj.save_run(tmp_path / "run.mcap", _tiny_run({"m0": 21.0, "J0": 0.5, "rho1": 0.25, "rho2": 0.15}))
    vehicle = tmp_path / "robot.toml"
    vehicle.write_text("m0 = 23.0\n")
    parser = build_parser()
    args = parser.parse_args(["sensitivity", "--run", str(run_path), "--params", str(vehicle), "--dt", "0.02"])
    scenario, params, _, _ = study_drive(args)
    assert float(params.m0) == 23.0 and float(params.J0) == 0.5
    args = parser.parse_args(["sweep", "--run", str(run_path), "--rho1", "0.1", "--param", "m0=20:22:2"])
    scenario, params, _, _ = study_drive(args)
    assert float(params.rho1) == 0.1 and float(params.rho2) == pytest.approx(0.3)
    assert float(params.m0) == 21.0
    # The grid and start of the recording (mecanum_jax.recorded_scenario).
    # The grid starts at the first step (10 ms) at or after the first pose (5 ms), from the
    # pose there, x = 0.1 (t - 0.005); it ends one torque interval after the last stamp.
    assert scenario.start_pose[0] == pytest.approx(0.1 * (0.01 - 0.005), abs=1e-12)
    assert abs(len(scenario.torques) * 0.01 - (1.02 - 0.01)) <= 0.01


def test_fit_says_where_each_fixed_value_came_from(tmp_path, capsys, monkeypatch):
    """The printed table and the JSON: vehicle file, log metadata or default, per fixed
    parameter (the fit itself replaced by one that returns what it was given)."""
    import json

    import identification.fit.run as fit
    from identification.fit.run import FitResult

    def fake_fit_runs(runs, free, base, **kwargs):
        fixed = {n: float(getattr(base, n)) for n in mj.PARAM_NAMES if n not in free}
        return FitResult(
            free=tuple(free),
            estimates={n: float(getattr(base, n)) for n in free},
            std={n: 0.1 for n in free},
            ci95={n: (0.0, 1.0) for n in free},
            fixed=fixed,
            correlation=np.eye(len(free)),
            condition_number=1.0,
            unidentifiable=[],
            residual_rms={"pose_xy_m": 1e-3, "pose_psi_rad": 1e-3},
            sigma={},
            converged=True,
            iterations=1,
            wall_time_s=0.0,
            cost=0.0,
            initial_states=[np.zeros(10)],
        )

    monkeypatch.setattr(fit, "fit_runs", fake_fit_runs)
    log = mj.save_run(tmp_path / "run.mcap", _tiny_run({"J2": 3e-4, "R": 0.06}))
    vehicle = tmp_path / "robot.toml"
    vehicle.write_text("[vehicle]\nR = 0.051\n")
    out = tmp_path / "fit.json"
    assert main(["fit", str(log), "--vehicle", str(vehicle), "--free", "m0,J0", "--out", str(out), "--quiet"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines() if line.strip()}
    assert "fixed from" in rows["fixed"]
    assert rows["R"].split()[1] == "0.051" and rows["R"].endswith(f"vehicle file {vehicle}")
    assert rows["J2"].split()[1] == "0.0003" and rows["J2"].endswith(f"log metadata ({log})")
    assert rows["l"].endswith(DEFAULT_SOURCE)
    assert "m0" in rows and "fixed from" not in rows["m0"]
    saved = json.loads(out.read_text())["fixed_from"]
    assert set(saved) == set(mj.PARAM_NAMES) - {"m0", "J0"} and saved["R"] == f"vehicle file {vehicle}"


# ---------------------------------------------------------------------------- numbers


def test_inspect_prints_metadata_to_six_significant_digits(capsys):
    assert main(["inspect", str(DATASETS / "nexus_run.mcap")]) == 0
    out = capsys.readouterr().out
    assert "J0 = 0.482667," in out and "0.48266666666666674" not in out
    assert "format_version = 2," in out  # an integer stays as it is
    assert significant("0.00037500000000000006") == "0.000375" and significant("synthetic run") == "synthetic run"


def test_the_command_line_and_its_help_start_without_jax():
    """bench must set the CPU device count before JAX starts, and --help need not wait for it."""
    import subprocess
    import sys

    code = (
        "import sys; from identification.cli import build_parser; build_parser().format_help(); "
        "assert 'jax' not in sys.modules, 'jax was imported'; print('OK')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]


@pytest.mark.parametrize(
    "text, said",
    [
        ('[vehicle]\nm0 = "heavy"\n', "(m0 = 'heavy' is not)"),
        (
            "[vehicel]\nm0 = 20.0\n",
            "[vehicel] is a table: a vehicle file has the tables [vehicle], [topics] and [wheels]",
        ),
        ("[vehicle]\nm0 = 20.0\n\n[topic]\npose = '/p'\n", "unknown table(s) or key(s) topic"),
        ("[vehicle]\nmass = 20.0\n", "unknown key(s) mass; known: m0"),
    ],
)
def test_a_vehicle_file_mistake_is_named_in_one_line(tmp_path, capsys, text, said):
    vehicle = tmp_path / "robot.toml"
    vehicle.write_text(text)
    assert main(["inspect", str(DATASETS / "nexus_run.mcap"), "--vehicle", str(vehicle)]) == 2
    err = capsys.readouterr().err
    assert said in err and len(err.strip().splitlines()) == 1, err
