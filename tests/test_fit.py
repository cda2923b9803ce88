"""Identification: recovery of the truth, honest standard errors, identifiability, CLI."""

import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.fit.problem import DEFAULT_FREE, Transform
from identification.fit.run import fit_run, fit_runs

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
sys.path.insert(0, str(DATASETS))
import generate  # noqa: E402

sys.path.pop(0)
from helpers import independent_crb  # noqa: E402

SHORT = generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)]  # 23 s: every kind of motion once
NOISE_FREE = mj.SensorModel(
    pose_noise=0.0, heading_noise=0.0, counts_per_rev=None, encoder_rate_noise=0.0, imu_rate=None, jitter=0.0
)


@pytest.fixture(scope="module")
def clean_run():
    run = generate.nexus_run(seed=1, waypoints=SHORT, sensors=NOISE_FREE)
    run.vehicle = {k: float(v) for k, v in generate.NOMINAL.to_dict().items()}
    return run


@pytest.fixture(scope="module")
def nexus():
    return mj.load_run(DATASETS / "nexus_run.mcap", warn=False)


def test_noise_free_data_recover_the_truth(clean_run):
    res = fit_run(clean_run)
    assert res.converged
    for n in DEFAULT_FREE:
        assert res.estimates[n] == pytest.approx(clean_run.truth[n], rel=1e-6), n


def test_nexus_run_within_3_standard_errors_and_near_the_cramer_rao_bound(nexus):
    """The bundled 60 s recording itself is the claim (README command 1 fits it), so no
    shorter run can stand in: one fit of it, compiling its own two solve programs, is
    the suite's longest test (about 60-90 s on 2 cores)."""
    res = fit_run(nexus)
    assert res.converged and not res.unidentifiable
    # The model made these data: it follows the whole run, so there is no model-form check.
    assert res.shooting == "single" and res.model_form is None and "b_roller" not in res.decision
    truth = nexus.truth
    for n in DEFAULT_FREE:
        assert abs(res.estimates[n] - truth[n]) < 3 * res.std[n], (n, res.estimates[n], truth[n], res.std[n])
    # The IMU's constant biases are estimated with the initial state.
    sensors = mj.REALISTIC
    bias = res.imu_bias[0]
    for key, true in (
        ("gyro_rad_s", sensors.gyro_bias),
        ("accel_x_m_s2", sensors.accel_bias),
        ("accel_y_m_s2", sensors.accel_bias),
    ):
        assert abs(bias[key]["value"] - true) < 3 * bias[key]["std"], (key, bias[key], true)
    assert 0.95 < res.residual_rms["imu_gyro_rad_s"] / sensors.gyro_noise < 1.05
    assert 0.95 < res.residual_rms["imu_accel_m_s2"] / sensors.accel_noise < 1.05
    # Cramer-Rao bound at the truth, with the noise levels the sensors were made with, from
    # a Jacobian of the test's own prediction (helpers.independent_crb: jacfwd of a plain
    # simulate and a measurement model written there), not the fit's linearisation.  1.5x
    # either way is the README's claim.
    sigma = {
        "xy": sensors.pose_noise,
        "psi": sensors.heading_noise,
        "phi": 2 * np.pi / 4096 / np.sqrt(12),
        "gyro": sensors.gyro_noise,
        "acc": sensors.accel_noise,
    }
    biases = (sensors.gyro_bias, sensors.accel_bias, sensors.accel_bias)  # the run starts at rest at the origin
    crb = independent_crb(nexus, mj.Params.from_dict(truth), DEFAULT_FREE, sigma, biases=biases)
    for n in DEFAULT_FREE:
        bound = crb[n]
        assert 1 / 1.5 < res.std[n] / bound < 1.5, (n, res.std[n], bound)


def test_imu_residuals_vanish_at_the_truth_of_a_noise_free_recording():
    """The fit's IMU model (yaw rate, body acceleration of the pose point, constant biases)
    is the recorder's: residuals at the truth are rounding, and the biases enter with the
    sign the sensor adds them."""
    from identification.fit.problem import STATE_SIZE_IMU, prepare_single, segment_residuals

    rng = np.random.default_rng(5)
    dt, steps = 1e-3, 5000
    torques = np.repeat(rng.uniform(-1.5, 1.5, (steps // 100, 4)), 100, axis=0)
    truth = generate.NEXUS_RUN_TRUTH
    traj = mj.simulate(truth, mj.rest_state(), jnp.asarray(torques), dt)
    sensors = mj.SensorModel(
        pose_noise=0.0, heading_noise=0.0, counts_per_rev=None, encoder_rate_noise=0.0, gyro_noise=0.0, accel_noise=0.0
    )  # jittered stamps, biases kept
    run = mj.record(traj, dt * np.arange(steps), torques, truth, sensors, seed=2)
    unit = {"xy": 1.0, "psi": 1.0, "phi": 1.0, "gyro": 1.0, "acc": 1.0}
    data = prepare_single(run, dt=dt, segment=1.0, sigma=unit)
    i0 = int(round(data.t0 / dt))
    bias = np.array([sensors.gyro_bias, sensors.accel_bias, sensors.accel_bias])
    x = np.concatenate([traj.pose[i0], traj.velocity[i0], traj.wheel_angles[i0], bias])
    assert data.state_size == STATE_SIZE_IMU and data.counts["imu"] > 700
    meas = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), data.meas)  # segment 0
    K, L, M = (s.w.shape[1] for s in (data.meas.pose, data.meas.enc, data.meas.imu))

    def imu_residuals(x):
        r, end = segment_residuals(truth, jnp.asarray(x), jnp.asarray(data.torques[0]), meas, unit, dt)
        assert end.shape == (13,)
        r = np.asarray(r)[3 * K + 4 * L : 3 * K + 4 * L + 3 * M]
        return r[:M], r[M:].reshape(M, 2)

    gyro, acc = imu_residuals(x)
    assert np.max(np.abs(gyro)) < 1e-9 and np.max(np.abs(acc)) < 1e-9
    assert np.max(np.abs(acc)) < 1e-6 * np.max(np.abs(run.imu.extra["linear_acceleration"]))
    gyro0, acc0 = imu_residuals(np.concatenate([x[:10], np.zeros(3)]))
    real = data.meas.imu.w[0, :, 0] > 0
    assert np.allclose(gyro0[real], -bias[0]) and np.allclose(acc0[real], -bias[1])


@pytest.mark.ci_study  # four starts solved to the end (30 s on 2 cores): CI runs it
def test_multi_start_from_50_percent_off_finds_the_truth(clean_run):
    truth = clean_run.truth
    # Every parameter 50% off (alternating high and low), and three random starts besides.
    off = {n: truth[n] * (1.5 if i % 2 == 0 else 0.5) for i, n in enumerate(DEFAULT_FREE)}
    res = fit_run(clean_run, start=off, starts=4, seed=3)
    assert res.converged and len(res.start_costs) == 4
    for n in DEFAULT_FREE:
        assert res.estimates[n] == pytest.approx(truth[n], rel=1e-6), n


#: Two recordings of different lengths whose shapes fall in the same buckets
#: (:func:`identification.fit.problem.bucket`): 11 and 12 one-second segments (both padded to
#: 12), 11000 and 12000 whole-run steps (both padded to 12288).
BUCKET_RUNS = (generate.WAYPOINTS[:2] + [(0.0, 0.0, 0.0, 1.5)], generate.WAYPOINTS[:2] + [(0.0, 0.0, 0.0, 2.5)])


def _count_compilations():
    """A switchable counter of jax.monitoring's trace and compile events, checked to count
    a first compile."""
    import jax.monitoring

    events = {"trace": 0, "compile": 0, "on": False}

    def count(event, duration, **_):
        if events["on"] and event.endswith("jaxpr_trace_duration"):
            events["trace"] += 1
        if events["on"] and event.endswith("backend_compile_duration"):
            events["compile"] += 1

    jax.monitoring.register_event_duration_secs_listener(count)
    # Before it is trusted to read zero: it must fire on a program not compiled before
    # (were JAX's events renamed, it would read zero whatever the fit did).  A shape no
    # other call used, so no cache can hold it.
    _FRESH[0] += 1
    events["on"] = True
    jax.jit(lambda x: x * 3.0 + 1.0)(np.arange(7.0 + _FRESH[0]))
    events["on"] = False
    assert events["trace"] == 1 and events["compile"] == 1, events
    events.update(trace=0, compile=0)
    return events


_FRESH = [0]


@pytest.fixture(scope="module")
def bucket_runs():
    return [generate.nexus_run(seed=3 + i, waypoints=w) for i, w in enumerate(BUCKET_RUNS)]


@pytest.fixture(scope="module")
def bucketed_fit_and_its_compiles(bucket_runs):
    """The first recording's fit (the padding is on by default: problem.BUCKETS) and the
    trace and compile events it caused."""
    events = _count_compilations()
    events.update(trace=0, compile=0, on=True)
    result = fit_run(bucket_runs[0])
    events["on"] = False
    return result, dict(events)


@pytest.fixture(scope="module")
def bucketed_fit(bucketed_fit_and_its_compiles):
    return bucketed_fit_and_its_compiles[0]


def test_a_second_fit_of_the_same_shapes_or_of_another_length_traces_and_compiles_nothing(
    bucket_runs, bucketed_fit_and_its_compiles
):
    """The compiled programs are built once per static configuration and shape (optax's
    check that a second call does not recompile): a second fit of the same problem in the
    same process, every LM and transform built anew, runs them again (before this, the
    second fit traced and compiled 15 programs again).  Segment counts, whole-run steps and
    samples per segment are padded to bucket sizes, so a recording of another length
    (11.5 s, then 12.5 s, with other sample counts) runs them too (before: 33 traces and
    compiles).  Counted with jax.monitoring's trace and compile events."""
    first, compiled = bucketed_fit_and_its_compiles
    # What the fit's own clock counted is what the events say (at most 6 programs, the
    # acceptance of the one-compiled-solver issue; fewer where an earlier test compiled them).
    assert first.timing["programs_compiled"] == compiled["compile"] <= 6, compiled
    events = _count_compilations()
    events["on"] = True
    again = fit_run(bucket_runs[0])
    events["on"] = False
    assert events == {"trace": 0, "compile": 0, "on": False}, events
    assert again.estimates == first.estimates
    events.update(trace=0, compile=0, on=True)
    other = fit_run(bucket_runs[1])
    events["on"] = False
    assert events == {"trace": 0, "compile": 0, "on": False}, events
    assert first.converged and other.converged
    assert first.shooting == other.shooting


def test_bucket_padding_changes_no_result(bucket_runs, bucketed_fit, monkeypatch):
    """The padded segments, steps and samples add nothing: estimates, standard errors,
    cost, residual levels, whiteness and the segments' states are those of the fit laid
    out at its own sizes, to rounding."""
    import identification.fit.problem as problem

    monkeypatch.setattr(problem, "BUCKETS", False)
    plain, padded = fit_run(bucket_runs[0]), bucketed_fit
    assert (plain.shooting, plain.covariance, plain.decision) == (padded.shooting, padded.covariance, padded.decision)
    for n in DEFAULT_FREE:
        assert padded.estimates[n] == pytest.approx(plain.estimates[n], rel=1e-10), n
        # The covariance's pseudo-inverse amplifies rounding (measured 2e-9 relative).
        assert padded.std[n] == pytest.approx(plain.std[n], rel=1e-7), n
    assert padded.cost == pytest.approx(plain.cost, rel=1e-10)
    for k, v in plain.residual_rms.items():
        assert padded.residual_rms[k] == pytest.approx(v, rel=1e-10), k
    for k, v in plain.whiteness.items():
        assert padded.whiteness[k] == pytest.approx(v, abs=1e-10), k
    for a, b in zip(plain.segment_states, padded.segment_states):
        np.testing.assert_allclose(b, a, rtol=1e-7, atol=1e-9)


@pytest.fixture(scope="module")
def two_noisy_runs():
    runs = [
        generate.nexus_run(seed=s, waypoints=w)
        for s, w in ((11, SHORT), (12, generate.WAYPOINTS[4:8] + [(0.0, 0.0, 0.0, 4.0)]))
    ]
    for run in runs:
        run.vehicle = {k: float(v) for k, v in generate.NOMINAL.to_dict().items()}
    return runs


@pytest.fixture(scope="module")
def two_short_noisy_runs():
    """CI's size of the joint fit: two 10 s runs (straight and strafe; diagonal and turn)."""
    runs = [
        generate.nexus_run(seed=s, waypoints=w)
        for s, w in ((11, generate.WAYPOINTS[:2]), (12, generate.WAYPOINTS[2:4] + [(0.0, 0.0, 0.0, 2.0)]))
    ]
    for run in runs:
        run.vehicle = {k: float(v) for k, v in generate.NOMINAL.to_dict().items()}
    return runs


@pytest.mark.slow  # about 2 minutes on 2 cores: behind the marker to keep the default suite short
def test_joint_fit_of_two_runs_shares_the_parameters(two_noisy_runs):
    """Full size: ``pytest -m slow tests/test_fit.py -k joint_fit``."""
    _check_joint_fit(two_noisy_runs)


@pytest.mark.ci_study
def test_joint_fit_of_two_short_runs_shares_the_parameters(two_short_noisy_runs):
    _check_joint_fit(two_short_noisy_runs)


def _check_joint_fit(two_noisy_runs):
    joint = fit_runs(two_noisy_runs)
    single = fit_run(two_noisy_runs[0])
    truth = two_noisy_runs[0].truth
    assert joint.converged and len(joint.initial_states) == 2
    for n in DEFAULT_FREE:
        assert abs(joint.estimates[n] - truth[n]) < 3 * joint.std[n], (n, joint.estimates[n], truth[n], joint.std[n])
        # The second run adds information: the joint standard error is the smaller.
        assert joint.std[n] < single.std[n], n
    # Each run keeps its own initial state: the second starts where its own pose starts.
    # The state is C's, the pose the mocap point's (the mounting's reference G, offset
    # (rho2 - rho1) / 2 along the body x axis: 3 cm here).
    second = two_noisy_runs[1]
    x, y, psi = second.pose.values[0]
    g = (truth["rho2"] - truth["rho1"]) / 2 if second.mounting.reference == "G" else 0.0
    start_C = np.array([x - g * np.cos(psi), y - g * np.sin(psi)])
    assert np.allclose(joint.initial_states[1][:2], start_C, atol=5e-3), (joint.initial_states[1][:3], start_C)


def test_J0_and_J2_together_are_reported_unidentifiable(clean_run):
    res = fit_run(clean_run, free=DEFAULT_FREE + ("J2",))
    assert any("J0" in u and "J2" in u for u in res.unidentifiable), res.unidentifiable
    assert res.std["J0"] is None and res.ci95["J2"] is None
    truth = clean_run.truth
    # What the data do fix: every other parameter, and the combination J0 + 4 J2.
    for n in DEFAULT_FREE:
        if n != "J0":
            assert res.std[n] is not None
            assert res.estimates[n] == pytest.approx(truth[n], rel=1e-6), n
    assert res.estimates["J0"] + 4 * res.estimates["J2"] == pytest.approx(truth["J0"] + 4 * truth["J2"], rel=1e-6)


def test_fit_cli_writes_json_and_plot(tmp_path, clean_run, capsys):
    log = mj.save_run(tmp_path / "clean.mcap", clean_run)
    out, png = tmp_path / "fit.json", tmp_path / "fit.png"
    assert main(["fit", str(log), "--out", str(out), "--plot", str(png), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "m0" in text and "95% interval" in text
    assert "compiling" in text and "programs" in text  # compile time shown apart from the iterations
    # Each fixed parameter with where its value came from (the log's metadata here).
    fixed_rows = [line for line in text.splitlines() if line.startswith("m1 ")]
    assert len(fixed_rows) == 1 and "log metadata" in fixed_rows[0] and "fixed from" in text
    result = json.loads(out.read_text())
    assert result["fixed_from"]["m1"].startswith("log metadata")
    assert set(result) >= {
        "estimates",
        "fixed",
        "correlation",
        "identifiability",
        "residual_rms",
        "converged",
        "iterations",
        "wall_time_s",
        "timing",
    }
    assert 0 <= result["timing"]["compile_s"] <= result["timing"]["wall_s"] <= result["wall_time_s"] + 1.0
    est = result["estimates"]["rho1"]
    assert est["ci95"][0] <= est["value"] <= est["ci95"][1]
    assert result["correlation"]["names"] == list(DEFAULT_FREE)
    assert png.stat().st_size > 20_000


def test_fit_cli_user_errors(tmp_path, clean_run, capsys):
    no_torques = mj.RunLog(joints=clean_run.joints, pose=clean_run.pose)
    log = mj.save_run(tmp_path / "kin.mcap", no_torques)
    assert main(["fit", str(log)]) == 2
    err = capsys.readouterr().err
    assert "needs torques" in err and len(err.strip().splitlines()) == 1
    assert main(["fit", str(log), "--free", "mass"]) == 2
    assert main(["fit", str(tmp_path / "none.mcap")]) == 2
    assert main(["fit", str(log), "--out", str(log)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["fit", str(log), "--imu", "magnetometer"]) == 2
    assert "--imu" in capsys.readouterr().err


@pytest.mark.parametrize(
    "waypoints",
    [
        pytest.param(SHORT, marks=pytest.mark.slow, id="23s"),
        pytest.param(generate.WAYPOINTS[:2], marks=pytest.mark.ci_study, id="10s"),
    ],
)
def test_torque_delay_is_estimated_and_removes_the_bias(waypoints):
    """Full size: ``pytest -m slow tests/test_fit.py -k torque_delay`` (23 s); CI: 10 s."""
    run = generate.nexus_run(seed=11, waypoints=waypoints)
    run.torques = mj.Stream(run.torques.t - 0.032, run.torques.values)  # stamped 32 ms early
    res = fit_run(run, estimate_delay=True, max_delay=0.05)
    assert abs(res.delay["value"] - 0.032) < 1e-3  # the grid resolution
    for n in DEFAULT_FREE:
        assert abs(res.estimates[n] - run.truth[n]) < 3 * res.std[n], n
    # Ignored, the delay biases m0 by far more than the delay-aware fit's standard error;
    # the fit sees the mismatch in its residuals and answers with robust intervals.
    ignored = fit_run(run)
    assert abs(ignored.estimates["m0"] - run.truth["m0"]) > 20 * res.std["m0"]
    assert ignored.covariance == "robust" and any("model mismatch" in w for w in ignored.warnings)


@pytest.fixture(scope="module")
def short_clean_run():
    run = generate.nexus_run(seed=1, waypoints=generate.WAYPOINTS[:2], sensors=NOISE_FREE)  # 10 s
    run.vehicle = {k: float(v) for k, v in generate.NOMINAL.to_dict().items()}
    return run


@pytest.mark.parametrize(
    "which",
    [
        pytest.param("clean_run", marks=pytest.mark.slow, id="23s"),
        pytest.param("short_clean_run", marks=pytest.mark.ci_study, id="10s"),
    ],
)
def test_optax_alternative_reports_when_it_has_not_converged(which, request, tmp_path, capsys, monkeypatch):
    """Adam with a budget far too small: the fit must say it did not converge (exit 1),
    never present the numbers as a result.  Full size (about 2 minutes on 2 cores: Adam
    compiles reverse mode through a 23 s run): ``pytest -m slow tests/test_fit.py -k optax``."""
    import identification.fit.run as fit

    clean_run = request.getfixturevalue(which)
    monkeypatch.setattr(fit, "OPTAX_ITERATIONS", {"lbfgs": 5, "adam": 5})
    res = fit_run(clean_run, method="adam")
    assert not res.converged and np.isfinite(res.cost)
    log = mj.save_run(tmp_path / "clean.mcap", clean_run)
    assert main(["fit", str(log), "--method", "adam", "--quiet"]) == 1
    assert "did not converge" in capsys.readouterr().err
    with pytest.raises(ValueError, match="one start"):
        fit_run(clean_run, method="lbfgs", starts=2)


def test_a_mass_running_to_zero_is_not_held_there_and_gets_no_interval():
    """A mass or inertia at ~0 is no bound a vehicle can sit at (holding it there raised
    ParameterError before): the stage is not converged and the parameter has no interval,
    while friction at zero is still held with its one-sided interval."""
    import dataclasses

    from identification.fit.stages import FitOptions, FitSetup, hold_bounds, multiple_shooting

    run = generate.nexus_run(seed=2, waypoints=generate.WAYPOINTS[:2], sensors=NOISE_FREE)  # 10 s
    free = ("m0", "J0", "b")
    setup = FitSetup((run,), Transform(generate.NOMINAL, free), mj.Mounting(reference="C"), FitOptions(free=free))
    stage, _ = multiple_shooting(setup, np.zeros((1, len(free))), 2.0)
    assert stage.converged
    z = np.array(stage.z, dtype=float)
    z[0] = np.log(1e-9)  # m0 at 1e-9 of its scale: as if the fit had run it to zero
    z[2] = np.log(1e-9)  # b likewise: a bound a vehicle may have
    _, held, report = hold_bounds(setup, dataclasses.replace(stage, z=z))
    assert report["m0"]["astray"] and report["m0"]["ci95"] is None
    assert not held.converged
    assert report["b"]["bound"] == 0.0 and report["b"]["ci95"][1] > 0
