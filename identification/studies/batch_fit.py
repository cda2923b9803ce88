"""Many fits in one batch: the Levenberg-Marquardt solve of :mod:`identification.fit.solver`
``vmap``-ed over members (noise realisations, or bootstrap resamples of one recording), the
fit's rules applied member by member (:func:`fit_batch`: parameters at a bound held there
with one-sided intervals, unidentifiable directions without one), and the Cramér-Rao
bound at a truth (:func:`crb_at_truth`).  The coverage studies of
:mod:`identification.studies.coverage` are built on it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj

from ..fit.problem import Transform
from ..fit.solver import SegmentLM, driver, information, iterate, segment_contributions
from ..fit.stages import residual_variance
from ..fit.types import Data
from ..fit.uncertainty import at_bound, bound_intervals, uncertainty

__all__ = ["BatchLM", "crb_at_truth", "fit_batch", "segment_row", "take_segments", "truth_bounds", "z_at_truth"]


def take_segments(data: Data, rows) -> Data:
    """The segments ``rows`` of ``data`` (in that order, repeats allowed) as a :class:`Data`."""
    return data.segments(np.asarray(rows))


def segment_row(stacked: Data, k: int) -> Data:
    """Segment ``k`` of stacked data as a one-segment :class:`Data`."""
    return take_segments(stacked, [k])


class BatchLM:
    """The :class:`SegmentLM` that ``make_lm`` builds for ``transform``, with init, propose,
    relinearize and residuals ``vmap``-ed over a batch (noise realisations or resamples):
    z, start states, measurements and noise levels per member, torques (the segments'
    inputs) per member where ``per_member_torques``."""

    def __init__(self, make_lm, transform: Transform, per_member_torques: bool):
        self.make_lm = make_lm
        self.transform = transform
        self.lm = make_lm(transform)
        self.t_ax = 0 if per_member_torques else None
        drv = driver(self.lm, batched=(per_member_torques, True, True))  # compiled once per layout
        self.init, self.propose, self.relinearize = drv.init, drv.propose, drv.relinearize
        self.propose_geodesic = drv.propose_geodesic
        self.residuals, self.linearize = drv.residuals, drv.linearize

    def solve(self, z, xs, torques, meas, sigma, max_iter: int, chunk: int | None = None, report=None):
        """LM from every member's (z, xs), in chunks of ``chunk`` members (memory: the
        Jacobian keeps every step of every rollout); returns the final :class:`LMState`
        (numpy arrays, leading batch axis)."""
        n = len(z)
        chunk = n if chunk is None else chunk
        parts = []
        for a in range(0, n, chunk):
            s = slice(a, min(a + chunk, n))
            tq = torques[s] if self.t_ax == 0 else torques
            args = (
                jnp.asarray(tq),
                jax.tree_util.tree_map(lambda m: jnp.asarray(m[s]), meas),
                {k: jnp.asarray(v[s]) for k, v in sigma.items()},
            )
            state = self.init(jnp.asarray(z[s]), jnp.asarray(xs[s]), *args)
            state, _ = iterate(
                self.propose,
                self.relinearize,
                state,
                args,
                max_iter,
                None if report is None else (lambda it, st, a=a: report(it, st, a)),
                geodesic=self.propose_geodesic,  # as the fit's solve switches to it
            )
            parts.append(jax.tree_util.tree_map(np.asarray, state))
        return jax.tree_util.tree_map(lambda *x: np.concatenate(x), *parts)

    def weighted_residuals(self, z, xs, torques, meas, sigma) -> np.ndarray:
        return np.asarray(
            self.residuals(
                jnp.asarray(z),
                jnp.asarray(xs),
                jnp.asarray(torques),
                jax.tree_util.tree_map(jnp.asarray, meas),
                {k: jnp.asarray(v) for k, v in sigma.items()},
            )
        )


def _member(tree, k: int):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[k], tree)


def fit_batch(
    batch: BatchLM,
    z,
    xs,
    torques,
    meas,
    sigma,
    datas: list[Data],
    max_iter: int,
    robust: bool,
    chunk: int | None = None,
    progress=None,
    model_form: dict[str, float] | None = None,
) -> dict:
    """Solve every member, then apply the fit's rules member by member: parameters at a
    bound held there (one-sided interval from the information before holding; the others
    solved again with them held, members with the same pattern together), unidentifiable
    directions without an interval.  ``datas[k]`` gives member k's degrees of freedom and
    segment count; ``robust``: segment-jackknife intervals (members with several segments);
    ``model_form``: the fit's model-form share per parameter
    (:attr:`identification.fit.run.FitResult.model_form`), added in quadrature as the fit
    adds it.  Returns the arrays of :class:`identification.studies.coverage.CoverageResult`."""
    transform = batch.transform
    free = transform.free
    p, n = len(free), len(z)
    state = batch.solve(z, xs, torques, meas, sigma, max_iter, chunk, progress)
    scales = {name: transform.scale(name) for name in free}
    total_rho = float(transform.base.rho1 + transform.base.rho2)
    out = {
        "estimates": np.zeros((n, p)),
        "std": np.full((n, p), np.nan),
        "lower": np.full((n, p), np.nan),
        "upper": np.full((n, p), np.nan),
        "at_bound": np.zeros((n, p), bool),
        "unidentifiable": np.zeros((n, p), bool),
        "converged": np.asarray(state.done).copy(),
    }

    def variances(sub: BatchLM, st, idx) -> dict[int, float]:
        # The fit's residual variance (residual_variance) of members idx (rows of st), each
        # with its own levels; their residuals in batches of ``chunk`` members.
        idx, n_free = np.asarray(idx), len(sub.transform.free)
        out_, streams = {}, []
        for j, k in enumerate(idx):
            if isinstance(datas[k], Data):
                streams.append(j)
            else:  # a residual function without streams: cost per degree of freedom
                out_[int(k)] = float(st.cost[j]) / datas[k].degrees_of_freedom(n_free)
        tq = torques[idx] if sub.t_ax == 0 else torques
        step = max(len(streams), 1) if chunk is None else chunk
        for a in range(0, len(streams), step):
            rows = np.asarray(streams[a : a + step])
            members = idx[rows]
            r = sub.weighted_residuals(
                st.z[rows],
                st.xs[rows],
                tq[rows] if sub.t_ax == 0 else tq,
                jax.tree_util.tree_map(lambda m: m[members], meas),
                {key: v[members] for key, v in sigma.items()},
            )
            for r_k, j, k in zip(r, rows, members):
                data = datas[k].with_sigma({key: float(v[k]) for key, v in sigma.items()})
                out_[int(k)] = residual_variance(r_k, data, float(st.cost[j]), n_free)
        return out_

    def record(k, tr, zk, blocks, s2, data):
        names = tr.free
        vals = tr.values(zk)
        segments = segment_contributions(blocks) if robust and data.n_seg > 1 else None
        unc = uncertainty(
            names,
            vals,
            tr.jacobian(zk),
            information(blocks),
            s2,
            segments=segments,
            systematic=None if not model_form else np.array([model_form.get(n_, 0.0) for n_ in names]),
        )
        for name in names:
            i = free.index(name)
            out["estimates"][k, i] = vals[name]
            if unc["ci95"][name] is None:
                out["unidentifiable"][k, i] = True
            else:
                out["std"][k, i] = unc["std"][name]
                out["lower"][k, i], out["upper"][k, i] = unc["ci95"][name]

    groups: dict[tuple, list[int]] = {}
    s2_all = variances(batch, state, np.arange(n))
    for k in range(n):
        vals = transform.values(state.z[k])
        bounds = at_bound(free, vals, scales, total_rho)
        groups.setdefault(tuple(sorted(bounds.items())), []).append(k)
        s2 = s2_all[k]
        if not bounds:
            record(k, transform, state.z[k], _member(state.blocks, k), s2, datas[k])
            continue
        report = bound_intervals(
            free, transform.jacobian(state.z[k]), information(_member(state.blocks, k)), s2, bounds
        )
        for name, rep in report.items():
            i = free.index(name)
            out["estimates"][k, i] = rep["bound"]
            out["lower"][k, i], out["upper"][k, i] = rep["ci95"]
            out["at_bound"][k, i] = True
    for key, members in groups.items():
        if not key:
            continue
        held = tuple(name for name in free if name not in dict(key))
        if not held:
            continue
        try:
            tr = Transform(transform.base.replace(**dict(key)), held)
        except mj.ParameterError:
            # A mass or inertia at zero: the fit cannot hold it there either (it has gone
            # astray); counted as not converged, with the intervals of the solve before.
            out["converged"][members] = False
            for k in members:
                record(k, transform, state.z[k], _member(state.blocks, k), s2_all[k], datas[k])
            continue
        sub = BatchLM(batch.make_lm, tr, batch.t_ax == 0)
        idx = np.asarray(members)
        z0 = np.stack([tr.z_of(transform.values(state.z[k])) for k in members])
        tq = torques[idx] if batch.t_ax == 0 else torques
        st = sub.solve(
            z0,
            state.xs[idx],
            tq,
            jax.tree_util.tree_map(lambda m: m[idx], meas),
            {k: v[idx] for k, v in sigma.items()},
            max_iter,
            chunk,
        )
        s2_held = variances(sub, st, idx)
        for j, k in enumerate(members):
            record(k, tr, st.z[j], _member(st.blocks, j), s2_held[k], datas[k])
            out["converged"][k] = bool(st.done[j])
    return out


def truth_bounds(transform: Transform) -> dict[str, float]:
    """The free parameters whose truth (``transform.base``) is at a bound."""
    free = transform.free
    return at_bound(
        free,
        {n: float(getattr(transform.base, n)) for n in free},
        {n: transform.scale(n) for n in free},
        float(transform.base.rho1 + transform.base.rho2),
    )


def z_at_truth(transform: Transform) -> np.ndarray:
    """z of the truth (``transform.base``): 0, except that a truth of zero has no z in log
    coordinates; there 1e-9 of the typical scale, zero to the model."""
    bounds = truth_bounds(transform)
    return np.array([np.log(1e-9) if n in bounds else 0.0 for n in transform.free])


def crb_at_truth(transform: Transform, lm: SegmentLM, x_true, torques, meas, sigma) -> np.ndarray:
    """Cramér-Rao bound (p,) of the values at the truth (``transform.base``): a parameter
    whose truth is at a bound gets the standard error in value coordinates there (the
    scale of its one-sided interval), the others theirs with those held (the fit's rule)."""
    free = transform.free
    bounds = truth_bounds(transform)
    z = z_at_truth(transform)
    info_z = information(driver(lm).linearize(jnp.asarray(z), x_true, torques, meas, sigma))
    D = transform.jacobian(z)
    crb = np.full(len(free), np.nan)
    inner = tuple(n for n in free if n not in bounds)
    if inner:  # the fit's own rule, unit noise factor: an unidentifiable direction has no bound (inf)
        ii = [free.index(n) for n in inner]
        unc = uncertainty(inner, dict.fromkeys(inner, 0.0), D[np.ix_(ii, ii)], info_z[np.ix_(ii, ii)], 1.0)
        for n in inner:
            crb[free.index(n)] = np.inf if unc["std"][n] is None else unc["std"][n]
    for n, rep in bound_intervals(free, D, info_z, 1.0, bounds).items():
        lo, hi = rep["ci95"]
        crb[free.index(n)] = (hi - lo) / 1.6448536269514722  # the one-sided 95% quantile back out
    return crb
