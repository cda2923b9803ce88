"""Fits on physics the model did not generate: intervals, bounds, identifiability, mismatch.

The MuJoCo recording (``datasets/mujoco_rollers_run.mcap``, discrete rollers, compliant
contacts, suspension) is the independent physics; the rest checks the pieces the fit's
decision rests on against closed forms.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.fit.run import fit_run
from identification.fit.uncertainty import at_bound, segment_jackknife, t_quantile, uncertainty

DATASETS = Path(__file__).resolve().parents[1] / "datasets"
sys.path.insert(0, str(DATASETS))
import generate  # noqa: E402

sys.path.pop(0)


def test_t_quantiles_match_the_tables():
    # Student's t tables: 2.262 (9 dof), 2.045 (29 dof), 1.960 (normal).
    assert t_quantile(0.975, 9) == pytest.approx(2.2622, abs=2e-4)
    assert t_quantile(0.975, 29) == pytest.approx(2.0452, abs=2e-4)
    assert t_quantile(0.975, float("inf")) == pytest.approx(1.95996, abs=1e-5)
    assert t_quantile(0.025, 9) == pytest.approx(-2.2622, abs=2e-4)


def test_segment_jackknife_of_a_mean_is_the_classical_variance():
    # Estimating a mean from G segments: H_s = 1, g_s = x_s - mean; the jackknife must give s^2 / G.
    rng = np.random.default_rng(0)
    x = rng.normal(size=40)
    H_s = np.ones((40, 1, 1))
    g_s = (x - x.mean())[:, None]
    cov, G = segment_jackknife(H_s, g_s)
    assert G == 40
    assert cov[0, 0] == pytest.approx(np.var(x, ddof=1) / 40, rel=1e-12)


def test_a_weak_direction_is_kept_and_an_invisible_one_is_named_not_truncated():
    free = ("a", "b", "c")
    values = {"a": 1.0, "b": 2.0, "c": 3.0}
    D = np.eye(3)
    # a and b enter only through a + b (exactly), c is well determined.
    J = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]])
    out = uncertainty(free, values, D, J.T @ J, 1.0)
    assert out["std"]["a"] is None and out["std"]["b"] is None and out["ci95"]["a"] is None
    assert out["std"]["c"] == pytest.approx(1 / np.sqrt(5))
    assert len(out["unidentifiable"]) == 1 and "a, b" in out["unidentifiable"][0]
    # A weak but real direction (standard error 1e4 times the others') keeps its interval:
    # the covariance and the identifiability come from the same scaled matrix.
    J[1, 1] += 1e-4
    out = uncertainty(free, values, D, J.T @ J, 1.0)
    assert not out["unidentifiable"]
    exact = np.linalg.inv(J.T @ J)
    assert out["std"]["a"] == pytest.approx(np.sqrt(exact[0, 0]), rel=1e-6)


def test_a_model_form_share_widens_each_interval_in_quadrature_and_keeps_the_correlations():
    free = ("a", "b")
    values = {"a": 1.0, "b": 2.0}
    D = np.diag([2.0, 0.5])  # values per unit of z: the share is in the values' own units
    info = np.array([[4.0, 1.0], [1.0, 2.0]])
    plain = uncertainty(free, values, D, info, 1.0)
    shifted = uncertainty(free, values, D, info, 1.0, systematic=np.array([0.3, 0.0]))
    assert shifted["std"]["a"] == pytest.approx(np.hypot(plain["std"]["a"], 0.3), rel=1e-12)
    assert shifted["std"]["b"] == pytest.approx(plain["std"]["b"], rel=1e-12)
    half = shifted["ci95"]["a"][1] - values["a"]
    assert half == pytest.approx(1.959964 * shifted["std"]["a"], rel=1e-6)
    np.testing.assert_allclose(shifted["correlation"], plain["correlation"], rtol=1e-12)


def test_estimates_at_a_bound_are_found():
    scales = {"b": 1e-3, "m0": 20.0}
    assert at_bound(("b", "m0"), {"b": 1e-30, "m0": 20.0}, scales, 0.4) == {"b": 0.0}
    assert at_bound(("rho1",), {"rho1": 0.4 * (1 - 1e-5)}, {}, 0.4) == {"rho1": 0.4}
    assert at_bound(("rho1", "b"), {"rho1": 0.2, "b": 2e-3}, scales, 0.4) == {}


def test_simulate_then_fit_reports_bounds_and_weak_directions_honestly(tmp_path, capsys):
    """The issue's pair: a run without friction (b, tau_c run to zero) from `simulate`,
    which now integrates on the fit's step, fitted with the defaults."""
    run_path, out = tmp_path / "cr.mcap", tmp_path / "fit.json"
    assert main(["simulate", "--scenario", "complex", "--noise", "realistic", "--out", str(run_path)]) == 0
    code = main(["fit", str(run_path), "--out", str(out), "--quiet"])
    printed = capsys.readouterr().out
    # The fit must converge here: a fit that stopped converging would skip every check below.
    assert code == 0, printed
    res = json.loads(out.read_text())
    truth = mj.load_run(run_path, warn=False).truth
    for name in ("b", "tau_c"):
        assert name in res["at_bound"], res["at_bound"]
        lo, hi = res["at_bound"][name]["ci95"]
        assert lo == 0.0 < hi and res["estimates"][name]["value"] == 0.0
        assert "at bound" in printed
    for name, est in res["estimates"].items():
        if name in res["at_bound"]:
            continue
        if est["ci95"] is None:  # reported unidentifiable, by name
            assert any(name in w for w in res["identifiability"]["unidentifiable"]), name
        else:
            lo, hi = est["ci95"]
            assert lo <= truth[name] <= hi, (name, est, truth[name])


def _offset_pose(run: mj.RunLog, offset: float) -> mj.RunLog:
    """The run with its pose taken ``offset`` metres ahead of C along the body x axis."""
    psi = run.pose.values[:, 2]
    shifted = run.pose.values.copy()
    shifted[:, 0] += offset * np.cos(psi)
    shifted[:, 1] += offset * np.sin(psi)
    return mj.RunLog(
        torques=run.torques,
        joints=run.joints,
        pose=mj.Stream(run.pose.t, shifted),
        vehicle=run.vehicle,
        truth=run.truth,
    )


def test_a_pose_taken_4_cm_from_where_the_fit_assumes_is_named():
    """The mismatch check's own case: both fits multiple shooting on 1 s segments with the
    rollers' loss held (the formulation and the model-form check are tested elsewhere;
    here they would only add layouts to compile)."""
    short = generate.WAYPOINTS[:4] + [(0.5, 0.5, 1.0, 4.0)]
    run = generate.nexus_run(seed=5, waypoints=short, sensors=mj.SensorModel(imu_rate=None))
    options = dict(imu=(), shooting="multiple", segment=1.0, roller_loss="held")
    clean = fit_run(run, **options)
    assert not any("pose position" in w for w in clean.warnings), clean.warnings
    assert clean.whiteness["xy"] < 0.3
    res = fit_run(_offset_pose(run, 0.04), **options)
    assert res.whiteness["xy"] > 0.3
    assert any("model mismatch in the pose position stream" in w for w in res.warnings), res.warnings
    assert res.covariance == "robust"


MUJOCO_RUN = DATASETS / "mujoco_rollers_run.mcap"
#: The rollers' rolling loss of that run [N s/m] from MuJoCo's energy books (the energy
#: audit of datasets/generate_mujoco.py; docs/validation.md): independent of the fit.
B_ROLLER_ENERGY = 0.127


@pytest.fixture(scope="module")
def mujoco_fit(tmp_path_factory):
    """The roller-level MuJoCo run fitted from the command line with the defaults.  About
    30 s on 2 cores (every stage of the decision runs on it: streams left out, the model-form
    check, the robust intervals), and shared by the tests below: the whole 40 s recording is
    the claim, as the README's independent-physics figures are of it."""
    out = tmp_path_factory.mktemp("mujoco") / "fit.json"
    code = main(["fit", str(MUJOCO_RUN), "--out", str(out), "--quiet"])
    return code, mj.load_run(MUJOCO_RUN, warn=False).truth, json.loads(out.read_text())


def test_independent_physics_fit_holds_and_says_the_model_does_not_follow(mujoco_fit, capsys):
    code, truth, res = mujoco_fit
    assert code == 0
    assert res["formulation"]["shooting"] == "multiple"
    # The encoders and the gyro (the yaw rate carries the rollers' effects) disagree with the
    # pose and are left out; the rest is white at 1 s, but the prediction curve says the model
    # cannot follow beyond it, so the intervals are the segments' jackknife, wider than the
    # information's (measured: median 5.5x; m0 1.9x the information's std would not hold it).
    assert any("encoders were left out" in w for w in res["warnings"]), res["warnings"]
    assert any("the intervals are the robust ones, from the scatter of the segments" in w for w in res["warnings"])
    assert res["formulation"]["covariance"] == "robust"
    info = res["information_std"]
    assert all(res["estimates"][n]["std"] > 2 * info[n] for n in ("m0", "J0", "rho1")), (info, res["estimates"])
    assert any("wheel-level loss that dissipates the same energy" in w for w in res["warnings"]), res["warnings"]
    est = {n: e["value"] for n, e in res["estimates"].items()}
    std = {n: e["std"] for n, e in res["estimates"].items()}
    # measured at 92ffd67: m0 -0.52%, J0 -1.97%, rho1 +0.48 mm (the README's figures):
    # regression guard, margins about 4x, 2.5x and 4x of those.
    assert abs(est["m0"] / truth["m0"] - 1) < 0.02
    assert abs(est["J0"] / truth["J0"] - 1) < 0.05
    assert abs(est["rho1"] - truth["rho1"]) < 2e-3
    # The claim that is derived: each interval holds the truth (3 reported standard errors).
    # J1's is wide (17% of the truth) because J1 is weakly identifiable on any vehicle
    # (4 J1 / R^2 is 0.4 kg of apparent mass beside 20 kg); that is its honest width.
    for name in ("m0", "J0", "rho1", "J1", "tau_c"):
        assert abs(est[name] - truth[name]) < 3 * std[name], (name, est[name], truth[name], std[name])
    # measured at 92ffd67: J1's std 4.2e-5 (17%): regression guard against an interval
    # that holds only by growing.
    assert std["J1"] < 0.3 * truth["J1"], std["J1"]
    # The reason of the coverage study's strict xfail (tests/test_coverage.py,
    # KNOWN_FAILURES): this one recording's J1 is more than one robust standard error from
    # the truth (measured at 92ffd67: +1.21; now +1.29), so the bootstrap's resamples,
    # scattered about it, cover the truth less often than 95%.
    assert abs(est["J1"] - truth["J1"]) > std["J1"], (est["J1"], truth["J1"], std["J1"])


def test_independent_physics_frees_the_rollers_kinematic_factors_and_m0_bias_halves(mujoco_fit):
    """The model cannot follow the run, so the fit frees the rollers' kinematic factors;
    the data support them (the likelihood-ratio test), and they stay free.  m0's error,
    -0.47% with them held (the fit of this recording before the stage), is under half of
    that; m0 was 1.08 robust standard errors off, and is now within one (so the coverage
    study's m0 xfail is gone)."""
    _, truth, res = mujoco_fit
    kinematic = [d["text"] for d in res["formulation"]["decisions"] if d["stage"] == "kinematic"]
    assert len(kinematic) == 1 and "so they stay free" in kinematic[0], kinematic
    assert {"k_y", "k_psi"} <= set(res["estimates"]), res["estimates"]
    # generate_mujoco's kinematic check of this vehicle: k_y 1.0118 (docs/calibrate.md).
    k_y = res["estimates"]["k_y"]
    assert k_y["ci95"][0] < 1.0118 < k_y["ci95"][1], k_y
    m0 = res["estimates"]["m0"]
    assert abs(m0["value"] / truth["m0"] - 1) < 0.0047 / 2, m0
    assert abs(m0["value"] - truth["m0"]) < m0["std"], m0


def test_independent_physics_friction_holds_the_axles_through_the_model_form_share(mujoco_fit):
    """With the defaults (``--roller-loss check``) b_roller is held, and b comes out 9%
    above the axle damping: the rollers' loss lands in it.  The check frees b_roller once
    (MuJoCo's energy books give 0.127 N s/m for this run); b moves about 5% towards the
    axle's, and that shift, in quadrature, is what makes its interval hold the axle's
    value: the statistical share alone puts it about 7 standard errors off."""
    _, truth, res = mujoco_fit
    form = res["model_form"]
    assert form is not None and form["estimates"] == "b_roller held", form
    # The freed solve's b_roller against MuJoCo's energy books (B_ROLLER_ENERGY), within 3
    # of that solve's standard errors: measured at 92ffd67 0.124 with std 0.019 (the std
    # the --roller-loss auto fit reports; this output carries no std of it): regression guard.
    assert abs(form["b_roller"] - B_ROLLER_ENERGY) < 3 * 0.019, form
    b = res["estimates"]["b"]
    assert form["shift"]["b"] < 0 and abs(b["value"] - truth["b"]) < 3 * b["std"], (b, form)
    assert abs(b["value"] - truth["b"]) > 3 * form["statistical_std"]["b"], (b, form)
    assert b["std"] == pytest.approx(np.hypot(form["statistical_std"]["b"], form["shift"]["b"]), rel=1e-9)
    assert any("model-form share" in w and "b_roller came to" in w for w in res["warnings"]), res["warnings"]
    assert "as a check" in res["formulation"]["decision"], res["formulation"]["decision"]
    assert not any("are those with b_roller free" in w for w in res["warnings"]), res["warnings"]


@pytest.mark.ci_study  # a second whole fit of the 40 s MuJoCo run (50 s on 2 cores): CI runs it
def test_independent_physics_with_the_rollers_loss_free_b_is_the_axles():
    """``--roller-loss auto``: the model cannot follow the whole MuJoCo run, so the fit
    frees the rollers' rolling loss; b is then the axle damping within 3 robust standard
    errors (with it held at zero, 9% above at 6.8 of them: the rollers' loss in the wrong
    term), and b_roller's interval excludes zero (MuJoCo's energy books give 0.127 N s/m
    for this run)."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "fit.json"
        code = main(["fit", str(MUJOCO_RUN), "--roller-loss", "auto", "--out", str(out), "--quiet"])
        res = json.loads(out.read_text())
    truth = mj.load_run(MUJOCO_RUN, warn=False).truth
    assert code == 0
    assert "b_roller is freed" in res["formulation"]["decision"], res["formulation"]["decision"]
    assert any("read it as the axle's loss plus those" in w for w in res["warnings"]), res["warnings"]
    b, roller = res["estimates"]["b"], res["estimates"]["b_roller"]
    assert abs(b["value"] - truth["b"]) < 3 * b["std"], b
    # Derived from the reported std: the energy books' value within 3 standard errors.
    assert roller["ci95"][0] > 0 and abs(roller["value"] - B_ROLLER_ENERGY) < 3 * roller["std"], roller
    assert res["model_form"]["estimates"] == "b_roller free", res["model_form"]
    # What 15 independent recordings showed of the masses with b_roller free is said where it is
    # used, and every interval also holds the one the b_roller-held solution reports.
    assert any("m0 and J1 are those with b_roller free" in w for w in res["warnings"]), res["warnings"]
    held = res["model_form"]["held_ci95"]
    assert set(held) == set(res["estimates"]) - {"b_roller"}, held
    for name, ci in held.items():
        lo, hi = res["estimates"][name]["ci95"]
        assert lo <= ci[0] and ci[1] <= hi, (name, ci, (lo, hi))
        e = res["estimates"][name]
        assert lo <= e["value"] - 1.959 * e["std"] and e["value"] + 1.959 * e["std"] <= hi, (name, e)
    # The acceptance's, each within 3 standard errors.  J1 is not among them: with b_roller free
    # it trades against it, and since the gyro (whose mismatch made the intervals robust) is
    # left out, J1 sits 3.3 of its standard errors high on this run, outside the envelope too
    # (measured at this commit; issue #30 asks for J1 covered or reported without an interval).
    for name in ("m0", "J0", "rho1"):
        e = res["estimates"][name]
        assert abs(e["value"] - truth[name]) < 3 * e["std"], (name, e)
