"""Coverage of the fit's 95% intervals on the study's truths (identification/studies/coverage.py).

The slow cases are the study itself (``pytest -m slow -s tests/test_coverage.py`` prints
each truth's table; about 45 CPU-minutes: the bundled truth 5, the frictionless one 15,
where LM creeps towards the bound, the weak one 15 (931 s while other jobs ran), where it
crawls along a narrow valley until it switches to geodesic acceleration, the MuJoCo
bootstrap 8 with its whole-recording fit).  Why K = 50: with
intervals that really hold 95%, the number of the 50 inside is binomial(50, 0.95), and a
coverage below 0.85 (42 or fewer) has probability 0.003; intervals that hold only 75% still
pass 0.85 with probability 0.045.  The 0.85 floor at K = 50 is therefore a check with a 0.3%
false alarm per parameter and 95% power against
0.75.  The seeds are fixed, so each case is one reproducible draw of that check.
"""

import functools
import types

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import binomial_floor, independent_crb

import mecanum_jax as mj
from identification.fit.problem import DEFAULT_FREE
from identification.studies.coverage import TRUTHS, coverage_study, synthetic_truth

K = 50


def test_truths_are_selected_by_name():
    bundled = synthetic_truth("bundled")
    no_friction = synthetic_truth("no_friction")
    weak = synthetic_truth("weak")
    assert bundled[0].b > 0 and bundled[0].tau_c > 0
    assert no_friction[0].b == 0.0 and no_friction[0].tau_c == 0.0 and no_friction[0].m0 == bundled[0].m0
    # The bundled path without friction: the commands less the friction met (b times the
    # wheel rate, under 40 rad/s here, plus at most tau_c), the same stamps.
    assert np.array_equal(no_friction[1], bundled[1])
    assert 0 < np.abs(no_friction[2] - bundled[2]).max() < 0.003 * 40 + 0.025
    # The weak programme: a tenth of the torque, smoothed (its peak below a tenth of the bundled one's).
    assert np.abs(weak[2]).max() <= 0.1 * np.abs(bundled[2]).max() + 1e-12
    assert weak[3] == bundled[3] == 23.0 and bundled[1][-1] < 23.0
    with pytest.raises(ValueError, match="unknown truth"):
        coverage_study("nope", n=2)
    with pytest.raises(ValueError, match="synthetic truths"):
        synthetic_truth("mujoco")
    assert TRUTHS == ("bundled", "no_friction", "weak", "mujoco")


def test_bounds_and_unidentifiable_directions_are_counted_not_given_intervals():
    """The study's accounting (the fit's rules, member by member) on a linear model small
    enough for the default suite: y = X1 m0 + X2 (J0 + 4 J2) + 1e7 X3 b + offset + noise,
    the offset a per-member "start state", b's truth zero.  b runs to its bound in every
    member (its standard error, 2e-8, is far inside the at-bound cut of 1e-6): held at 0 with
    a one-sided interval; J0 and J2 are unidentifiable (no interval, counted); m0, solved
    again with b held, is the ordinary least-squares estimate with its textbook error."""
    from identification.fit.problem import Transform
    from identification.fit.solver import SegmentLM
    from identification.studies.batch_fit import BatchLM, fit_batch
    from identification.studies.coverage import CoverageResult

    truth = mj.nexus_params().replace(J2=0.05, b=0.0)  # J2 far from its own bound (see below)
    free = ("m0", "J0", "J2", "b")
    rng = np.random.default_rng(0)
    n, rows = 3, 40
    X = rng.normal(size=(1, rows, 3))  # one segment per member, shared inputs
    theta = np.array([truth.m0, truth.J0 + 4 * truth.J2, 0.0])
    y = X[0] @ theta + 0.3 + rng.normal(size=(n, rows))

    def make_lm(transform):
        def segment(z, x, inputs, meas, sigma):
            p = transform.params(z)
            return (inputs @ jnp.stack([p.m0, p.J0 + 4 * p.J2, 1e7 * p.b]) + x[0] - meas[0]) / sigma["xy"]

        return SegmentLM(segment)

    layout = types.SimpleNamespace(n_seg=1, degrees_of_freedom=lambda p: rows - p - 1)
    out = fit_batch(
        BatchLM(make_lm, Transform(truth, free), per_member_torques=False),
        np.zeros((n, 4)),
        np.zeros((n, 1, 1)),
        X,
        (y[:, None, :],),
        {"xy": np.ones(n)},
        [layout] * n,
        60,
        robust=False,
    )
    res = CoverageResult(
        free, {k: float(getattr(truth, k)) for k in free}, crb=np.full(4, np.nan), wall_time_s=0.0, **out
    )
    s = res.summary()
    assert res.converged.all()
    assert s["b"]["at_bound"] == n and s["b"]["intervals"] == n and s["b"]["coverage_95"] == 1.0, s["b"]
    assert np.all(res.estimates[:, 3] == 0.0) and np.all(res.lower[:, 3] == 0.0) and np.all(res.upper[:, 3] > 0)
    assert np.all(np.isnan(res.std[:, 3]))
    # The one-sided edge: 1.645 standard errors of b (m0, J0 + 4 J2 and the offset
    # marginalised), s2 from the fit before b was held: the least squares with b >= 0.
    B = np.column_stack([X[0, :, :2], 1e7 * X[0, :, 2], np.ones(rows)])
    for k in range(n):
        coef, rss = np.linalg.lstsq(B, y[k], rcond=None)[:2]
        rss = rss[0] if coef[2] > 0 else np.linalg.lstsq(np.delete(B, 2, axis=1), y[k], rcond=None)[1][0]
        se_b = np.sqrt(rss / (rows - 4 - 1) * np.linalg.inv(B.T @ B)[2, 2])
        # 0.5%: the solve before holding stops while b still creeps towards zero in log
        # coordinates, a little above the constrained minimum's cost (0.1% here).
        assert res.upper[k, 3] == pytest.approx(1.6448536 * se_b, rel=5e-3)
    for name in ("J0", "J2"):
        assert s[name]["unidentifiable"] == n and s[name]["intervals"] == 0 and np.isnan(s[name]["coverage_95"])
    A = np.column_stack([X[0, :, :2], np.ones(rows)])
    for k in range(n):
        coef, rss = np.linalg.lstsq(A, y[k], rcond=None)[:2]
        se = np.sqrt(rss[0] / (rows - 3 - 1) * np.linalg.inv(A.T @ A)[0, 0])  # the fit's dof: 3 held-free + 1 state
        assert res.estimates[k, 0] == pytest.approx(coef[0], rel=1e-9)
        assert res.std[k, 0] == pytest.approx(se, rel=1e-6)
        assert res.upper[k, 0] - res.lower[k, 0] == pytest.approx(2 * 1.959964 * se, rel=1e-6)
    assert s["m0"]["intervals"] == n and s["m0"]["at_bound"] == s["m0"]["unidentifiable"] == 0
    assert "at bound" in res.table() and "unident." in res.table()


@functools.cache
def _study(truth: str, n: int = K):
    res = coverage_study(truth, n=n, seed=100)
    kind = "resamples" if truth == "mujoco" else "noise realisations"
    print(
        f"\n{truth}: {n} {kind}, {int(res.converged.sum())} converged, {res.covariance} intervals, "
        f"{res.wall_time_s:.0f} s\n{res.table()}"
    )
    return res


def _cases():
    out = []
    for truth in TRUTHS:
        for name in DEFAULT_FREE:
            marks = [pytest.mark.slow]
            reason = KNOWN_FAILURES.get((truth, name))
            if reason:
                marks.append(pytest.mark.xfail(strict=True, reason=reason))
            out.append(pytest.param(truth, name, marks=marks, id=f"{truth}-{name}"))
    return out


_ONE_RECORDING = (
    "one recording: the resamples scatter about the whole recording's estimate, which is {e} robust "
    "standard errors from the truth, so about P(|N({e}, 1)| < 2.02) = {p} of their intervals can hold "
    "the truth however right their widths are (measured {c})"
)
#: Where the coverage of the truth honestly falls below 0.85 (measured, not tuned): on the
#: MuJoCo recording's segment bootstrap (the widths themselves hold there:
#: test_bootstrap_interval_widths_match_the_resampling_spread).  The weakly excited run was
#: here (coverage 0.69) until the study weighted the encoders as the fit does: at a tenth of
#: the torque their rounding errors are correlated (lag-1 0.36 to 0.41), and at their
#: effective level, with geodesic acceleration for the valley, 50 of 50 fits converge with
#: coverage 0.92 to 1.00.  J0 (0.83) and b (0.00: the rollers' loss in it) were here until
#: the fit's model-form share went into the intervals (0.90 and 0.94 with it).
#: Measured at 92ffd67, with intervals from the information and the model-form share; since
#: then the fit frees the rollers' kinematic factors there and its intervals are the
#: segments' jackknife: the recording's J1 is +1.29 of its standard errors off (m0, whose
#: xfail this was too, within one: tests/test_mismatch.py), not measured again here.
KNOWN_FAILURES = {
    ("mujoco", "J1"): _ONE_RECORDING.format(e="+1.2", p="0.79", c="0.80"),
}


@pytest.mark.parametrize("truth, name", _cases())
def test_coverage_of_the_95_percent_intervals(truth, name):
    """Every converged fit's interval of ``name`` (two-sided, or one-sided at a bound) is
    checked against the truth; a fit without one must have named it unidentifiable."""
    s = _study(truth).summary()[name]
    assert s["intervals"] + s["unidentifiable"] == s["converged"], s
    # The floor from the binomial bound (module docstring): 43 of 50 at a 0.3% false alarm.
    assert binomial_floor(s["intervals"]) <= s["coverage_95"] <= 1.0, s


@pytest.mark.slow
@pytest.mark.parametrize(
    "truth",
    [
        "bundled",
        "no_friction",
        # Plain LM left 1 of 50 at the budget, alternating accepted and rejected steps along
        # the m0-J0-J1 valley; geodesic acceleration, switched on where LM crawls, ends all.
        "weak",
    ],
)
def test_every_fit_of_a_synthetic_truth_converges(truth):
    assert _study(truth).converged.all()


@pytest.mark.slow
@pytest.mark.parametrize(
    "truth",
    [
        "bundled",
        "no_friction",
        "weak",
    ],
)
def test_synthetic_truths_report_the_cramer_rao_bound(truth):
    """On data the model made, the converged fits' standard errors are the Cramér-Rao
    bound's and the spread of the estimates theirs (within 1.5x), the bias small.  The
    bound is that of white noise at the levels the fit's rule gives the true errors (on
    the weak truth the encoders' effective level: their rounding errors are correlated)."""
    for name, s in _study(truth).summary().items():
        if s["at_bound"]:
            # Truth at the bound: held at it in every converged fit, and the one-sided edge
            # is 1.645 of its Cramér-Rao bound.
            assert s["at_bound"] == s["converged"], (name, s)
            assert 1 / 1.5 < s["mean_one_sided_edge"] / (1.645 * s["crb"]) < 1.5, (name, s)
            continue
        assert abs(s["bias_in_std"]) < 0.5, (name, s)
        assert 1 / 1.5 < s["mean_reported_std"] / s["crb"] < 1.5, (name, s)
        assert 1 / 1.5 < s["spread_over_std"] < 1.5, (name, s)


@pytest.mark.slow
def test_bootstrap_interval_widths_match_the_resampling_spread():
    """In the resampling world the whole recording's estimate is the truth: the intervals
    of the resamples (the whole fit's kind) must hold it, and their statistical standard
    errors (the systematic shares taken out: resampling the same recording cannot
    see the model's error) must match the resamples' spread."""
    res = _study("mujoco")
    assert res.converged.sum() >= 40
    assert res.model_form and set(res.model_form) == set(res.free), res.model_form  # the defaults' check ran
    ok = res.converged
    statistical = res.statistical_std()
    for j, (name, s) in enumerate(res.summary().items()):
        assert 0.85 <= s["coverage_95_of_centre"] <= 1.0, (name, s)
        spread = np.std(res.estimates[ok, j], ddof=1) / np.mean(statistical[ok, j])
        assert 1 / 1.5 < spread < 1.5, (name, spread, s)


def test_the_study_command_turns_on_float64_itself(tmp_path):
    """``python -m identification.studies.coverage`` is a command: it turns float64 on before the
    study (run on its own it raised PrecisionError).  The study is replaced by a probe that
    exits 0 when float64 is on, 3 when not."""
    import subprocess
    import sys

    probe = (
        "import sys, mecanum_jax as mj, identification.studies.coverage as c\n"
        "def study(*a, **k):\n"
        "    sys.exit(0 if mj.x64_enabled() else 3)\n"
        "c.coverage_study = study\n"
        "c.main(['--truth', 'bundled', '--realisations', '2', '--quiet'])\n"
    )
    env = {**__import__("os").environ, "MECANUM_JAX_CACHE": "off"}
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr


# ---------------------------------------------------------------- the studies at CI size
#: Realisations (resamples) of each truth in CI's reduced study (``pytest -m ci_study``, run
#: by .ci/run): the bundled truth at 20, the slow ones (LM creeps to the bound, crawls the
#: weak valley; the bootstrap's whole-recording fit) at 6.  The floors are the binomial
#: bounds at those sizes (helpers.binomial_floor: 16 of 20, 4 of 6, each at a false alarm
#: of at most 0.5% per parameter).  The full studies are the slow cases above.
K_CI = {"bundled": 20, "no_friction": 6, "weak": 6, "mujoco": 6}


@pytest.mark.ci_study
@pytest.mark.parametrize("truth", ["bundled", "no_friction", "weak"])
def test_reduced_coverage_study_of_a_synthetic_truth(truth):
    """The full study's claims at CI size: every fit converges, each parameter's intervals
    cover the truth at least as often as the binomial floor allows, the reported standard
    errors and the spread are the Cramér-Rao bound's (1.5x; at 6 realisations the spread
    is not checked: its own error is 30%)."""
    n = K_CI[truth]
    res = _study(truth, n)
    assert res.converged.all()
    for name, s in res.summary().items():
        assert s["intervals"] + s["unidentifiable"] == s["converged"], (name, s)
        assert binomial_floor(s["intervals"]) <= s["coverage_95"] <= 1.0, (name, s)
        if s["at_bound"]:
            assert s["at_bound"] == s["converged"], (name, s)
            assert 1 / 1.5 < s["mean_one_sided_edge"] / (1.645 * s["crb"]) < 1.5, (name, s)
            continue
        assert 1 / 1.5 < s["mean_reported_std"] / s["crb"] < 1.5, (name, s)
        if n >= 20:
            assert 1 / 1.5 < s["spread_over_std"] < 1.5, (name, s)
    if truth == "bundled":
        # The study's Cramér-Rao bound against one from a Jacobian computed another way
        # (helpers.independent_crb: jacfwd of a plain simulate and the test's own
        # measurement model, from rest at t = 0 over the same programme; the study's starts
        # at 0.02 s with the start state free: within 5%).
        params, t, values, duration = synthetic_truth("bundled")
        held = mj.hold_on_grid(t, values, 0.0, 1e-3, int(round(duration / 1e-3)))
        traj = mj.simulate(params, mj.rest_state(), jnp.asarray(held), 1e-3)
        sensors = mj.REALISTIC
        run = mj.record(traj, t, values, params, sensors, seed=100)
        sigma = {
            "xy": sensors.pose_noise,
            "psi": sensors.heading_noise,
            "phi": 2 * np.pi / sensors.counts_per_rev / np.sqrt(12),
            "gyro": sensors.gyro_noise,
            "acc": sensors.accel_noise,
        }
        biases = (sensors.gyro_bias, sensors.accel_bias, sensors.accel_bias)
        crb = independent_crb(run, params, res.free, sigma, biases=biases)
        for j, name in enumerate(res.free):
            assert res.crb[j] == pytest.approx(crb[name], rel=0.05), (name, res.crb[j], crb[name])


@pytest.mark.ci_study
def test_reduced_bootstrap_of_the_mujoco_recording():
    """test_bootstrap_interval_widths_match_the_resampling_spread at CI size: the
    intervals of 6 resamples hold the whole recording's estimate at least as often as the
    binomial floor allows (4 of 6).  The strict xfail's reason (the whole recording's J1
    more than a robust standard error from the truth) is checked in the default run
    (tests/test_mismatch.py, on the fit this bootstrap starts from): 6 resamples cannot tell
    a coverage of 0.8 from 0.95."""
    res = _study("mujoco", K_CI["mujoco"])
    # The resamples take the whole fit's intervals: the segments' jackknife (the model
    # cannot follow the run beyond them) with the model-form share.
    assert res.converged.sum() >= K_CI["mujoco"] - 1
    for name, s in res.summary().items():
        assert binomial_floor(s["intervals"]) <= s["coverage_95_of_centre"] <= 1.0, (name, s)
