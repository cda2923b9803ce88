"""The paper's scenarios and the ``simulate`` command."""

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main


def test_standard_motions_go_where_their_names_say():
    p = mj.nexus_params()  # rho1 = rho2
    expect = {
        "forward": (1, 0, 0),
        "backward": (-1, 0, 0),
        "left": (0, 1, 0),
        "right": (0, -1, 0),
        "forward-left": (1, 1, 0),
        "forward-right": (1, -1, 0),
        "backward-left": (-1, 1, 0),
        "backward-right": (-1, -1, 0),
        "rotate-left": (0, 0, 1),
        "rotate-right": (0, 0, -1),
    }
    for name, signs in expect.items():
        sc = mj.paper_scenario(name, dt=0.02)
        final = np.asarray(mj.simulate(p, mj.rest_state(), sc.torques, sc.dt).pose[-1])
        for value, sign in zip(final, signs):
            if sign == 0:
                assert abs(value) < 1e-9, (name, final)
            else:
                assert np.sign(value) == sign and abs(value) > 0.1, (name, final)


def test_off_centre_mass_bends_the_right_motion():
    """Fig. 8: with rho1 != rho2 the strafing motion turns; with rho1 = rho2 it does not."""
    sc = mj.paper_scenario("right", dt=0.02)
    straight = mj.simulate(mj.nexus_params(rho1=0.2), mj.rest_state(), sc.torques, sc.dt)
    bent = mj.simulate(mj.nexus_params(rho1=0.1), mj.rest_state(), sc.torques, sc.dt)
    assert abs(float(straight.pose[-1, 2])) < 1e-12
    assert abs(float(bent.pose[-1, 2])) > 0.05


def test_complex_scenario_ends_at_rest_without_friction():
    sc = mj.paper_scenario("complex", dt=0.02)
    assert sc.duration == pytest.approx(16.0)
    traj = mj.simulate(mj.nexus_params(), mj.rest_state(), sc.torques, sc.dt)
    np.testing.assert_allclose(traj.velocity[-1], 0.0, atol=1e-9)
    assert np.ptp(np.asarray(traj.pose[:, 0])) > 0.5 and np.ptp(np.asarray(traj.pose[:, 1])) > 0.5


def test_unknown_scenario():
    with pytest.raises(ValueError, match="unknown scenario"):
        mj.paper_scenario("sideways")


def test_simulate_cli_writes_npz_and_plot(tmp_path, capsys):
    out, png = tmp_path / "run.npz", tmp_path / "run.png"
    assert (
        main(["simulate", "--scenario", "forward-right", "--rho1", "0.15", "--out", str(out), "--plot", str(png)]) == 0
    )
    data = np.load(out)
    assert data["pose"].shape == (201, 3) and data["torques"].shape == (200, 4)
    assert float(data["param_rho2"]) == pytest.approx(0.25)  # rho1 + rho2 kept at 0.4 m
    assert png.stat().st_size > 10_000
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind


@pytest.mark.parametrize(
    "argv,words",
    [
        (["simulate", "--scenario", "sideways"], "unknown 'sideways'"),
        (["simulate", "--scenario", "forward", "--rho1", "-0.1"], "rho1 must be non-negative"),
        (["simulate", "--scenario", "forward", "--dt", "0"], "--dt must be positive"),
        (["simulate", "--scenario", "forward", "--params", "/nonexistent.toml"], "no such file"),
        (["simulate", "--scenario", "forward", "--out", "/nonexistent/dir/run.npz"], "does not exist"),
        (["simulate", "--scenario", "forward", "--out", "run.csv"], "use a .npz or .mcap"),
        # Mistakes in the command line itself (["simulate"], ["frobnicate"]) print argparse's
        # usage before their one error line: tests/test_cli.py.
    ],
)
def test_simulate_cli_user_errors_are_one_line_exit_2(argv, words, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_params_toml(tmp_path, capsys):
    toml = tmp_path / "robot.toml"
    toml.write_text("[vehicle]\nm0 = 25.0\nrho1 = 0.18\nrho2 = 0.22\n")
    assert main(["simulate", "--scenario", "forward", "--params", str(toml), "--dt", "0.02"]) == 0
    assert "rho1 = 0.18" in capsys.readouterr().out
    toml.write_text("[vehicle]\nm0 = -1.0\n")
    assert main(["simulate", "--scenario", "forward", "--params", str(toml)]) == 2
    assert "m0 must be positive" in capsys.readouterr().err
    toml.write_text("m0 = = 3")
    assert main(["simulate", "--scenario", "forward", "--params", str(toml)]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    # Never over an input.
    assert main(["simulate", "--scenario", "forward", "--params", str(toml), "--out", str(toml)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err


def test_a_recording_drives_the_model_on_the_fits_grid():
    """recorded_scenario: the grid starts on the torque stamps at the first step at or after
    the first pose, holds each interval's midpoint sample, and starts from the pose there."""
    t = np.arange(10) * 0.1
    values = np.outer(np.arange(10), np.ones(4))  # torque k during [0.1 k, 0.1 (k + 1))
    pose = mj.Stream(t + 0.25, np.column_stack([t, 2 * t, 0 * t]))
    sc = mj.recorded_scenario(mj.RunLog(torques=mj.Stream(t, values), pose=pose), 0.1, source="r.mcap")
    assert sc.dt == 0.1 and sc.name == "r.mcap"
    np.testing.assert_array_equal(sc.torques[:, 0], np.arange(3, 10))  # from t = 0.3 to 1.0
    assert sc.start_pose == pytest.approx((0.05, 0.1, 0.0))
    np.testing.assert_allclose(sc.initial_state().pose, [0.05, 0.1, 0.0])
    with pytest.raises(mj.MissingTopicsError, match="r.mcap: this needs"):
        mj.recorded_scenario(mj.RunLog(torques=mj.Stream(t, values)), 0.1, source="r.mcap")
    for dt in (0.0, -0.01):
        with pytest.raises(ValueError, match="dt must be positive"):
            mj.recorded_scenario(mj.RunLog(torques=mj.Stream(t, values), pose=pose), dt)
        with pytest.raises(ValueError, match="dt must be positive"):
            mj.paper_scenario("forward", dt=dt)
