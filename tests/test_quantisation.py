"""Quantised encoders on slowly turning wheels (identification/fit/diagnostics.py): their
rounding errors are correlated from sample to sample, which the fit must read as the
sensor's, not as model mismatch."""

import dataclasses

import numpy as np
import pytest

import mecanum_jax as mj
from identification.fit.diagnostics import encoder_count, explained_by_quantisation, rounding_lag1

COUNT = 2 * np.pi / 4096


def _rounding_errors(angles, rng):
    """Errors of readings rounded to whole counts from a random zero per channel."""
    zero = rng.uniform(0, COUNT, size=angles.shape[-1])
    return np.round((angles + zero) / COUNT) * COUNT - zero - angles


@pytest.mark.parametrize("counts_per_sample", [0.05, 0.3, 0.5, 3.0])
def test_rounding_lag1_is_the_measured_autocorrelation_of_rounding_errors(counts_per_sample):
    """The sawtooth formula against the lag-1 of real rounding errors (measured, as
    :func:`~identification.fit.diagnostics.whiteness` pools it) over random motions that turn
    about ``counts_per_sample`` counts per sample, with a random speed profile."""
    rng = np.random.default_rng(int(counts_per_sample * 100))
    n, c = 4000, 4
    speed = counts_per_sample * COUNT * (1 + 0.5 * np.sin(np.linspace(0, 6, n))[:, None] * rng.uniform(-1, 1, c))
    angles = np.cumsum(speed, axis=0)[None]  # (1, n, c)
    measured = []
    for _ in range(40):
        e = _rounding_errors(angles, rng)
        measured.append(np.sum(e[:, 1:] * e[:, :-1]) / np.sum(e**2))
    predicted = rounding_lag1(angles, np.ones((1, n)), COUNT)
    assert abs(np.mean(measured) - predicted) < 0.03, (np.mean(measured), predicted)


def test_rounding_lag1_limits():
    """A wheel at rest: errors identical, correlation 1; half a count per sample: -0.5."""
    still = np.zeros((1, 10, 4))
    assert rounding_lag1(still, np.ones((1, 10)), COUNT) == pytest.approx(1.0)
    half = np.cumsum(np.full((1, 10, 4), 0.5 * COUNT), axis=1)
    assert rounding_lag1(half, np.ones((1, 10)), COUNT) == pytest.approx(-0.5)
    # Padding (zero weight) does not count.
    w = np.ones((1, 10))
    w[:, 5:] = 0
    mixed = np.concatenate([still[:, :5], half[:, 5:]], axis=1)
    assert rounding_lag1(mixed, w, COUNT) == pytest.approx(1.0)


def _run(sensors, seed=0):
    truth = mj.nexus_params()
    t = np.arange(0.0, 1.0, 0.02)
    torques = np.tile([0.05, -0.05, 0.05, -0.05], (len(t), 1))
    held = mj.hold_on_grid(t, torques, 0.0, 1e-3, 1000)
    traj = mj.simulate(truth, mj.rest_state(), held, 1e-3)
    return mj.record(traj, t, torques, truth, sensors, seed=seed)


def test_encoder_count_from_the_stated_noise_or_from_the_readings():
    run = _run(dataclasses.replace(mj.REALISTIC, encoder_phase=True))
    assert encoder_count(run) == pytest.approx(COUNT, rel=1e-12)  # stated: a count / sqrt(12)
    unstated = dataclasses.replace(run, noise=None)
    assert encoder_count(unstated) == pytest.approx(COUNT, rel=1e-9)  # the readings' grid
    # Counts converted to radians in float32, as some drivers publish them: still found.
    as_float32 = dataclasses.replace(
        unstated, joints=dataclasses.replace(run.joints, values=run.joints.values.astype(np.float32).astype(float))
    )
    assert encoder_count(as_float32) == pytest.approx(COUNT, rel=1e-4)
    # Readings not on a grid (filtered, or exact): no count.
    smooth = _run(dataclasses.replace(mj.REALISTIC, counts_per_rev=None))
    assert encoder_count(dataclasses.replace(smooth, noise=None)) is None


def test_quantisation_explains_only_correlation_at_a_counts_level():
    sd = COUNT / np.sqrt(12)
    assert explained_by_quantisation(0.38, sd, 0.37, COUNT)
    assert not explained_by_quantisation(0.6, sd, 0.37, COUNT)  # more correlated than rounding makes
    assert not explained_by_quantisation(0.38, 3 * sd, 0.37, COUNT)  # larger than rounding makes
    assert not explained_by_quantisation(0.97, 18e-3, 0.0, COUNT)  # the MuJoCo rollers' encoders


@pytest.mark.slow  # pytest -m slow tests/test_quantisation.py; in CI the weak truth's reduced study stands in
def test_a_weakly_excited_run_keeps_its_quantised_encoders_and_covers_the_truth():
    """The coverage study's weak truth, one realisation, fitted as a user would: the
    encoders' correlation (lag-1 about 0.4: the wheels turn a tenth of a count per sample
    at the median) is read as their rounding's, so they stay in the fit at their effective
    level; LM crawls along the m0-J0-J1 valley and switches to geodesic acceleration; the
    fit converges and every interval holds the truth.  (Before, the encoders were left out
    as "disagreeing with the pose" and the fit did not converge in 500 iterations.)"""
    from identification import fit_run
    from identification.studies.coverage import synthetic_truth

    truth, t, values, duration = synthetic_truth("weak")
    held = mj.hold_on_grid(t, values, 0.0, 1e-3, int(round(duration / 1e-3)))
    traj = mj.simulate(truth, mj.rest_state(), held, 1e-3)
    run = mj.record(traj, t, values, truth, dataclasses.replace(mj.REALISTIC, encoder_phase=True), seed=100)
    res = fit_run(run)
    assert res.converged
    assert "wheel_angles_rad" in res.residual_rms
    assert res.quantised_encoders is not None and res.quantised_encoders["count_rad"] > 0  # the report's label
    text = " ".join(res.warnings)
    assert "quantisation makes them" in text and "not model mismatch" in text
    assert "disagree" not in text and "model mismatch in" not in text and "wheel-level loss" not in text
    for name in res.free:
        assert res.ci95[name] is not None, name
        lo, hi = res.ci95[name]
        assert lo <= getattr(truth, name) <= hi, (name, res.estimates[name], res.std[name])
