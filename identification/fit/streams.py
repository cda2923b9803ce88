"""Which recorded streams a fit can trust: the consistency check of every stream but the
pose, and the known faults it can name.

A stream the model cannot follow leaves structured residuals (:mod:`identification.fit.diagnostics`).
Where that is the model's fault, every stream shows it; where it is the stream's own (an
accelerometer mounted rotated or reporting in g, a gyro upside down, encoders with a
wrong count per revolution), the other streams are fitted within their noise once it is
left out.  :func:`identification.fit.procedure.stream_stage` tries each structured stream out
in turn and keeps it out where :func:`judge` says so; this module holds what it judges by
and the evidence it reports (:class:`StreamCheck`).

The pose is the reference: it is never left out.  The encoders' quantisation exception
(:func:`identification.fit.procedure.quantised_encoders`) is decided before: a stream whose
correlation its quantisation explains is not a suspect.

Known faults (:func:`known_fault`) are tested against the residuals of the fit without the
stream: the model's prediction of it, ``p``, against its readings ``y``, each centred per
segment (which takes out the biases and the wheel angles' offsets).  A fault is a linear
map ``T`` of the channels (``y = T p``): a sign, a unit, a rotation by a multiple of 90
degrees about z, a constant reading (fields not filled), a scale.  It is named where it
explains the readings to within :data:`FAULT_EXPLAINS` of the best linear map of all and
takes out at least half of the residual the stream has as it is (for the encoders the
best map is a scale per wheel: a general one would fit their noise through the
dependence of four wheel angles on three body motions).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mecanum_jax import WHEEL_NAMES

from .diagnostics import STATED_NOISE_KEYS, STREAM_LABELS, STREAM_UNITS, mismatched, stream_residuals
from .problem import CHECKED_STREAMS
from .types import Data

__all__ = [
    "CHECKED",
    "STREAM_CAUSES",
    "FAULT_EXPLAINS",
    "StreamCheck",
    "judge",
    "disagrees",
    "structured_others",
    "pose_lag1",
    "measured_and_predicted",
    "known_fault",
    "stated_noise",
    "stream_table",
]

#: The residual keys of the streams the check may leave out ("phi", "gyro", "acc").
CHECKED = tuple(CHECKED_STREAMS.values())
#: What the user calls each (the names ``--keep`` and ``--imu`` take).
USER_NAMES = {key: name for name, key in CHECKED_STREAMS.items()}

#: The usual causes of a stream that disagrees with the rest.
STREAM_CAUSES = {
    "phi": "discrete rollers or tyre compliance, wheel slip, a wheel radius or count per revolution that is off "
    "(run mecanum-jax calibrate; set encoder_counts_per_rev), a wheel that counts backwards",
    "gyro": "its sign (an IMU mounted upside down), its scale or units in deg/s, bias drift, or a yaw motion the "
    "model cannot follow (roller or tyre effects show in the yaw rate first)",
    "acc": "a mounting rotation (a multiple of 90 degrees about z, or upside down), units in g, fields not filled, "
    "vibration on the rollers, the IMU's lever arm, or motion the model cannot follow",
}

#: A named fault must explain the readings about as well as the best linear map of the
#: channels does: its residual RMS at most this factor of that map's.
FAULT_EXPLAINS = 1.25
#: ...and take out at least half of the residual RMS the stream has as it is.
FAULT_GAIN = 0.5
#: Standard gravity [m/s^2], for an accelerometer that reports in g.
G = 9.80665


@dataclasses.dataclass(frozen=True)
class StreamCheck:
    """What the consistency check found for one structured stream.

    Attributes:
        stream: its residual key ("phi", "gyro", "acc").
        left_out: whether the fit leaves it out.
        forced: whether the user asked for it to be kept (it is then kept).
        rms, lag1: its residual RMS [SI units] and lag-1 autocorrelation with it fitted.
        stated: the noise level the recording states for it, where it does.
        rms_without: its residual RMS where the fit leaves it out (the model's prediction
            from the other streams, against its readings).
        pose_lag1: the pose's lag-1 autocorrelation (position and heading, the larger)
            with it fitted and without.
        others: the streams still structured without it (empty: every other stream is
            fitted within its noise).
        reason: why it is left out ("" where it is kept).
        fault: the known fault that explains its readings (:func:`known_fault`), or None.
    """

    stream: str
    left_out: bool
    forced: bool
    rms: float
    lag1: float
    stated: float | None
    rms_without: float | None
    pose_lag1: tuple[float, float]
    others: tuple[str, ...]
    reason: str
    fault: str | None

    @property
    def label(self) -> str:
        return STREAM_LABELS[self.stream]

    def evidence(self) -> str:
        """The numbers, in words."""
        u = STREAM_UNITS[self.stream]
        level = f"residual RMS {self.rms * u.scale:.3g} {u.unit}"
        if self.stated:
            level += f", {self.rms / self.stated:.3g}x the {self.stated * u.scale:.3g} {u.unit} the recording states"
        text = f"{level}, lag-1 autocorrelation {self.lag1:.2f}"
        if self.rms_without is not None:
            text += f"; predicted from the other streams it is off by {self.rms_without * u.scale:.3g} {u.unit} RMS"
        before, after = self.pose_lag1
        others = (
            "every other stream is fitted within its noise"
            if not self.others
            else "still structured: " + ", ".join(STREAM_LABELS[k] for k in self.others)
        )
        return f"{text}; without it the pose lag-1 goes {before:.2f} -> {after:.2f} and {others}"

    def warning(self) -> str:
        """The one warning the fit gives about it."""
        what = f"the {self.label} {disagrees(self.stream)} with the pose and the other streams ({self.evidence()})"
        lead = "Their readings look as if" if self.stream == "phi" else "It reads as if"
        fault = f" {lead} {self.fault}." if self.fault else ""
        causes = f" Usual causes for this stream: {STREAM_CAUSES[self.stream]}."
        if self.forced:
            return (
                f"{what}, but it is kept in the fit as asked (--keep {USER_NAMES[self.stream]}, or --imu): "
                f"its mismatch then decides the formulation and widens every interval.{fault}{causes}"
            )
        if not self.left_out:
            return ""
        pose = ""
        if self.pose_lag1[0] > 0.3 and self.pose_lag1[1] > 0.3:
            pose = (
                " The pose is structured with it and without it: if the pose is the faulty stream (a mocap "
                "body turned, a pose point other than the stated one), no stream here can tell."
            )
        verb = "were" if self.stream == "phi" else "was"
        return (
            f"the {self.label} {verb} left out of the fit: {what}.{fault}{causes} "
            f"To keep it anyway: --keep {USER_NAMES[self.stream]}.{pose}"
        )

    def to_dict(self) -> dict:
        out = dataclasses.asdict(self)
        out["pose_lag1"] = list(self.pose_lag1)
        out["others"] = list(self.others)
        out["label"] = self.label
        out["evidence"] = self.evidence()
        return out


def disagrees(key: str) -> str:
    """The verb for stream ``key`` ("the wheel encoders disagree", "the IMU gyro disagrees")."""
    return "disagree" if key == "phi" else "disagrees"


def pose_lag1(lag1: dict[str, float]) -> float:
    """The pose's lag-1 autocorrelation: the larger of its position's and its heading's."""
    return max(lag1.get("xy", 0.0), lag1.get("psi", 0.0))


def judge(others: tuple[str, ...], before: dict[str, float], after: dict[str, float]) -> str:
    """Why a stream is to be left out, or "" where it is not: ``others`` the streams still
    structured without it (:func:`structured_others`), ``before`` and ``after`` the
    streams' lag-1 autocorrelations with it fitted and without
    (:func:`~identification.fit.diagnostics.whiteness`).

    It is left out where every other stream is fitted within its noise without it, or
    where the pose follows the model better without it (the rule the encoders have had:
    through the constraints they carry the rollers' kinematic error, which pulls the
    parameters)."""
    if not others:
        return "every other stream is fitted within its noise without it"
    if pose_lag1(after) < pose_lag1(before):
        return "the pose follows the model better without it"
    return ""


def structured_others(key: str, after: dict[str, float], after_rms: dict, explained) -> tuple[str, ...]:
    """The streams other than ``key`` still structured without it: ``after`` and
    ``after_rms`` their lag-1 autocorrelations and residual RMS without it, ``explained(key,
    lag1)`` whether a stream's correlation is its quantisation's (see :func:`judge`)."""
    return tuple(k for k in mismatched(after, after_rms) if k != key and not explained(k, after[k]))


def measured_and_predicted(key: str, r: np.ndarray, data: Data):
    """Stream ``key``'s readings, the model's prediction of them and their weights, each
    (S, n, c), from the weighted residuals ``r`` (S, k) of ``data`` (in which it is fitted):
    the prediction is the reading plus the residual times its noise level."""
    e, w = stream_residuals(r, data)[key]
    m = data.meas
    val = {"phi": m.enc.val, "gyro": m.imu.val[..., :1], "acc": m.imu.val[..., 1:]}[key]
    val = np.asarray(val, float)
    return val, val + e * float(data.sigma[key]), np.asarray(w, float)


def _centred(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``a`` (S, n, c) less its weighted mean per segment and channel, zero where ``w`` is."""
    mean = np.sum(a * w, axis=1, keepdims=True) / np.maximum(np.sum(w, axis=1, keepdims=True), 1.0)
    return (a - mean) * w


def _rotation(degrees: float) -> np.ndarray:
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return np.array([[c, -s], [s, c]])


def _candidates(key: str, p: np.ndarray, y: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The known faults of stream ``key`` as ``(what it reads as, T)``, ``y = T p``."""
    if key == "gyro":
        deg = 180.0 / math.pi
        return [
            ("its yaw rate had the sign flipped (an IMU mounted upside down): negate it", -np.eye(1)),
            ("it reports in deg/s, not rad/s", deg * np.eye(1)),
            ("it reports in deg/s with the sign flipped", -deg * np.eye(1)),
            ("its yaw rate were not filled (it reads a constant)", np.zeros((1, 1))),
        ]
    if key == "acc":
        out = []
        for scale, unit in ((1.0, ""), (1.0 / G, " and reports in g, not m/s^2")):
            for yaw, axis in ((90, "+y, to the left"), (180, "-x, backwards"), (-90, "-y, to the right")):
                # An IMU yawed by `yaw` reads the body's acceleration turned by -yaw.
                out.append(
                    (
                        f"its axes were turned by {yaw:+d} degrees about z (its x axis along the body's {axis}){unit}; "
                        "rotate its x, y readings back (the vehicle file has no IMU orientation setting)",
                        scale * _rotation(-yaw),
                    )
                )
            if unit:
                out.append(("it reports in g, not m/s^2: multiply by 9.80665", scale * np.eye(2)))
            for axis, flip in (("x", [1.0, -1.0]), ("y", [-1.0, 1.0])):
                negated = "y" if axis == "x" else "x"
                out.append(
                    (
                        f"it were mounted upside down about its {axis} axis ({negated} reads negated){unit}",
                        scale * np.diag(flip),
                    )
                )
        out.append(("its x and y fields were not filled (they read a constant)", np.zeros((2, 2))))
        return out
    # Encoders: one scale for all wheels (a count per revolution, or R, that is off), or
    # one wheel counting backwards.
    f = float(np.sum(y * p) / max(np.sum(p * p), 1e-300))
    out = [
        (
            f"they were {f:.4g} times the wheel angles the pose implies: a count per revolution {abs(f - 1):.2%} "
            "off (set encoder_counts_per_rev), or a wheel radius R off by the same (mecanum-jax calibrate)",
            f * np.eye(4),
        )
    ]
    for j in range(4):
        signs = np.ones(4)
        signs[j] = -1.0
        out.append(
            (
                f"wheel {j + 1} ({WHEEL_NAMES[j]}) counted backwards (its sign flipped: set reversed_wheels = "
                f'["{WHEEL_NAMES[j]}"] in the vehicle file, or --reverse-wheels {WHEEL_NAMES[j]})',
                np.diag(signs),
            )
        )
    out.append(("they were not filled (they read a constant)", np.zeros((4, 4))))
    return out


def known_fault(key: str, measured: np.ndarray, predicted: np.ndarray, w: np.ndarray) -> str | None:
    """The known fault (a sign, a unit, a rotation, a constant, a scale) that maps the
    model's prediction of stream ``key`` onto its readings (each (S, n, c), weights ``w``),
    in words, or None where none explains them (see the module docstring)."""
    y, p = _centred(measured, w), _centred(predicted, w)
    c = y.shape[-1]
    Y, P = y.reshape(-1, c), p.reshape(-1, c)
    real = w.reshape(-1, c).any(axis=1)
    Y, P = Y[real], P[real]
    if len(Y) < 4 * c:
        return None

    def rms(T: np.ndarray) -> float:
        return float(np.sqrt(np.mean((Y - P @ T.T) ** 2)))

    if key == "phi":
        # The four wheel angles follow three body motions, so a general map of them would
        # fit the readings' noise through that dependence: a scale per wheel is the floor.
        best_map = np.diag(np.sum(Y * P, axis=0) / np.maximum(np.sum(P * P, axis=0), 1e-300))
    else:
        best_map = np.linalg.lstsq(P, Y, rcond=None)[0].T
    floor, as_is = rms(best_map), rms(np.eye(c))
    name, T = min(_candidates(key, P, Y), key=lambda cand: rms(cand[1]))
    if rms(T) <= FAULT_EXPLAINS * floor + 1e-300 and rms(T) <= FAULT_GAIN * as_is:
        return name
    return None


def stated_noise(runs, key: str) -> float | None:
    """The noise level the first run states for stream ``key`` (None where it states none)."""
    value = (runs[0].noise or {}).get(STATED_NOISE_KEYS[key]) if runs else None
    return float(value) if value else None


def stream_table(runs, rms: dict, lag1: dict, checks, left_out) -> dict[str, dict]:
    """Every stream the runs have, as used or left out, with its evidence: ``{key:
    {"label", "used", "rms", "lag1", "stated_noise", "check"}}`` (``rms`` and ``lag1``
    those of the answer, for the streams it fits; ``check`` the last
    :class:`StreamCheck` of the stream, as a dict, where it was tried)."""
    last = {c.stream: c for c in checks}
    out = {}
    for key in list(rms) + [k for k in left_out if k not in rms]:
        check = last.get(key)
        out[key] = {
            "label": STREAM_LABELS[key],
            "used": key not in left_out,
            "rms": rms.get(key),
            "lag1": lag1.get(key),
            "stated_noise": stated_noise(runs, key),
            "check": None if check is None else check.to_dict(),
        }
    return out
