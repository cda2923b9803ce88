"""What one fit solves and how: its options (:class:`FitOptions`), the runs with the
parameters it frees, the mounting and the delay (:class:`FitSetup`), and one solved
formulation (:class:`Stage`).  :mod:`identification.fit.stages` solves the stages with them;
both are frozen, and every stage makes changed copies.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

import mecanum_jax as mj

from .lm import FitResiduals, LMState, SegmentLM
from .problem import (
    CHECKED_STREAMS,
    DEFAULT_FREE,
    IMU_CHANNELS,
    Data,
    Transform,
    guess_start_states,
    mounting_arms,
    prepare,
    prepare_single,
    slot_count,
    stack_data,
)

__all__ = ["FitOptions", "FitSetup", "Stage", "MAX_ITERATIONS", "ROLLER_LOSS", "KINEMATIC_FACTORS"]

#: Levenberg-Marquardt iterations per stage.  Where the model does not follow the data
#: (another engine, a real robot) Gauss-Newton's neglected second-order term is large and
#: LM converges linearly, the distance to the minimum falling about tenfold per 10 steps:
#: the last stage of one independent MuJoCo recording's fit reached the EDM test at its
#: 40th iteration, and whole fits of 15 recordings took 45 to 429 over their stages, the
#: model-form check included (an iteration of a 40 s fit is about 0.15 s).
MAX_ITERATIONS = 100
#: What the fit does with the rollers' rolling loss ``b_roller`` where the model cannot
#: follow the whole run: "check" (the default: held, and freed once to see how far the
#: estimates move, which goes into their intervals), "auto" (freed: the estimates are
#: those with it free, with the same share) or "held" (held, no check).
ROLLER_LOSS = ("check", "auto", "held")
#: What the fit does with the rollers' kinematic factors ``k_y``, ``k_psi`` (those not
#: free and still at 1) where the model cannot follow the whole run: "auto" (the default:
#: freed, and kept free where the data support them,
#: :func:`identification.fit.procedure.kinematic_stage`) or "held" (held at 1).
KINEMATIC_FACTORS = ("auto", "held")


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How :func:`identification.fit.run.fit_runs` fits (its arguments but the runs, the
    vehicle and the mounting); checked on construction.  See ``fit_runs`` for each field."""

    free: tuple[str, ...] = DEFAULT_FREE
    dt: float = 1e-3
    segment: float | None = None
    shooting: str = "auto"
    starts: int = 1
    seed: int = 0
    max_iter: int = MAX_ITERATIONS
    progress: bool = False
    delay: float = 0.0
    estimate_delay: bool = False
    max_delay: float = 0.1
    method: str = "lm"
    imu: tuple[str, ...] = IMU_CHANNELS
    roller_loss: str = "check"
    keep: tuple[str, ...] = ()
    kinematic_factors: str = "auto"

    def __post_init__(self):
        unknown = [s for s in self.keep if s not in CHECKED_STREAMS]
        if unknown:
            raise ValueError(f"keep: unknown stream(s) {unknown}; choose from {', '.join(CHECKED_STREAMS)}")
        if self.roller_loss not in ROLLER_LOSS:
            choices = ", ".join(map(repr, ROLLER_LOSS))
            raise ValueError(f"roller_loss must be one of {choices}, got {self.roller_loss!r}")
        if self.kinematic_factors not in KINEMATIC_FACTORS:
            choices = ", ".join(map(repr, KINEMATIC_FACTORS))
            raise ValueError(f"kinematic_factors must be one of {choices}, got {self.kinematic_factors!r}")
        if self.shooting not in ("auto", "multiple", "single"):
            raise ValueError(f"shooting must be 'auto', 'multiple' or 'single', got {self.shooting!r}")
        if self.starts < 1:
            raise ValueError(f"starts must be at least 1, got {self.starts}")
        if self.segment is not None and self.segment <= 0:
            raise ValueError(f"segment must be positive, got {self.segment}")
        if not self.dt > 0:
            raise ValueError(f"dt must be positive, got {self.dt}")
        if self.delay < 0 or not self.max_delay > 0:
            raise ValueError(
                f"delay must be non-negative and max_delay positive, got {self.delay} and {self.max_delay}"
            )
        if self.method not in ("lm", "lbfgs", "adam"):
            raise ValueError(f"method must be 'lm', 'lbfgs' or 'adam', got {self.method!r}")
        if self.method != "lm" and (self.starts > 1 or self.estimate_delay):
            raise ValueError(f"--method {self.method} fits one start without delay estimation; use lm for those")


@dataclasses.dataclass(frozen=True)
class FitSetup:
    """What one fit solves: the ``runs`` (sharing the physical parameters), the parameters
    it frees (``transform``), where the pose point and the IMU sit (``mounting``), the
    torque delay in grid steps, and the :class:`FitOptions`; ``optax_iterations`` is the
    budget per stage of the gradient-based methods."""

    runs: tuple[mj.RunLog, ...]
    transform: Transform
    mounting: mj.Mounting
    options: FitOptions
    delay_steps: int = 0
    optax_iterations: int = 0

    @property
    def lm(self) -> SegmentLM:
        """The LM of every stage: only the grid step is static (:class:`~identification.fit.solver.FitResiduals`);
        the free set and the mounting go in with the noise levels (:meth:`shared`)."""
        return SegmentLM(FitResiduals(float(self.options.dt)))

    @property
    def slots(self) -> int:
        """Slots of the solver's z (:func:`~identification.fit.problem.slot_count`)."""
        return slot_count(len(self.transform.free))

    def shared(self, sigma: dict) -> dict:
        """What every segment's residuals read besides their own data: the noise levels,
        the free set and the mounting, all as data."""
        return {
            **{k: np.float64(v) for k, v in sigma.items()},
            "free_set": self.transform.free_set(self.slots),
            "mounting": mounting_arms(self.mounting),
        }

    def to_slots(self, Z) -> np.ndarray:
        """``Z`` (..., p) in the solver's slots (..., P), the unused ones zero."""
        Z = np.asarray(Z, float)
        return np.concatenate([Z, np.zeros(Z.shape[:-1] + (self.slots - Z.shape[-1],))], axis=-1)

    def streams(self, left_out: Sequence[str] = ()) -> dict:
        """What :func:`~identification.fit.problem.prepare` is given to lay out every stream
        but those ``left_out`` ("phi", "gyro", "acc"): the encoders flag and the IMU
        channels (none left: no IMU, and start states of 10)."""
        imu = tuple(c for c in self.options.imu if CHECKED_STREAMS[c] not in left_out)
        return {"encoders": "phi" not in left_out, "imu": imu}

    def layout(self, segment: float, left_out: Sequence[str] = ()) -> tuple[Data, list[Data]]:
        """Every run cut into segments of ``segment`` seconds, the streams ``left_out`` at
        zero weight: the stacked data and each run's."""
        o = self.options
        parts = [
            prepare(run, dt=o.dt, segment=segment, delay_steps=self.delay_steps, **self.streams(left_out))
            for run in self.runs
        ]
        return stack_data(parts), parts

    def layout_single(self, segment: float, left_out: Sequence[str] = ()) -> tuple[Data, list[Data]]:
        """Every run as one segment (the span ``segment``-long segments cover)."""
        o = self.options
        parts = [
            prepare_single(run, dt=o.dt, segment=segment, delay_steps=self.delay_steps, **self.streams(left_out))
            for run in self.runs
        ]
        return stack_data(parts), parts

    def guess(self, parts: Sequence[Data]) -> np.ndarray:
        """Packed start states (S, n) of every segment of ``parts``, from the measurements."""
        return np.concatenate([guess_start_states(run, d) for run, d in zip(self.runs, parts)])


@dataclasses.dataclass(frozen=True)
class Stage:
    """One solved formulation: its data, solution, blocks (batch of one) and residuals.

    Attributes:
        z: (p,) the transformed parameters.
        xs: (S, n) the packed segment start states.
        data, parts: the stacked data it was solved on, and each run's.
        state: the :class:`~identification.fit.solver.LMState` (leading batch axis of 1).
        converged: whether the last solve converged.
        iterations: the iterations it took (every solve of the stage).
        segment: the segment length [s] (each run's whole span for single shooting).
        r: (S, k) weighted residuals at the solution.
        rms: physical residual RMS per stream ("xy", "psi", "phi", "gyro", "acc").
    """

    z: np.ndarray
    xs: np.ndarray
    data: Data
    parts: list[Data]
    state: LMState
    converged: bool
    iterations: int
    segment: float
    r: np.ndarray
    rms: dict[str, float]

    def firsts(self) -> np.ndarray:
        """Index of each run's first segment."""
        return np.cumsum([0] + [d.n_seg for d in self.parts])[:-1]

    @property
    def single(self) -> bool:
        """One segment per run (single shooting)."""
        return self.data.n_seg == len(self.parts)
