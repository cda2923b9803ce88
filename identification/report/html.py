"""A fit as one self-contained HTML file, to attach to a lab notebook.

The file holds everything: the figures are PNGs embedded as base64 ``data:`` URIs, the
style sheet is inline, and there is no script.  A Content-Security-Policy in the page
(:data:`CONTENT_SECURITY_POLICY`) forbids it to load anything else, so a report opened
years later, or offline, looks as it did, and a browser names any attempt to reach out as
an error.  Every piece of text from the recording, the vehicle file or the fit is escaped
(:func:`html.escape`): topic names and file names are the user's, not markup.

Sections: the runs (streams, rates, durations, gaps), the estimates with their intervals
and where every fixed value came from, identifiability (unidentifiable directions,
parameters at a bound, correlations), the residual diagnostics (RMS against the noise the
fit used and the sensors' stated noise, whiteness per stream, open-loop prediction error
against horizon, warnings), and the figures of :mod:`identification.report.plots`.
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

import mecanum_jax as mj
from mecanum_jax._atomic import atomic_path

from ..fit.diagnostics import (
    RESIDUAL_RMS_KEYS,
    STATED_NOISE_KEYS,
    STREAM_LABELS,
    STREAM_UNITS,
    WHITENESS_LIMIT,
    whiteness_verdict,
)

__all__ = [
    "CONTENT_SECURITY_POLICY",
    "GAP_FACTOR",
    "parameter_sources",
    "stream_summary",
    "render_report",
    "write_report",
]

#: The page may show its own inline style and ``data:`` images, and load nothing.
CONTENT_SECURITY_POLICY = "default-src 'none'; img-src data:; style-src 'unsafe-inline'"
#: An interval between two samples of a stream longer than this many times the stream's
#: median interval is counted as a gap (a dropped message or more).
GAP_FACTOR = 3.0
#: Correlations at least this large in magnitude are listed by name.
STRONG_CORRELATION = 0.95
#: A standard error of at least this percentage of the estimate is shown in red.
POOR_PERCENT = 50.0
#: The recording roles summarised, in order.
_ROLES = (("torques", "wheel torques"), ("joints", "wheel encoders"), ("pose", "pose (motion capture)"), ("imu", "IMU"))
_NEXUS = "built-in default (NEXUS)"


def _e(value) -> str:
    return html.escape(str(value), quote=True)


def _num(value, fmt: str = ".4g", none: str = "–") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return none
    return format(value, fmt)


def parameter_sources(
    runs: Sequence[mj.RunLog], vehicle: dict | None = None, vehicle_file: str | os.PathLike | None = None
) -> dict[str, str]:
    """Where each parameter's value (a fixed value, or a free one's start) came from, in
    the command line's words (its ``resolve_params`` adds the command-line layer): the
    vehicle file (``vehicle``, its parameter keys) over the first run's
    ``mecanum_jax.vehicle`` metadata over the NEXUS defaults."""
    meta = runs[0].vehicle if runs else {}
    out = {}
    for name in mj.PARAM_NAMES:
        if vehicle and name in vehicle:
            out[name] = f"vehicle file {vehicle_file}" if vehicle_file else "vehicle file"
        elif name in meta:
            out[name] = "log metadata"
        else:
            out[name] = _NEXUS
    return out


def stream_summary(run: mj.RunLog) -> list[dict]:
    """Per recording role (torques, joints, pose, imu): its topic, samples, start and end
    [s], median rate [Hz], longest interval [s] and the number of gaps (intervals over
    :data:`GAP_FACTOR` times the median); ``samples`` 0 for a role the run lacks."""
    rows = []
    for role, label in _ROLES:
        stream = getattr(run, role)
        row = {
            "role": role,
            "label": label,
            "topic": run.topics.get(role, mj.DEFAULT_TOPICS.get(role, "")),
            "samples": 0 if stream is None else len(stream),
        }
        if stream is not None and len(stream) > 1:
            dt = np.diff(stream.t)
            median = float(np.median(dt))
            row.update(
                start=float(stream.t[0]),
                end=float(stream.t[-1]),
                rate_hz=1 / median if median > 0 else None,
                max_gap_s=float(dt.max()),
                gaps=int(np.sum(dt > GAP_FACTOR * median)),
            )
        rows.append(row)
    return rows


def _figure_png(fig, dpi: int = 100) -> str:
    """A figure as a base64 PNG (laid out as :func:`mecanum_jax.plotting.save_figure` does), closed."""
    from mecanum_jax.plotting import pyplot

    if fig.get_layout_engine() is None:
        fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    pyplot().close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(png: str, alt: str, caption: str) -> str:
    return (
        f'<figure><img src="data:image/png;base64,{png}" alt="{_e(alt)}">'
        f"<figcaption>{_e(caption)}</figcaption></figure>"
    )


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str) -> str:
    """A table of already escaped cells; ``align`` has one letter per column: "l" text,
    "r" numbers (right-aligned, tabular figures)."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f'<td class="{"n" if a == "r" else ""}">{c}</td>' for a, c in zip(align, row)) + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _digits(value: float, std: float | None) -> int:
    """Significant digits that show the estimate to about a hundredth of its std (as the
    command line's table does)."""
    if not std or not value:
        return 6
    return min(15, max(3, math.ceil(math.log10(abs(value) / std)) + 2))


def render_report(
    result,
    runs: Sequence[mj.RunLog],
    *,
    dt: float = 1e-3,
    inputs: Sequence[str] | None = None,
    sources: dict[str, str] | None = None,
    noise: dict[str, float] | None = None,
    truth: dict[str, float] | None = None,
    counts_per_rev: float | None = None,
    title: str | None = None,
) -> str:
    """The report of :func:`write_report` as a string."""
    from .plots import (
        correlation_figure,
        fit_figure,
        fit_residuals,
        fitted_run,
        prediction_figure,
        residuals_figure,
    )

    runs = list(runs)
    if not runs:
        raise ValueError("a report needs the runs that were fitted")
    if len(runs) != len(result.initial_states):
        raise ValueError(f"the fit has {len(result.initial_states)} run(s), {len(runs)} given")
    inputs = [str(p) for p in inputs] if inputs is not None else [f"run {i + 1}" for i in range(len(runs))]
    sources = {**parameter_sources(runs), **(sources or {})}
    truth = truth if truth is not None else dict(runs[0].truth)
    if noise is None:
        stated = runs[0].noise or {}
        noise = {k: stated[v] for k, v in STATED_NOISE_KEYS.items() if stated.get(v)}

    fitted = [fitted_run(run, result, dt, i) for i, run in enumerate(runs)]
    residuals = [fit_residuals(run, result, dt, i, fitted=f) for i, (run, f) in enumerate(zip(runs, fitted))]
    title = title or f"Fit report: {', '.join(inputs)}"
    parts = [_header(result, inputs, title)]
    parts.append(_runs_section(runs, inputs, fitted, result))
    parts.append(_estimates_section(result, sources, truth))
    corr_png = _figure_png(correlation_figure(result)) if len(result.free) > 1 else None
    parts.append(_identifiability_section(result, corr_png))
    pred_png = _figure_png(prediction_figure(result)) if result.prediction else None
    parts.append(_residuals_section(result, residuals, noise, pred_png))
    figures = []
    for i, (run, f, res) in enumerate(zip(runs, fitted, residuals)):
        name = inputs[i]
        figures.append(
            _img(
                _figure_png(fit_figure(run, result, dt, i, fitted=f)),
                f"fit of {name}",
                f"{name}: measured and fitted path, heading, wheel angles, pose residuals"
                + (" and IMU" if res.get("gyro") or res.get("acc") else "")
                + ".",
            )
        )
        figures.append(
            _img(
                _figure_png(
                    residuals_figure(
                        res, result, counts_per_rev=counts_per_rev, title=f"residuals per stream of {name}"
                    )
                ),
                f"residuals of {name}",
                f"{name}: measured - fitted per stream and channel, in the stream's unit, with ±2σ "
                "(σ the noise level the fit weighted the stream with); beside each, the histogram of "
                "residual / σ against the unit normal density.",
            )
        )
    parts.append('<section id="plots"><h2>Plots</h2>' + "".join(figures) + "</section>")
    parts.append(_footer())
    return (
        f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f'<meta http-equiv="Content-Security-Policy" content="{_e(CONTENT_SECURITY_POLICY)}">'
        f'<meta name="viewport" content="width=device-width, initial-scale=1">'
        f'<meta name="generator" content="mecanum-jax {_e(mj.__version__)}">'
        f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>" + "\n".join(parts) + "</body></html>\n"
    )


def write_report(
    result,
    runs: Sequence[mj.RunLog],
    path: str | os.PathLike,
    *,
    dt: float = 1e-3,
    inputs: Sequence[str] | None = None,
    sources: dict[str, str] | None = None,
    noise: dict[str, float] | None = None,
    truth: dict[str, float] | None = None,
    counts_per_rev: float | None = None,
    title: str | None = None,
) -> Path:
    """Write a fit's report to ``path`` as one self-contained HTML file, atomically
    (temporary file beside it, then rename).

    Args:
        result: the :class:`identification.fit.run.FitResult`.
        runs: the runs it was fitted to, in the same order.
        dt: the fit's internal step [s] (the fitted model is rolled out on it again).
        inputs: the runs' file names, for the tables (default "run 1", ...).
        sources: parameter -> where its value came from (default
            :func:`parameter_sources` of the runs alone: their metadata, else NEXUS).
        noise: the sensors' stated noise per stream ("xy" [m], "psi" [rad], "phi" [rad],
            "gyro" [rad/s], "acc" [m/s^2]) to set the residual RMS against (default: the
            first run's :attr:`mecanum_jax.RunLog.noise` where it says).
        truth: true values to show beside the estimates (default: the first run's
            ``truth`` metadata, which synthetic logs carry).
        counts_per_rev: show the encoder residuals in counts of an encoder with this
            many counts per wheel revolution (default mrad).
        title: the page title (default "Fit report: <inputs>").

    Returns the path written.
    """
    text = render_report(
        result,
        runs,
        dt=dt,
        inputs=inputs,
        sources=sources,
        noise=noise,
        truth=truth,
        counts_per_rev=counts_per_rev,
        title=title,
    )
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return Path(path)


def _header(result, inputs, title: str) -> str:
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    status = (
        '<p class="ok">The fit converged.</p>'
        if result.converged
        else '<p class="bad">The fit did not converge: the numbers below are not a result.</p>'
    )
    n_warn = len(result.warnings)
    warn = (
        f'<p class="warn">{n_warn} warning{"s" if n_warn != 1 else ""}: see <a href="#warnings">Warnings</a>.</p>'
        if n_warn
        else ""
    )
    facts = [
        ("inputs", ", ".join(inputs)),
        ("free parameters", ", ".join(result.free)),
        ("answer from", result.decision or result.shooting),
        (
            "formulation",
            f"{result.shooting} shooting"
            + (f", segments of {result.segment_s:g} s" if result.shooting == "multiple" else ""),
        ),
        (
            "intervals",
            (
                "robust (delete-one-segment jackknife)"
                if result.covariance == "robust"
                else "from the information (Gauss-Newton)"
            )
            + (", with the model-form share" if getattr(result, "model_form", None) else ""),
        ),
        (
            "iterations",
            f"{result.iterations}; wall time {result.wall_time_s:.1f} s{_compile_note(result)}; "
            f"final cost {result.cost:.6g}",
        ),
        (
            "starts",
            (
                f"{len(result.start_costs)} (costs {', '.join(f'{c:.6g}' for c in result.start_costs)})"
                if result.start_costs
                else "1"
            ),
        ),
        ("generated", f"{when} by mecanum-jax {mj.__version__}"),
    ]
    if result.message:
        facts.insert(3, ("solver message", result.message))
    dl = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in facts)
    toc = "".join(
        f'<a href="#{a}">{_e(t)}</a>'
        for a, t in (
            ("runs", "Runs"),
            ("estimates", "Estimates"),
            ("identifiability", "Identifiability"),
            ("residuals", "Residual diagnostics"),
            ("warnings", "Warnings"),
            ("plots", "Plots"),
        )
    )
    return f"<header><h1>{_e(title)}</h1>{status}{warn}<dl>{dl}</dl><nav>{toc}</nav></header>"


def _runs_section(runs, inputs, fitted, result) -> str:
    out = ['<section id="runs"><h2>Runs</h2>']
    for _i, (run, name, (data1, _, traj)) in enumerate(zip(runs, inputs, fitted)):
        rows = []
        for s in stream_summary(run):
            if "start" not in s:
                rows.append([_e(s["label"]), _e(s["topic"]), _e(s["samples"] or "absent"), "", "", "", ""])
                continue
            rows.append(
                [
                    _e(s["label"]),
                    _e(s["topic"]),
                    _e(s["samples"]),
                    _e(f"{s['start']:.3f} – {s['end']:.3f}"),
                    _e(_num(s["rate_hz"], ".2f")),
                    _e(f"{s['max_gap_s'] * 1e3:.1f}"),
                    _e(s["gaps"]),
                ]
            )
        span = (float(data1.t0), float(data1.t0 + data1.dt * (len(np.asarray(traj.time)) - 1)))
        out.append(f"<h3>{_e(name)}</h3>")
        out.append(
            f"<p>Recorded {run.duration:.3f} s; the fit used {span[0]:.3f} – {span[1]:.3f} s "
            f"({span[1] - span[0]:.3f} s) on a {data1.dt * 1e3:g} ms grid.</p>"
        )
        out.append(
            _table(
                [
                    "stream",
                    "topic",
                    "samples",
                    "span [s]",
                    "median rate [Hz]",
                    "longest interval [ms]",
                    f"gaps (&gt; {GAP_FACTOR:g}× median interval)",
                ],
                rows,
                "llrrrrr",
            )
        )
        if run.problems:
            out.append(
                "<p>Repaired while reading:</p><ul>" + "".join(f"<li>{_e(p)}</li>" for p in run.problems) + "</ul>"
            )
    m = result.mounting
    if m is not None:
        ref = "the centre of mass C" if m.reference == "C" else "the geometric centre G, midway between the axles"
        out.append(
            f"<p>Mounting (body frame, x forward, y left, from {_e(ref)}): pose point "
            f"({m.pose_x:.4g}, {m.pose_y:.4g}) m, IMU ({m.imu_x:.4g}, {m.imu_y:.4g}) m.</p>"
        )
    out.append("</section>")
    return "".join(out)


def _estimates_section(result, sources, truth) -> str:
    units = mj.PARAM_UNITS
    show_truth = any(n in truth for n in result.free)
    rows = []
    for n in result.free:
        value, sd, ci = result.estimates[n], result.std[n], result.ci95[n]
        digits = _digits(value, sd)
        if n in result.at_bound:
            status = f"at its bound {result.at_bound[n]['bound']:g}: one-sided 95% interval"
        elif ci is None:
            status = "not identifiable"
        else:
            status = "identified"
        ci_text = f"[{ci[0]:.{digits}g}, {ci[1]:.{digits}g}]" if ci else "–"
        rel = 100 * sd / abs(value) if sd and value else None
        # A std of half the value or more: the interval says little, whatever the status.
        rel_text = _e(_num(rel, ".3g")) if rel is None or rel < POOR_PERCENT else f'<span class="bad">{rel:.3g}</span>'
        row = [
            _e(n),
            f'<span class="u">{_e(units.get(n, ""))}</span>',
            _e(f"{value:.{digits}g}"),
            _e(_num(sd, ".3g")),
            rel_text,
            _e(ci_text),
            _e(status),
            _e(sources.get(n, "")),
        ]
        if show_truth:
            t = truth.get(n)
            row += [_e(_num(t, ".6g")), _e(f"{(value - t) / sd:+.2f}" if t is not None and sd else "–")]
        rows.append(row)
    header = ["parameter", "unit", "estimate", "std error", "std [%]", "95% interval", "status", "start value from"]
    if show_truth:
        header += ["truth", "(estimate − truth) / std"]
    how = (
        "from the information (Gauss-Newton, with the noise levels estimated from the residuals)"
        if result.covariance != "robust"
        else "robust: the delete-one-segment jackknife, as the model does not follow the data (a stream's "
        "residuals are correlated, or its prediction error grows past the noise beyond the segments), and the "
        "information alone would give the intervals of a correct model. The estimates are then the parameters of "
        "the reduced model that best explain these data: tau_c and b are the wheel-level losses (the axle's and "
        "the rollers'), J1 the wheel's inertia with its rollers"
    )
    form = getattr(result, "model_form", None)
    if form:
        how += (
            "; each std error also holds, in quadrature, how far the estimate moved when the rollers' loss "
            f"b_roller was freed (to {form['b_roller']:.3g} N s/m; the estimates are those with "
            f"{form['estimates']}): "
            + ", ".join(
                f"{n} {v:+.3g} (statistical std {_num(form['statistical_std'].get(n), '.3g')})"
                for n, v in form["shift"].items()
            )
        )
    out = [
        '<section id="estimates"><h2>Estimates</h2>',
        _table(header, rows, "llrrrrll" + "rr" * show_truth),
        f"<p>Intervals: {_e(how)}.</p>",
    ]
    free = set(result.free)
    wheelbase = ("rho1" in free) != ("rho2" in free)
    fixed_rows = []
    for n, v in result.fixed.items():
        src = sources.get(n, "")
        if wheelbase and n in ("rho1", "rho2"):
            other = "rho2" if n == "rho1" else "rho1"
            total = v + result.estimates[other]
            src = (
                f"follows from {other}: rho1 + rho2 held at {total:.6g} m, the wheelbase; the values "
                f"from {sources.get(n, 'the base vehicle')}"
            )
        fixed_rows.append([_e(n), f'<span class="u">{_e(units.get(n, ""))}</span>', _e(f"{v:.6g}"), _e(src)])
    out.append("<h3>Fixed values</h3>")
    out.append(_table(["parameter", "unit", "value", "from"], fixed_rows, "llrl"))
    if result.imu_bias:
        rows = []
        for k, bias in enumerate(result.imu_bias):
            for key, label, unit, scale in (
                ("gyro_rad_s", "gyro", "mrad/s", 1e3),
                ("accel_x_m_s2", "accelerometer x", "m/s^2", 1.0),
                ("accel_y_m_s2", "accelerometer y", "m/s^2", 1.0),
            ):
                if key in bias:
                    b = bias[key]
                    rows.append(
                        [
                            _e(k + 1),
                            _e(label),
                            _e(unit),
                            _e(f"{b['value'] * scale:.4g}"),
                            _e(_num(b["std"] * scale if b["std"] is not None else None, ".3g")),
                        ]
                    )
        out.append("<h3>IMU biases (constant per run, estimated with the initial state)</h3>")
        out.append(_table(["run", "channel", "unit", "bias", "std error"], rows, "lllrr"))
    if result.delay is not None:
        d = result.delay
        sd = (
            f" ± {d['std'] * 1e3:.3g} ms (95% interval {d['ci95'][0] * 1e3:.3g} – {d['ci95'][1] * 1e3:.3g} ms)"
            if d.get("std") and d.get("ci95")
            else ""
        )
        how = "estimated by profiling" if "profile" in d else "given"
        out.append(
            f"<h3>Torque delay</h3><p>{_e(how)}: {d['value'] * 1e3:.2f} ms{_e(sd)}"
            + (f"; {_e(d['message'])}" if d.get("message") else "")
            + "</p>"
        )
    out.append("</section>")
    return "".join(out)


def _identifiability_section(result, corr_png: str | None) -> str:
    out = [
        '<section id="identifiability"><h2>Identifiability</h2>',
        f"<p>Condition number of the normalised information: {_e(_num(result.condition_number, '.3g'))}.</p>",
    ]
    if result.unidentifiable:
        items = "".join(f"<li>{_e(u)}</li>" for u in result.unidentifiable)
        out.append(
            f"<p>Unidentifiable directions (the data do not fix them; their parameters get no "
            f"interval):</p><ul>{items}</ul>"
        )
    else:
        out.append("<p>Unidentifiable directions: none.</p>")
    if result.at_bound:
        rows = [
            [
                _e(n),
                _e(_num(rep.get("bound"), "g")),
                _e(f"[{rep['ci95'][0]:.3g}, {rep['ci95'][1]:.3g}]" if rep.get("ci95") else "–"),
            ]
            for n, rep in result.at_bound.items()
        ]
        out.append("<p>Parameters at a bound (held there; their interval is one-sided):</p>")
        out.append(_table(["parameter", "bound", "one-sided 95% interval"], rows, "lrr"))
    else:
        out.append("<p>Parameters at a bound: none.</p>")
    corr = np.asarray(result.correlation, float)
    pairs = [
        (result.free[i], result.free[j], corr[i, j])
        for i in range(len(result.free))
        for j in range(i + 1, len(result.free))
        if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= STRONG_CORRELATION
    ]
    if pairs:
        out.append(
            f"<p>Strongly correlated pairs (|ρ| ≥ {STRONG_CORRELATION:g}; the data fix a combination "
            "better than each):</p><ul>"
            + "".join(f"<li>{_e(a)} – {_e(b)}: {c:+.4f}</li>" for a, b, c in pairs)
            + "</ul>"
        )
    if corr_png:
        out.append(
            _img(
                corr_png,
                "correlation matrix of the estimates",
                "Correlation of the estimates (from the covariance the intervals come from); grey: held at a bound.",
            )
        )
    out.append("</section>")
    return "".join(out)


def _residuals_section(result, residuals, noise, pred_png) -> str:
    rows = []
    for key, label in STREAM_LABELS.items():
        have = [r[key] for r in residuals if key in r]
        if not have:
            continue
        units = STREAM_UNITS[key]
        stamps, n = int(sum(len(s.t) for s in have)), int(sum(s.values.size for s in have))
        fitted = all(s.fitted for s in have)
        rms = result.residual_rms.get(RESIDUAL_RMS_KEYS[key]) if fitted else None
        if rms is None:
            rms = float(np.sqrt(np.mean(np.concatenate([s.values.ravel() for s in have]) ** 2)))
        sigma = have[0].sigma
        stated = noise.get(key)
        lag1 = result.whiteness.get(key) if fitted else None
        verdict = whiteness_verdict(key, lag1, rms) if lag1 is not None else "left out of the fit"
        if key == "phi" and verdict == "correlated" and getattr(result, "quantised_encoders", None):
            # The fit found the encoders' rounding explains it: a sensor effect, weighted for.
            verdict = f"correlated by quantisation (rounding alone: {result.quantised_encoders['rounding_lag1']:+.2f})"
        cls = "bad" if verdict == "correlated" else ""
        rows.append(
            [
                _e(label),
                _e(units.unit),
                _e(stamps),
                _e(f"{rms * units.scale:.4g}"),
                _e(f"{sigma * units.scale:.4g}"),
                _e(_num(stated * units.scale if stated else None, ".4g")),
                _e(f"{rms / stated:.3g}" if stated else "–"),
                _e(_num(lag1, "+.3f")),
                _e(f"±{2 / math.sqrt(n):.3f}"),
                f'<span class="{cls}">{_e(verdict)}</span>',
            ]
        )
    out = [
        '<section id="residuals"><h2>Residual diagnostics</h2>',
        _table(
            [
                "stream",
                "unit",
                "samples",
                "residual RMS",
                "noise level the fit used (σ)",
                "stated sensor noise",
                "RMS / stated",
                "lag-1 autocorrelation",
                "white-noise band (2/√n)",
                "whiteness",
            ],
            rows,
            "llrrrrrrrl",
        ),
        (
            f"<p>A stream is <em>correlated</em> (the model does not follow it) where its lag-1 autocorrelation "
            f"exceeds {WHITENESS_LIMIT:g}: intervals from the information alone would then be 1.35× or more too "
            "narrow, and the fit says what it did about it under Warnings. White noise stays within the band "
            "2/√n of zero (n the stream's values, all its channels). The noise level σ is the one the fit "
            "weighted the stream with (re-estimated from its residuals, larger than the RMS for a correlated "
            "stream); the stated sensor noise is what the recording says of its sensors, where it does.</p>"
        ),
    ]
    checked = [entry for entry in (getattr(result, "streams", None) or {}).values() if entry.get("check")]
    if checked:
        out.append('<h3 id="streams">Streams checked against the others</h3>')
        out.append(
            "<p>Each stream but the pose (the reference) whose residuals were structured was tried out of the "
            "fit: it is left out where every other stream is then fitted within its noise, or the pose follows "
            "the model better, unless it was kept as asked (<code>--keep</code>, <code>--imu</code>).</p>"
        )
        rows = []
        for entry in checked:
            check = entry["check"]
            status = "left out" if check["left_out"] else ("kept, as asked" if check["forced"] else "kept")
            rows.append(
                [
                    _e(entry["label"]),
                    f'<span class="{"bad" if check["left_out"] else ""}">{_e(status)}</span>',
                    _e(check["evidence"]),
                    _e(check["fault"] or "–"),
                ]
            )
        out.append(_table(["stream", "in the fit", "evidence", "its readings look as if"], rows, "llll"))
    pe = result.prediction
    if pe:
        rows = []
        for h, exy, epsi, n in zip(pe["horizon_s"], pe["pose_xy_m"], pe["pose_psi_rad"], pe["samples"]):
            nxy, npsi = result.residual_rms.get("pose_xy_m"), result.residual_rms.get("pose_psi_rad")
            rows.append(
                [
                    _e(f"{h:g}"),
                    _e(n),
                    _e(_num(exy * 1e3 if exy is not None else None, ".3g")),
                    _e(f"{exy / nxy:.2f}" if exy is not None and nxy else "–"),
                    _e(_num(epsi * 1e3 if epsi is not None else None, ".3g")),
                    _e(f"{epsi / npsi:.2f}" if epsi is not None and npsi else "–"),
                ]
            )
        out.append("<h3>Open-loop prediction error against horizon</h3>")
        out.append(
            "<p>The fitted model run open loop from every segment's fitted start state, against the "
            "measured pose; RMS per horizon bin (position per axis), with the measurement noise in it.</p>"
        )
        out.append(
            _table(
                [
                    "horizon [s]",
                    "samples",
                    "position error [mm]",
                    "× residual RMS",
                    "heading error [mrad]",
                    "× residual RMS",
                ],
                rows,
                "rrrrrr",
            )
        )
        if pred_png:
            out.append(
                _img(
                    pred_png,
                    "prediction error against horizon",
                    "Open-loop prediction error against horizon, with the fit's residual level and the "
                    "tolerance within which the model is taken to predict within the noise.",
                )
            )
    out.append('<h3 id="warnings">Warnings</h3>')
    if result.warnings:
        out.append('<ul class="warnings">' + "".join(f"<li>{_e(w)}</li>" for w in result.warnings) + "</ul>")
    else:
        out.append("<p>None.</p>")
    out.append("</section>")
    return "".join(out)


def _footer() -> str:
    return (
        "<footer><p>Residuals are measured minus fitted, at each sensor's own stamps, as the fit compares "
        "them. This file is self-contained: its figures are embedded and it loads nothing.</p></footer>"
    )


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,Helvetica,Arial,sans-serif;margin:0 auto;
max-width:1200px;padding:1em 1.5em;color:#1a1a1a;line-height:1.4;font-size:15px}
h1{font-size:1.5em;margin:.2em 0}h2{border-bottom:2px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
h3{margin:1.2em 0 .4em}
dl{display:grid;grid-template-columns:max-content auto;gap:.15em 1em;margin:.6em 0}dt{font-weight:600}dd{margin:0}
nav a{margin-right:1em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ccc;padding:.25em .55em;vertical-align:top}th{background:#f2f2f2;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
tbody tr:nth-child(even){background:#fafafa}
.ok{color:#176b2c;font-weight:600}.bad{color:#b00020;font-weight:600}.warn{color:#8a5a00;font-weight:600}
ul.warnings li{margin-bottom:.4em}.u{white-space:nowrap}
figure{margin:1em 0;page-break-inside:avoid}figure img{max-width:100%;height:auto;border:1px solid #ddd}
figcaption{font-size:.9em;color:#444}
footer{margin-top:2em;border-top:1px solid #ccc;font-size:.85em;color:#555}
@media print{body{max-width:none;font-size:11pt}nav{display:none}}
"""


def _compile_note(result) -> str:
    timing = getattr(result, "timing", None) or {}
    if not timing:
        return ""
    return f" (of which compiling {timing['compile_s']:.1f} s, {timing['programs_compiled']} programs)"
