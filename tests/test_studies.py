"""Sensitivities, sweeps and Monte Carlo studies (issue 5)."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.studies.montecarlo import METRICS, MonteCarloSpec, SpecError, run_monte_carlo
from identification.studies.sensitivity import parse_axis, run_sweep, trajectory_sensitivities

FRICTION = mj.nexus_params(rho1=0.17, b=0.002, tau_c=0.01, omega_s=1.0)


def test_sensitivities_agree_with_central_differences():
    sc = mj.paper_scenario("forward-right", dt=0.02)
    names = ("m0", "J0", "J1", "rho1", "R", "b", "tau_c")
    sens = trajectory_sensitivities(FRICTION, sc.torques, sc.dt, names=names)
    for j, n in enumerate(names):
        v = float(getattr(FRICTION, n))
        h = 1e-5 * v

        def out(value):
            traj = mj.simulate(FRICTION.replace(**{n: value}), mj.rest_state(), sc.torques, sc.dt)
            return np.concatenate([np.asarray(traj.pose), np.asarray(traj.wheel_angles)], axis=1)

        fd = (out(v + h) - out(v - h)) / (2 * h)
        scale = np.max(np.abs(fd))
        assert scale > 0, n
        np.testing.assert_allclose(sens.raw[:, :, j], fd, rtol=1e-5, atol=1e-6 * scale, err_msg=n)
    # Normalised = raw * p / RMS(output); the ranking covers every parameter once.
    y_rms = np.sqrt(np.mean(sens.outputs**2, axis=0))
    np.testing.assert_allclose(sens.normalised[:, 0, 0], sens.raw[:, 0, 0] * FRICTION.m0 / y_rms[0])
    assert sorted(n for n, _ in sens.ranking()) == sorted(names)


def test_sweep_grid_points_equal_single_runs():
    sc = mj.paper_scenario("forward-right", dt=0.02)
    axes = [parse_axis("rho1=0.15:0.25:5"), parse_axis("m0=15:25:3")]
    res = run_sweep(FRICTION, axes, sc.torques, sc.dt, chunk_size=4)
    assert res.metrics["final_x"].shape == (5, 3)
    nominal = mj.simulate(FRICTION, mj.rest_state(), sc.torques, sc.dt)
    for i, rho1 in enumerate(axes[0][1]):
        for k, m0 in enumerate(axes[1][1]):
            p = FRICTION.replace(rho1=rho1, rho2=0.4 - rho1, m0=m0)
            traj = mj.simulate(p, mj.rest_state(), sc.torques, sc.dt)
            assert res.metrics["final_x"][i, k] == pytest.approx(float(traj.pose[-1, 0]), rel=1e-12)
            assert res.metrics["final_psi"][i, k] == pytest.approx(float(traj.pose[-1, 2]), rel=1e-12, abs=1e-15)
            dev = np.linalg.norm(np.asarray(traj.pose[:, :2] - nominal.pose[:, :2]), axis=1)
            assert res.metrics["max_deviation"][i, k] == pytest.approx(dev.max(), rel=1e-10, abs=1e-14)
    for bad in ("rho1=0.1:0.2", "mass=1:2:3", "m0=a:2:3"):
        with pytest.raises(ValueError, match="--param"):
            parse_axis(bad)
    with pytest.raises(mj.ParameterError, match="m0 must be positive"):
        run_sweep(FRICTION, [parse_axis("m0=-1:2:3")], sc.torques, sc.dt)


def _ramp_spec(**extra):
    return MonteCarloSpec.from_dict(
        {"scenario": "forward", "dt": 0.02, "params": {"m0": {"dist": "uniform", "low": 15.0, "high": 25.0}}, **extra}
    )


def test_monte_carlo_mean_converges_to_the_closed_form():
    """Forward ramp without friction: x(T) = 4 (M_max / 2) T^2 / (6 R (m + 4 k)) (model-notes
    section 5), with m = m0 + 4 m1; for m0 ~ U(a, b) its mean is c ln((b + r) / (a + r)) / (b - a)."""
    spec = _ramp_spec()
    res = run_monte_carlo(spec, 4000, seed=3, chunk_size=1024)
    p = spec.base
    rest = float(mj.total_mass(p) - p.m0 + 4 * mj.wheel_inertia_ratio(p))
    c = 4 * 0.45 / float(p.R) * 2.0**3 / 6
    exact = c * np.log((25 + rest) / (15 + rest)) / 10
    x = res.metrics[:, METRICS.index("final_x")]
    assert abs(x.mean() - exact) < 4 * x.std(ddof=1) / np.sqrt(len(x))
    # and each variant is the closed form of its own m0 (independent of the averaging)
    m0 = np.asarray([float(spec.variant(i, 3)[0].m0) for i in range(5)])
    # (dt = 0.02: the midpoint-held ramp has the exact impulse, its position is off by
    # O(dt^2), 5e-5 here, far below the Monte Carlo error of the mean)
    np.testing.assert_allclose(x[:5], c / (m0 + rest), rtol=1e-4)


def test_monte_carlo_is_identical_for_any_chunk_size():
    spec = MonteCarloSpec.from_dict(
        {
            "scenario": "forward-right",
            "dt": 0.05,
            "params": {
                "m0": {"dist": "normal", "mean": 20.0, "std": 2.0},
                "rho1": {"dist": "normal", "mean": 0.2, "std": 0.03},
                "J0": {"dist": "lognormal", "median": 0.48, "sigma": 0.1},
            },
            "initial": {"pose_std": [0.01, 0.01, 0.02]},
            "torques": {"noise_std": 0.02, "gain_std": 0.03},
        }
    )
    a = run_monte_carlo(spec, 300, seed=7, chunk_size=64)
    b = run_monte_carlo(spec, 300, seed=7, chunk_size=256)
    np.testing.assert_array_equal(a.metrics, b.metrics)
    np.testing.assert_array_equal(a.drawn, b.drawn)
    np.testing.assert_array_equal(a.band_offsets, b.band_offsets)
    drop_time = lambda s: {k: v for k, v in s.items() if k != "wall_time_s"}  # noqa: E731
    assert drop_time(a.summary()) == drop_time(b.summary())
    # A later range of the same study (another host's share) is the tail of a longer one:
    # bit for bit when it starts on a block boundary (64), to rounding otherwise.
    tail = run_monte_carlo(spec, 108, seed=7, first=192, chunk_size=64)
    np.testing.assert_array_equal(tail.metrics, a.metrics[192:])
    tail = run_monte_carlo(spec, 100, seed=7, first=200, chunk_size=64)
    np.testing.assert_allclose(tail.metrics, a.metrics[200:], rtol=1e-13, atol=1e-15)
    # Bounds hold: truncated normal rho1 stays within [0, rho1 + rho2].
    rho1 = np.asarray([float(spec.variant(i, 7)[0].rho1) for i in range(50)])
    assert np.all((rho1 > 0) & (rho1 < 0.4)) and rho1.std() > 0.01


def test_monte_carlo_on_two_cpu_devices_is_identical():
    code = textwrap.dedent(
        f"""
        import jax, numpy as np, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_studies import _ramp_spec
        from identification.studies.montecarlo import run_monte_carlo
        assert len(jax.devices()) == 2
        spec = _ramp_spec(torques={{"noise_std": 0.05}})
        one = run_monte_carlo(spec, 300, seed=5, chunk_size=128, devices=jax.devices()[:1])
        two = run_monte_carlo(spec, 300, seed=5, chunk_size=128)
        assert np.array_equal(one.metrics, two.metrics)
        assert np.array_equal(one.band_offsets, two.band_offsets)
        print("OK")
    """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


def test_spec_errors_name_the_field():
    for bad, words in [
        ({"scenario": "forward", "params": {"m0": {"dist": "gauss"}}}, "params.m0"),
        ({"scenario": "forward", "params": {"mass": {"dist": "normal", "mean": 1, "std": 1}}}, "unknown parameter"),
        ({"scenario": "forward", "params": {"m0": {"dist": "normal", "mean": 20}}}, "needs mean and std"),
        ({"scenario": "forward", "params": {"rho1": {"dist": "uniform", "low": 0.1, "high": 0.5}}}, "uniform needs"),
        ({"scenario": "sideways"}, "sideways"),
        ({"params": {}}, "exactly one of"),
        ({"scenario": "forward", "colour": 1}, "unknown key"),
    ]:
        with pytest.raises(SpecError, match=words):
            MonteCarloSpec.from_dict(bad)


def test_a_misspelt_key_of_a_spec_is_named(tmp_path, capsys):
    """stdev for std: the error names the unknown key and what it could be, not only the
    key it left out; the [initial] and [torques] tables no longer ignore one."""
    normal = {"dist": "normal", "mean": 20.0, "stdev": 2.0}
    for bad, words in [
        (
            {"scenario": "forward", "params": {"m0": normal}},
            r"\[params.m0\]: unknown key 'stdev' \(expected one of dist, mean, std, low, high\)",
        ),
        (
            {"scenario": "forward", "params": {"m0": {"dist": "uniform", "low": 15.0, "high": 25.0, "mean": 20.0}}},
            r"unknown key 'mean' \(expected one of dist, low, high\)",
        ),
        (
            {"scenario": "forward", "torques": {"noise_stdev": 0.01}},
            r"\[torques\]: unknown key 'noise_stdev' \(expected one of noise_std, gain_std\)",
        ),
        ({"scenario": "forward", "initial": {"pose_sd": [0.0, 0.0, 0.0]}}, "unknown key 'pose_sd'"),
    ]:
        with pytest.raises(SpecError, match=words):
            MonteCarloSpec.from_dict(bad)
    spec = tmp_path / "spec.toml"
    spec.write_text('scenario = "forward"\n[params.m0]\ndist = "normal"\nmean = 20.0\nstdev = 2.0\n')
    assert main(["montecarlo", "--spec", str(spec), "--n", "2", "--out", str(tmp_path / "mc")]) == 2
    err = capsys.readouterr().err
    assert "unknown key 'stdev'" in err and len(err.strip().splitlines()) == 1


def test_study_commands_write_their_outputs(tmp_path, capsys):
    spec = tmp_path / "spec.toml"
    spec.write_text(
        'scenario = "forward-right"\ndt = 0.05\n[params.rho1]\ndist = "normal"\nmean = 0.2\n'
        'std = 0.03\n[params.m0]\ndist = "normal"\nmean = 20.0\nstd = 2.0\n'
    )
    out = tmp_path / "mc"
    assert main(["montecarlo", "--spec", str(spec), "--n", "500", "--seed", "1", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n"] == 500 and summary["final_offset"]["p95"] > summary["final_offset"]["p50"] > 0
    assert (out / "montecarlo.png").stat().st_size > 20_000
    assert np.load(out / "variants.npz")["metrics"].shape == (500, len(METRICS))
    assert (
        main(
            [
                "sensitivity",
                "--scenario",
                "forward-right",
                "--dt",
                "0.05",
                "--plot",
                str(tmp_path / "s.png"),
                "--out",
                str(tmp_path / "s.npz"),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "rank" in captured.out
    assert "sensitivity: done in" in captured.err and "compile" in captured.err  # progress on stderr
    assert np.load(tmp_path / "s.npz")["raw"].shape[1:] == (7, len(mj.PARAM_NAMES))
    assert (
        main(
            [
                "sweep",
                "--scenario",
                "forward",
                "--dt",
                "0.05",
                "--param",
                "m0=15:25:4",
                "--csv",
                str(tmp_path / "w.csv"),
                "--plot",
                str(tmp_path / "w.png"),
                "--quiet",
            ]
        )
        == 0
    )
    rows = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1)
    assert rows.shape == (4, 1 + len(METRICS)) and np.all(np.diff(rows[:, 1]) < 0)  # heavier: shorter
    capsys.readouterr()
    for argv, words in [
        (["montecarlo", "--spec", str(tmp_path / "none.toml"), "--n", "5", "--out", str(out)], "no such file"),
        (["montecarlo", "--spec", str(spec), "--n", "0", "--out", str(out)], "--n"),
        (["sweep", "--scenario", "forward", "--param", "m0=1:2"], "NAME=LOW:HIGH:N"),
        (["sweep", "--param", "m0=1:2:3"], "exactly one of"),
        (["sensitivity", "--scenario", "forward", "--free", "mass"], "unknown parameter"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, (argv, err)


def _design_check():
    """examples/design_check.py, the independent check of a design (a plain Python loop
    of the PI law around ``mecanum_jax.final_state`` at 1 ms)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "examples" / "design_check.py"
    spec = importlib.util.spec_from_file_location("design_check", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


#: The command line of the short closed-loop design the tests below share (2 s, arena
#: +-1 m, so that the limits bind); :func:`short_design` is the same design from Python, so
#: the command line reuses its compiled programs (compiling them is nearly all of its cost).
SHORT_DESIGN = ["design", "--duration", "2", "--iterations", "12", "--free", "m0,J1", "--arena", "1"]


@pytest.fixture(scope="module")
def short_design():
    from identification.studies.design import design_experiment

    return design_experiment(mj.nexus_params(), free=("m0", "J1"), duration=2.0, iterations=12, arena=1.0)


def test_experiment_design_holds_the_limits_at_every_vehicle(short_design):
    """The short closed-loop design keeps every draw within the limits, and so does an
    independent simulation at the issue's vehicles; its torques played open loop do not
    (the command line's refusal of them is in the next test).  The 20 s acceptance check is
    test_experiment_design_acceptance (slow)."""
    from identification.studies.design import prior_draws

    d = short_design
    check = _design_check()
    p = mj.nexus_params(**d.assumed)  # the prior the design drew around
    assert d.assumed == {"b": 1e-3, "tau_c": 1e-2}  # friction the vehicle does not give, said so
    assert not prior_draws(mj.nexus_params(b=0.003, tau_c=0.02), ("b", "tau_c")).assumed  # given
    assert d.feasible and d.loop == "closed" and len(d.worst) == 16
    assert d.log_det > d.initial_log_det
    label, reach, _, speed = d.worst_case
    assert reach <= 1.0 and speed <= 1.5, d.worst
    for name in check.CASES:
        q = check.case_params(p, name)
        pose, v, torques = check.play_closed_loop(q, d.wheel_ref, 0.01, 0.9, d.pi)
        assert np.max(np.abs(pose[:, :2])) <= 1.0 and np.max(v) <= 1.5, name
        assert np.all(np.abs(torques) <= 0.9)
    # The design's own rollout at the prior is the independent one's (1 ms against 10 ms steps).
    pose, _, torques = check.play_closed_loop(p, d.wheel_ref, 0.01, 0.9, d.pi)
    np.testing.assert_allclose(pose[:, :2], d.path[:, :2], atol=5e-3)
    np.testing.assert_allclose(torques, d.torques, atol=0.02)
    # Open loop, the same torques take some draws out of the arena.
    assert not d.open_loop_holds() and max(r for r, _ in d.open_loop_worst.values()) > 1.0


def test_design_cli_writes_velocity_programmes_and_refuses(short_design, tmp_path, capsys):
    argv = [*SHORT_DESIGN, "--quiet"]
    out = [
        "--csv",
        str(tmp_path / "d.csv"),
        "--plot",
        str(tmp_path / "d.png"),
        "--out",
        str(tmp_path / "d.npz"),
        "--out-velocity-bag",
        str(tmp_path / "vel"),
        "--out-cmd-vel",
        str(tmp_path / "cmd.mcap"),
    ]
    assert main(argv + out) == 0
    text = capsys.readouterr().out
    assert "worst over the draws" in text and "the design assumed b = 0.001" in text
    csv = np.loadtxt(tmp_path / "d.csv", delimiter=",", skiprows=1)
    assert csv.shape[1] == 12
    # The command line's design is the library's.
    np.testing.assert_allclose(
        csv[:, 1:],
        np.hstack([short_design.torques, short_design.wheel_ref, short_design.body_ref]),
        rtol=1e-9,
        atol=1e-12,
    )  # %.10g
    # --out once failed: the design's path array clashed with the writer's own argument name.
    with np.load(tmp_path / "d.npz") as npz:
        assert npz["torques"].shape[1] == 4 and npz["path"].shape[0] == npz["time"].shape[0] + 1  # and the start
        assert npz["wheel_ref"].shape == npz["torques"].shape
    info = mj.describe_log(tmp_path / "cmd.mcap")
    assert info["topics"]["/cmd_vel"]["count"] == 201
    assert mj.describe_log(tmp_path / "vel")["topics"]["/velocity_controller/commands"]["count"] == 201
    # Its torques do not hold open loop (previous test): --out-bag is refused, pointing at
    # the velocity programme, and nothing is written.
    assert main(argv + ["--out-bag", str(tmp_path / "effort")]) == 1
    err = capsys.readouterr().err
    assert "refusing --out-bag" in err and "--out-velocity-bag" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "effort").exists()
    # Information that cannot be had: exit 1, one line, nothing written.
    assert main(argv + ["--require", "m0=1e-12", "--out-velocity-bag", str(tmp_path / "v2")]) == 1
    err = capsys.readouterr().err
    assert "--require" in err and len(err.strip().splitlines()) == 1 and not (tmp_path / "v2").exists()
    for bad, words in [
        (["--free", "mass"], "unknown parameter"),
        (["--spread", "m0"], "NAME=NUMBER"),
        (["--sensor", "pose_hz=3"], "unknown name"),
        (["--loop", "open", "--out-cmd-vel", "x.mcap"], "closed-loop"),
        (["--like", str(tmp_path / "nothing.mcap")], "nothing.mcap"),
    ]:
        assert main(["design", *bad]) == 2, bad
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.slow
def test_experiment_design_acceptance(tmp_path):
    """Issue 33's acceptance (about 5 min on 2 busy cores: the design 4 min, the fits 1):
    ``python examples/design_check.py --duration 20 --out check.json``."""
    check = _design_check()
    out = tmp_path / "check.json"
    assert check.main(["--duration", "20", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    for name, row in result["limits"].items():
        assert row["closed_reach_m"] <= 2.5 and row["closed_speed_m_s"] <= 1.6, name
    assert result["geometric_mean_designed_over_arcs"] < 1
    for n, ratio in result["fitted_over_predicted"]["designed"].items():
        assert 1 / 1.5 <= ratio <= 1.5, (n, ratio)


def test_package_exports_load_lazily():
    code = (
        "import sys, identification; assert 'jax' not in sys.modules; "
        "from identification import fit_runs, run_monte_carlo, trajectory_sensitivities; print('OK')"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]
