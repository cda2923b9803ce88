"""How a fit decides, as a sequence of stages over one fit state.

:func:`identification.fit.fit` runs :data:`AUTO` (or :data:`SINGLE` where single shooting
is asked for): each stage is a function ``FitState -> FitState`` that solves what it needs
(:mod:`identification.stages`) and appends what it decided, and why, to
:attr:`FitState.decisions` as a :class:`Decision` record.  The command line, the JSON and
the HTML report render those records; a new stage is one function and one entry in the
sequence.

The stages of :data:`AUTO`, in order:

1. :func:`multiple_shooting_stage`: the runs cut into segments with free start states,
   from every start, re-weighted;
2. :func:`bounds_stage`: parameters that ran to a bound held there;
3. :func:`encoder_stage`: encoders that disagree with the pose left out;
4. :func:`prediction_stage`: the open-loop prediction error against horizon, and how long
   the model predicts within the noise;
5. :func:`model_form_stage`: where it cannot predict the whole run, the rollers' loss
   freed once (the model-form share);
6. :func:`formulation_stage`: single shooting tried where the model predicts the whole
   run, else the segment length chosen.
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
from .problem import Transform
from .stages import FitSetup, Stage, hold_bounds, log_progress, multiple_shooting, polish, prediction_curve
from .stages import single_shooting as solve_single_shooting

__all__ = [
    "Decision",
    "FitState",
    "AUTO",
    "SINGLE",
    "run_stages",
    "multiple_shooting_stage",
    "single_shooting_stage",
    "bounds_stage",
    "encoder_stage",
    "prediction_stage",
    "model_form_stage",
    "formulation_stage",
    "DEFAULT_SEGMENT",
    "SEGMENT_CHOICES",
    "HORIZON_TOLERANCE",
    "SINGLE_SHOOTING_TOLERANCE",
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
    what and why (:attr:`identification.fit.FitResult.decisions`)."""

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
        bound_report: parameters at a bound (:func:`identification.stages.hold_bounds`).
        encoders: whether the encoders are fitted.
        curve, good: the prediction curve and the horizon the model predicts within the
            noise over [s] (:func:`prediction_stage`).
        model_form: the model-form check's record (:attr:`identification.fit.FitResult.model_form`).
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
    encoders: bool = True
    curve: dict | None = None
    good: float = 0.0
    model_form: dict | None = None
    held_answer: tuple | None = None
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
    (:func:`identification.stages.multiple_shooting`)."""
    ms, start_costs = multiple_shooting(state.setup, state.Z0, state.segment)
    return state.solved(ms, start_costs=start_costs)


def single_shooting_stage(state: FitState) -> FitState:
    """Single shooting over each whole run from the start, as asked (``shooting="single"``)."""
    ss, start_costs = solve_single_shooting(state.setup, state.Z0, state.segment)
    state = state.solved(ss, start_costs=start_costs)
    return state.decide("single shooting", "single shooting over each whole run, as asked (shooting='single')")


def bounds_stage(state: FitState) -> FitState:
    """Parameters that ran to a bound held there, the rest solved again
    (:func:`identification.stages.hold_bounds`)."""
    assert state.stage is not None
    setup, held, report = hold_bounds(state.setup, state.stage)
    more = held.iterations if held is not state.stage else 0
    return dataclasses.replace(state, setup=setup, stage=held, bound_report=report, iterations=state.iterations + more)


def encoder_stage(state: FitState) -> FitState:
    """The encoders see the motion only through the constraints (2.13)-(2.16); where they
    disagree with the pose (discrete rollers, slip, a radius that is off), they pull the
    parameters by that kinematic error.  Where their residuals show model mismatch (and
    their quantisation does not explain it), the stage is solved again without them, and
    that is kept if the pose then follows the model better."""
    setup, ms = state.setup, state.stage
    assert ms is not None
    lag1 = whiteness(ms.r, ms.data)
    if "phi" not in mismatched(lag1, ms.rms) or quantised_encoders(setup, ms, lag1):
        return state
    trial = polish(
        setup,
        ms.z,
        ms.xs,
        ms.data.without_encoders(),
        [d.without_encoders() for d in ms.parts],
        ms.segment,
        "multiple shooting (encoders left out)",
    )
    state = dataclasses.replace(state, iterations=state.iterations + trial.iterations)
    pose_before = max(lag1.get("xy", 0.0), lag1.get("psi", 0.0))
    after = whiteness(trial.r, trial.data)
    pose_after = max(after.get("xy", 0.0), after.get("psi", 0.0))
    if pose_after >= pose_before:
        return state
    decision = (
        f"the wheel encoders disagree with the pose through the constraints (residual RMS "
        f"{ms.rms['phi'] * 1e3:.3g} mrad, lag-1 autocorrelation {lag1['phi']:.2f}) and the pose follows "
        f"the model better without them (pose lag-1 {pose_before:.2f} -> {pose_after:.2f}): they are left "
        f"out of the dynamics fit (check R and the lever arms with mecanum-jax calibrate);"
    )
    note = (
        f"The wheel encoders were left out of the fit: through the constraints they "
        f"disagree with the pose (residual RMS {ms.rms['phi'] * 1e3:.3g} mrad, lag-1 "
        f"autocorrelation {lag1['phi']:.2f}). Usual causes: discrete rollers or tyre "
        f"compliance, wheel slip, a wheel radius or lever arm that is off (run "
        f"mecanum-jax calibrate)."
    )
    return state.decide("encoders", decision, stage=trial, encoders=False, warnings=state.warnings + (note,))


def quantised_encoders(setup: FitSetup, stage: Stage, lag1: dict | None = None) -> tuple[float, float, float] | None:
    """``(lag-1, the lag-1 quantisation alone makes, one count [rad])`` where the encoders'
    residuals are correlated and their quantisation explains it
    (:func:`~identification.diagnostics.explained_by_quantisation`: a slowly turning wheel,
    residuals at a count's level); None otherwise, or where the count is not known (the
    runs do not agree on one, or neither state it nor read in whole counts).  ``lag1``:
    the stage's :func:`~identification.diagnostics.whiteness`, where the caller has it."""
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
    (:func:`identification.stages.prediction_curve`) and the longest horizon the model
    predicts within the noise over (:func:`predicts_within_noise`)."""
    assert state.stage is not None
    curve = prediction_curve(state.setup, state.stage)
    return dataclasses.replace(state, curve=curve, good=predicts_within_noise(curve, state.stage.rms))


def _whole_run(state: FitState) -> bool:
    """Whether the model predicts within the noise over the curve's longest horizon."""
    assert state.curve is not None
    return state.good >= state.curve["horizon_s"][-1]


def model_form_stage(state: FitState) -> FitState:
    """Where the model cannot predict the whole run and ``b_roller`` is not free, the
    segments solved again with the rollers' rolling loss free (:func:`free_roller_loss`):
    how far each estimate moves is its model-form share.  With ``roller_loss="auto"`` the
    solution with it free becomes the answer (the held one kept for the envelope)."""
    setup, ms = state.setup, state.stage
    o = setup.options
    assert ms is not None and state.curve is not None
    if o.roller_loss == "held" or "b_roller" in state.free or _whole_run(state):
        return state
    before = setup.transform.values(ms.z)
    wider, freed, freed_bounds, more = free_roller_loss(setup, ms, state.bound_report)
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


def free_roller_loss(setup: FitSetup, ms: Stage, bound_report: dict):
    """Free ``b_roller`` (from its typical scale) and solve ``ms``'s segments again from
    their solution, its streams and noise levels (with twice the iteration budget where
    the first round does not converge); its bounds judged as the others' were.
    Returns ``(setup, stage, bound_report, iterations)`` with it free."""
    t = setup.transform
    # Those already held at a bound stay out of the free set (and in the report).
    wider = dataclasses.replace(setup, transform=Transform(t.base, t.free + ("b_roller",)))
    z = np.concatenate([np.asarray(ms.z, float), [0.0]])
    stage = polish(wider, z, ms.xs, ms.data, ms.parts, ms.segment, "multiple shooting (rollers' loss free)")
    if not stage.converged:
        # The new direction opens a shallow valley (b_roller against m0, J1 and b) that LM
        # may still be descending at the stage's budget (1 of 15 MuJoCo recordings): one
        # more round from where it got to, so this stage has twice the budget.
        more = polish(wider, stage.z, stage.xs, stage.data, stage.parts, ms.segment, "multiple shooting (continued)")
        stage = dataclasses.replace(more, iterations=stage.iterations + more.iterations)
    wider, held, roller_bounds = hold_bounds(wider, stage)
    iterations = stage.iterations + (held.iterations if held is not stage else 0)
    return wider, held, {**bound_report, **roller_bounds}, iterations


def formulation_stage(state: FitState) -> FitState:
    """Which formulation is the answer.  Where the model predicts within the noise over
    the whole curve (and ``shooting="auto"``), single shooting over each whole run is
    tried from the segments' solution, and it is the answer only if every stream's
    residual RMS is within :data:`SINGLE_SHOOTING_TOLERANCE` of the segments'.  Otherwise
    the segments are, refitted at the longest of :data:`SEGMENT_CHOICES` the model
    predicts over (where no segment length was given)."""
    setup, ms = state.setup, state.stage
    o = setup.options
    assert ms is not None and state.curve is not None
    curve, good, seg0 = state.curve, state.good, state.segment
    log_progress(
        o.progress,
        "  prediction error: "
        + ", ".join(
            f"{h:g} s {e * 1e3:.2f} mm" for h, e in zip(curve["horizon_s"], curve["pose_xy_m"]) if e is not None
        )
        + f" (noise {ms.rms['xy'] * 1e3:.2f} mm)",
    )
    if o.shooting == "auto" and _whole_run(state):
        # A mass or inertia the segments ran towards zero (astray) starts single shooting
        # from its starting value again: in log coordinates it could not climb back.
        astray = [setup.transform.free.index(n) for n, rep in state.bound_report.items() if rep.get("astray")]
        z_single = np.array(ms.z, float)
        z_single[astray] = 0.0
        ss, _ = solve_single_shooting(
            setup, z_single[None], seg0, x1=ms.xs[ms.firsts()], encoders=state.encoders, sigma=ms.data.sigma
        )
        state = dataclasses.replace(state, iterations=state.iterations + ss.iterations)
        worse = {k: ss.rms[k] / max(ms.rms[k], NUMERICAL_FLOOR[k]) for k in ms.rms if k in ss.rms}
        if ss.converged and all(v <= SINGLE_SHOOTING_TOLERANCE for v in worse.values()):
            # Its own bounds: those the segments held stay held; the rest are judged again here.
            setup, final, ss_bounds = hold_bounds(setup, ss)
            bounds = {**{n: r for n, r in state.bound_report.items() if not r.get("astray")}, **ss_bounds}
            return state.decide(
                "formulation",
                f"the model predicts within the noise over {good:g} s, and single shooting over "
                f"each whole run fits every stream as well as the {seg0:g} s segments "
                f"(RMS ratios {', '.join(f'{k} {v:.3f}' for k, v in worse.items())})",
                setup=setup,
                stage=final,
                bound_report=bounds,
                iterations=state.iterations + (final.iterations if final is not ss else 0),
            )
        bad = ", ".join(f"{STREAM_LABELS[k]} {v:.2f}x" for k, v in worse.items() if v > SINGLE_SHOOTING_TOLERANCE)
        return state.decide(
            "formulation",
            "single shooting over the whole run was tried and rejected: "
            + (f"its residuals exceed the segments' ({bad})" if bad else "it did not converge")
            + f"; the {seg0:g} s segments are the answer",
        )
    choice = max([c for c in SEGMENT_CHOICES if c <= max(good, SEGMENT_CHOICES[0])])
    reason = (
        f"the fitted model predicts within the noise for {good:g} s only"
        if not _whole_run(state)
        else "multiple shooting asked (shooting='multiple')"
    )
    final = ms
    if o.segment is None and abs(choice - seg0) > 1e-9:
        final = multiple_shooting(setup, ms.z[None], choice, encoders=state.encoders)[0]
        state = dataclasses.replace(state, iterations=state.iterations + final.iterations)
    return state.decide(
        "formulation", f"{reason}: segments of {final.segment:g} s with free start states are the answer", stage=final
    )


#: The stages of ``shooting="single"``.
SINGLE = (single_shooting_stage, bounds_stage)
#: The stages of ``shooting="auto"`` and ``"multiple"`` (the module docstring says what each does).
AUTO = (multiple_shooting_stage, bounds_stage, encoder_stage, prediction_stage, model_form_stage, formulation_stage)
