"""The independent-physics dataset: MuJoCo's roller-level vehicle and its bundled recording.

The generator's checks need MuJoCo (an optional extra, ``pip install mecanum-jax[mujoco]``)
and are skipped without it; the bundled recording is checked with numpy alone.
"""

import math
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj

ROOT = Path(__file__).resolve().parents[1]
DATASETS = ROOT / "datasets"
BUNDLED = DATASETS / "mujoco_rollers_run.mcap"


def _generator():
    pytest.importorskip(
        "mujoco", reason="MuJoCo is an optional extra (mecanum-jax[mujoco]); only the generator needs it"
    )
    sys.path.insert(0, str(DATASETS))
    try:
        import generate_mujoco
    finally:
        sys.path.pop(0)
    return generate_mujoco


@pytest.fixture(scope="module")
def gen():
    return _generator()


@pytest.fixture(scope="module")
def model(gen):
    return gen.build_model()


@pytest.fixture(scope="module")
def bundled():
    with warnings.catch_warnings():
        warnings.simplefilter("error", mj.LogWarning)  # the bundled run needs no repairs
        return mj.load_run(BUNDLED)


# ---------------------------------------------------------------------------- with MuJoCo


def test_rollers_follow_the_x_configuration_constraints(gen):
    # Shorter than the generator's check (1.4 s instead of 2 s), for time; the factors
    # move by less than 1e-3 between the two.
    factors = gen.kinematic_factors(seconds=1.4, ramp=0.2, skip=0.6)
    for name, f in factors.items():
        u, u_cmd = f["u"], f["u_cmd"]
        # The direction of travel is the one asked for: a roller of the wrong hand would
        # turn forward into sideways or rotation into translation, not scale it.
        assert np.linalg.norm(u - u_cmd * (u @ u_cmd) / (u_cmd @ u_cmd)) < 0.01 * np.linalg.norm(u_cmd), name
    assert abs(factors["forward"]["factor"] - 1) < 0.02
    assert abs(factors["rotation"]["factor"] - 1) < 0.02
    # Discrete rollers: sideways the wheels turn about 1.2% faster than (2.13)-(2.16) say
    # (identification-notes: ln(sec(pi/N) + tan(pi/N)) / (pi/N) = 1.0116 for N = 12).
    n = gen.N_ROLLERS
    expected = math.log(1 / math.cos(math.pi / n) + math.tan(math.pi / n)) / (math.pi / n)
    assert abs(factors["sideways"]["factor"] - expected) < 0.005
    assert 1.0 <= factors["mixed"]["factor"] <= factors["sideways"]["factor"]


def test_true_params_are_those_of_the_compiled_model(gen, model):
    p = gen.true_params(model)
    assert set(p.to_dict()) == set(mj.PARAM_NAMES)
    assert p.m0 + 4 * p.m1 == pytest.approx(float(np.sum(model.body_mass)), rel=1e-12)
    assert p.m0 == pytest.approx(gen.CHASSIS_MASS) and p.m1 == pytest.approx(
        gen.HUB_MASS + gen.N_ROLLERS * gen.ROLLER_MASS
    )
    assert p.rho1 + p.rho2 == pytest.approx(0.4, abs=1e-12)
    assert p.rho2 - p.rho1 == pytest.approx(0.06, abs=1e-12)  # C 3 cm behind the geometric centre
    assert p.l == pytest.approx(0.18, abs=1e-12)
    assert (p.b, p.tau_c, p.omega_s) == (gen.AXLE_DAMPING, gen.AXLE_FRICTION, 0.1)
    length, width, _ = gen.CHASSIS_BOX
    assert p.J0 == pytest.approx(gen.CHASSIS_MASS * (length**2 + width**2) / 12, rel=1e-9)
    # The wheel assembly by hand: hub (a cylinder) plus 12 rollers (ellipsoids, axis at 45
    # degrees to the axle, centres at ROLLER_CENTRE from it).
    m, r, w, rc = gen.ROLLER_MASS, gen.ROLLER_RADIUS, gen.ROLLER_HALF_LENGTH, gen.ROLLER_CENTRE
    i_axis, i_perp = m * 2 * r * r / 5, m * (r * r + w * w) / 5
    s2 = math.sin(gen.ROLLER_ANGLE) ** 2
    hub_axle = gen.HUB_MASS * gen.HUB_RADIUS**2 / 2
    hub_diam = gen.HUB_MASS * (3 * gen.HUB_RADIUS**2 + gen.HUB_WIDTH**2) / 12
    J1 = hub_axle + gen.N_ROLLERS * (m * rc * rc + i_axis * s2 + i_perp * (1 - s2))
    trace = hub_axle + 2 * hub_diam + gen.N_ROLLERS * (2 * m * rc * rc + i_axis + 2 * i_perp)
    assert p.J1 == pytest.approx(J1, rel=1e-9)
    assert p.J2 == pytest.approx((trace - J1) / 2, rel=1e-9)  # same about every diameter
    # The rollers' envelope is the circle of radius R to within 17 micrometres.
    env = gen.envelope(model)
    assert env.max() - env.min() < 2e-5 and p.R == pytest.approx(0.05, abs=2e-5)


def test_short_run_is_deterministic_recorded_and_followed_by_the_model(gen, model):
    waypoints = [(0.4, 0.3, 0.5, 1.5), (0.0, 0.0, 0.0, 1.5)]
    run = gen.closed_loop_run(model, waypoints=waypoints, seed=3)
    again = gen.closed_loop_run(model, waypoints=waypoints, seed=3)
    for k in run:
        np.testing.assert_array_equal(run[k], again[k])
    assert run["t_cmd"].shape == (150,) and run["commands"].shape == (150, 4)
    np.testing.assert_allclose(np.diff(run["t_cmd"]), 0.02, atol=1e-12)
    assert np.abs(run["commands"]).max() <= gen.TORQUE_LIMIT
    # The state samples are MuJoCo's: positions are the integral of the logged velocities.
    dt = model.opt.timestep
    np.testing.assert_allclose(np.diff(run["states"][:, 0]) / dt, run["states"][1:, 3], atol=1e-9)

    truth = gen.true_params(model)
    drift = gen.open_loop_drift(run, truth, starts=(0.4, 1.0, 1.6), horizons=(0.5,))
    assert drift[0.5]["position"].max() < 0.01  # the reduced model follows MuJoCo for 0.5 s

    rec = gen.record(run, mj.REALISTIC, seed=3)
    assert rec.torques.values.shape == (150, 4)
    assert rec.joints.values.shape[1] == 4 and rec.joints.extra["velocity"].shape == rec.joints.values.shape
    assert rec.pose.values.shape[1] == 3
    assert rec.imu.values.shape[1] == 1 and rec.imu.extra["linear_acceleration"].shape == (len(rec.imu), 2)
    tick = 2 * np.pi / 4096
    np.testing.assert_allclose(rec.joints.values / tick, np.round(rec.joints.values / tick), atol=1e-6)
    # The accelerometer reads MuJoCo's acceleration of C, which the reduced model's body-frame
    # acceleration matches up to contact vibration (bias and noise as REALISTIC adds them).
    stamps = rec.imu.t
    x = run["states"]
    i = np.clip(np.searchsorted(run["t"], stamps), 1, len(x) - 1)
    u = np.asarray(mj.world_to_body(x[i, 2], x[i, 3:6]))
    u = np.concatenate([u[:, :2], x[i, 6:7]], axis=1)
    torques = mj.zoh_resample(rec.torques.t, rec.torques.values, stamps)
    model_acc = np.asarray(mj.body_frame_acceleration(truth, u, torques)) + mj.REALISTIC.accel_bias
    err = rec.imu.extra["linear_acceleration"] - model_acc
    assert np.sqrt(np.mean(err**2)) < 0.15 * np.sqrt(np.mean(model_acc**2)) + 0.05


def test_imu_model_reads_what_mujocos_own_sensors_read(gen):
    """The fit's IMU model (:func:`mecanum_jax.point_acceleration`: the lever arm's
    tangential and centripetal terms, body axes; a gyro reads the yaw rate anywhere) against
    MuJoCo's own accelerometer and gyro at a site 12 cm ahead of and 7 cm left of C, not
    the generator's finite differences.  Sensors computed in MuJoCo's step for the state
    before it, averaged over each 20 ms torque hold (contact vibration)."""
    import mujoco

    arm = np.array([0.12, 0.07])
    xml = gen.model_xml().replace(
        '<site name="C" pos="0 0 0"/>', f'<site name="C" pos="0 0 0"/><site name="imu" pos="{arm[0]} {arm[1]} 0"/>'
    )
    sensors = '<sensor><accelerometer site="imu"/><gyro site="imu"/><accelerometer site="C"/></sensor>'
    model = mujoco.MjModel.from_xml_string(xml.replace("</mujoco>", sensors + "\n</mujoco>"))
    readings = []
    run = gen.closed_loop_run(
        model,
        [(0.4, 0.3, 0.8, 1.5), (0.0, 0.0, 0.0, 1.5)],
        seed=3,
        monitor=lambda m, d: readings.append(d.sensordata.copy()),
    )
    x, hold, dt = run["states"], gen.CONTROL_EVERY, model.opt.timestep
    holds = len(run["t_cmd"])
    sensed = np.asarray(readings)[1:]  # reading k + 1: the state of row k under command k // hold
    acc_imu = sensed[:, 0:2].reshape(holds, hold, 2).mean(1)
    acc_C = sensed[:, 6:8].reshape(holds, hold, 2).mean(1)
    np.testing.assert_allclose(sensed[:, 5], x[:-1, 6], atol=1e-9)  # the gyro at the arm reads C's yaw rate

    # The lever arm alone: the difference of the two accelerometers is Omega' (-r_y, r_x)
    # - Omega^2 (r_x, r_y) of MuJoCo's own yaw rate, exactly but for roll and pitch (tiny).
    om = x[:-1, 6].reshape(holds, hold)
    om_dot = (x[hold::hold, 6] - x[:-1:hold, 6]) / (hold * dt)
    om2 = (om**2).mean(1)
    lever = np.column_stack([-om_dot * arm[1] - om2 * arm[0], om_dot * arm[0] - om2 * arm[1]])
    lever_rms = np.sqrt(np.mean(lever**2))
    assert lever_rms > 0.1  # the run turns: the check has something to check (0.30 m/s^2)
    assert np.sqrt(np.mean((acc_imu - acc_C - lever) ** 2)) < 0.01 * lever_rms  # measured 2e-5 m/s^2

    # The whole model at the arm: no worse than the reduced model's own mismatch at C, with
    # a factor 2 for the arm's share of it (measured 0.025 against 0.017 m/s^2; a flipped
    # centripetal sign gives 0.069, the arm left out 0.30).
    truth = gen.true_params(model)
    u = np.asarray(mj.world_to_body(x[:-1, 2], x[:-1, 3:6]))
    u = np.concatenate([u[:, :2], x[:-1, 6:7]], axis=1)
    torques = np.repeat(run["commands"], hold, axis=0)
    at_arm = np.asarray(mj.point_acceleration(truth, u, torques, arm)).reshape(holds, hold, 2).mean(1)
    at_C = np.asarray(mj.body_frame_acceleration(truth, u, torques)).reshape(holds, hold, 2).mean(1)
    mismatch_at_C = np.sqrt(np.mean((acc_C - at_C) ** 2))
    assert mismatch_at_C < 0.1 * np.sqrt(np.mean(at_C**2))
    assert np.sqrt(np.mean((acc_imu - at_arm) ** 2)) < 2 * mismatch_at_C


def test_a_run_whose_wheels_slip_is_an_answer_of_its_own(gen, tmp_path, capsys):
    """MuJoCo's vehicle on a slippery floor (friction 0.35) driven at twice the torque
    limit: its wheels spin.  The fit refuses it before compiling anything, with exit code 1
    and one line naming slip, and no numpy warning; the model's own recording and
    MuJoCo's bundled one (rolling wheels) pass the same check."""
    import warnings

    from identification.cli import main
    from identification.fit.diagnostics import SLIP_RATIO, wheel_travel_ratio
    from identification.fit.problem import run_mounting

    model = gen.build_model(vehicle=gen.SLIPPERY)
    truth = gen.true_params(model)
    waypoints = [(1.0, 0.0, 0.0, 2.0), (1.0, 1.0, 1.0, 2.0), (0.0, 0.0, 0.0, 2.0), (0.0, 0.0, -1.5, 2.0)]
    run = gen.closed_loop_run(model, waypoints, seed=4, torque_limit=2 * gen.TORQUE_LIMIT)
    path = mj.save_run(tmp_path / "slip.mcap", gen.bundled_recording(run, truth, 4, "slip", "test"))
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert main(["fit", str(path), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "cannot follow this run" in err and "wheel slip" in err and len(err.strip().splitlines()) == 1, err
    for name, rolling in (("slip", False), ("nexus_run", True), ("mujoco_rollers_run", True)):
        rec = mj.load_run(path if name == "slip" else DATASETS / f"{name}.mcap", warn=False)
        params = mj.Params.from_dict(rec.vehicle, base=mj.nexus_params())
        ratio = wheel_travel_ratio(rec, params, run_mounting(rec))
        if rolling:  # measured 0.990-0.997 (model-made) and 1.004-1.006 (MuJoCo's rollers)
            assert np.all(np.abs(ratio - 1) < 0.02), (name, ratio)
        else:  # measured 2.6 to 7.1
            assert ratio.max() > 2 * SLIP_RATIO, ratio


def _study():
    _generator()
    sys.path.insert(0, str(DATASETS))
    try:
        import mujoco_study
    finally:
        sys.path.pop(0)
    return mujoco_study


def test_energy_audit_gives_back_the_axle_losses_and_finds_the_rest(gen):
    """mujoco_study's audit regresses the power lost on the reduced model's two loss terms.
    Fed the axle's own damping and friction-loss power it must return the axle's b and
    tau_c (a check of the regression and of reading MuJoCo's friction-loss forces); fed
    the whole energy balance it finds more loss than the axles alone take (rollers,
    contacts, suspension), but not more than a fifth more."""
    study = _study()
    model = gen.build_model()
    truth = gen.true_params(model)
    audit = study.EnergyAudit(model)
    rng = np.random.default_rng(3)
    gen.closed_loop_run(model, study.random_waypoints(rng, duration=6.0, legs=2), seed=3, monitor=audit)
    found = audit.regress(model.opt.timestep, float(truth.omega_s))
    assert found["axle_b"] == pytest.approx(float(truth.b), rel=0.01)
    assert found["axle_tau_c"] == pytest.approx(float(truth.tau_c), rel=0.01)
    assert 0.8 < found["axle_share"] < 1.0, found
    # The rollers' rolling loss as a third term takes up most of the rest: the viscous
    # coefficient then comes back nearer the axle's (on the 40 s runs 0.5% off, not 7%).
    assert abs(found["b_with_rollers"] / float(truth.b) - 1) < abs(found["b"] / float(truth.b) - 1), found
    assert found["b_roller"] > 0, found


def test_tow_test_gives_back_the_axle_when_lifted_and_finds_the_rolling_loss_on_the_floor(gen):
    """The wheel-level loss as a test rig would measure it (steady drives, mean motor
    torque).  Lifted off the floor it must give back the axle hinge's damping and friction
    exactly (nothing else takes energy there: a check of the method).  On the floor the
    vehicle needs more torque than its axles take at every speed, straight ahead a little
    (no roller spins) and sideways more (every roller in contact spins): the loss a
    wheel-level friction term of the reduced model also takes up.  Three speeds and 2 s
    drives instead of the generator's ten and 3 s, for time."""
    speeds = (0.1, 0.3, 0.5)
    short = dict(speeds=speeds, seconds=2.0, skip=1.0)
    lifted = gen.tow_test(lifted=True, **short)
    assert lifted["b"] == pytest.approx(gen.AXLE_DAMPING, rel=2e-3)
    assert lifted["tau_c"] == pytest.approx(gen.AXLE_FRICTION, rel=2e-3)
    assert lifted["residual"] < 1e-6
    excess = {}
    n = len(speeds)
    for name, motion in (("forward", (1.0, 0.0, 0.0)), ("sideways", (0.0, 1.0, 0.0))):
        found = gen.tow_test(motion=motion, **short)
        excess[name] = found["torque"] - gen.AXLE_FRICTION - gen.AXLE_DAMPING * found["rate"]
        # Each drive forward and backward alike (the vehicle is symmetric fore and aft in its rollers).
        np.testing.assert_allclose(found["torque"][:n], found["torque"][n:], rtol=0.02)
    assert (excess["forward"] > 0).all(), excess
    # Measured: about 0.0005 N m straight ahead, 0.0017-0.0025 sideways, against the axle's 0.02.
    assert (excess["forward"] < 0.1 * gen.AXLE_FRICTION).all(), excess
    assert (excess["sideways"] > 2 * excess["forward"]).all(), excess


def test_generator_refuses_a_missing_output_folder_in_one_line(gen, capsys):
    with pytest.raises(SystemExit) as exit_:
        gen.main(["--out", "/nonexistent/folder"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("--out /nonexistent/folder: no such folder"), err
    assert "Traceback" not in "\n".join(err)


@pytest.mark.slow  # one re-simulation and one fit, no smaller form: CI runs it as it is
@pytest.mark.ci_study
def test_bundled_fits_friction_dissipates_the_energy_mujoco_lost(gen, tmp_path):
    """The viscous friction of the bundled run's fit (defaults: b_roller held at 0) comes
    out 9% above the axle damping (6.8 statistical standard errors: test_mismatch); what it
    and tau_c dissipate over the run is the energy MuJoCo's vehicle lost (its energy books),
    within 3 standard errors.

    The run is simulated again here, with the energy books kept, and that recording is
    fitted: the books and the fit must see the same run.  With the mujoco the bundled file
    was made with it is the bundled recording, bit for bit; with mujoco 4.1.0 it parts from
    it at 8.3 s (torques 0.7% of their range, pose 0.7 mm apart by the end: the closed loop
    amplifies rounding), so the bundled file is not the one fitted."""
    import json

    study = _study()
    model = gen.build_model()
    truth = gen.true_params(model)
    audit = study.EnergyAudit(model)
    run = gen.closed_loop_run(model, seed=gen.SEED, monitor=audit)
    found = audit.regress(model.opt.timestep, float(truth.omega_s))
    rec = gen.bundled_recording(run, truth, gen.SEED, description="", generator="")
    bundled = mj.load_run(BUNDLED, warn=False)
    # The same manoeuvre whatever the rounding: the same samples, torques within 2% of their range.
    assert rec.torques.values.shape == bundled.torques.values.shape
    assert np.abs(rec.torques.values - bundled.torques.values).max() < 0.02 * np.abs(bundled.torques.values).max()
    path = tmp_path / "rerun.mcap"
    mj.save_run(path, rec)
    code, fit = study.fit_as_a_user(path, tmp_path / "fit.json")
    assert code == 0, json.dumps(fit.get("warnings"))
    loss = study.friction_loss(fit, found)
    assert loss is not None
    assert abs(loss["value"] - found["lost_J"]) < 3 * loss["std"], (loss, found)

    # The best the reduced model can do on this motion without noise or integration (the
    # velocity change per hold period) is 0.9% low in m0 (measured); with the wheels'
    # generalised forces scaled by the discrete rollers' kinematic factors (the generator's
    # check: sideways 1.0116, rotation 1.0062) it is 0.1% low.  So most of the mass's bias
    # is the rollers' effective radius sideways, which the reduced model does not have.
    plain = gen.equation_error_fit(run, truth)
    factors = gen.equation_error_fit(run, truth, force_scale=(1.00006, 1.01156, 1.00621))
    assert -0.02 < plain["m0"] < -0.004, plain
    assert abs(factors["m0"]) < 0.3 * abs(plain["m0"]), (plain, factors)


def test_bundled_truth_is_the_generators_model(gen, model, bundled):
    # b_roller and the kinematic factors came after the bundled run (and the generator's
    # true_params leaves the factors at their defaults: gen.kinematic_factors measures them).
    later = ("b_roller", "k_y", "k_psi")
    truth = {k: float(v) for k, v in gen.true_params(model).to_dict().items() if k not in later}
    assert bundled.truth == pytest.approx(truth, rel=1e-12)


# ---------------------------------------------------------------------------- numpy only


def test_bundled_run_has_every_stream_and_its_metadata(bundled):
    assert {"torques", "joints", "pose", "imu"} <= set(bundled.streams())
    assert bundled.duration >= 35.0
    assert bundled.torques.values.shape[1] == 4 and bundled.joints.values.shape[1] == 4
    assert bundled.joints.extra["velocity"].shape == bundled.joints.values.shape
    assert bundled.pose.values.shape[1] == 3
    assert bundled.imu.extra["linear_acceleration"].shape == (len(bundled.imu), 2)
    # Recorded before b_roller and the rollers' kinematic factors existed, and b_roller has
    # no value in the compiled model anyway (generate_mujoco.bundled_recording): absent, so
    # the vehicle's are the defaults (0 and 1).
    later = {"b_roller", "k_y", "k_psi"}
    assert set(bundled.truth) == set(mj.PARAM_NAMES) - later
    nominal = {k: float(v) for k, v in mj.nexus_params().to_dict().items()}
    assert set(nominal) - set(bundled.vehicle) <= later and nominal["b_roller"] == 0.0
    assert nominal["k_y"] == nominal["k_psi"] == 1.0
    assert bundled.vehicle == pytest.approx({k: nominal[k] for k in bundled.vehicle})
    assert bundled.info["generator"] == "datasets/generate_mujoco.py"
    # The mocap body sits at the geometric centre G (format 2), the IMU at C, 3 cm behind it.
    assert bundled.info["format_version"] == "2"
    assert bundled.mounting == mj.Mounting(imu_x=(bundled.truth["rho1"] - bundled.truth["rho2"]) / 2)
    t = bundled.truth
    assert t["rho1"] + t["rho2"] == pytest.approx(0.4) and t["rho1"] < t["rho2"]
    assert BUNDLED.stat().st_size < 3e6
    # Within the arena and below 1.5 m/s (mocap differentiated over 50 ms).
    p = bundled.pose.values
    assert np.abs(p[:, :2]).max() < 2.5
    step = 6
    v = np.hypot(*(p[step:, :2] - p[:-step, :2]).T) / (bundled.pose.t[step:] - bundled.pose.t[:-step])
    assert v.max() < 1.5


def test_bundled_encoders_follow_the_constraints_on_the_mocap_velocity(bundled):
    # Integrate (2.13)-(2.16) along the mocap track, decimated to 10 Hz so that its noise is
    # small against each step: R dphi_i = (W u)_i dt with u dt = Rot(-psi) dp and Omega dt = dpsi.
    # The mocap point is G, midway between the axles: from it both lever arms are l + (rho1 + rho2) / 2.
    t = bundled.truth
    arm = t["l"] + (t["rho1"] + t["rho2"]) / 2
    W = np.array([[1, -1, -arm], [1, 1, arm], [1, 1, -arm], [1, -1, arm]])
    tp, p = bundled.pose.t[::12], bundled.pose.values[::12]
    dp, psi = np.diff(p, axis=0), 0.5 * (p[1:, 2] + p[:-1, 2])
    du = np.column_stack(
        [np.cos(psi) * dp[:, 0] + np.sin(psi) * dp[:, 1], -np.sin(psi) * dp[:, 0] + np.cos(psi) * dp[:, 1], dp[:, 2]]
    )
    predicted = np.cumsum(du @ W.T, axis=0) / t["R"]
    measured = np.column_stack([np.interp(tp, bundled.joints.t, bundled.joints.values[:, j]) for j in range(4)])
    measured = measured[1:] - measured[0]
    # Compare over 2 s windows: the wheels turn within a few percent of what the
    # constraints say (discrete rollers add up to 1.2% sideways).
    win = 20
    a = (measured[win:] - measured[:-win]).ravel()
    b = (predicted[win:] - predicted[:-win]).ravel()
    scale = (a @ b) / (b @ b)
    assert abs(scale - 1) < 0.02
    assert np.sqrt(np.mean((a - b) ** 2)) < 0.05 * np.sqrt(np.mean(b**2))


@pytest.mark.slow  # CI runs it as it is (one recording): pytest -m ci_study tests/test_mujoco_dataset.py
@pytest.mark.ci_study
def test_independent_recordings_study_runs_end_to_end(tmp_path, capsys):
    """``python datasets/mujoco_study.py --n 1``: one new recording, fitted with the
    defaults (exit 0), its JSON written, and the m0, J0 and rho1 intervals hold the truth
    (the README's table: 14 of 14 each)."""
    import json

    study = _study()
    assert study.main(["--n", "1", "--seed", "101", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "mujoco_study.json").read_text())
    (run,) = out["runs"]
    assert run["code"] == 0 and run["fit"]["converged"]
    for name in ("m0", "J0", "rho1"):
        assert out["summary"][name]["coverage_95"] == 1.0, (name, run["fit"]["estimates"][name], run["truth"][name])
    assert "coverage of the 95% intervals" in capsys.readouterr().out


@pytest.mark.parametrize("argv", [["--n", "0"], ["--out", "/nonexistent/folder"], ["--keep", "/nonexistent/folder"]])
def test_study_refuses_bad_arguments_in_one_line(argv, capsys):
    """Checked before MuJoCo is needed: exit 2 and one line naming the option."""
    sys.path.insert(0, str(DATASETS))
    try:
        import mujoco_study
    finally:
        sys.path.pop(0)
    with pytest.raises(SystemExit) as exc:
        mujoco_study.main(argv)
    assert exc.value.code == 2
    assert f"error: {argv[0]} {argv[1]}:" in capsys.readouterr().err
