"""``mecanum-jax bench --fit``: this library's fit of the bundled run against
``scipy.optimize.least_squares`` with finite-difference Jacobians on the numpy model
(:mod:`benchmarks.baselines`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from .baselines import PARAM_ORDER, numpy_rhs

__all__ = ["SCIPY_BUDGET_S", "fit_comparison"]


#: Wall-time budget of the scipy route in ``bench --fit`` [s]: past it the fit is stopped
#: and reported at its best point so far, as not finished.
SCIPY_BUDGET_S = 1200.0


class _OutOfTime(Exception):
    pass


def fit_comparison(say, budget_s: float = SCIPY_BUDGET_S) -> dict:
    """This library's fit of nexus_run against scipy least_squares (2-point differences on
    the numpy model, single shooting over the run from the nominal vehicle).  Both fit the
    same streams (pose and wheel angles; the IMU is left out of ours, since the scipy
    route has no model of it) from the same start, with the same log-scaled parameters."""
    from scipy.optimize import least_squares

    import mecanum_jax as mj
    from identification.fit.problem import DEFAULT_FREE, Transform, prepare_single
    from identification.fit.run import fit_run

    path = Path(__file__).resolve().parents[1] / "datasets" / "nexus_run.mcap"
    run = mj.load_run(path, warn=False)
    truth = run.truth
    say("bench: fit of nexus_run with mecanum-jax (pose and wheel angles)")
    t = time.perf_counter()
    ours = fit_run(run, imu=())
    t_ours = time.perf_counter() - t
    err_ours = {n: abs(ours.estimates[n] / truth[n] - 1) for n in DEFAULT_FREE}
    say(f"  {t_ours:.1f} s, worst relative error {max(err_ours.values()):.2e}")
    base = mj.Params.from_dict(run.vehicle, base=mj.nexus_params())
    transform = Transform(base, DEFAULT_FREE)  # for the scale of a friction term that starts at 0
    d = prepare_single(run, imu=())
    tq = d.torques[0]
    pose, enc = d.meas.pose, d.meas.enc
    pidx, pfrac, pval, pw = pose.idx[0], pose.frac[0], pose.val[0], pose.w[0] > 0
    eidx, efrac, evals, ew = enc.idx[0], enc.frac[0], enc.val[0], enc.w[0] > 0
    row0 = np.array([float(getattr(base, k)) for k in PARAM_ORDER])
    scale0 = np.array([transform.scale(k) if k in DEFAULT_FREE else 1.0 for k in PARAM_ORDER])
    free_cols = [PARAM_ORDER.index(n) for n in DEFAULT_FREE]
    total = row0[7] + row0[8]

    def rows_of(U):  # U (n, 6 + 10): log-scaled parameters and the initial state
        P = np.tile(row0, (len(U), 1))
        for j, c in enumerate(free_cols):
            P[:, c] = scale0[c] * np.exp(U[:, j]) if PARAM_ORDER[c] != "rho1" else total / (1 + np.exp(-U[:, j]))
        P[:, 8] = total - P[:, 7]
        return P

    t_scipy0 = time.perf_counter()
    calls: dict[str, Any] = {"n": 0, "best": (np.inf, None)}

    def residuals_many(U):
        if time.perf_counter() - t_scipy0 > budget_s:
            raise _OutOfTime
        P = rows_of(U)
        y = U[:, 6:].copy()
        ys = [y]
        for M in tq:
            k1 = numpy_rhs(P, y, M)
            k2 = numpy_rhs(P, y + 0.5e-3 * k1, M)
            k3 = numpy_rhs(P, y + 0.5e-3 * k2, M)
            k4 = numpy_rhs(P, y + 1e-3 * k3, M)
            y = y + 1e-3 / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            ys.append(y)
        Y = np.stack(ys, 1)  # (n, T + 1, 10)
        pose = Y[:, pidx, :3] + pfrac[None, :, None] * (Y[:, pidx + 1, :3] - Y[:, pidx, :3])
        phi = Y[:, eidx, 6:] + efrac[None, :, None] * (Y[:, eidx + 1, 6:] - Y[:, eidx, 6:])
        dxy = (pose[:, pw, :2] - pval[None, pw, :2]) / 5e-4
        dpsi = np.angle(np.exp(1j * (pose[:, pw, 2] - pval[None, pw, 2]))) / 3e-3
        dphi = (phi[:, ew] - evals[None, ew]) / 4.4e-4
        return np.concatenate([dxy.reshape(len(U), -1), dpsi, dphi.reshape(len(U), -1)], 1)

    def fun(u):
        r = residuals_many(u[None])[0]
        calls["n"] += 1
        cost = float(r @ r)
        if cost < calls["best"][0]:
            calls["best"] = (cost, u.copy())
        elapsed = time.perf_counter() - t_scipy0
        say(f"  scipy: evaluation {calls['n']}, cost {cost:.6e}, {elapsed:.0f} s")
        return r

    u0 = np.zeros(16)
    u0[6:9] = run.pose.values[0]
    u0[6 + 6 :] = run.joints.values[0]
    if row0[7] > 0:
        u0[3] = np.log(row0[7] / (total - row0[7]))

    def jac(u):  # two-point differences, all columns in one vectorised numpy rollout
        steps = 1e-7 * np.maximum(1.0, np.abs(u))
        U = np.vstack([u, u + np.diag(steps)])
        R = residuals_many(U)
        return ((R[1:] - R[0]) / steps[:, None]).T

    say(f"bench: the scipy route (least_squares, 2-point Jacobian, numpy model; slow, at most {budget_s:.0f} s)")
    try:
        sol = least_squares(fun, u0, jac=jac, method="lm", max_nfev=200)
        u_best, message, finished = sol.x, str(sol.message), bool(sol.success)
    except _OutOfTime:
        u_best, finished = calls["best"][1], False
        message = f"stopped after the {budget_s:.0f} s budget, at its best point so far"
    t_scipy = time.perf_counter() - t_scipy0
    P = rows_of(u_best[None])[0]
    est = {n: float(P[PARAM_ORDER.index(n)]) for n in DEFAULT_FREE}
    err_scipy = {n: abs(est[n] / truth[n] - 1) for n in DEFAULT_FREE}
    say(f"  {t_scipy:.1f} s, worst relative error {max(err_scipy.values()):.2e} ({message})")
    return {
        "mecanum_jax_s": t_ours,
        "mecanum_jax_worst_rel_error": max(err_ours.values()),
        "mecanum_jax_rel_errors": err_ours,
        "scipy_s": t_scipy,
        "scipy_worst_rel_error": max(err_scipy.values()),
        "scipy_rel_errors": err_scipy,
        "scipy_estimates": est,
        "scipy_message": message,
        "scipy_finished": finished,
        "scipy_evaluations": calls["n"],
        "speedup": t_scipy / t_ours,
    }
