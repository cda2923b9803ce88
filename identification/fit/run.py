"""Fitting: batched Levenberg-Marquardt on segments with free start states, and the data's
say in which formulation is the answer.

Why segments (``../shared/design/identification-notes.md``): single shooting over a long
run has a cost valley too narrow to find from far away.  Cutting the run into segments of a
second or two, each with its own start state as an unknown, gives a well-conditioned
problem that converges from 50% off (multiple shooting).  The segments are left untied; a
stiff continuity penalty (tried first) made LM crawl, since the penalty dominated the cost,
and a looser one let the segments drift into a wrong minimum.  Where the fitted model
predicts within the noise over the whole prediction horizon, a single-shooting polish over
each whole run is tried and kept only if every stream fits as well as on the segments;
where it does not (model mismatch: rollers, compliance, slip), the segments are the answer,
at the longest length the model predicts over, with robust (segment-jackknife) intervals.
:func:`fit_runs`'s docstring and ``result.decision`` say what was decided and why.

Every stage is one batched computation (:class:`identification.fit.solver.SegmentLM`,
``vmap``-ed over starting points); several runs share the physical parameters and keep
their own initial states.  The stages are :mod:`identification.fit.stages`; this module
decides which run (:func:`fit`) and turns the last into a :class:`FitResult`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence

import numpy as np

import mecanum_jax as mj

from .diagnostics import (
    SLIP_RATIO,
    mismatch_warnings,
    mismatched,
    quantisation_note,
    wheel_travel_ratio,
    whiteness,
)
from .problem import DEFAULT_FREE, IMU_BIAS_NAMES, IMU_CHANNELS, Transform, run_mounting, runs_mounting
from .procedure import (
    AUTO,
    DEFAULT_SEGMENT,
    SINGLE,
    FitState,
    quantised_encoders,
    run_stages,
)
from .solver import segment_contributions
from .stages import (
    MAX_ITERATIONS,
    FitOptions,
    FitSetup,
    Stage,
    profile_delay,
    residual_variance,
    standard_errors,
    state_std,
)
from .streams import stream_table
from .types import SegmentState

__all__ = [
    "FitResult",
    "FitOptions",
    "FitFailure",
    "fit",
    "fit_run",
    "fit_runs",
    "start_points",
    "run_mounting",
    "runs_mounting",
]


class FitFailure(RuntimeError):
    """The model cannot follow a run at all: the fit's numbers broke down (a linear
    algebra failure, estimates that are not finite).  Not a mistake in the input, an
    answer of its own: the command line reports it with exit code 1."""


#: What a run the model cannot follow at all usually is.
CANNOT_FOLLOW = (
    "the model cannot follow this run: {what}. The likely cause is wheel slip (a slippery floor, torques "
    "strong enough to break the wheels' grip): the model holds every wheel to its rollers' rolling, so a run "
    "whose wheels slip is outside it; check that the encoders agree with the pose (mecanum-jax calibrate) and "
    "fit a run with gentler torques. Other causes: torques that are not the wheels' (motor currents, another "
    "joint's), a pose of another body"
)


@dataclasses.dataclass
class FitResult:
    free: tuple[str, ...]
    estimates: dict[str, float]
    std: dict[str, float | None]
    ci95: dict[str, tuple[float, float] | None]
    fixed: dict[str, float]
    correlation: np.ndarray
    condition_number: float
    unidentifiable: list[str]
    residual_rms: dict[str, float]
    sigma: dict[str, float]
    converged: bool
    iterations: int
    wall_time_s: float
    cost: float
    initial_states: list[np.ndarray]  # (10,) per run: pose, world velocity, wheel angles [, IMU biases]
    start_costs: list[float] = dataclasses.field(default_factory=list)
    delay: dict | None = None  # {"value", "std", "ci95", "profile"} with --estimate-delay
    #: Per run, where the IMU was fitted: {"gyro_rad_s" | "accel_x_m_s2" | "accel_y_m_s2":
    #: {"value", "std"}}, the constant biases estimated with the initial state.
    imu_bias: list[dict] | None = None
    message: str = ""
    #: The formulation that gave the answer: "single" (each whole run) or "multiple"
    #: (segments of ``segment_s`` with free start states), and why (``decision``).
    shooting: str = "single"
    segment_s: float = 0.0
    decision: str = ""
    #: The same as records, one per stage that decided something:
    #: ``{"stage", "text"}`` (:class:`identification.fit.procedure.Decision`).
    decisions: list[dict] = dataclasses.field(default_factory=list)
    #: "model" (information) or "robust" (segment jackknife) intervals.
    covariance: str = "model"
    #: Parameters at a bound: name -> {"bound", "ci95" (one-sided)}.
    at_bound: dict = dataclasses.field(default_factory=dict)
    #: Lag-1 autocorrelation of each stream's residuals ("xy", "psi", "phi", "gyro", "acc").
    whiteness: dict = dataclasses.field(default_factory=dict)
    #: Where the encoders' correlation is their quantisation's (a sensor effect, not model
    #: mismatch): {"lag1", "rounding_lag1", "count_rad"}; None otherwise.
    quantised_encoders: dict | None = None
    #: Where the rollers' loss was freed (``roller_loss`` "check" or "auto", where the model
    #: cannot follow the whole run): {"change", "b_roller" (its value when freed),
    #: "estimates" (which of the two the estimates are), "shift" (name -> how far the
    #: estimate moved), "converged" (that solve's), "statistical_std" (name -> the
    #: standard error without that share)}; the reported ``std`` and ``ci95`` hold the
    #: shift in quadrature.  With "auto" also "held_ci95" (name -> the interval with
    #: b_roller held), which each reported ``ci95`` is widened to hold, and "free_ci95"
    #: (the intervals before that).
    model_form: dict | None = None
    #: Where the intervals are the robust ones (``covariance`` "robust"): name -> the
    #: standard error the information alone would give, which the jackknife's replaces.
    information_std: dict | None = None
    #: A calibration's window-length share where its odometry does not follow the pose
    #: (:func:`identification.fit.calibrate.calibrate_run`): {"lengths" [s], "estimates"
    #: (length -> name -> value), "share" (name -> the largest move), "statistical_std"};
    #: in ``std`` and ``ci95`` in quadrature.  None for a fit.
    segment_share: dict | None = None
    #: Every stream, as used or left out (the consistency check,
    #: :func:`identification.fit.procedure.stream_stage`): key ("xy", "psi", "phi", "gyro",
    #: "acc") -> {"label", "used", "rms", "lag1", "stated_noise", "check"}
    #: (:func:`identification.fit.streams.stream_table`).
    streams: dict = dataclasses.field(default_factory=dict)
    #: Open-loop prediction error against horizon (:func:`identification.fit.diagnostics.prediction_errors`).
    prediction: dict | None = None
    #: Plain sentences about model mismatch, bounds and identifiability.
    warnings: list[str] = dataclasses.field(default_factory=list)
    #: Per run, the start state of each segment (n_seg, n) and the first segment's start time.
    segment_states: list[np.ndarray] = dataclasses.field(default_factory=list)
    segment_t0: list[float] = dataclasses.field(default_factory=list)
    #: Where the pose point and the IMU were taken to sit.
    mounting: mj.Mounting | None = None
    #: Of ``wall_time_s``: ``compile_s`` (tracing, lowering, XLA; a cold fit on two cores is
    #: mostly this), ``run_s``, ``programs_compiled`` and ``programs_from_cache`` (the
    #: persistent compilation cache) (:class:`mecanum_jax.CompileClock`).
    timing: dict = dataclasses.field(default_factory=dict)

    @property
    def initial_state(self) -> np.ndarray:
        return self.initial_states[0]

    def to_json(self, truth: dict[str, float] | None = None) -> dict:
        out = {
            "estimates": {
                n: {
                    "value": self.estimates[n],
                    "std": self.std[n],
                    "ci95": list(ci) if (ci := self.ci95[n]) is not None else None,
                }
                for n in self.free
            },
            "fixed": self.fixed,
            "correlation": {"names": list(self.free), "matrix": np.asarray(self.correlation).tolist()},
            "identifiability": {"condition_number": self.condition_number, "unidentifiable": self.unidentifiable},
            "residual_rms": self.residual_rms,
            "noise_sigma": self.sigma,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "timing": self.timing,
            "starts": {"count": len(self.start_costs), "costs": self.start_costs},
            "message": self.message,
            "formulation": {
                "shooting": self.shooting,
                "segment_s": self.segment_s,
                "decision": self.decision,
                "decisions": self.decisions,
                "covariance": self.covariance,
            },
            "at_bound": self.at_bound,
            "residual_whiteness_lag1": self.whiteness,
            "quantised_encoders": self.quantised_encoders,
            "streams": self.streams,
            "model_form": self.model_form,
            "information_std": self.information_std,
            "segment_share": self.segment_share,
            "prediction_error": self.prediction,
            "warnings": self.warnings,
        }
        if self.mounting is not None:
            out["mounting"] = {**self.mounting.to_dict(), "reference": self.mounting.reference}
        if self.delay is not None:
            out["delay_s"] = self.delay
        if self.imu_bias is not None:
            out["imu_bias"] = self.imu_bias
        if truth:
            out["truth"] = {n: truth[n] for n in self.free if n in truth}
        return out


#: Iteration budgets of the gradient-based alternatives (per stage).
OPTAX_ITERATIONS = {"lbfgs": 400, "adam": 3000}


def start_points(transform: Transform, count: int, seed: int = 0, spread: float = 2.0) -> np.ndarray:
    """``count`` starting points in z, (count, p): the first is the start itself (z = 0);
    the others multiply every positive parameter by a factor drawn log-uniformly from
    [1/spread, spread] and move the rho fraction by up to +-log(spread) in its logit."""
    rng = np.random.default_rng(seed)
    width = math.log(spread)
    z = np.zeros((count, len(transform.free)))
    z[1:] = rng.uniform(-width, width, (count - 1, len(transform.free)))
    return z


def fit_run(run: mj.RunLog, **kwargs) -> FitResult:
    """Fit one recorded run; see :func:`fit_runs`."""
    return fit_runs([run], **kwargs)


def fit_runs(
    runs: Sequence[mj.RunLog],
    free=DEFAULT_FREE,
    base: mj.Params | None = None,
    start: dict[str, float] | None = None,
    dt: float = 1e-3,
    segment: float | None = None,
    shooting: str = "auto",
    starts: int = 1,
    seed: int = 0,
    max_iter: int = MAX_ITERATIONS,
    progress: bool = False,
    delay: float = 0.0,
    estimate_delay: bool = False,
    max_delay: float = 0.1,
    method: str = "lm",
    imu: Sequence[str] = IMU_CHANNELS,
    mounting: mj.Mounting | None = None,
    options: FitOptions | None = None,
    roller_loss: str = "check",
    keep: Sequence[str] = (),
    kinematic_factors: str = "auto",
) -> FitResult:
    """Fit the free parameters of ``base`` to one or more recorded runs (shared physical
    parameters, one initial state per run).

    How the answer is decided (``shooting="auto"``):

    1. Multiple shooting: the run cut into segments of ``segment`` seconds (default
       :data:`~identification.fit.procedure.DEFAULT_SEGMENT`), each with its own free start state, solved from every
       start; each stream is then re-weighted by its residual RMS (the noise level the
       segments leave) and solved again.
    2. The open-loop prediction error against horizon (:func:`~identification.fit.stages.prediction_curve`)
       says how long the fitted model predicts within the noise.  Where it does for the longest
       horizon, a single-shooting polish over each whole run is tried, and it is the answer
       only if every stream's residual RMS stays within :data:`~identification.fit.procedure.SINGLE_SHOOTING_TOLERANCE`
       of the segments'.  Otherwise the segments are the answer, refitted at the longest
       of :data:`~identification.fit.procedure.SEGMENT_CHOICES` the model predicts over (when ``segment`` is not given).
       Where the model cannot predict the whole run and ``b_roller`` is not free, the
       segments are first solved again with the rollers' rolling loss
       (:func:`mecanum_jax.roller_forces`) free: a real wheel's rollers lose energy that
       the axle friction ``b``, ``tau_c`` would otherwise take up.  How far each estimate
       moves is its *model-form share* (:attr:`FitResult.model_form`).  With
       ``roller_loss="check"`` (the default) the estimates are those with ``b_roller``
       held; with ``"auto"``, those with it free, each interval widened to hold the one
       with it held as well (:func:`_envelope`); ``"held"`` skips the check.  Before that
       check, the rollers' kinematic factors ``k_y``, ``k_psi`` are freed, and stay free
       where a likelihood-ratio test says the data support them
       (:func:`~identification.fit.procedure.kinematic_stage`; ``kinematic_factors="held"``
       holds them at 1).
    3. Intervals: from the information where the residuals are white; from the
       delete-one-segment jackknife (:mod:`identification.fit.uncertainty`) where a stream's
       residuals are correlated (model mismatch), with a warning naming the stream, or
       where the segments are the answer because the model cannot predict beyond them
       (:func:`~identification.fit.procedure.robust_stage`); and
       with the model-form share added in quadrature where there is one (on 15 independent
       MuJoCo recordings it took the axle damping's coverage from 0.00 to 1.00; the README
       has the study).  Parameters at a bound and unidentifiable directions are reported
       as such.

    Args:
        base: known constants (default: the first run's vehicle metadata over the NEXUS
            values); ``start`` overrides the starting values of free parameters.
        segment: multiple-shooting segment length [s] (default: chosen, starting at
            :data:`~identification.fit.procedure.DEFAULT_SEGMENT`).
        shooting: "auto" (above), "multiple" (the segments are the answer), or "single"
            (single shooting over each whole run from the start, no segments).
        starts: number of starting points fitted at once (:func:`start_points`); the one
            with the lowest cost is polished.
        delay: a known delay [s] between the torque stamps and their action (rounded to
            whole steps of ``dt``).
        estimate_delay: estimate the delay in [0, max_delay] instead
            (:func:`~identification.fit.stages.profile_delay`); the fit then uses it and reports it.
        method: "lm" (default), or the gradient-based alternatives "lbfgs" and "adam"
            (optax, one start, :data:`OPTAX_ITERATIONS` per stage); the covariance is the
            Gauss-Newton information at their result either way.
        imu: the IMU channels fitted where a run has an IMU ("gyro", "accel"; empty for
            none); their biases are estimated per run (:attr:`FitResult.imu_bias`).
        mounting: where the pose point and the IMU sit (:class:`mecanum_jax.Mounting`;
            default: the runs' own, :func:`run_mounting`).
        keep: streams kept even where they disagree with the pose and the others
            ("encoders", "gyro", "accel"); the others such are left out
            (:func:`~identification.fit.procedure.stream_stage`), with a warning.
        options: every argument from ``free`` to ``imu`` but ``base`` and ``start``, and
            ``roller_loss``, ``keep`` and ``kinematic_factors``, at once (:class:`FitOptions`);
            given, those arguments are not read.
        roller_loss: "check" (default), "auto" or "held" (step 2; :data:`~identification.fit.stages.ROLLER_LOSS`).
            Held, ``b_roller`` stays at the vehicle's value (0 unless set); ``free``
            naming it frees it throughout, with no check.
        kinematic_factors: "auto" (default) or "held" (step 2;
            :data:`~identification.fit.setup.KINEMATIC_FACTORS`).

    The stages are :mod:`identification.fit.stages`; :func:`fit` is this with the options
    as one :class:`FitOptions`.
    """
    if options is None:
        options = FitOptions(
            free=tuple(free),
            dt=dt,
            segment=segment,
            shooting=shooting,
            starts=starts,
            seed=seed,
            max_iter=max_iter,
            progress=progress,
            delay=delay,
            estimate_delay=estimate_delay,
            max_delay=max_delay,
            method=method,
            imu=tuple(imu),
            roller_loss=roller_loss,
            keep=tuple(keep),
            kinematic_factors=kinematic_factors,
        )
    return fit(runs, options, base=base, start=start, mounting=mounting)


def fit(
    runs: Sequence[mj.RunLog],
    options: FitOptions | None = None,
    base: mj.Params | None = None,
    start: dict[str, float] | None = None,
    mounting: mj.Mounting | None = None,
) -> FitResult:
    """:func:`fit_runs` with its options as one :class:`FitOptions` (None: the defaults).
    The result's ``timing`` says how much of its wall time went to compiling
    (:class:`mecanum_jax.CompileClock`)."""
    # Where the numbers break down, that is said once (FitFailure), not as numpy's warnings.
    with mj.CompileClock() as clock, np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        try:
            result = _fit(runs, options or FitOptions(), base, start, mounting)
        except (np.linalg.LinAlgError, FloatingPointError) as exc:
            raise FitFailure(CANNOT_FOLLOW.format(what=f"its linear algebra failed ({exc})")) from exc
    bad = [n for n in result.free if not np.isfinite(result.estimates[n])]
    if bad or not np.isfinite(result.cost):
        what = f"the estimates of {', '.join(bad)} are not finite" if bad else "its cost is not finite"
        raise FitFailure(CANNOT_FOLLOW.format(what=what))
    return dataclasses.replace(result, timing=clock.to_dict())


def _fit(runs, options: FitOptions, base, start, mounting) -> FitResult:
    t_begin = time.perf_counter()
    runs = tuple(runs)
    if not runs:
        raise ValueError("no runs to fit")
    o = options
    if base is None:
        v = runs[0].vehicle
        base = mj.Params.from_dict(v, base=mj.nexus_params()) if v else mj.nexus_params()
    if start:
        base = base.replace(**mj.hold_wheelbase(base, start))  # rho1 + rho2, the axle spacing, is known
    free = tuple(o.free)
    setup = FitSetup(
        runs,
        Transform(base, free),
        runs_mounting(runs) if mounting is None else mounting,
        o,
        delay_steps=int(round(o.delay / o.dt)),
        optax_iterations=OPTAX_ITERATIONS[o.method] if o.method != "lm" else 0,
    )
    _refuse_slipping(runs, base, setup.mounting)
    seg0 = DEFAULT_SEGMENT if o.segment is None else float(o.segment)
    delay_report = None
    if o.estimate_delay:
        steps, delay_report = profile_delay(setup, start_points(setup.transform, 1), seg0)
        setup = dataclasses.replace(setup, delay_steps=steps)
    elif setup.delay_steps:
        delay_report = {"value": setup.delay_steps * o.dt, "std": None, "ci95": None, "steps": setup.delay_steps}
    state = FitState(setup, start_points(setup.transform, o.starts, o.seed), seg0, free)
    state = run_stages(state, SINGLE if o.shooting == "single" else AUTO)
    assert state.stage is not None
    final = dataclasses.replace(state.stage, iterations=state.iterations)
    result = fit_result(
        state.setup,
        final,
        state.free,
        state.bound_report,
        state.start_costs,
        state.curve,
        state.decisions,
        t_begin,
        delay_report,
        state.warnings,
        model_form=state.model_form,
        streams=(state.checks, state.left_out),
        unfollowed_s=state.unfollowed_s,
    )
    if state.held_answer is not None and state.model_form is not None:
        h_setup, h_stage, h_bounds, h_free = state.held_answer
        held_result = fit_result(
            h_setup,
            h_stage,
            h_free,
            h_bounds,
            state.start_costs,
            state.curve,
            (),
            t_begin,
            delay_report,
            model_form={**state.model_form, "estimates": "b_roller held"},
            unfollowed_s=state.unfollowed_s,
        )
        result = _envelope(result, held_result)
    return result


def _refuse_slipping(runs, base: mj.Params, mounting: mj.Mounting) -> None:
    """Raise :class:`FitFailure` before anything is compiled where a run's wheels turn,
    by their encoders, more than :data:`~identification.fit.diagnostics.SLIP_RATIO` times
    as far as the pose's motion turns them (:func:`~identification.fit.diagnostics.wheel_travel_ratio`):
    the model holds every wheel to rolling, so no parameter of it can follow such a run."""
    for k, run in enumerate(runs):
        ratio = wheel_travel_ratio(run, base, mounting)
        if ratio is None or ratio.max() <= SLIP_RATIO:
            continue
        which = f"run {k + 1}: " if len(runs) > 1 else ""
        per_wheel = ", ".join(f"{name} {r:.3g}x" for name, r in zip(mj.WHEEL_NAMES, ratio))
        raise FitFailure(
            f"{which}the model cannot follow this run: by their encoders the wheels turned up to "
            f"{ratio.max():.3g} times as far as the pose's motion turns them through the constraints "
            f"({per_wheel}; wheels that roll give 1). The likely cause is wheel slip (a slippery floor, "
            "torques strong enough to break the wheels' grip): the model holds every wheel to its rollers' "
            "rolling, so a run whose wheels slip is outside it; fit a run with gentler torques. Otherwise the "
            "encoders' scale is off (encoder_counts_per_rev, joint_velocity_unit, or R: mecanum-jax calibrate)"
        )


def _envelope(free_answer: FitResult, held_answer: FitResult) -> FitResult:
    """``free_answer`` (b_roller free) with each 95% interval widened to hold the interval
    the b_roller-held solution reports for the same parameter.

    The two are two models of the same data that the segments cannot choose between on
    the inertial parameters: with b_roller free m0 and J1 trade against it (correlated
    -0.7 to -0.97) and, on 15 independent MuJoCo recordings, their intervals with the
    shift in quadrature held the truth 12 times in 15, the held ones 15 times.  So the
    interval of ``roller_loss="auto"`` is the envelope of both; ``std`` stays the free
    solution's (statistical and model-form share in quadrature), and
    ``model_form["held_ci95"]`` keeps the held intervals, ``["free_ci95"]`` the free
    solution's own.
    """
    ci95 = dict(free_answer.ci95)
    widened = []
    for name, ci in free_answer.ci95.items():
        other = held_answer.ci95.get(name)
        if ci is None or other is None:
            continue
        both = (min(ci[0], other[0]), max(ci[1], other[1]))
        if both != tuple(ci):
            widened.append(name)
        ci95[name] = both
    form = dict(free_answer.model_form or {})
    form["held_ci95"] = {n: (list(c) if c is not None else None) for n, c in held_answer.ci95.items()}
    form["free_ci95"] = {n: (list(c) if c is not None else None) for n, c in free_answer.ci95.items()}
    warnings_ = list(free_answer.warnings)
    if widened:
        warnings_.append(
            f"the 95% intervals of {', '.join(widened)} are widened to hold those with b_roller held as well "
            "(roller_loss 'auto': the two models fit these data alike, and where they differ neither "
            "interval alone is to be trusted)"
        )
    return dataclasses.replace(free_answer, ci95=ci95, model_form=form, warnings=warnings_)


def fit_result(
    setup: FitSetup,
    final: Stage,
    free,
    bound_report,
    start_costs,
    curve,
    decision,
    t_begin,
    delay_report,
    warnings_first=(),
    model_form: dict | None = None,
    streams: tuple = ((), ()),
    unfollowed_s: float | None = None,
) -> FitResult:
    """The :class:`FitResult` of the final stage (whose setup frees ``free`` less the
    parameters held at a bound, ``bound_report``): residual levels, whiteness, the
    covariance (robust where a stream shows model mismatch), bounds; ``warnings_first``
    go before the others; ``streams``: the consistency check's ``(checks, left_out)``
    (:func:`identification.fit.streams.stream_table`).  ``model_form`` (:attr:`FitResult.model_form` less its
    ``statistical_std``): its ``shift`` per parameter, how far the estimate moved when the
    model was changed, is added to the standard errors in quadrature.  ``unfollowed_s``:
    where the answer is segments because the model predicts within the noise only that
    far (:func:`identification.fit.procedure.robust_stage`), the intervals are the robust ones."""
    transform = setup.transform
    data, z, state = final.data, final.z, final.state
    fitted_free = transform.free
    p = len(fitted_free)
    residual_rms = {
        name: final.rms[k]
        for k, name in (
            ("xy", "pose_xy_m"),
            ("psi", "pose_psi_rad"),
            ("phi", "wheel_angles_rad"),
            ("gyro", "imu_gyro_rad_s"),
            ("acc", "imu_accel_m_s2"),
        )
        if k in final.rms
    }
    lag1 = whiteness(final.r, data)
    cost = float(state.cost[0])
    mismatch = mismatched(lag1, final.rms)
    quantised = quantised_encoders(setup, final, lag1)
    # Correlated encoders that their quantisation explains are weighted at their effective
    # level (stream_weights) and get the robust intervals where there are segments, but
    # are no model mismatch, and are said to be what they are.
    model_mismatch = [k for k in mismatch if not (k == "phi" and quantised)]
    segments = None
    unfollowed = unfollowed_s is not None and data.n_seg > 1
    if mismatch and data.n_seg > 1 or unfollowed:
        segments = segment_contributions(state.blocks, 0)
        how = f"The intervals are the robust ones (jackknife over the {data.n_seg} segments of {final.segment:g} s)."
    elif model_mismatch:
        how = (
            "Single shooting has one segment per run, so no robust interval can be formed: "
            "refit with shooting='multiple' for one."
        )
    elif mismatch:
        how = "The intervals are from the information at that level (the coverage study's weak truth checks them)."
    else:
        how = ""
    s2 = residual_variance(final.r, data, cost, p)
    shift = {n: v for n, v in model_form["shift"].items() if n in fitted_free} if model_form else None
    unc = standard_errors(transform, z, state.blocks, s2, segments=segments, systematic=shift)
    statistical = unc.pop("statistical_std", None)
    information_std = unc.pop("information_std", None)
    form_report = None
    if model_form and shift is not None:
        form_report = {**model_form, "shift": shift, "statistical_std": {n: statistical[n] for n in shift}}
        shares = ", ".join(f"{n} {v / unc['estimates'][n]:+.1%}" for n, v in shift.items() if unc["estimates"][n])
    warnings_ = list(warnings_first) + mismatch_warnings(lag1, how, model_mismatch)
    if unfollowed and information_std:
        robust = statistical or unc["std"]  # without the model-form share
        widening = [robust[n] / information_std[n] for n in fitted_free if robust[n] and information_std[n]]
        median = f"; median {np.median(widening):.2g}x the information's standard errors" if widening else ""
        warnings_.append(
            f"the model cannot follow the run beyond {unfollowed_s:g} s (its open-loop prediction error then grows "
            "past the noise)"
            + ("" if model_mismatch else f", though its residuals over the {final.segment:g} s segments look white")
            + ": what it cannot follow pulls each segment its own way, so the intervals are the robust ones, "
            "from the scatter "
            f"of the segments (jackknife over the {data.n_seg} segments{median}). The estimates are those of "
            "the reduced model that best explain "
            "these data: b and tau_c the wheel-level losses (axle and rollers), J1 the wheel's inertia with its "
            "rollers"
            + (
                "; a bias common to every segment no interval from one run can see: where the vehicle has "
                "discrete rollers, free their kinematic factors too (--free with k_y,k_psi, or k_y from "
                "mecanum-jax calibrate in the vehicle file), which took m0's bias out on MuJoCo vehicles"
                if setup.options.kinematic_factors == "held"
                and not {"k_y", "k_psi"} & set(free)
                and float(transform.base.k_y) == 1.0
                else ""
            )
        )
    if form_report:
        warnings_.append(
            "the intervals also hold a model-form share, added in quadrature to the statistical one: how far "
            f"each estimate moved when the rollers' loss b_roller was freed ({shares}; b_roller came to "
            f"{form_report['b_roller']:.3g} N s/m), standing for that one cause of the mismatch the model has"
            + (" beyond it" if "b_roller" in fitted_free else "")
            + (
                ""
                if form_report["converged"]
                else "; the solve with b_roller free had not converged, so the shares may be short of it"
            )
        )
    inertial = [n for n in ("m0", "J1") if n in fitted_free]
    if form_report and form_report.get("estimates") == "b_roller free" and inertial:
        # Measured on 15 independent MuJoCo recordings (README): with b_roller free, m0 and J1
        # trade against each other (correlation -0.7 to -0.97) and sit further from the truth.
        them, they = ("them", "they") if len(inertial) > 1 else ("it", "it")
        warnings_.append(
            f"{' and '.join(inertial)} are those with b_roller free (roller_loss 'auto'); b_roller trades "
            f"against {them}: on 15 independent recordings of a roller-level MuJoCo vehicle {they} sat further "
            "from the truth than with b_roller held (the default, 'check'); take the inertial parameters from a "
            "default fit"
        )
    if quantised:
        warnings_.append(quantisation_note(*quantised, how=how))
    friction = [n for n in ("b", "tau_c") if n in fitted_free]
    if (model_mismatch or unfollowed) and friction:
        # With the rollers' loss free, b and tau_c came within a few percent of the axle's
        # own on the MuJoCo vehicle; what remains unmodelled is a smaller share.
        rollers = "b_roller" in fitted_free
        warnings_.append(
            f"{' and '.join(friction)}: where the model does not follow the data, the wheel friction "
            + (
                "may still take up losses the model does not have (contact slip, suspension; the rollers' "
                "rolling loss is b_roller): read it as the axle's loss plus those"
                if rollers
                else "also takes up losses the model does not have (roller hinges, contact slip, suspension): "
                "read it as the wheel-level loss that dissipates the same energy, not as the axle's alone"
            )
        )
    # Back to the parameters asked for: those held at a bound get the bound and a one-sided interval.
    order = {n: i for i, n in enumerate(fitted_free)}
    correlation = np.full((len(free), len(free)), np.nan)
    for a in free:
        for b_ in free:
            if a in order and b_ in order:
                correlation[free.index(a), free.index(b_)] = unc["correlation"][order[a], order[b_]]
    unc["correlation"] = correlation
    for name, rep in bound_report.items():
        if rep.get("astray"):
            unc["std"][name] = None
            unc["ci95"][name] = None
            warnings_.append(
                f"{name} ran towards zero, which no vehicle has: the fit went astray (a start far off, "
                "a unit that is wrong, or data the model cannot follow); no interval is reported"
            )
            continue
        unc["estimates"][name] = rep["bound"]
        unc["std"][name] = None
        unc["ci95"][name] = tuple(rep["ci95"])
        edge = rep["ci95"][1] if rep["bound"] == 0 else rep["ci95"][0]
        warnings_.append(
            f"{name} ran to its bound ({rep['bound']:g}): reported at the bound with a one-sided "
            f"95% interval to {edge:.3g}; the other parameters' intervals hold it there"
        )
    unc["at_bound"] = {n: rep for n, rep in bound_report.items() if not rep.get("astray")}
    unc["estimates"] = {n: unc["estimates"][n] for n in free}
    unc["std"] = {n: unc["std"][n] for n in free}
    unc["ci95"] = {n: unc["ci95"][n] for n in free}
    warnings_ += list(unc["unidentifiable"])
    imu_bias = None
    firsts = final.firsts()
    if data.uses_imu:
        states_std = state_std(state.blocks, s2)
        used = [i for i in range(3) if data.meas.imu.w[..., i].any()]  # a channel left out has only its prior
        bias, bias_std = SegmentState.unpack(final.xs).imu_bias, SegmentState.unpack(states_std).imu_bias
        assert bias is not None and bias_std is not None  # states of 13 entries where the IMU is fitted
        imu_bias = [
            {IMU_BIAS_NAMES[i]: {"value": float(bias[f, i]), "std": float(bias_std[f, i])} for i in used}
            for f in firsts
        ]
    fitted = transform.all_values(z)
    fixed = {n: fitted[n] for n in mj.PARAM_NAMES if n not in free}
    lasts = list(firsts[1:]) + [data.n_seg]
    return FitResult(
        free=free,
        fixed=fixed,
        residual_rms=residual_rms,
        sigma=dict(data.sigma),
        converged=final.converged,
        iterations=final.iterations,
        wall_time_s=time.perf_counter() - t_begin,
        cost=cost,
        initial_states=[np.asarray(final.xs[f]) for f in firsts],
        start_costs=start_costs,
        delay=delay_report,
        imu_bias=imu_bias,
        shooting="single" if all(d.n_seg == 1 for d in final.parts) else "multiple",
        segment_s=float(final.segment),
        whiteness=lag1,
        model_form=form_report,
        information_std=information_std,
        quantised_encoders=None
        if quantised is None
        else dict(zip(("lag1", "rounding_lag1", "count_rad"), (float(v) for v in quantised))),
        prediction=curve,
        streams=stream_table(setup.runs, final.rms, lag1, *streams),
        warnings=warnings_,
        decision="; ".join(d.text.rstrip(";") for d in decision),
        decisions=[d._asdict() for d in decision],
        segment_states=[np.asarray(final.xs[a:b]) for a, b in zip(firsts, lasts)],
        segment_t0=[float(d.t0) for d in final.parts],
        mounting=setup.mounting,
        **unc,
    )
