"""Fitting: Levenberg-Marquardt on block Jacobians, multiple shooting then a single-shooting
polish, with uncertainty from the polish (whose continuity is exact).

Why two stages (``../shared/design/identification-notes.md``): single shooting over a long
run has a cost valley too narrow to find from far away; multiple shooting (segments of a
couple of seconds, their start states as extra unknowns) is well conditioned and finds it.
Its continuity enters as a stiff penalty, which makes the Gauss-Newton Hessian of that
problem over-confident, so the covariance is read off the single-shooting problem at the
end instead, with noise levels re-estimated from its residuals.

Jacobians are computed by forward mode per segment (each segment's residuals depend only
on its own start state and the parameters) and assembled into normal equations by blocks.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from .problem import (
    DEFAULT_FREE, Data, Transform, measurement_tuple, prepare, prepare_single, segment_residuals,
)

__all__ = ["FitResult", "fit_run", "lm_multiple_shooting", "lm_single_shooting"]

#: Continuity penalty scales of multiple shooting [state units].  A stiff penalty (1e-7)
#: converges slowly but stays in the right basin on nexus_run; looser ones (1e-4, 1e-6,
#: tried as a continuation) let the segments drift into a wrong minimum (J1 -> 0).  The
#: single-shooting polish makes continuity exact at the end.
CONTINUITY_SIGMAS = (1e-7,)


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
    initial_state: np.ndarray
    message: str = ""

    def to_json(self, truth: dict[str, float] | None = None) -> dict:
        out = {
            "estimates": {
                n: {"value": self.estimates[n], "std": self.std[n],
                    "ci95": list(self.ci95[n]) if self.ci95[n] is not None else None}
                for n in self.free
            },
            "fixed": self.fixed,
            "correlation": {"names": list(self.free), "matrix": np.asarray(self.correlation).tolist()},
            "identifiability": {"condition_number": self.condition_number,
                                "unidentifiable": self.unidentifiable},
            "residual_rms": self.residual_rms,
            "noise_sigma": self.sigma,
            "converged": self.converged,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "message": self.message,
        }
        if truth:
            out["truth"] = {n: truth[n] for n in self.free if n in truth}
        return out


def _progress(enabled: bool, text: str) -> None:
    if enabled:
        print(text, file=sys.stderr, flush=True)


def _compiled(transform: Transform, dt: float):
    """Jitted per-segment residuals and their forward-mode Jacobians, vmapped over
    segments: ``value(z, xs, torques, meas, sigma)`` and ``jac(...)`` (w.r.t. z and xs)."""

    def seg_fn(z, x, torques, meas, sigma):
        return segment_residuals(transform.params(z), x, torques, meas, sigma, dt)

    in_axes = (None, 0, 0, 0, None)
    value = jax.jit(jax.vmap(seg_fn, in_axes=in_axes))
    jac = jax.jit(jax.vmap(jax.jacfwd(seg_fn, argnums=(0, 1)), in_axes=in_axes))
    return value, jac


#: Marquardt damping above which no step lowers the cost: a minimum, to rounding.
_LAMBDA_MAX = 1e12
#: Largest change of a transformed parameter in one step (a factor e^2 ~ 7.4 on a positive
#: parameter).  Along a direction the data cannot see (J0 and J2 both free) the damped
#: Gauss-Newton step is unbounded and would overflow exp(z); a longer step counts as
#: rejected, which raises the damping.
MAX_PARAM_STEP = 2.0


def _damped_step(H, g, lam, cost, trial, n_params, strict=True):
    """Solve (H + lam diag H) step = -g, raising lam until ``trial(step)`` lowers the cost.

    The first ``n_params`` entries of the step are the transformed parameters; a step that
    changes one by more than :data:`MAX_PARAM_STEP` is not tried.  ``trial`` returns
    ``(new_cost, payload)``.  Returns ``((new_cost, payload), lam)`` for an accepted step
    (lam then lowered for the next one), or ``(None, lam)`` when lam passes
    :data:`_LAMBDA_MAX`.  ``strict=False`` also accepts a step that keeps the cost equal.
    """
    diag = np.diag(np.maximum(np.diag(H), 1e-12))
    while lam <= _LAMBDA_MAX:
        step = np.linalg.solve(H + lam * diag, -g)
        if np.max(np.abs(step[:n_params]), initial=0.0) > MAX_PARAM_STEP:
            lam *= 4
            continue
        result = trial(step)
        new_cost = result[0]
        if np.isfinite(new_cost) and (new_cost < cost or (not strict and new_cost == cost)):
            return result, max(lam / 3, 1e-12)
        lam *= 4
    return None, lam


def _initial_states(run: mj.RunLog, data: Data) -> np.ndarray:
    """Segment start states from the measurements (a guess: they are unknowns)."""
    t = data.t0 + data.dt * data.seg * np.arange(data.n_seg)
    pose = np.column_stack([np.interp(t, run.pose.t, run.pose.values[:, j]) for j in range(3)])
    h = 0.05
    vel = np.column_stack([
        (np.interp(t + h, run.pose.t, run.pose.values[:, j]) - np.interp(t - h, run.pose.t, run.pose.values[:, j])) / (2 * h)
        for j in range(3)
    ])
    phi = np.column_stack([np.interp(t, run.joints.t, run.joints.values[:, j]) for j in range(4)])
    return np.concatenate([pose, vel, phi], axis=1)


def lm_multiple_shooting(compiled, data, z0, xs0, max_iter=60, progress=False, tol=1e-10,
                         continuity_sigma=1e-6):
    """Levenberg-Marquardt over (z, segment start states) with a continuity penalty."""
    value, jac = compiled
    meas = measurement_tuple(data)
    torques = jnp.asarray(data.torques)
    sigma = dict(data.sigma)
    S, p = data.n_seg, len(z0)
    n_u = p + 10 * S
    wc = 1.0 / continuity_sigma

    def evaluate(z, xs):
        r, end = (np.asarray(a) for a in value(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
        c = wc * (xs[1:] - end[:-1])
        return float(np.sum(r**2) + np.sum(c**2)), (z, xs, r, end)

    def trial(step):
        return evaluate(z + step[:p], xs + step[p:].reshape(S, 10))

    z, xs = np.asarray(z0, float), np.asarray(xs0, float)
    cost, (_, _, r, end) = evaluate(z, xs)
    lam = 1e-3
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        (Jr_z, Jr_x), (Je_z, Je_x) = jax.tree_util.tree_map(
            np.asarray, jac(jnp.asarray(z), jnp.asarray(xs), torques, meas, sigma))
        H = np.zeros((n_u, n_u))
        g = np.zeros(n_u)
        for s in range(S):
            xs_cols = slice(p + 10 * s, p + 10 * (s + 1))
            _accumulate(H, g, [(slice(0, p), Jr_z[s]), (xs_cols, Jr_x[s])], r[s])
            if s < S - 1:
                c = wc * (xs[s + 1] - end[s])
                nxt = slice(p + 10 * (s + 1), p + 10 * (s + 2))
                _accumulate(H, g, [(slice(0, p), -wc * Je_z[s]), (xs_cols, -wc * Je_x[s]),
                                   (nxt, wc * np.eye(10))], c)
        accepted, lam = _damped_step(H, g, lam, cost, trial, p)
        if accepted is None:
            converged = True
            break
        new_cost, (z, xs, r, end) = accepted
        rel = (cost - new_cost) / max(cost, 1e-300)
        cost = new_cost
        _progress(progress, f"  multiple shooting  iter {it:3d}  cost {cost:.6e}  lambda {lam:.1e}")
        if rel < tol:
            converged = True
            break
    return z, xs, cost, it, converged


def _accumulate(H, g, blocks, r):
    for ci, Ji in blocks:
        g[ci] += Ji.T @ r
        for cj, Jj in blocks:
            H[ci, cj] += Ji.T @ Jj


def lm_single_shooting(compiled, data1, z0, x00, max_iter=30, progress=False, tol=1e-12):
    """Levenberg-Marquardt over (z, initial state) on the whole run (one segment)."""
    value, jac = compiled
    meas = measurement_tuple(data1)
    torques = jnp.asarray(data1.torques)
    sigma = dict(data1.sigma)
    p = len(z0)

    def residual(u):
        r, _ = value(jnp.asarray(u[:p]), jnp.asarray(u[p:])[None], torques, meas, sigma)
        return np.asarray(r[0])

    def jacobian(u):
        (Jz, Jx), _ = jac(jnp.asarray(u[:p]), jnp.asarray(u[p:])[None], torques, meas, sigma)
        return np.concatenate([np.asarray(Jz[0]), np.asarray(Jx[0])], axis=1)

    def trial(step):
        r_new = residual(u + step)
        return float(r_new @ r_new), (u + step, r_new)

    u = np.concatenate([z0, x00])
    r = residual(u)
    cost = float(r @ r)
    lam = 1e-4
    converged = False
    it = 0
    for it in range(1, max_iter + 1):
        J = jacobian(u)
        accepted, lam = _damped_step(J.T @ J, J.T @ r, lam, cost, trial, p, strict=False)
        if accepted is None:
            converged = True
            break
        new_cost, (u, r) = accepted
        rel = (cost - new_cost) / max(cost, 1e-300)
        cost = new_cost
        _progress(progress, f"  single shooting    iter {it:3d}  cost {cost:.6e}")
        if rel < tol:
            converged = True
            break
    return u, r, jacobian(u), cost, it, converged


def _stream_slices(data1: Data):
    K = data1.pose_w.shape[1]
    L = data1.enc_w.shape[1]
    return {"pose_xy": slice(0, 2 * K), "pose_psi": slice(2 * K, 3 * K), "wheel_angles": slice(3 * K, 3 * K + 4 * L)}


def fit_run(
    run: mj.RunLog,
    free=DEFAULT_FREE,
    base: mj.Params | None = None,
    start: dict[str, float] | None = None,
    dt: float = 1e-3,
    segment: float = 2.0,
    shooting: str = "multiple",
    max_iter: int = 40,
    progress: bool = False,
) -> FitResult:
    """Fit the free parameters of ``base`` (defaults: the log's vehicle metadata over the
    NEXUS values) to a recorded run.  ``start`` overrides the starting values."""
    t_begin = time.perf_counter()
    if base is None:
        base = mj.Params.from_dict(run.vehicle, base=mj.nexus_params()) if run.vehicle else mj.nexus_params()
    if start:
        base = base.replace(**start)
    free = tuple(free)
    transform = Transform(base, free)
    data = prepare(run, dt=dt, segment=segment)
    data1 = prepare_single(run, dt=dt, segment=segment)
    # One compilation per data shape: the segments, and the whole run (both polishes).
    compiled = _compiled(transform, dt)
    z = np.zeros(len(free))
    iterations = 0
    xs = _initial_states(run, data)
    if shooting == "multiple":
        _progress(progress, f"fit: {data.n_seg} segments of {segment:g} s, {len(free)} free parameters")
        for sigma_c in CONTINUITY_SIGMAS:
            z, xs, _, it, _ = lm_multiple_shooting(compiled, data, z, xs, max_iter=max_iter,
                                                   progress=progress, continuity_sigma=sigma_c)
            iterations += it
    elif shooting != "single":
        raise ValueError(f"shooting must be 'multiple' or 'single', got {shooting!r}")
    # Polish by single shooting; then re-weight each stream by its residual RMS (the noise
    # level estimated from the data) and polish again for the covariance.
    slices = _stream_slices(data1)
    mask = {"pose_xy": np.repeat(data1.pose_w[0], 2), "pose_psi": data1.pose_w[0],
            "wheel_angles": np.repeat(data1.enc_w[0], 4)}
    key = {"pose_xy": "xy", "pose_psi": "psi", "wheel_angles": "phi"}
    converged = False
    passes = 2
    for n_pass in range(passes):
        u, r, J, cost, it, converged = lm_single_shooting(compiled, data1, z, xs[0], max_iter=max_iter, progress=progress)
        iterations += it
        z, xs = u[: len(free)], np.concatenate([u[len(free):][None], xs[1:]])
        rms = {k: float(np.sqrt(np.sum(r[s] ** 2) / max(mask[k].sum(), 1))) for k, s in slices.items()}
        if n_pass == passes - 1 or all(abs(v - 1) < 0.05 for v in rms.values()):
            break  # keep the weights that r and J were computed with
        # Floor: noise-free data would otherwise drive a weight to infinity.
        data1.sigma.update({key[k]: max(data1.sigma[key[k]] * rms[k], 1e-12) for k in rms})
    residual_rms = {
        "pose_xy_m": data1.sigma["xy"] * rms["pose_xy"],
        "pose_psi_rad": data1.sigma["psi"] * rms["pose_psi"],
        "wheel_angles_rad": data1.sigma["phi"] * rms["wheel_angles"],
    }
    # Covariance of (z, x0) from the Gauss-Newton Hessian with the residual variance.
    n_res = int(sum(m.sum() for m in mask.values()))
    dof = max(n_res - J.shape[1], 1)
    s2 = cost / dof
    H = J.T @ J
    p = len(free)
    # Marginal information of z: Schur complement of the initial-state block.
    Hzz, Hzx, Hxx = H[:p, :p], H[:p, p:], H[p:, p:]
    info_z = Hzz - Hzx @ np.linalg.lstsq(Hxx, Hzx.T, rcond=None)[0]
    scale = np.sqrt(np.maximum(np.abs(np.diag(info_z)), 1e-300))
    normed = info_z / np.outer(scale, scale)
    # SVD of the symmetric, normalised information: robust where it is (near) singular.
    vecs, svals, _ = np.linalg.svd(normed)
    eigval, eigvec = svals[::-1], vecs[:, ::-1]
    cond = float(eigval[-1] / max(eigval[0], 1e-300))
    unidentifiable: list[str] = []
    bad_params: set[str] = set()
    values = transform.values(z)
    for k in range(p):
        if eigval[k] / eigval[-1] < 1e-10:
            vec = eigvec[:, k] / scale
            vec = vec / np.max(np.abs(vec))
            # In value space: a change d value_i = value_i * vec_i leaves the fit unchanged.
            names = [n for n, c in zip(free, vec) if abs(c) > 1e-3]
            terms = " ".join(f"{'+' if c * values[n] > 0 else '-'} {abs(c * values[n]):.3g} d{n}"
                             for n, c in zip(free, vec) if abs(c) > 1e-3)
            unidentifiable.append(f"the data do not tell {', '.join(names)} apart: "
                                  f"changing them together as {terms.lstrip('+ ')} leaves the fit unchanged")
            bad_params.update(names)
    cov_z = s2 * np.linalg.pinv(info_z, rcond=1e-12)
    D = np.diag(transform.jacobian(z))
    cov_v = D[:, None] * cov_z * D[None, :]
    std = {}
    ci = {}
    for i, n in enumerate(free):
        if n in bad_params:
            std[n], ci[n] = None, None
        else:
            sd = float(np.sqrt(max(cov_v[i, i], 0.0)))
            std[n], ci[n] = sd, (values[n] - 1.96 * sd, values[n] + 1.96 * sd)
    sd_all = np.sqrt(np.maximum(np.diag(cov_v), 1e-300))
    corr = cov_v / np.outer(sd_all, sd_all)
    fitted = transform.params(jnp.asarray(z))
    fixed = {n: float(getattr(fitted, n)) for n in mj.PARAM_NAMES if n not in free}
    return FitResult(
        free=free, estimates=values, std=std, ci95=ci, fixed=fixed, correlation=corr,
        condition_number=cond, unidentifiable=unidentifiable, residual_rms=residual_rms,
        sigma=dict(data1.sigma), converged=bool(converged), iterations=iterations,
        wall_time_s=time.perf_counter() - t_begin, cost=float(cost), initial_state=u[p:],
    )
