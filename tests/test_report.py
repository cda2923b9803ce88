"""Fit plots and the HTML fit report: every stream gets its panels and whitened histogram,
units on every numeric axis, sensitivities at machine zero called zero, and one
self-contained page that a real headless browser renders with every figure decoded and
nothing on its console.

No fit runs here (a fit of even a short run takes minutes on a shared machine): the
result is the truth itself, laid out as a :class:`FitResult` (:func:`result_at_truth`),
so the residuals are the recorder's noise and their whitened histograms are N(0, 1).
"""

import dataclasses
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest

import mecanum_jax as mj
from identification.cli import main
from identification.fit.diagnostics import STREAM_UNITS, series_lag1
from identification.fit.problem import IMU_BIAS_NAMES, prepare_single
from identification.fit.run import FitResult
from identification.report import html as html_report
from identification.report import plots as report
from identification.studies.sensitivity import ZERO_SCORE, Sensitivities, SweepResult

DT = 1e-3
FREE = ("m0", "J0", "b")
TRUTH = mj.nexus_params(b=0.003)
SENSORS = mj.REALISTIC
#: Text that must come out of the report escaped, never as markup.
HOSTILE = '<script>alert("x")</script> & <b>'


@pytest.fixture(scope="module")
def recorded():
    """5 s of the paper's complex programme, recorded with the realistic sensors (IMU too)."""
    torques = np.asarray(mj.paper_scenario("complex", dt=0.01).torques)[:500]
    traj = mj.simulate(TRUTH, mj.rest_state(), np.repeat(torques, 10, axis=0), DT)
    run = mj.record(traj, 0.01 * np.arange(len(torques)), torques, TRUTH, sensors=SENSORS, seed=1)
    return run, traj


def result_at_truth(run, traj, shooting="single", segment=1.0, **changes) -> FitResult:
    """A :class:`FitResult` whose estimates and start states are the truth: the fitted
    model is the one that made the recording (noise levels: the sensors')."""
    span = prepare_single(run, dt=DT, segment=segment)
    n_seg = 1 if shooting == "single" else int(round(span.seg * DT / segment))
    seg_s = span.seg * DT / n_seg
    bias = [SENSORS.gyro_bias, SENSORS.accel_bias, SENSORS.accel_bias]

    def state(t):
        k = int(round(t / DT))
        return np.concatenate(
            [np.asarray(traj.pose[k]), np.asarray(traj.velocity[k]), np.asarray(traj.wheel_angles[k]), bias]
        )

    states = np.stack([state(span.t0 + s * seg_s) for s in range(n_seg)])
    est = {n: float(getattr(TRUTH, n)) for n in FREE}
    std = {"m0": 0.05, "J0": 0.004, "b": 2e-4}
    sigma = {
        "xy": SENSORS.pose_noise,
        "psi": SENSORS.heading_noise,
        "phi": 2 * np.pi / SENSORS.counts_per_rev / np.sqrt(12),
        "gyro": SENSORS.gyro_noise,
        "acc": SENSORS.accel_noise,
    }
    fields = dict(
        free=FREE,
        estimates=est,
        std=std,
        ci95={n: (est[n] - 2 * std[n], est[n] + 2 * std[n]) for n in FREE},
        fixed={n: float(getattr(TRUTH, n)) for n in mj.PARAM_NAMES if n not in FREE},
        correlation=np.array([[1.0, 0.3, -0.2], [0.3, 1.0, 0.97], [-0.2, 0.97, 1.0]]),
        condition_number=12.0,
        unidentifiable=[],
        residual_rms={},
        sigma=sigma,
        converged=True,
        iterations=7,
        wall_time_s=1.0,
        cost=1.0,
        initial_states=[states[0]],
        shooting=shooting,
        segment_s=seg_s,
        decision="built from the truth by the test",
        imu_bias=[{k: {"value": b, "std": 1e-3} for k, b in zip(IMU_BIAS_NAMES, bias)}],
        segment_states=[states],
        segment_t0=[float(span.t0)],
        mounting=run.mounting,
        prediction={
            "horizon_s": [0.25, 0.5, 1.0],
            "pose_xy_m": [5e-4, 5.2e-4, 6e-4],
            "pose_psi_rad": [3e-3, 3.1e-3, 3.2e-3],
            "samples": [150, 150, 300],
        },
    )
    result = FitResult(**fields)
    res = report.fit_residuals(run, result, DT)
    keys = {
        "xy": "pose_xy_m",
        "psi": "pose_psi_rad",
        "phi": "wheel_angles_rad",
        "gyro": "imu_gyro_rad_s",
        "acc": "imu_accel_m_s2",
    }
    result.residual_rms = {keys[k]: s.rms for k, s in res.items()}
    result.whiteness = {k: series_lag1(s.values) for k, s in res.items()}
    return dataclasses.replace(result, **changes)


@pytest.fixture(scope="module")
def at_truth(recorded):
    run, traj = recorded
    return run, result_at_truth(run, traj)


def _numeric_axes(fig):
    """The axes of ``fig`` with numbers on them (not the categorical heat-map axes)."""
    return [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]


def test_every_stream_has_its_panel_and_whitened_histogram_with_units(at_truth):
    run, result = at_truth
    res = report.fit_residuals(run, result, DT)
    assert set(res) == {"xy", "psi", "phi", "gyro", "acc"}
    # The residuals at the truth are the recorder's noise: the levels it was given.
    assert res["xy"].rms == pytest.approx(SENSORS.pose_noise, rel=0.15)
    assert res["psi"].rms == pytest.approx(SENSORS.heading_noise, rel=0.15)
    assert res["gyro"].rms == pytest.approx(SENSORS.gyro_noise, rel=0.15)
    assert res["acc"].rms == pytest.approx(SENSORS.accel_noise, rel=0.15)
    fig = report.residuals_figure(res, result)
    titles = [ax.get_title() for ax in fig.axes]
    for units in STREAM_UNITS.values():
        for channel in units.channels:
            series = [ax for ax, t in zip(fig.axes, titles) if t.startswith(channel + "\n")]
            assert len(series) == 1, f"no panel of its own for {channel}"
            assert series[0].get_ylabel() == f"measured - fitted [{units.unit}]"
    hists = [ax for ax in fig.axes if ax.get_xlabel() == "residual / σ [-]"]
    assert len(hists) == sum(len(u.channels) for u in STREAM_UNITS.values()) == 10
    for ax in hists:
        assert len(ax.patches) == 50  # the histogram's bars
        peak = max(line.get_ydata().max() for line in ax.lines)
        assert peak == pytest.approx(1 / np.sqrt(2 * np.pi), rel=1e-3)  # the unit normal density
        # Whitened by the noise the sensors were given: a unit spread (encoders: quantisation).
        assert 0.85 < float(re.search(r"std ([\d.]+)", ax.texts[0].get_text()).group(1)) < 1.15
    for ax in _numeric_axes(fig):
        assert re.search(r"\[.+\]", ax.get_xlabel()) and re.search(r"\[.+\]", ax.get_ylabel()), ax.get_title()
    report.pyplot().close(fig)


def test_encoder_residuals_in_counts_where_the_count_is_known(at_truth):
    run, result = at_truth
    res = report.fit_residuals(run, result, DT)
    fig = report.residuals_figure(res, result, counts_per_rev=4096)
    labels = {ax.get_ylabel() for ax in fig.axes if ax.get_title().startswith("encoder")}
    assert labels == {"measured - fitted [counts]"}
    # Quantisation to one count: the residuals stay within about half a count.
    enc = next(ax for ax in fig.axes if ax.get_title().startswith("encoder phi1"))
    assert np.abs(enc.lines[0].get_ydata()).max() < 1.0
    report.pyplot().close(fig)


def test_multiple_shooting_residuals_use_each_segments_start(recorded):
    run, traj = recorded
    result = result_at_truth(run, traj, shooting="multiple", segment=1.0)
    assert len(result.segment_states[0]) >= 4
    res = report.fit_residuals(run, result, DT)
    assert res["xy"].rms == pytest.approx(SENSORS.pose_noise, rel=0.15)


def test_correlation_heat_map_and_prediction_curve_carry_units(at_truth):
    _, result = at_truth
    fig = report.correlation_figure(result)
    image = fig.axes[0].images[0].get_array()
    np.testing.assert_allclose(np.asarray(image), result.correlation)
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == list(FREE)
    assert fig.axes[1].get_ylabel() == "correlation coefficient [-]"  # the colour bar
    report.pyplot().close(fig)
    fig = report.prediction_figure(result)
    assert [ax.get_xlabel() for ax in fig.axes] == ["prediction horizon [s]"] * 2
    assert [ax.get_ylabel() for ax in fig.axes] == ["pose position error per axis [mm]", "pose heading error [mrad]"]
    report.pyplot().close(fig)
    run, _ = at_truth
    fig = report.fit_figure(run, result, DT)
    for ax in fig.axes:
        twin = ax.get_xlabel() == "" and len(ax.get_shared_x_axes().get_siblings(ax)) > 1  # heading's own y axis
        assert twin or re.search(r"\[.+\]", ax.get_xlabel())
        assert re.search(r"\[.+\]", ax.get_ylabel())
    report.pyplot().close(fig)


def _captured(monkeypatch):
    figures = []
    monkeypatch.setattr(report, "save_figure", lambda fig, path, **kw: figures.append(fig))
    return figures


def test_sensitivities_at_machine_zero_are_zero_and_drawn_as_such(monkeypatch):
    t = np.linspace(0, 1, 11)
    names = ("R", "m0", "J0", "b")
    curves = np.ones((11, 7, 4)) * np.array([2.0, 0.5, 3e-18, 0.0])
    sens = Sensitivities(t, names, np.array([0.05, 20.0, 0.48, 0.0]), np.zeros((11, 7)), curves, curves)
    assert sens.zero == ("J0", "b")
    assert sens.ranking() == [("R", 2.0), ("m0", 0.5), ("J0", 0.0), ("b", 0.0)]
    # Just above the threshold is not zero.
    sens2 = dataclasses.replace(sens, normalised=curves * np.array([1, 1, 1e9, 1]))
    assert sens2.zero == ("b",) and 3e-18 * 1e9 > ZERO_SCORE * 2.0
    figures = _captured(monkeypatch)
    report.plot_sensitivities(sens, "unused.png", title="test")
    fig = figures[0]
    ranking = fig.axes[3]
    texts = [tx.get_text() for tx in ranking.texts]
    assert texts == ["0 (the run does not excite it)", "0 (value 0: normalised is 0; see the raw curves)"]
    drawn = {line.get_label() for ax in fig.axes[:3] for line in ax.lines}
    assert drawn == {"R", "m0"}
    for ax in fig.axes:
        assert re.search(r"\[.+\]", ax.get_xlabel())


def test_sweep_axes_and_colour_bars_carry_units(monkeypatch):
    figures = _captured(monkeypatch)
    one = SweepResult(("rho1",), (np.linspace(0.15, 0.25, 5),), {"final_x": np.ones(5), "peak_speed": np.ones(5)})
    report.plot_sweep(one, "unused.png")
    used = [ax for ax in figures[0].axes if ax.axison]
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in used] == [
        ("rho1 [m]", "final_x [m]"),
        ("rho1 [m]", "peak_speed [m/s]"),
    ]
    two = SweepResult(
        ("m0", "J0"),
        (np.linspace(18, 22, 3), np.linspace(0.4, 0.6, 4)),
        {"final_psi": np.ones((3, 4)), "fit_cost": np.ones((3, 4))},
    )
    report.plot_sweep(two, "unused.png")
    fig = figures[1]
    bars = [ax.get_ylabel() for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert bars == ["final_psi [rad]", "fit_cost [-]"]
    assert ("J0 [kg m^2]", "m0 [kg]") in [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes]


# --- the HTML report ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def page(tmp_path_factory, at_truth):
    """A report with the user's text (topic, file name, repairs, warnings) made hostile."""
    run, result = at_truth
    run = dataclasses.replace(run, topics={**run.topics, "pose": f"/mocap/{HOSTILE}"}, problems=[f"repaired {HOSTILE}"])
    result = dataclasses.replace(
        result,
        warnings=[f"a warning with {HOSTILE}"],
        unidentifiable=["the data do not tell J0 and J2 apart"],
        at_bound={"b": {"bound": 0.0, "ci95": [0.0, 1e-3]}},
        model_form={
            "change": "b_roller freed",
            "b_roller": 0.124,
            "estimates": "b_roller held",
            "shift": {"m0": -0.0191, "J0": 2.5e-3},
            "converged": True,
            "statistical_std": {"m0": 0.0681, "J0": None},
        },
    )
    folder = tmp_path_factory.mktemp("report")
    path = html_report.write_report(
        result,
        [run],
        folder / "fit.html",
        dt=DT,
        inputs=[f"run {HOSTILE}.mcap"],
        sources={"m1": "vehicle file robot.toml"},
        truth={"m0": 20.0},
    )
    assert not list(folder.glob(".fit.html.*"))  # the temporary file is gone
    return path


def test_report_is_self_contained_escaped_and_complete(page):
    text = page.read_text(encoding="utf-8")
    assert HOSTILE not in text and html_report._e(HOSTILE) in text
    assert "<script" not in text.lower()
    # Nothing outside the file: every src is a data: URI, every href an anchor.
    assert all(v.startswith("data:image/png;base64,") for v in re.findall(r'src="([^"]*)"', text))
    assert all(v.startswith("#") for v in re.findall(r'href="([^"]*)"', text))
    assert "url(" not in text and "@import" not in text
    assert f'content="{html_report._e(html_report.CONTENT_SECURITY_POLICY)}"' in text
    for needed in (
        "Runs",
        "Estimates",
        "Fixed values",
        "Identifiability",
        "Residual diagnostics",
        "Open-loop prediction error against horizon",
        "Warnings",
        "Plots",
        "vehicle file robot.toml",
        "the data do not tell J0 and J2 apart",
        "at its bound 0",
        "one-sided 95% interval",
        "/joint_states",
        "median rate [Hz]",
        "gaps",
        "IMU biases",
        "stated sensor noise",
        "lag-1 autocorrelation",
        "J0 – b: +0.9700",
        "with the model-form share",
        "b_roller was freed (to 0.124 N s/m; the estimates are those with b_roller held): m0 -0.0191 "
        "(statistical std 0.0681), J0 +0.0025 (statistical std –)",
    ):
        assert needed in text, needed
    # Figures: the fit and the residuals of the run, the correlations, the prediction curve.
    assert len(re.findall(r"<img ", text)) == 4


def test_report_of_two_runs_has_each_runs_tables_and_figures(at_truth):
    run, result = at_truth
    two = dataclasses.replace(
        result,
        initial_states=result.initial_states * 2,
        segment_states=result.segment_states * 2,
        segment_t0=result.segment_t0 * 2,
        imu_bias=result.imu_bias * 2,
    )
    text = html_report.render_report(two, [run, run], dt=DT, inputs=["a.mcap", "b.mcap"])
    assert "<title>Fit report: a.mcap, b.mcap</title>" in text
    assert "<h3>a.mcap</h3>" in text and "<h3>b.mcap</h3>" in text
    assert text.count("<img ") == 6  # fit and residuals of each run, correlations, prediction
    assert text.count("accelerometer x</td>") == 2  # the IMU biases of each run


def test_report_write_is_atomic(tmp_path, at_truth):
    run, result = at_truth
    target = tmp_path / "fit.html"
    target.write_text("before")
    with pytest.raises(ValueError, match="2 given"):
        html_report.write_report(result, [run, run], target, dt=DT)
    assert target.read_text() == "before" and len(list(tmp_path.iterdir())) == 1


def test_parameter_sources_follow_the_command_line_order():
    run = mj.RunLog(vehicle={"m0": 20.0, "R": 0.05})
    src = html_report.parameter_sources([run], {"R": 0.06}, "robot.toml")
    assert src["R"] == "vehicle file robot.toml"
    assert src["m0"] == "log metadata"
    assert src["J2"] == "built-in default (NEXUS)"


def test_fit_report_cli_writes_the_report_and_refuses_inputs(tmp_path, at_truth, monkeypatch, capsys):
    import identification.fit.run

    run, result = at_truth
    log = mj.save_run(tmp_path / "run.mcap", run)
    monkeypatch.setattr(identification.fit.run, "fit_runs", lambda runs, **kw: result)
    out = tmp_path / "fit.html"
    assert main(["fit", str(log), "--report", str(out), "--quiet"]) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    text = out.read_text(encoding="utf-8")
    assert "run.mcap" in text and text.count("<img ") == 4
    before = log.read_bytes()
    assert main(["fit", str(log), "--report", str(log)]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["fit", str(log), "--report", str(tmp_path / "fit.png")]) == 2
    assert "--report" in capsys.readouterr().err
    assert log.read_bytes() == before


# --- in a real browser -------------------------------------------------------------------


@pytest.fixture(scope="module")
def chromium() -> str:
    """A Chromium (or Chrome) binary: $CHROMIUM, else the usual names on PATH.  Absent, the
    browser tests skip, except in CI (CI=true), which installs it (Debian: chromium)."""
    names = [os.environ.get("CHROMIUM", "")] + [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
        "chrome",
    ]
    found = next((shutil.which(n) for n in names if n and shutil.which(n)), None)
    if found is None:
        reason = "no chromium binary found (apt-get install chromium, or set CHROMIUM)"
        if os.environ.get("CI", "").strip().lower() == "true":
            pytest.fail(f"{reason}; CI=true, so it must be there", pytrace=False)
        pytest.skip(reason)
    return found


def _headless(binary, tmp_path, *args, timeout=180):
    """Run headless Chromium on its own throw-away profile; returns (stdout, stderr)."""
    profile = tmp_path / f"profile-{len(list(tmp_path.glob('profile-*')))}"
    cmd = [
        binary,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--no-first-run",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        "--enable-logging=stderr",
        "--v=0",
        *args,
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, proc.stderr


def _console(stderr: str) -> list[str]:
    """Messages of the page's console (Chromium logs them as ``...:CONSOLE(line)] "text"``
    or ``...:CONSOLE:line] "text"``); the report has no script, so any is an error: a
    resource the policy blocked, a broken image, markup that ran."""
    return [line for line in stderr.splitlines() if re.search(r":CONSOLE[(:]", line)]


def test_report_renders_in_headless_chromium(chromium, tmp_path, page):
    binary = chromium
    shot = tmp_path / "fit-screenshot.png"
    _, err = _headless(binary, tmp_path, f"--screenshot={shot}", "--window-size=1280,6000", page.as_uri())
    assert _console(err) == []
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.shape[:2] == (6000, 1280)
    ink = (pixels < 0.9).any(axis=-1)
    assert ink.mean() > 0.02, "the page rendered (nearly) blank"
    # The figures' colours, which no text on the page has.
    colourful = (pixels.max(axis=-1) - pixels.min(axis=-1)) > 0.4
    assert colourful.sum() > 20_000, "no figure visible in the screenshot"
    # Every image decoded: a copy of the page with a probe that, once loaded, lists each
    # image's decoded size in the DOM (the policy admits this one inline script).
    text = page.read_text(encoding="utf-8")
    probe = (
        "<script>window.addEventListener('load', () => { const p = document.createElement('pre');"
        "p.id = 'probe'; p.textContent = JSON.stringify(Array.from(document.images).map("
        "i => [i.alt, i.complete, i.naturalWidth, i.naturalHeight])); document.body.appendChild(p); });"
        "</script>"
    )
    policy = html_report.CONTENT_SECURITY_POLICY
    allowed = html_report._e(policy + "; script-src 'unsafe-inline'")
    probed = tmp_path / "probed.html"
    probed.write_text(
        text.replace(html_report._e(policy), allowed).replace("</body>", probe + "</body>"), encoding="utf-8"
    )
    dom, err = _headless(binary, tmp_path, "--dump-dom", "--virtual-time-budget=10000", probed.as_uri())
    assert _console(err) == []
    found = re.search(r'<pre id="probe">(.*?)</pre>', dom, re.DOTALL)
    assert found, "the page did not finish loading"
    images = json.loads(found.group(1).replace("&quot;", '"').replace("&amp;", "&"))
    assert len(images) == 4
    for alt, complete, width, height in images:
        assert complete and width > 300 and height > 200, alt
