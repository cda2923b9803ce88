"""How a fit decides, as a sequence of stages over one fit state.

:func:`identification.fit.run.fit` runs :data:`AUTO` (or :data:`SINGLE` where single shooting
is asked for): each stage is a function ``FitState -> FitState`` that solves what it needs
(:mod:`identification.fit.stages`) and appends what it decided, and why, to
:attr:`FitState.decisions` as a :class:`Decision` record.  The command line, the JSON and
the HTML report render those records; a new stage is one function and one entry in the
sequence.

The stages of :data:`AUTO`, in order:

1. :func:`multiple_shooting_stage`: the runs cut into segments with free start states,
   from every start, re-weighted;
2. :func:`bounds_stage`: parameters that ran to a bound held there;
3. :func:`stream_stage`: a stream (encoders, gyro, accelerometer) that disagrees with the
   pose and the others left out;
4. :func:`prediction_stage`: the open-loop prediction error against horizon, and how long
   the model predicts within the noise;
5. :func:`kinematic_stage`: where it cannot predict the whole run, the rollers'
   kinematic factors freed, and kept free where the data support them;
6. :func:`model_form_stage`: where it still cannot, the rollers' loss freed once (the
   model-form share);
7. :func:`formulation_stage`: single shooting tried where the model predicts the whole
   run, else the segment length chosen;
8. :func:`robust_stage`: where the answer is segments because the model cannot follow
   the run beyond them, the robust intervals (the segment jackknife).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from .diagnostics import (
    NUMERICAL_FLOOR,
    STREAM_LABELS,
    encoder_count,
    explained_by_quantisation,
    mismatched,
    quantisation_lag1,
    whiteness,
)
from .problem import CHECKED_STREAMS, Transform
from .stages import (
    FitSetup,
    Stage,
    hold_bounds,
    log_progress,
    multiple_shooting,
    polish,
    prediction_curve,
    residual_variance,
    solve,
)
from .stages import single_shooting as solve_single_shooting
from .streams import (
    CHECKED,
    StreamCheck,
    disagrees,
    judge,
    known_fault,
    measured_and_predicted,
    pose_lag1,
    stated_noise,
    structured_others,
)

__all__ = [
    "Decision",
    "FitState",
    "AUTO",
    "SINGLE",
    "run_stages",
    "multiple_shooting_stage",
    "single_shooting_stage",
    "bounds_stage",
    "stream_stage",
    "prediction_stage",
    "kinematic_stage",
    "model_form_stage",
    "formulation_stage",
    "robust_stage",
    "DEFAULT_SEGMENT",
    "SEGMENT_CHOICES",
    "HORIZON_TOLERANCE",
    "SINGLE_SHOOTING_TOLERANCE",
    "KINEMATIC_TEST",
]

#: Segment length the multiple-shooting stage starts from [s] (shorter segments follow a
#: model that is not exact better; 1 s kept J0 within 5% on a roller-level MuJoCo vehicle
#: where 2 s did not).
DEFAULT_SEGMENT = 1.0
#: Segment lengths the automatic choice takes [s].
SEGMENT_CHOICES = (0.5, 1.0, 2.0, 4.0, 8.0)
#: The model predicts "within the noise" up to a horizon where its prediction error stays
#: below this factor of the noise level the segments leave (the error includes that noise:
#: 1.5x means the prediction adds at most 1.1x the noise in quadrature).
HORIZON_TOLERANCE = 1.5
#: Single shooting over the whole run is the answer only where every stream's residual RMS
#: is within this factor of the segments' (about 1 + 5 S / N on data the model made).
SINGLE_SHOOTING_TOLERANCE = 1.1


class Decision(NamedTuple):
    """One thing a fit decided: the ``stage`` that decided it and the sentence that says
    what and why (:attr:`identification.fit.run.FitResult.decisions`)."""

    stage: str
    text: str


@dataclasses.dataclass(frozen=True)
class FitState:
    """What the stages pass on (none changes it in place: each returns a changed copy).

    Attributes:
        setup: what is fitted (its transform frees the parameters not held at a bound).
        Z0: (starts, p) the starting points.
        segment: the segment length the first stage uses [s].
        free: the parameters asked for (with ``b_roller`` where ``roller_loss="auto"``
            freed it).
        stage: the current solution (None before the first stage).
        start_costs: each start's cost in the first stage.
        bound_report: parameters at a bound (:func:`identification.fit.stages.hold_bounds`).
        left_out: the streams left out of the fit ("phi", "gyro", "acc";
            :func:`stream_stage`).
        checks: what the consistency check found for each stream it tried
            (:class:`~identification.fit.streams.StreamCheck`).
        curve, good: the prediction curve and the horizon the model predicts within the
            noise over [s] (:func:`prediction_stage`).
        model_form: the model-form check's record (:attr:`identification.fit.run.FitResult.model_form`).
        unfollowed_s: where the answer is segments because the model cannot follow the run
            beyond them, how far it predicts within the noise [s] (:func:`robust_stage`;
            the intervals are then the robust ones).
        held_answer: with ``roller_loss="auto"``, ``(setup, stage, bound_report, free)``
            of the solution with ``b_roller`` held, for the envelope of the intervals.
        iterations: LM iterations over every stage.
        decisions: what was decided, in order.
        warnings: warnings that go before the result's own.
    """

    setup: FitSetup
    Z0: np.ndarray
    segment: float
    free: tuple[str, ...]
    stage: Stage | None = None
    start_costs: list[float] = dataclasses.field(default_factory=list)
    bound_report: dict = dataclasses.field(default_factory=dict)
    left_out: tuple[str, ...] = ()
    checks: tuple[StreamCheck, ...] = ()
    curve: dict | None = None
    good: float = 0.0
    model_form: dict | None = None
    held_answer: tuple | None = None
    unfollowed_s: float | None = None
    iterations: int = 0
    decisions: tuple[Decision, ...] = ()
    warnings: tuple[str, ...] = ()

    def decide(self, by: str, text: str, **changes) -> FitState:
        """A copy with ``changes`` and the decision ``text`` of stage ``by`` appended."""
        return dataclasses.replace(self, decisions=self.decisions + (Decision(by, text),), **changes)

    def solved(self, stage: Stage, **changes) -> FitState:
        """A copy whose solution is ``stage``, its iterations counted."""
        return dataclasses.replace(self, stage=stage, iterations=self.iterations + stage.iterations, **changes)


def run_stages(state: FitState, stages: tuple[Callable[[FitState], FitState], ...]) -> FitState:
    """``state`` through every stage in turn."""
    for stage in stages:
        state = stage(state)
    return state


def multiple_shooting_stage(state: FitState) -> FitState:
    """Segments of ``state.segment`` with free start states, from every start
    (:func:`identification.fit.stages.multiple_shooting`)."""
    ms, start_costs = multiple_shooting(state.setup, state.Z0, state.segment)
    return state.solved(ms, start_costs=start_costs)


def single_shooting_stage(state: FitState) -> FitState:
    """Single shooting over each whole run from the start, as asked (``shooting="single"``)."""
    ss, start_costs = solve_single_shooting(state.setup, state.Z0, state.segment)
    state = state.solved(ss, start_costs=start_costs)
    return state.decide("single shooting", "single shooting over each whole run, as asked (shooting='single')")


def bounds_stage(state: FitState) -> FitState:
    """Parameters that ran to a bound held there, the rest solved again
    (:func:`identification.fit.stages.hold_bounds`)."""
    assert state.stage is not None
    setup, held, report = hold_bounds(state.setup, state.stage)
    more = held.iterations if held is not state.stage else 0
    return dataclasses.replace(state, setup=setup, stage=held, bound_report=report, iterations=state.iterations + more)


def stream_stage(state: FitState) -> FitState:
    """Every stream but the pose checked against the others (:mod:`identification.fit.streams`).

    A stream whose residuals are structured (model mismatch its quantisation does not
    explain, :func:`quantised_encoders`) is tried out of the fit: the segments are solved
    again without it.  It is left out where :func:`~identification.fit.streams.judge` says so
    (every other stream is then fitted within its noise, or the pose follows the model
    better), unless ``keep`` names it; the later stages, the formulation's choice among
    them, then see only the streams left in.  The furthest off its stated noise is tried first; one
    left out gives those kept before another turn.  Each try records a
    :class:`~identification.fit.streams.StreamCheck`, with the known fault its readings
    show where one explains them (:func:`~identification.fit.streams.known_fault`)."""
    setup = state.setup
    forced = {CHECKED_STREAMS[n] for n in setup.options.keep}
    kept: set[str] = set()
    while True:
        ms = state.stage
        assert ms is not None
        lag1 = whiteness(ms.r, ms.data)
        explained = _quantisation_explains(setup, ms, lag1)
        suspects = [
            k
            for k in mismatched(lag1, ms.rms)
            if k in CHECKED and k not in state.left_out and k not in kept and not explained(k, lag1[k])
        ]
        if not suspects:
            return _pose_check(state, lag1)
        key = max(suspects, key=lambda k: _severity(setup, ms, lag1, k))
        left_out = state.left_out + (key,)
        data, parts = setup.layout(ms.segment, left_out)
        data = data.with_sigma(ms.data.sigma)
        parts = [d.with_sigma(ms.data.sigma) for d in parts]
        trial = polish(
            setup,
            ms.z,
            ms.xs[:, : data.state_size],
            data,
            parts,
            ms.segment,
            f"multiple shooting ({STREAM_LABELS[key]} left out)",
        )
        state = dataclasses.replace(state, iterations=state.iterations + trial.iterations)
        after = whiteness(trial.r, trial.data)
        explained_after = _quantisation_explains(setup, trial, after)
        others = structured_others(key, after, trial.rms, explained_after)
        reason = judge(others, lag1, after)
        rms_without, fault = _without_evidence(setup, ms, trial, key)
        check = StreamCheck(
            stream=key,
            left_out=bool(reason) and key not in forced,
            forced=key in forced,
            rms=float(ms.rms[key]),
            lag1=float(lag1[key]),
            stated=stated_noise(setup.runs, key),
            rms_without=rms_without,
            pose_lag1=(pose_lag1(lag1), pose_lag1(after)),
            others=others,
            reason=reason,
            fault=fault,
        )
        state = dataclasses.replace(state, checks=state.checks + (check,))
        if not check.left_out:
            kept.add(key)
            if check.forced and reason:
                state = state.decide(
                    "streams",
                    f"the {check.label} {disagrees(key)} with the other streams ({reason}) but is kept, as asked;",
                    warnings=state.warnings + (check.warning(),),
                )
            continue
        kept = set()  # with this one out, those kept before get another turn
        state = state.decide(
            "streams",
            f"the {check.label} {disagrees(key)} with the other streams (lag-1 {check.lag1:.2f}; {reason}): "
            "it is left out of the fit;",
            stage=trial,
            left_out=left_out,
            warnings=state.warnings + (check.warning(),),
        )


def _severity(setup: FitSetup, stage: Stage, lag1: dict[str, float], key: str) -> tuple[float, float]:
    """How far stream ``key`` is off, to try the worst first: its residual RMS over the
    noise the recording states for it (1 where it states none), then its lag-1."""
    stated = stated_noise(setup.runs, key)
    return (stage.rms[key] / stated if stated else 1.0, lag1[key])


#: How the warning about a pose that alone is structured begins (:func:`_pose_check`).
POSE_NOTE = "the pose disagrees with the other streams"


def _pose_check(state: FitState, lag1: dict[str, float]) -> FitState:
    """Where the pose alone is structured while every other stream is fitted within its
    noise, the pose is the likely faulty stream: it is the reference, so the fit says so
    (it cannot leave it out)."""
    ms = state.stage
    assert ms is not None
    structured = mismatched(lag1, ms.rms)
    pose = [k for k in ("xy", "psi") if k in structured]
    others = [k for k in lag1 if k not in ("xy", "psi")]
    if not pose or not others or any(k in structured for k in others):
        return state
    note = (
        f"{POSE_NOTE}: its residuals are structured (lag-1 "
        f"{', '.join(f'{STREAM_LABELS[k]} {lag1[k]:.2f}' for k in pose)}) while the "
        f"{', '.join(STREAM_LABELS[k] for k in others)} are fitted within their noise. The pose is the fit's "
        "reference, so it is not left out, and the estimates are not to be trusted until it is mended. Usual "
        "causes: a motion-capture body whose frame is turned against the vehicle's axes (a constant heading "
        "offset), a pose of a point other than the stated one (pose_x, pose_y in the vehicle file), a pose "
        "topic of another body"
    )
    return state.decide(
        "streams",
        "the pose is structured while every other stream is fitted within its noise;",
        warnings=state.warnings + (note,),
    )


def _quantisation_explains(setup: FitSetup, stage: Stage, lag1: dict) -> Callable[[str, float], bool]:
    """``explained(key, lag1)``: whether a stream's correlation is its quantisation's (the
    encoders' exception, :func:`quantised_encoders`) at ``stage``."""
    quantised = quantised_encoders(setup, stage, lag1)
    return lambda key, _lag1: key == "phi" and quantised is not None


def _without_evidence(setup: FitSetup, ms: Stage, trial: Stage, key: str) -> tuple[float | None, str | None]:
    """Stream ``key``'s residual RMS [SI] where the fit leaves it out (``trial``; ``ms``
    fitted it), and the known fault its readings show against that prediction: one
    residual evaluation of ``trial``'s solution with the stream back in (a solve of no
    steps, the same program as the stages')."""
    data = ms.data.with_sigma({**trial.data.sigma, key: ms.data.sigma[key]})
    xs = np.concatenate([trial.xs, ms.xs[:, trial.xs.shape[1] :]], axis=1)
    _, _, r = solve(setup, trial.z[None], xs[None], data, 0, False, "")
    measured, predicted, w = measured_and_predicted(key, np.asarray(r[0]), data)
    rms = float(np.sqrt(np.sum(((predicted - measured) * w) ** 2) / max(np.sum(w), 1.0)))
    return rms, known_fault(key, measured, predicted, w)


def quantised_encoders(setup: FitSetup, stage: Stage, lag1: dict | None = None) -> tuple[float, float, float] | None:
    """``(lag-1, the lag-1 quantisation alone makes, one count [rad])`` where the encoders'
    residuals are correlated and their quantisation explains it
    (:func:`~identification.fit.diagnostics.explained_by_quantisation`: a slowly turning wheel,
    residuals at a count's level); None otherwise, or where the count is not known (the
    runs do not agree on one, or neither state it nor read in whole counts).  ``lag1``:
    the stage's :func:`~identification.fit.diagnostics.whiteness`, where the caller has it."""
    if "phi" not in stage.rms:
        return None
    counts = {encoder_count(run) for run in setup.runs}
    count = counts.pop() if len(counts) == 1 else None
    if count is None:
        return None
    r = float((whiteness(stage.r, stage.data) if lag1 is None else lag1)["phi"])
    if "phi" not in mismatched({"phi": r}, stage.rms):
        return None
    expected = quantisation_lag1(stage.r, stage.data, count)
    return (r, expected, count) if explained_by_quantisation(r, stage.rms["phi"], expected, count) else None


def predicts_within_noise(curve: dict, noise: dict[str, float]) -> float:
    """The longest horizon up to which every bin of ``curve`` is within
    :data:`HORIZON_TOLERANCE` of the noise (0 if not even the first)."""
    good = 0.0
    for h, exy, epsi in zip(curve["horizon_s"], curve["pose_xy_m"], curve["pose_psi_rad"]):
        if exy is None:
            continue
        if exy > HORIZON_TOLERANCE * max(noise["xy"], NUMERICAL_FLOOR["xy"]) or epsi > HORIZON_TOLERANCE * max(
            noise["psi"], NUMERICAL_FLOOR["psi"]
        ):
            break
        good = h
    return good


def prediction_stage(state: FitState) -> FitState:
    """The open-loop prediction error against horizon
    (:func:`identification.fit.stages.prediction_curve`) and the longest horizon the model
    predicts within the noise over (:func:`predicts_within_noise`)."""
    assert state.stage is not None
    curve = prediction_curve(state.setup, state.stage)
    return dataclasses.replace(state, curve=curve, good=predicts_within_noise(curve, state.stage.rms))


def _whole_run(state: FitState) -> bool:
    """Whether the model predicts within the noise over the curve's longest horizon."""
    assert state.curve is not None
    return state.good >= state.curve["horizon_s"][-1]


#: The rollers' kinematic factors stay free only where freeing them lowers the cost (the
#: sum of the squared residuals over their noise levels, per its residual variance) by more
#: than this: the chi-squared quantile of 2 degrees of freedom at 1e-3, so that a likelihood-
#: ratio test passes a vehicle whose factors are 1 999 times in 1000.
KINEMATIC_TEST = 13.8


def kinematic_stage(state: FitState) -> FitState:
    """Where the model cannot predict the whole run, the rollers' kinematic factors
    ``k_y`` and ``k_psi`` (those not free and still at 1; ``kinematic_factors="auto"``)
    freed and the segments solved again from the answer.

    A wheel with discrete rollers rolls with effective radii that differ along and across
    it, and its generalised forces scale with them (:func:`mecanum_jax.generalized_forces`):
    held at 1, m0 came out 0.4-0.5% low on two MuJoCo vehicles, a pull common to every
    segment that no interval from one run sees; free, +0.1%.  They stay free where the
    data support them: the cost falls by more than :data:`KINEMATIC_TEST` (a
    likelihood-ratio test), the solve converges, and nothing runs astray (J1 towards zero,
    as m0 takes up its apparent mass on a recording that does not tell them apart).
    Otherwise they are held at 1, and the decision says why.  Kept free, encoders left
    out before are tried again (:func:`_encoders_back`), and the warning that the pose
    alone is structured is withdrawn where the pose is now white."""
    setup, ms = state.setup, state.stage
    assert ms is not None and state.curve is not None
    t = setup.transform
    names = tuple(n for n in ("k_y", "k_psi") if n not in t.free and float(getattr(t.base, n)) == 1.0)
    if setup.options.kinematic_factors == "held" or ms.single or not names or _whole_run(state):
        return state
    label = "multiple shooting (rollers' kinematic factors free)"
    wider, freed_held, bounds, iterations = free_more(setup, ms, names, label, {})
    state = dataclasses.replace(state, iterations=state.iterations + iterations)
    # The freed solution's cost at the answer's noise levels (polish re-weights), against the answer's.
    at_answer, _, _ = solve(wider, freed_held.z[None], freed_held.xs[None], ms.data, 0, False, "")
    s2 = residual_variance(ms.r, ms.data, float(ms.state.cost[0]), len(t.free))
    drop = (float(ms.state.cost[0]) - float(at_answer.cost[0])) / s2
    values = wider.transform.values(freed_held.z)
    factors = ", ".join(f"{n} {values[n]:.4g}" for n in names if n in values)
    astray = [n for n, rep in bounds.items() if rep.get("astray")]
    what = (
        f"the model cannot follow the whole run ({state.good:g} s within the noise), so the rollers' "
        f"kinematic factors were freed ({factors})"
    )
    if astray or not freed_held.converged or drop <= KINEMATIC_TEST:
        why = (
            f"{', '.join(astray)} then ran towards zero"
            if astray
            else "that solve did not converge"
            if not freed_held.converged
            else f"they lower the cost by {drop:.3g} only, within what a vehicle whose factors are 1 gives"
        )
        return state.decide("kinematic", f"{what}: {why}, so they are held at 1;")
    state = state.decide(
        "kinematic",
        f"{what}: they lower the cost by {drop:.3g} (a vehicle whose factors are 1 gives more than "
        f"{KINEMATIC_TEST:g} once in 1000), so they stay free;",
        setup=wider,
        stage=freed_held,
        bound_report={**state.bound_report, **bounds},
        free=state.free + tuple(n for n in names if n in values),
    )
    if "phi" in state.left_out:
        state = _encoders_back(state)
    final = state.stage
    assert final is not None
    if not any(k in ("xy", "psi") for k in mismatched(whiteness(final.r, final.data), final.rms)):
        # A structured pose the stream check put down to the pose itself was the factors'.
        state = dataclasses.replace(state, warnings=tuple(w for w in state.warnings if not w.startswith(POSE_NOTE)))
    curve = prediction_curve(state.setup, final)
    return dataclasses.replace(state, curve=curve, good=predicts_within_noise(curve, final.rms))


def _encoders_back(state: FitState) -> FitState:
    """Encoders left out before the kinematic factors were freed, tried in the fit again:
    the factors are in their constraint, so what made them disagree may have been those.
    They are back where, with them, every stream is fitted white (no model mismatch,
    :func:`~identification.fit.diagnostics.mismatched`); else they stay out."""
    setup, ms = state.setup, state.stage
    assert ms is not None
    left_out = tuple(k for k in state.left_out if k != "phi")
    data, parts = setup.layout(ms.segment, left_out)
    data = data.with_sigma(ms.data.sigma)
    parts = [d.with_sigma(ms.data.sigma) for d in parts]
    if data.state_size != ms.xs.shape[1]:
        return state
    trial = polish(setup, ms.z, ms.xs, data, parts, ms.segment, "multiple shooting (wheel encoders back in)")
    state = dataclasses.replace(state, iterations=state.iterations + trial.iterations)
    after = whiteness(trial.r, trial.data)
    if not trial.converged or mismatched(after, trial.rms):
        return state
    dropped = [c.warning() for c in state.checks if c.stream == "phi" and c.left_out]
    return state.decide(
        "streams",
        f"with the rollers' kinematic factors free the wheel encoders agree with the pose (lag-1 "
        f"{after['phi']:.2f}, RMS {trial.rms['phi'] * 1e3:.3g} mrad): they are back in the fit;",
        stage=trial,
        left_out=left_out,
        checks=tuple(c for c in state.checks if c.stream != "phi"),
        warnings=tuple(w for w in state.warnings if w not in dropped),
    )


def model_form_stage(state: FitState) -> FitState:
    """Where the model cannot predict the whole run and ``b_roller`` is not free, the
    segments solved again with the rollers' rolling loss free (:func:`free_more`):
    how far each estimate moves is its model-form share.  With ``roller_loss="auto"`` the
    solution with it free becomes the answer (the held one kept for the envelope)."""
    setup, ms = state.setup, state.stage
    o = setup.options
    assert ms is not None and state.curve is not None
    if o.roller_loss == "held" or "b_roller" in state.free or _whole_run(state):
        return state
    before = setup.transform.values(ms.z)
    # (b_roller against m0, J1 and b is a shallow valley LM may still be descending at the
    # budget: polish gives it a second round.)
    wider, freed, freed_bounds, more = free_more(
        setup, ms, ("b_roller",), "multiple shooting (rollers' loss free)", state.bound_report
    )
    after = wider.transform.values(freed.z)
    model_form = {
        "change": "b_roller freed",
        "b_roller": float(after.get("b_roller", 0.0)),
        "estimates": "b_roller free" if o.roller_loss == "auto" else "b_roller held",
        "shift": {n: float(after[n] - before[n]) for n in before if n in after},
        "converged": bool(freed.converged),
    }
    roller = "it ran to zero: held there" if "b_roller" in freed_bounds else f"{after['b_roller']:.3g} N s/m"
    state = dataclasses.replace(state, model_form=model_form, iterations=state.iterations + more)
    if o.roller_loss != "auto":
        return state.decide(
            "model form",
            f"the model cannot follow the whole run ({state.good:g} s within the noise), so the segments "
            f"were also solved with the rollers' rolling loss b_roller free ({roller}), as a check: "
            "the estimates are those with it held, and how far each moved is in its interval;",
        )
    curve = prediction_curve(wider, freed)
    return state.decide(
        "model form",
        f"the model cannot follow the whole run ({state.good:g} s within the noise), so the rollers' "
        f"rolling loss b_roller is freed ({roller}) and the segments solved again;",
        held_answer=(setup, ms, state.bound_report, state.free),
        setup=wider,
        stage=freed,
        bound_report=freed_bounds,
        free=state.free + ("b_roller",),
        curve=curve,
        good=predicts_within_noise(curve, freed.rms),
    )


def free_more(setup: FitSetup, ms: Stage, names: tuple[str, ...], label: str, bound_report: dict):
    """Free ``names`` as well (each from z = 0: its value, or its typical scale where that
    is 0) and solve ``ms``'s segments again from their solution, its streams and noise
    levels (polish gives a solve still descending at its budget a second round); their
    bounds judged as the others' were.  Returns ``(setup, stage, bound_report,
    iterations)`` with them free."""
    t = setup.transform
    # Those already held at a bound stay out of the free set (and in the report).
    wider = dataclasses.replace(setup, transform=Transform(t.base, t.free + names))
    z = np.concatenate([np.asarray(ms.z, float), np.zeros(len(names))])
    stage = polish(wider, z, ms.xs, ms.data, ms.parts, ms.segment, label)
    wider, held, bounds = hold_bounds(wider, stage)
    iterations = stage.iterations + (held.iterations if held is not stage else 0)
    return wider, held, {**bound_report, **bounds}, iterations


def formulation_stage(state: FitState) -> FitState:
    """Which formulation is the answer.  Where the model predicts within the noise over
    the whole curve (and ``shooting="auto"``), single shooting over each whole run is
    tried from the segments' solution (:func:`_single_or_segments`).  Otherwise the
    segments are, refitted at the longest of :data:`SEGMENT_CHOICES` the model predicts
    over (where no segment length was given).  Longer segments determine the parameters
    better, and a model that is right then predicts further: where the refitted one does,
    the choice is made again from its prediction curve, up to single shooting."""
    setup, ms = state.setup, state.stage
    o = setup.options
    assert ms is not None and state.curve is not None
    curve = state.curve
    log_progress(
        o.progress,
        "  prediction error: "
        + ", ".join(
            f"{h:g} s {e * 1e3:.2f} mm" for h, e in zip(curve["horizon_s"], curve["pose_xy_m"]) if e is not None
        )
        + f" (noise {ms.rms['xy'] * 1e3:.2f} mm)",
    )
    first = ms.segment
    while True:
        ms = state.stage
        assert ms is not None
        if o.shooting == "auto" and _whole_run(state):
            return _single_or_segments(state)
        good = state.good
        choice = max([c for c in SEGMENT_CHOICES if c <= max(good, SEGMENT_CHOICES[0])])
        reason = (
            f"the fitted model predicts within the noise for {good:g} s only"
            if not _whole_run(state)
            else "multiple shooting asked (shooting='multiple')"
        )
        answer = f"{reason}: segments of {{:g}} s with free start states are the answer"
        if o.segment is not None or abs(choice - ms.segment) < 1e-9 or (ms.segment != first and choice < ms.segment):
            return state.decide("formulation", answer.format(ms.segment))
        final, _ = multiple_shooting(setup, ms.z[None], choice, left_out=state.left_out)
        state = dataclasses.replace(state, iterations=state.iterations + final.iterations)
        if o.shooting != "auto" or choice < ms.segment:
            return state.decide("formulation", answer.format(final.segment), stage=final)
        curve = prediction_curve(setup, final)
        further = predicts_within_noise(curve, final.rms)
        if further <= good:
            return state.decide("formulation", answer.format(final.segment), stage=final)
        state = state.decide(
            "formulation",
            f"{reason} from {ms.segment:g} s segments; refitted with {choice:g} s segments, whose parameters are "
            f"better determined, it predicts within the noise over {further:g} s;",
            stage=final,
            curve=curve,
            good=further,
        )


def _single_or_segments(state: FitState) -> FitState:
    """Single shooting over each whole run, from the segments' solution: the answer only
    if every stream's residual RMS is within :data:`SINGLE_SHOOTING_TOLERANCE` of the
    segments' (else the segments are).  Where it is, a model-form check made on the
    shorter segments (``roller_loss="check"``) is dropped: the model follows the run."""
    setup, ms = state.setup, state.stage
    assert ms is not None
    # A mass or inertia the segments ran towards zero (astray) starts single shooting
    # from its starting value again: in log coordinates it could not climb back.
    astray = [setup.transform.free.index(n) for n, rep in state.bound_report.items() if rep.get("astray")]
    z_single = np.array(ms.z, float)
    z_single[astray] = 0.0
    ss, _ = solve_single_shooting(
        setup, z_single[None], state.segment, x1=ms.xs[ms.firsts()], left_out=state.left_out, sigma=ms.data.sigma
    )
    state = dataclasses.replace(state, iterations=state.iterations + ss.iterations)
    worse = {k: ss.rms[k] / max(ms.rms[k], NUMERICAL_FLOOR[k]) for k in ms.rms if k in ss.rms}
    if ss.converged and all(v <= SINGLE_SHOOTING_TOLERANCE for v in worse.values()):
        # Its own bounds: those the segments held stay held; the rest are judged again here.
        setup, final, ss_bounds = hold_bounds(setup, ss)
        bounds = {**{n: r for n, r in state.bound_report.items() if not r.get("astray")}, **ss_bounds}
        dropped = {}
        if state.model_form is not None and state.model_form.get("estimates") == "b_roller held":
            dropped = {"model_form": None, "held_answer": None}
        return state.decide(
            "formulation",
            f"the model predicts within the noise over {state.good:g} s, and single shooting over "
            f"each whole run fits every stream as well as the {ms.segment:g} s segments "
            f"(RMS ratios {', '.join(f'{k} {v:.3f}' for k, v in worse.items())})"
            + ("; the shorter segments' model-form check is dropped, as the model follows the run" if dropped else ""),
            setup=setup,
            stage=final,
            bound_report=bounds,
            iterations=state.iterations + (final.iterations if final is not ss else 0),
            **dropped,
        )
    bad = ", ".join(f"{STREAM_LABELS[k]} {v:.2f}x" for k, v in worse.items() if v > SINGLE_SHOOTING_TOLERANCE)
    return state.decide(
        "formulation",
        "single shooting over the whole run was tried and rejected: "
        + (f"its residuals exceed the segments' ({bad})" if bad else "it did not converge")
        + f"; the {ms.segment:g} s segments are the answer",
    )


def robust_stage(state: FitState) -> FitState:
    """Where the answer is segments because the model cannot follow the run beyond them,
    the intervals are the robust ones: the delete-one-segment jackknife
    (:func:`identification.fit.uncertainty.segment_jackknife`) in place of the information.

    Residuals can be white at the segments' length while the model is wrong beyond it
    (the free start states absorb the rest), and then the information gives the intervals
    of a correct model.  What the model cannot follow still pulls each segment its own
    way: the segments' estimates scatter more than the noise makes them, and the
    jackknife measures that scatter (on 16 roller-level MuJoCo recordings 1.4 to 12 times
    the information's standard error, median about 5, where the information's intervals
    held m0 once).  The rule reads only what the fit has: its prediction curve
    says whether the model follows the run."""
    ms = state.stage
    assert ms is not None and state.curve is not None
    if ms.single or _whole_run(state):
        return state
    return state.decide(
        "intervals",
        f"the model cannot follow the run beyond {state.good:g} s, so the intervals are the robust ones "
        f"(the jackknife over the {ms.data.n_seg} segments), not the information's",
        unfollowed_s=float(state.good),
    )


#: The stages of ``shooting="single"``.
SINGLE = (single_shooting_stage, bounds_stage)
#: The stages of ``shooting="auto"`` and ``"multiple"`` (the module docstring says what each does).
AUTO = (
    multiple_shooting_stage,
    bounds_stage,
    stream_stage,
    prediction_stage,
    kinematic_stage,
    model_form_stage,
    formulation_stage,
    robust_stage,
)
