"""The pose point and the IMU fixed to the chassis away from C (run-log-format, "The pose
point"): the kinematics of a point on the chassis, the recorder, the log format, the fit."""

import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import mecanum_jax as mj
from identification.fit.run import fit_run

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
sys.path.insert(0, str(DATASETS))
import generate  # noqa: E402

sys.path.pop(0)

TRUTH = generate.NEXUS_RUN_TRUTH  # rho1 = 0.17, rho2 = 0.23: G is 3 cm ahead of C


def test_lever_arm_of_the_geometric_centre_and_of_C():
    assert np.allclose(mj.lever_arm(TRUTH, mj.Mounting()), [0.03, 0.0])
    assert np.allclose(mj.lever_arm(TRUTH, mj.Mounting(pose_x=0.02, pose_y=-0.01)), [0.05, -0.01])
    assert np.allclose(mj.lever_arm(TRUTH, mj.Mounting(imu_x=0.1, reference="C"), "imu"), [0.1, 0.0])
    with pytest.raises(ValueError, match="reference"):
        mj.Mounting(reference="front")


def test_point_acceleration_is_the_second_derivative_of_the_point_path():
    """Independent check: differentiate the world path of a point fixed to the chassis
    twice (central differences on a fine grid) and turn it into body axes."""
    dt = 1e-4
    t = np.arange(4000) * dt
    torques = np.stack(
        [0.6 + 0.3 * np.sin(3 * t), -0.4 + 0.5 * np.cos(2 * t), 0.5 * np.sin(5 * t), 0.7 * np.cos(t)], axis=1
    )
    traj = mj.simulate(TRUTH, mj.rest_state(), jnp.asarray(torques), dt)
    r = jnp.asarray([0.11, -0.07])
    pose = np.asarray(mj.point_pose(traj.pose, r))
    acc_w = (pose[2:, :2] - 2 * pose[1:-1, :2] + pose[:-2, :2]) / dt**2
    psi = pose[1:-1, 2]
    acc_b = np.stack(
        [np.cos(psi) * acc_w[:, 0] + np.sin(psi) * acc_w[:, 1], -np.sin(psi) * acc_w[:, 0] + np.cos(psi) * acc_w[:, 1]],
        axis=1,
    )
    # At sample i the step's torque switches; compare with the mean of the two sides.
    u = traj.body_velocity[1:-1]
    a_before = np.asarray(mj.point_acceleration(TRUTH, u, jnp.asarray(torques[:-1]), r))
    a_after = np.asarray(mj.point_acceleration(TRUTH, u, jnp.asarray(torques[1:]), r))
    model = 0.5 * (a_before + a_after)
    assert np.max(np.abs(acc_b[10:-10] - model[10:-10])) < 1e-5 * np.max(np.abs(model))
    # With r = 0 it is the acceleration of C the IMU model used before.
    assert np.allclose(
        mj.point_acceleration(TRUTH, u, jnp.asarray(torques[1:]), jnp.zeros(2)),
        mj.body_frame_acceleration(TRUTH, u, jnp.asarray(torques[1:])),
        atol=1e-12,
    )


def test_recorded_pose_is_the_pose_point_and_the_format_says_so(tmp_path):
    torques = np.tile([0.5, -0.3, 0.4, -0.2], (300, 1))
    traj = mj.simulate(TRUTH, mj.rest_state(), jnp.asarray(torques), 0.01)
    mounting = mj.Mounting(pose_x=0.02, pose_y=0.01, imu_x=-0.1, imu_y=0.05)
    run = mj.record(traj, 0.01 * np.arange(300), torques, TRUTH, sensors=None, mounting=mounting)
    expected = np.asarray(mj.point_pose(traj.pose, mj.lever_arm(TRUTH, mounting)))
    assert np.allclose(run.pose.values, expected, atol=1e-12)
    run.vehicle = {k: float(v) for k, v in TRUTH.to_dict().items()}
    back = mj.load_run(mj.save_run(tmp_path / "run.mcap", run), warn=False)
    assert back.info["format_version"] == "2"
    assert back.mounting == mounting and "pose_x" not in back.vehicle
    run.mounting = mj.Mounting(reference="C")
    old = mj.load_run(mj.save_run(tmp_path / "old.mcap", run), warn=False)
    assert old.info["format_version"] == "1" and old.mounting.reference == "C"


@pytest.mark.ci_study  # a whole fit with the IMU off centre (30 s on 2 cores): CI runs it
def test_a_pose_of_the_geometric_centre_and_an_imu_off_centre_fit_at_the_noise():
    """The issue's acceptance: C 3 cm behind the geometric centre, mocap at G, the IMU
    12 cm ahead and 6 cm left of G; residuals at the noise, every parameter within 3 SE."""
    short = generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)]
    mounting = mj.Mounting(imu_x=0.12, imu_y=0.06)
    run = generate.nexus_run(seed=9, waypoints=short, mounting=mounting)
    assert run.mounting == mounting
    res = fit_run(run)
    assert res.converged and not [w for w in res.warnings if "mismatch" in w], res.warnings
    sensors = mj.REALISTIC
    assert 0.95 < res.residual_rms["pose_xy_m"] / sensors.pose_noise < 1.05
    assert 0.95 < res.residual_rms["imu_accel_m_s2"] / sensors.accel_noise < 1.05
    for name in res.free:
        assert abs(res.estimates[name] - run.truth[name]) < 3 * res.std[name], (name, res.estimates[name])
