"""Kinematic calibration from wheel angles and pose: robust to mocap spikes, near-duplicate
stamps and dropouts; no torques needed."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj
from identification.calibrate import calibrate_run
from identification.cli import main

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


def test_a_least_squares_loss_is_pulled_by_the_spikes(damaged, monkeypatch):
    """The reason for the Huber loss: without it the spikes inflate the noise and widen the
    intervals several times over."""
    import identification.calibrate as cal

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
    assert "l_plus_rho2" in capsys.readouterr().out
    result = json.loads(out.read_text())
    assert set(result["estimates"]) == {"R", "l_plus_rho1", "l_plus_rho2"}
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
