"""One faulty stream is found, named and left out, and the fit keeps the precision of the
others: each standard error within 1.3x the Cramér-Rao bound of the recording without
that stream.

The bound is computed here, independently of the fit's own linearisation: forward
differences of plain :func:`mecanum_jax.simulate` runs, each recorded through
:func:`mecanum_jax.record` with noise-free sensors at the recording's rates, with the
start state free (pose, velocity, wheel angles and the IMU's biases).

One 14 s recording made by the model (every kind of motion once) carries every fault in
turn; the suite fits it once per fault and once as it is.
"""

import copy
import dataclasses
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.fit.problem import DEFAULT_FREE
from identification.fit.run import fit_run

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
sys.path.insert(0, str(DATASETS))
import generate  # noqa: E402

sys.path.pop(0)

#: 14 s: forward, strafe, and a translation with rotation.
WAYPOINTS = generate.WAYPOINTS[:2] + [(0.5, 0.5, 1.0, 4.0)]
SENSORS = mj.REALISTIC
#: The noise levels the sensors were made with (the encoders' is their rounding to counts).
SIGMA = {
    "xy": SENSORS.pose_noise,
    "psi": SENSORS.heading_noise,
    "phi": 2 * np.pi / SENSORS.counts_per_rev / np.sqrt(12),
    "gyro": SENSORS.gyro_noise,
    "acc": SENSORS.accel_noise,
}
#: Each fault: what it does to the recording, the stream the fit must leave out, and
#: words its warning must use to name the fault.
FAULTS = {
    "accelerometer fields left at zero": ("acc", "not filled"),
    "accelerometer rotated 90 degrees": ("acc", "turned by +90 degrees about z"),
    "accelerometer in g": ("acc", "reports in g"),
    "gyro sign flipped": ("gyro", "sign flipped"),
    "encoders 5% off in scale": ("phi", "1.05 times"),
}


def with_fault(run: mj.RunLog, fault: str) -> mj.RunLog:
    run = copy.deepcopy(run)
    acc = run.imu.extra["linear_acceleration"]
    if fault == "accelerometer fields left at zero":
        run.imu.extra["linear_acceleration"] = np.zeros_like(acc)
    elif fault == "accelerometer rotated 90 degrees":
        # An IMU yawed by +90 degrees: its x axis along the body's y.
        run.imu.extra["linear_acceleration"] = np.column_stack([acc[:, 1], -acc[:, 0]])
    elif fault == "accelerometer in g":
        run.imu.extra["linear_acceleration"] = acc / 9.80665
    elif fault == "gyro sign flipped":
        run.imu = mj.Stream(t=run.imu.t, values=-run.imu.values, extra=run.imu.extra)
    elif fault == "encoders 5% off in scale":
        extra = {k: 1.05 * v for k, v in run.joints.extra.items()}
        run.joints = mj.Stream(t=run.joints.t, values=1.05 * run.joints.values, extra=extra)
    elif fault == "heading turned":
        pose = run.pose.values.copy()
        pose[:, 2] += 0.2  # a motion-capture body whose frame is turned by 0.2 rad
        run.pose = mj.Stream(t=run.pose.t, values=pose)
    else:
        raise ValueError(fault)
    return run


@pytest.fixture(scope="module")
def recording():
    return generate.nexus_run(seed=7, waypoints=WAYPOINTS, sensors=SENSORS)


def _measurements(params, state, held, torque_t, torque_values, end):
    """Noise-free readings (pose x, y, heading; encoders; gyro; accelerometer x, y) of a
    run of ``params`` from ``state``, at the sensors' nominal stamps before ``end``."""
    traj = mj.simulate(params, state, held, generate.SIM_DT)
    ideal = dataclasses.replace(
        SENSORS,
        pose_noise=0.0,
        heading_noise=0.0,
        counts_per_rev=None,
        encoder_rate_noise=0.0,
        gyro_noise=0.0,
        gyro_bias=0.0,
        accel_noise=0.0,
        accel_bias=0.0,
        jitter=0.0,
    )
    run = mj.record(traj, torque_t, torque_values, params, ideal)
    pose, joints, imu = (s.t < end for s in (run.pose, run.joints, run.imu))
    return {
        "xy": run.pose.values[pose, :2],
        "psi": run.pose.values[pose, 2:],
        "phi": run.joints.values[joints],
        "gyro": run.imu.values[imu],
        "acc": run.imu.extra["linear_acceleration"][imu],
    }


@pytest.fixture(scope="module")
def jacobian(recording):
    """d(readings / sigma) / d(parameter or start state), per stream, by forward
    differences: the free parameters (rho2 moving with rho1, their sum known) in their
    own units, then the 10 start-state entries and the 3 IMU biases."""
    truth = mj.Params.from_dict(recording.truth)
    held = jnp.asarray(np.repeat(recording.torques.values, generate.COMMAND_EVERY, axis=0))
    # The fit covers whole seconds of the run (its segments' span).
    end = float(np.floor(recording.torques.t[-1] + generate.COMMAND_EVERY * generate.SIM_DT))
    rest = mj.rest_state()
    x0 = np.concatenate([np.asarray(rest.pose), np.asarray(rest.velocity), np.asarray(rest.wheel_angles)])

    def readings(params, x):
        state = mj.State(pose=jnp.asarray(x[:3]), velocity=jnp.asarray(x[3:6]), wheel_angles=jnp.asarray(x[6:10]))
        return _measurements(params, state, held, recording.torques.t, recording.torques.values, end)

    columns = []
    at = readings(truth, x0)
    # Forward differences: float64 rollouts leave ~1e-16 of noise, so a relative step of
    # 1e-6 errs by ~1e-6 of each derivative, far below what a bound within 1.3x needs.
    for name in DEFAULT_FREE:
        h = 1e-6 * float(getattr(truth, name))
        change = {name: float(getattr(truth, name)) + h}
        if name == "rho1":
            change["rho2"] = float(truth.rho1 + truth.rho2) - change["rho1"]
        moved = readings(truth.replace(**change), x0)
        columns.append({k: (moved[k] - at[k]) / h for k in SIGMA})
    for i in range(10):
        h = 1e-7
        step = np.zeros(10)
        step[i] = h
        moved = readings(truth, x0 + step)
        columns.append({k: (moved[k] - at[k]) / h for k in SIGMA})
    shape = {k: v.shape for k, v in columns[0].items()}
    for channel, key in ((0, "gyro"), (0, "acc"), (1, "acc")):  # the biases add to their readings
        col = {k: np.zeros(shape[k]) for k in SIGMA}
        col[key][:, channel] = 1.0
        columns.append(col)
    return {k: np.stack([c[k].reshape(-1) for c in columns], axis=1) / SIGMA[k] for k in SIGMA}


def cramer_rao(jacobian, without: str | None = None) -> dict[str, float]:
    """The Cramér-Rao bound of each free parameter from every stream but ``without``."""
    rows = np.concatenate([j for k, j in jacobian.items() if k != without])
    p = len(DEFAULT_FREE)
    # Columns nothing left informs: the wheel angles' start without the encoders, a bias
    # without its channels.
    uninformed = {"phi": range(p + 6, p + 10), "gyro": [p + 10], "acc": [p + 11, p + 12]}.get(without, [])
    rows = np.delete(rows, list(uninformed), axis=1)
    cov = np.linalg.inv(rows.T @ rows)
    return {n: float(np.sqrt(cov[i, i])) for i, n in enumerate(DEFAULT_FREE)}


def check_efficient(result, truth, bound):
    for n in DEFAULT_FREE:
        assert abs(result.estimates[n] - truth[n]) < 3 * result.std[n], (n, result.estimates[n], truth[n])
        assert result.std[n] <= 1.3 * bound[n], (n, result.std[n], bound[n], result.std[n] / bound[n])


@pytest.fixture(scope="module")
def clean_fit(recording):
    return fit_run(recording)


def test_a_recording_without_a_fault_keeps_every_stream_at_the_bound(recording, clean_fit, jacobian):
    assert clean_fit.converged and clean_fit.shooting == "single"
    assert all(entry["used"] and entry["check"] is None for entry in clean_fit.streams.values())
    assert set(clean_fit.streams) == {"xy", "psi", "phi", "gyro", "acc"}
    assert not any("left out" in w for w in clean_fit.warnings), clean_fit.warnings
    check_efficient(clean_fit, recording.truth, cramer_rao(jacobian))


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_faulty_stream_is_left_out_named_and_the_rest_keeps_its_bound(recording, jacobian, fault):
    stream, named = FAULTS[fault]
    result = fit_run(with_fault(recording, fault))
    assert result.converged
    entry = result.streams[stream]
    assert not entry["used"] and entry["check"]["left_out"], entry
    assert all(e["used"] for k, e in result.streams.items() if k != stream), result.streams
    left = [w for w in result.warnings if "left out of the fit" in w]
    assert len(left) == 1 and entry["label"] in left[0] and named in left[0], left
    # The evidence: its level against the stated noise, and how structured it was.
    assert "the recording states" in left[0] and "lag-1 autocorrelation" in left[0]
    # Without it, the rest is what a correct model leaves: single shooting, white residuals.
    assert result.shooting == "single" and result.covariance == "model", result.decision
    check_efficient(result, recording.truth, cramer_rao(jacobian, without=stream))


@pytest.mark.ci_study  # a fit that tries every stream out (30 s on 2 cores): CI runs it
def test_a_faulty_pose_is_said_to_be_the_likely_cause(recording):
    result = fit_run(with_fault(recording, "heading turned"))
    pose = [w for w in result.warnings if w.startswith("the pose disagrees with the other streams")]
    assert len(pose) == 1 and "heading offset" in pose[0], result.warnings
    # The pose is the reference: nothing else is left out in its place.
    assert all(e["used"] for e in result.streams.values()), result.streams


def test_a_stream_the_user_keeps_stays_in_with_the_warning(tmp_path, recording, capsys):
    log = tmp_path / "zeros.mcap"
    mj.save_run(log, with_fault(recording, "accelerometer fields left at zero"))
    out = tmp_path / "fit.json"
    assert main(["fit", str(log), "--imu", "gyro,accel", "--out", str(out), "--quiet"]) == 0
    err = capsys.readouterr()
    payload = json.loads(out.read_text())
    acc = payload["streams"]["acc"]
    assert acc["used"] and acc["check"]["forced"] and not acc["check"]["left_out"], acc
    assert "kept in the fit as asked" in err.out + err.err
    assert main(["fit", str(log), "--keep", "magnetometer"]) == 2
    assert "--keep" in capsys.readouterr().err


def test_a_run_the_model_cannot_follow_at_all_is_an_answer_not_a_crash(tmp_path, recording, capsys, monkeypatch):
    """Where the fit's numbers break down (as on a run whose wheels slip: numpy's
    eigenvalues did not converge after an invalid division), the command says the model
    cannot follow the run and names slip, with exit code 1 (not 2, a user's mistake), and
    no numpy warning reaches the user."""
    import warnings

    import identification.fit.run as fit_module

    def breaks_down(*args, **kwargs):
        np.array([0.0]) / np.array([0.0])  # what uncertainty.py met on such a run
        raise np.linalg.LinAlgError("Eigenvalues did not converge")

    monkeypatch.setattr(fit_module, "_fit", breaks_down)
    log = tmp_path / "slip.mcap"
    mj.save_run(log, recording)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main(["fit", str(log), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1, err
    assert "the model cannot follow this run" in err and "wheel slip" in err, err
    assert len(err.strip().splitlines()) == 1, err
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
