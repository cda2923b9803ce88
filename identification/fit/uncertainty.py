"""Standard errors, intervals and identifiability of fitted parameters.

Everything here starts from the Gauss-Newton information of the transformed parameters
``z`` (:mod:`identification.fit.problem`), with the segment start states marginalised
(:func:`identification.fit.solver.information`), and follows three rules:

- **One scaled matrix.** Identifiability and the covariance come from the same
  information, normalised by its diagonal.  A direction whose normalised eigenvalue is
  below :data:`IDENTIFIABILITY_RCOND` of the largest is *unidentifiable*: it is named, and
  every parameter it involves gets no interval.  Nothing is dropped silently (a pseudo-
  inverse of the unnormalised matrix once dropped three directions without a word).
- **At a bound.** A parameter whose estimate ran to the edge of its range (friction at
  zero, rho1 at 0 or at rho1 + rho2; :func:`at_bound`) is reported as such, with a
  one-sided 95% interval from the information in value coordinates at the bound; the
  other parameters' covariance is computed with it held there.
- **Robust where the model does not follow the data.** Under model mismatch the residuals
  are neither at the noise nor white, and the information understates the spread.  The
  robust covariance is a delete-one-segment jackknife (:func:`segment_jackknife`): each
  segment's share of the information and of the gradient gives, by one Newton step, the
  estimate without that segment; the spread of those estimates is the covariance.  It
  needs no model of the residuals' correlation within a segment, and unlike the plain
  sandwich estimator with its G/(G - p) guess it is not biased low with a few tens of
  segments (a block sandwich over 23 segments covered 0.6-0.88 in an earlier test).
  Intervals from it use Student's t with G - 1 degrees of freedom.  The fit uses it too
  where the residuals are white over its segments but its prediction curve says the model
  cannot follow the run beyond them (:func:`identification.fit.procedure.robust_stage`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

__all__ = [
    "IDENTIFIABILITY_RCOND",
    "AT_BOUND_FRACTION",
    "at_bound",
    "bound_intervals",
    "length_share",
    "segment_jackknife",
    "t_quantile",
    "uncertainty",
]

#: Eigenvalue ratio of the normalised information below which a direction is unidentifiable:
#: J^T J formed in float64 holds its eigenvalues to about 1e-16 of the largest, and 1e-12
#: leaves four orders of margin above that rounding.  A direction above it is kept, with
#: its (wide) interval: a standard error up to 1e6 times the best-determined one's.
IDENTIFIABILITY_RCOND = 1e-12
#: An estimate within this fraction of its scale of a bound is at the bound (friction below
#: 1e-3 of its typical scale, rho1 within 0.1% of 0 or of rho1 + rho2): the log and logit
#: coordinates only approach a bound, they never reach it.
AT_BOUND_FRACTION = 1e-3


def at_bound(
    free: Sequence[str], values: dict[str, float], scales: dict[str, float], total_rho: float
) -> dict[str, float]:
    """The parameters of ``free`` at a bound, with the bound: positive ones (scale
    ``scales[name]``) at 0, rho1/rho2 at 0 or ``total_rho``."""
    out = {}
    for name in free:
        v = values[name]
        if name in ("rho1", "rho2"):
            if v < AT_BOUND_FRACTION * total_rho:
                out[name] = 0.0
            elif v > (1 - AT_BOUND_FRACTION) * total_rho:
                out[name] = float(total_rho)
        elif v < AT_BOUND_FRACTION * scales[name]:
            out[name] = 0.0
    return out


def t_quantile(q: float, dof: float) -> float:
    """Student's t quantile (Cornish-Fisher expansion in 1/dof about the normal one; to
    1e-3 for dof >= 5, the normal quantile for infinite dof)."""
    # Normal quantile by Acklam's rational approximation (relative error 1e-9).
    a = (
        -3.969683028665376e01,
        2.209460984245205e02,
        -2.759285104469687e02,
        1.383577518672690e02,
        -3.066479806614716e01,
        2.506628277459239e00,
    )
    b = (
        -5.447609879822406e01,
        1.615858368580409e02,
        -1.556989798598866e02,
        6.680131188771972e01,
        -1.328068155288572e01,
    )
    c = (
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e00,
        -2.549732539343734e00,
        4.374664141464968e00,
        2.938163982698783e00,
    )
    d = (7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e00, 3.754408661907416e00)
    if q < 0.02425:
        s = math.sqrt(-2 * math.log(q))
        z = (((((c[0] * s + c[1]) * s + c[2]) * s + c[3]) * s + c[4]) * s + c[5]) / (
            (((d[0] * s + d[1]) * s + d[2]) * s + d[3]) * s + 1
        )
    elif q > 1 - 0.02425:
        return -t_quantile(1 - q, dof)
    else:
        s = q - 0.5
        r = s * s
        z = (
            (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5])
            * s
            / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1)
        )
    if not math.isfinite(dof):
        return z
    g1 = (z**3 + z) / 4
    g2 = (5 * z**5 + 16 * z**3 + 3 * z) / 96
    g3 = (3 * z**7 + 19 * z**5 + 17 * z**3 - 15 * z) / 384
    g4 = (79 * z**9 + 776 * z**7 + 1482 * z**5 - 1920 * z**3 - 945 * z) / 92160
    return z + g1 / dof + g2 / dof**2 + g3 / dof**3 + g4 / dof**4


def _normalised_pinv(info: np.ndarray) -> np.ndarray:
    """pinv of ``info`` computed on its diagonal-normalised form with
    :data:`IDENTIFIABILITY_RCOND` (the same cut as the identifiability report)."""
    scale = np.sqrt(np.maximum(np.abs(np.diag(info)), 1e-300))
    normed = info / np.outer(scale, scale)
    return np.linalg.pinv(normed, rcond=IDENTIFIABILITY_RCOND, hermitian=True) / np.outer(scale, scale)


def segment_jackknife(H_s: np.ndarray, g_s: np.ndarray) -> tuple[np.ndarray, int]:
    """Delete-one-segment jackknife covariance of z from each segment's information
    ``H_s`` (S, p, p) and gradient ``g_s`` (S, p) at the solution (they sum to ~0 there).
    Dropping segment s moves the estimate by one Newton step, ``(H - H_s)^+ g_s``;
    the covariance is ``(G - 1) / G * sum (d_s - mean)(d_s - mean)^T`` over the G segments
    that hold data.  Returns ``(cov (p, p), G)``."""
    real = np.einsum("spp->s", np.abs(H_s)) > 0
    H_s, g_s = H_s[real], g_s[real]
    G = len(H_s)
    H = H_s.sum(axis=0)
    deltas = np.stack([_normalised_pinv(H - Hs) @ gs for Hs, gs in zip(H_s, g_s)])
    centred = deltas - deltas.mean(axis=0)
    return (G - 1) / max(G, 1) * centred.T @ centred, G


def bound_intervals(
    free: Sequence[str], dvalue_dz: np.ndarray, info_z: np.ndarray, s2: float, bounds: dict[str, float]
) -> dict[str, dict]:
    """One-sided 95% intervals of the parameters at a bound, from the information in value
    coordinates there, every parameter marginalised.  The Jacobian columns in z are the
    value ones times d value / d z, so dividing that back out is exact however small the
    value.  Returns name -> {"bound", "ci95"}."""
    D = np.diag(dvalue_dz).astype(float)
    cov_v = s2 * _normalised_pinv(info_z / np.outer(D, D))
    out = {}
    for i, n in enumerate(free):
        if n in bounds:
            side = 1.6448536269514722 * float(np.sqrt(max(cov_v[i, i], 0.0)))
            b = bounds[n]
            out[n] = {"bound": b, "ci95": [b, b + side] if b == 0.0 else [b - side, b]}
    return out


def length_share(answer: dict[str, float], others: Iterable[dict[str, float]]) -> dict[str, float]:
    """The systematic share of each estimate where the odometry model cannot follow the
    data beyond the calibration's windows: the largest move of the estimate when the same
    data are solved in windows of the other lengths.  (The fit used it for its segments
    until the segments' jackknife replaced it there: one number per fit was too noisy.)

    A correct model's estimates do not depend on the length beyond their noise; a wrong
    model's move with it, as far as what it cannot follow pulls them.  Used as a standard
    deviation added in quadrature (``uncertainty(systematic=...)``)."""
    others = list(others)
    return {n: max((abs(e[n] - answer[n]) for e in others), default=0.0) for n in answer}


def uncertainty(
    free: Sequence[str],
    values: dict[str, float],
    dvalue_dz: np.ndarray,
    info_z: np.ndarray,
    s2: float,
    segments: tuple[np.ndarray, np.ndarray] | None = None,
    systematic: np.ndarray | None = None,
) -> dict:
    """Standard errors, 95% intervals, correlations and identifiability of ``free``.
    (Parameters at a bound are held out of ``free`` by the caller; their one-sided
    intervals are :func:`bound_intervals`.)

    Args:
        values: the estimates; ``dvalue_dz`` (p, p) the transform's Jacobian at them.
        info_z: (p, p) information of z, states marginalised; ``s2`` the residual variance
            factor (cost per degree of freedom).
        segments: ``(H_s, g_s)`` per segment (:func:`identification.fit.solver.segment_contributions`):
            given, the intervals are the robust ones (the larger of the jackknife and the
            model-based standard error, per parameter; t quantiles with G - 1 dof).
        systematic: (p,) a model-form share per parameter, in its own units (how far the
            estimate moved when the model was changed; :func:`identification.fit.run.fit_runs`),
            added to the statistical standard error in quadrature; the correlations stay
            the statistical ones.

    Returns a dict of ``estimates``, ``std``, ``ci95``, ``correlation``,
    ``condition_number``, ``unidentifiable`` (one sentence per dropped direction),
    ``at_bound`` (empty here) and ``covariance`` ("model" or "robust"); with
    ``systematic``, also ``statistical_std`` (the standard errors without it); with
    ``segments``, also ``information_std`` (the model-based standard errors the robust
    ones replace).
    """
    free = list(free)
    D = np.diag(dvalue_dz).astype(float)
    std: dict[str, float | None] = {n: None for n in free}
    ci: dict[str, tuple[float, float] | None] = {n: None for n in free}
    unidentifiable: list[str] = []
    scale = np.sqrt(np.maximum(np.abs(np.diag(info_z)), 1e-300))
    eigval, eigvec = np.linalg.eigh(info_z / np.outer(scale, scale))  # ascending
    top = max(eigval[-1], 1e-300)
    cond = float(top / max(eigval[0], 1e-300))
    bad: set[str] = set()
    for k in range(len(free)):
        if eigval[k] / top < IDENTIFIABILITY_RCOND:
            vec = eigvec[:, k] / scale
            vec = vec / np.max(np.abs(vec))
            # In value space: a change d value_i = (d value / d z)_i vec_i leaves the fit unchanged.
            dv = vec * D
            big = np.abs(vec) > 1e-3
            involved = [n for n, b in zip(free, big) if b]
            terms = " ".join(f"{'+' if c > 0 else '-'} {abs(c):.3g} d{n}" for n, c, b in zip(free, dv, big) if b)
            unidentifiable.append(
                f"the data do not tell {', '.join(involved)} apart: changing them together "
                f"as {terms.lstrip('+ ')} leaves the fit unchanged; no interval for "
                f"{', '.join(involved)}"
            )
            bad.update(involved)
    cov_z = s2 * _normalised_pinv(info_z)
    quantile = 1.959963984540054
    covariance = "model"
    var, corr_src = np.diag(cov_z), cov_z
    if segments is not None:
        robust_z, G = segment_jackknife(*segments)
        # The larger of the two per parameter: the jackknife from a few tens of segments
        # can come out below the model's information by chance.
        var, corr_src = np.maximum(np.diag(robust_z), np.diag(cov_z)), robust_z
        quantile = t_quantile(0.975, max(G - 1, 1))
        covariance = "robust"
    sd_information = np.abs(D) * np.sqrt(np.maximum(np.diag(cov_z), 0.0))
    sd_statistical = np.abs(D) * np.sqrt(np.maximum(var, 0.0))
    sd_v = sd_statistical if systematic is None else np.hypot(sd_statistical, np.asarray(systematic, float))
    for j, n in enumerate(free):
        if n not in bad:
            std[n] = float(sd_v[j])
            ci[n] = (values[n] - quantile * float(sd_v[j]), values[n] + quantile * float(sd_v[j]))
    cv = D[:, None] * corr_src * D[None, :]
    sd_all = np.sqrt(np.maximum(np.diag(cv), 1e-300))
    extra = {}
    if systematic is not None:
        extra["statistical_std"] = {n: None if n in bad else float(s) for n, s in zip(free, sd_statistical)}
    if segments is not None:
        extra["information_std"] = {n: None if n in bad else float(s) for n, s in zip(free, sd_information)}
    return dict(
        **extra,
        estimates=values,
        std=std,
        ci95=ci,
        correlation=cv / np.outer(sd_all, sd_all),
        condition_number=cond,
        unidentifiable=unidentifiable,
        at_bound={},
        covariance=covariance,
    )
