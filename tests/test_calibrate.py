"""Kinematic calibration from wheel angles and pose: robust to mocap spikes, near-duplicate
stamps and dropouts; no torques needed."""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj
import mecanum_jax.logs
from identification.cli import main
from identification.fit.calibrate import calibrate_run, calibration_truth

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
sys.path.insert(0, str(DATASETS))
import generate  # noqa: E402

sys.path.pop(0)


def _damaged_kinematic_run(seed=5):
    """A realistic run without torques whose mocap has what real mocap has: 1% spikes
    (5 cm, 0.2 rad), 3% near-duplicate stamps 2 us apart, and two dropouts."""
    run = generate.nexus_run(seed=seed, waypoints=generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)])
    rng = np.random.default_rng(seed)
    t, v = run.pose.t.copy(), run.pose.values.copy()
    spikes = rng.random(len(t)) < 0.01
    v[spikes, :2] += rng.normal(0, 0.05, (spikes.sum(), 2))
    v[spikes, 2] += rng.normal(0, 0.2, spikes.sum())
    dup = rng.random(len(t)) < 0.03
    t = np.concatenate([t, t[dup] + 2e-6])
    v = np.concatenate([v, v[dup] + rng.normal(0, 5e-4, (dup.sum(), 3))])
    is_dup = np.arange(len(t)) >= len(run.pose.t)
    keep = ~(((t > 5.0) & (t < 5.8)) | ((t > 14.0) & (t < 16.5)))
    order = np.argsort(t[keep], kind="stable")
    pose = mj.Stream(t[keep][order], v[keep][order])
    return mj.RunLog(joints=run.joints, pose=pose, vehicle=run.vehicle, truth=run.truth), int(is_dup[keep].sum())


@pytest.fixture(scope="module")
def damaged():
    return _damaged_kinematic_run()


def _truth(run):
    """The lever arms from the pose point (the geometric centre here, 3 cm ahead of C):
    kinematics see that point's motion, not C's."""
    t = run.truth
    x_point = float(mj.lever_arm(mj.Params.from_dict(t), run.mounting)[0])
    return {"R": t["R"], "l_plus_rho1": t["l"] + t["rho1"] + x_point, "l_plus_rho2": t["l"] + t["rho2"] - x_point}


def test_calibration_recovers_radius_and_lever_arms_despite_spikes_and_dropouts(damaged):
    run, n_dup = damaged
    res = calibrate_run(run)
    assert res.converged and not res.unidentifiable
    truth = _truth(run)
    for n in ("R", "l_plus_rho1", "l_plus_rho2"):
        assert abs(res.estimates[n] - truth[n]) < 3 * res.std[n], (n, res.estimates[n], truth[n], res.std[n])
        assert abs(res.estimates[n] / truth[n] - 1) < 5e-3, n  # 23 s of data: SE ~ 0.1%
    assert f"{n_dup} near-duplicate" in res.message
    # The robust noise estimate sees through the spikes: close to the sensors' 0.5 mm.
    assert 4e-4 < res.sigma["xy"] < 6e-4
    # The model made this run, so the odometry follows it: no window-length share is added
    # and the intervals are the statistical ones.
    assert res.segment_share is None and not any("window-length share" in w for w in res.warnings)


def test_a_least_squares_loss_is_pulled_by_the_spikes(damaged, monkeypatch):
    """The reason for the Huber loss: without it the spikes inflate the noise and widen the
    intervals several times over."""
    import identification.fit.calibrate as cal

    run, _ = damaged
    robust = calibrate_run(run)
    monkeypatch.setattr(cal, "HUBER_C", 1e12)
    plain = calibrate_run(run)
    assert plain.std["R"] > 3 * robust.std["R"]


def test_encoder_scale_is_reported_inseparable_from_R(damaged):
    res = calibrate_run(damaged[0], encoder_scale=True)
    assert any("R" in u and "encoder_scale" in u for u in res.unidentifiable), res.unidentifiable
    assert res.std["R"] is None and res.std["encoder_scale"] is None
    truth = _truth(damaged[0])
    # What the data fix: the product, and the lever arms.
    assert res.estimates["R"] * res.estimates["encoder_scale"] == pytest.approx(truth["R"], rel=1e-3)
    assert res.std["l_plus_rho1"] is not None


def test_calibrate_cli_on_a_run_without_torques(tmp_path, damaged, capsys):
    log = mj.save_run(tmp_path / "kin.mcap", damaged[0])
    out, png = tmp_path / "calib.json", tmp_path / "calib.png"
    assert main(["fit", str(log)]) == 2
    err = capsys.readouterr().err
    assert "needs torques" in err and "mecanum-jax calibrate" in err and len(err.strip().splitlines()) == 1
    assert main(["calibrate", str(log), "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "l_plus_rho2 to the front axle" in printed and "from the pose point" in printed
    assert "torque" not in printed  # its warnings speak of what a calibration can get wrong
    result = json.loads(out.read_text())
    assert not {"formulation", "starts", "timing"} & set(result), sorted(result)
    assert "front axle" in result["lever_arms"]["l_plus_rho2"] and result["covariance"]
    assert set(result["estimates"]) == {"R", "l_plus_rho1", "l_plus_rho2", "k_y"}
    assert set(result) >= {
        "estimates",
        "fixed",
        "correlation",
        "identifiability",
        "residual_rms",
        "converged",
        "iterations",
        "wall_time_s",
    }
    assert png.stat().st_size > 20_000
    assert main(["calibrate", str(log), "--out", str(log)]) == 2
    assert main(["calibrate", str(log), "--window", "0"]) == 2
    assert main(["calibrate", str(log), "--window", "100"]) == 2
    assert "window" in capsys.readouterr().err


# ---------------------------------------------------------------------------- a real robot's bag

CPR = 210  # encoder counts per wheel turn of the robot the issue met (#32)
WHEEL_JOINTS = {"front_left": "fl_motor", "front_right": "fr_motor", "rear_left": "rl_motor", "rear_right": "rr_motor"}


@pytest.fixture(scope="module")
def robot_bag(tmp_path_factory):
    """The bundled discrete-roller (MuJoCo) run as a course robot records it: /wheel_states
    JointState with encoder counts and rpm under joint names of its own, no efforts, and
    /robot/pose PoseStamped; its first 16 s."""
    run = mj.load_run(DATASETS / "mujoco_rollers_run.mcap", warn=False)
    msgs = []
    names = list(WHEEL_JOINTS.values())
    rpm = run.joints.extra["velocity"] * 60 / (2 * np.pi)
    for t, phi, w in zip(run.joints.t, run.joints.values, rpm):
        if t <= 16.0:
            ns = int(round(t * 1e9)) + 10**18
            header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": ""}
            ticks = [float(c) for c in np.round(phi * CPR / (2 * np.pi))]
            msg = {"header": header, "name": names, "position": ticks, "velocity": [float(x) for x in w], "effort": []}
            msgs.append((ns, "/wheel_states", "sensor_msgs/msg/JointState", msg))
    for t, (x, y, psi) in zip(run.pose.t, run.pose.values):
        if t <= 16.0:
            ns = int(round(t * 1e9)) + 10**18
            header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "world"}
            q = {"x": 0.0, "y": 0.0, "z": float(np.sin(psi / 2)), "w": float(np.cos(psi / 2))}
            pose = {"position": {"x": float(x), "y": float(y), "z": 0.0}, "orientation": q}
            msgs.append((ns, "/robot/pose", "geometry_msgs/msg/PoseStamped", {"header": header, "pose": pose}))
    msgs = [(ns, topic, dtype, msg) for ns, topic, dtype, msg in sorted(msgs, key=lambda m: m[0])]
    folder = tmp_path_factory.mktemp("robot")
    bag = mj.logs.save_messages(folder / "robot.mcap", msgs)
    wheels = "".join(f'{w} = "{j}"\n' for w, j in WHEEL_JOINTS.items())
    (folder / "robot.toml").write_text(f'[vehicle]\njoint_velocity_unit = "rpm"\n\n[wheels]\n{wheels}')
    return bag, folder / "robot.toml", run.truth


def _suggested(err: str) -> list[str] | None:
    """The command a one-line error suggests, as argv for main (None: it suggests none)."""
    import re
    import shlex

    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    match = re.search(r": (mecanum-jax [a-z]+ .+)$", lines[0])
    return shlex.split(match.group(1))[1:] if match else None


def test_encoder_counts_are_refused_until_their_count_is_set(robot_bag, capsys):
    bag, vehicle, truth = robot_bag
    topics = ["--topic", "joints=/wheel_states", "--topic", "pose=/robot/pose"]
    for command in ("calibrate", "fit"):
        assert main([command, str(bag), "--vehicle", str(vehicle), *topics, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "whole numbers" in err and "look like encoder counts" in err, err
        assert "encoder_counts_per_rev" in err and "--encoder-counts N" in err
        # The logged rpm give the count itself.
        assert f"about {CPR} counts per wheel turn if the rates are rpm" in err
    assert main(["inspect", str(bag), "--vehicle", str(vehicle), *topics]) == 0
    out = capsys.readouterr().out
    assert "look like encoder counts" in out and "none found" not in out
    # A count ten times too large is taken: the estimate it gives is no answer (exit 1).
    argv = ["calibrate", str(bag), "--vehicle", str(vehicle), *topics, "--quiet"]
    assert main([*argv, "--encoder-counts", str(10 * CPR)]) == 1
    err = capsys.readouterr().err
    assert "no answer" in err and "R = " in err and "encoder_counts_per_rev" in err and len(err.splitlines()) == 1
    # rpm read as counts/s: said too.
    vehicle.with_name("counts.toml").write_text(vehicle.read_text().replace('joint_velocity_unit = "rpm"\n', ""))
    assert (
        main(
            [
                "inspect",
                str(bag),
                "--vehicle",
                str(vehicle.with_name("counts.toml")),
                *topics,
                "--encoder-counts",
                str(CPR),
            ]
        )
        == 0
    )
    assert 'look like rpm; set joint_velocity_unit = "rpm"' in capsys.readouterr().out


def test_every_suggested_command_runs_as_pasted(robot_bag, capsys, tmp_path):
    """Calibrate and fit on the bag without its topics: each error suggests a whole command
    (the user's --vehicle, --wheel and --encoder-counts kept); pasted, it gets past that
    error, until the calibration runs and recovers R within 1% from discrete rollers."""
    bag, vehicle, truth = robot_bag
    out = tmp_path / "calib.json"
    starts = [
        ["calibrate", str(bag), "--vehicle", str(vehicle), "--encoder-counts", str(CPR), "--out", str(out), "--quiet"],
        ["calibrate", str(bag), "--vehicle", str(vehicle), "--encoder-counts", str(CPR), "--topic", "pose=/robot_pose"],
        ["fit", str(bag), "--vehicle", str(vehicle), "--encoder-counts", str(CPR), "--quiet"],
    ]
    for argv in starts:
        seen = []
        for _ in range(4):
            code = main(argv)
            err = capsys.readouterr().err
            suggestion = _suggested(err) if code == 2 else None
            if suggestion is None:
                break
            assert "torques" not in err or argv[0] == "fit", err  # calibrate never asks for torques
            assert err not in seen, f"the suggestion did not get past its error: {err}"
            seen.append(err)
            assert "--encoder-counts" in suggestion and "--vehicle" in suggestion
            argv = suggestion
        assert code == 0 and argv[0] == "calibrate", (argv, err)
    result = json.loads(out.read_text())
    assert abs(result["estimates"]["R"]["value"] / truth["R"] - 1) < 0.01
    # With the rollers' sideways factor estimated (MuJoCo's wheels: 1.012) the odometry
    # follows the pose: no window-length share.
    assert "segment_share" not in result and abs(result["estimates"]["k_y"]["value"] - 1.012) < 0.005


@pytest.fixture(scope="module")
def mujoco_run():
    return mj.load_run(DATASETS / "mujoco_rollers_run.mcap", warn=False)


def test_the_rollers_sideways_factor_is_estimated_and_held_it_costs_r_and_widens_the_intervals(mujoco_run):
    """MuJoCo's 12-roller wheels turn 1.012 times as fast for sideways motion as the
    constraints say (the generator's own kinematic check).  Calibrate estimates that
    factor and then follows the pose within its noise; held at 1, R takes up what it can
    of it, the residuals correlate, and the intervals carry the window-length share."""
    free = calibrate_run(mujoco_run)
    truth = calibration_truth(mujoco_run)
    assert abs(free.estimates["k_y"] - 1.012) < 0.002  # measured 1.0115
    assert abs(free.estimates["R"] / truth["R"] - 1) < 1e-3  # measured -0.007%
    assert free.segment_share is None and not free.warnings
    # Kinematics see the arms times the rotation's factor, 1.0060 by the generator's own
    # kinematic check (generate_mujoco.kinematic_factors): from the pose point at the
    # geometric centre, k_psi (l + (rho1 + rho2) / 2).
    arm = mujoco_run.truth["l"] + (mujoco_run.truth["rho1"] + mujoco_run.truth["rho2"]) / 2
    for name in ("l_plus_rho1", "l_plus_rho2"):
        assert abs(free.estimates[name] / arm - 1.0060) < 1.5e-3, (
            name,
            free.estimates[name],
        )  # measured 1.0054, 1.0066
    held = calibrate_run(mujoco_run, k_y=False)
    assert "k_y" not in held.estimates and held.estimates["R"] / truth["R"] - 1 < -0.005  # measured -0.8%
    assert held.residual_rms["pose_xy_m"] > 1.5 * free.residual_rms["pose_xy_m"]  # measured 1.17 and 0.56 mm
    share = held.segment_share
    assert share is not None and {1.0, 2.0, 4.0} == set(share["lengths"]) and share["share"]["R"] > 0
    for n, s in share["share"].items():
        assert held.std[n] == pytest.approx(math.hypot(share["statistical_std"][n], s), rel=1e-9)
    assert any("window-length share" in w for w in held.warnings)
    # Calibrate's own warning (what a calibration can get wrong, not the fit's torque causes)
    # and the robust intervals, which hold the geometry's arms.
    assert held.covariance == "robust"
    assert any("the wheel odometry does not follow the position of the pose" in w for w in held.warnings)
    for name in ("l_plus_rho1", "l_plus_rho2"):
        assert abs(held.estimates[name] - arm) < 3 * held.std[name], (name, held.estimates[name], held.std[name])


def test_the_calibrate_guide_runs(robot_bag, tmp_path, monkeypatch, capsys):
    """docs/calibrate.md's vehicle file and commands, on the course robot's bag (as MCAP
    under the page's name for it): each exits 0, and the calibration recovers R within 1%."""
    import re

    bag, _, truth = robot_bag
    page = (Path(__file__).resolve().parents[1] / "docs" / "calibrate.md").read_text()
    toml = re.search(r"```toml\n(.*?)```", page, re.S).group(1)
    commands = re.findall(r"^\$ (mecanum-jax (?:inspect|calibrate) .+)$", page, re.M)
    assert len(commands) == 2, commands
    monkeypatch.chdir(tmp_path)
    (tmp_path / "robot.toml").write_text(toml)
    (tmp_path / "robot.mcap").write_bytes(Path(bag).read_bytes())
    for line in commands:
        argv = [a.replace("robot.bag", "robot.mcap") for a in line.split()[1:]]
        assert main(argv) == 0, (line, capsys.readouterr().err)
        out = capsys.readouterr().out
        if argv[0] == "inspect":
            assert "none found" in out, out
    result = json.loads((tmp_path / "calib.json").read_text())
    assert abs(result["estimates"]["R"]["value"] / truth["R"] - 1) < 0.01
    assert (tmp_path / "calib.png").stat().st_size > 20_000


def test_the_calibration_plot_shows_each_error_against_time_on_its_own_axis(damaged, monkeypatch, tmp_path):
    """The path panel cannot judge a calibration (R absorbs a scale), so the errors are
    drawn against time: position and heading each on its own axis, the noise level marked."""
    import identification.report.plots as report

    figures = []
    monkeypatch.setattr(report, "save_figure", lambda fig, path: figures.append(fig))
    res = calibrate_run(damaged[0])
    report.plot_calibration(damaged[0], res, 2.0, tmp_path / "unused.png")
    path, position, heading = figures[0].axes
    assert path.get_xlabel() == "x [m]"
    assert heading.get_xlabel().startswith("time") and "[mm]" in position.get_ylabel()
    assert "[mrad]" in heading.get_ylabel()
    assert {line.get_label() for line in position.lines} >= {"x error", "y error"}
    assert "heading error" in {line.get_label() for line in heading.lines}
    for ax in (position, heading):
        noise = [line for line in ax.lines if line.get_label().startswith("noise")]
        assert len(noise) == 1 and noise[0].get_linestyle() == "--"
        # Time in seconds along the run, not the sample index.
        times = np.concatenate([line.get_xdata() for line in ax.lines if "error" in line.get_label()])
        assert times.min() == 0.0 and times.max() > 2.0 and not np.all(np.diff(times) == 1)
