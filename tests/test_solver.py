"""The Levenberg-Marquardt step of :mod:`identification.fit.solver` on small problems whose
minimum an independent solver (scipy's ``least_squares``, tight tolerances) finds."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.extend.core import Literal
from scipy.optimize import least_squares

from identification.fit.solver import EDM_TOL, STATES_EDM_TOL, SegmentLM, driver, information, iterate

#: Three segments of 50 samples, each with its own offset (the "start state").
T = np.linspace(0.0, 2.0, 50)
#: Data the model exp(-a t) * c + offset cannot follow: a damped oscillation, so the
#: residuals at the minimum are large and systematic, as on a recording from another
#: engine, and Gauss-Newton (which drops their second-order term) converges linearly.
Y = np.stack([np.exp(-0.7 * T) * np.cos(1.3 * T + k) + 0.2 * k for k in range(3)])
SIGMA = 0.01


def misfit(z, x, inputs, meas, sigma):
    """One segment: z = (log a, c), x = (offset,), inputs the times, meas (y,)."""
    return (jnp.exp(-jnp.exp(z[0]) * inputs) * z[1] + x[0] - meas[0]) / sigma


LM = SegmentLM(misfit)


def stacked(v):
    """Every segment's residuals at v = (z, offsets), one vector (for scipy and jacfwd)."""
    return jnp.concatenate(
        [misfit(v[:2], v[2 + s : 3 + s], jnp.asarray(T), (jnp.asarray(Y[s]),), SIGMA) for s in range(3)]
    )


def _solve(max_iter):
    drv = driver(LM)
    args = (jnp.asarray(np.tile(T, (3, 1))), (jnp.asarray(Y),), SIGMA)
    state = drv.init(jnp.array([0.0, 1.0]), jnp.zeros((3, 1)), *args)
    return iterate(drv.propose, drv.relinearize, state, args, max_iter)


def _reference():
    def residuals(v):
        return np.asarray(stacked(jnp.asarray(v)))

    return least_squares(residuals, np.r_[0.0, 1.0, 0.0, 0.0, 0.0], xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")


def test_large_residual_fit_stops_within_a_fiftieth_of_a_standard_error_of_the_minimum():
    """The estimated distance to the minimum (EDM) ends the iteration: the point is within
    sqrt(2 EDM_TOL) = 0.02 standard errors of scipy's minimum, in every parameter."""
    state, iterations = _solve(200)
    assert bool(state.done) and iterations < 200
    assert 0.0 <= float(state.edm_params) < EDM_TOL
    assert 0.0 <= float(state.edm) - float(state.edm_params) < STATES_EDM_TOL
    ref = _reference()
    assert ref.success
    std = np.sqrt(np.diag(np.linalg.inv(information(state.blocks))))
    off = (np.asarray(state.z) - ref.x[:2]) / std
    assert np.all(np.abs(off) < np.sqrt(2 * EDM_TOL)), off
    # The cost at the minimum is far above the number of residuals: the model does not
    # follow the data, the case the EDM test is there for.
    assert ref.cost * 2 > 100 * Y.size


def test_edm_is_the_cost_decrease_gauss_newton_promises():
    """At the start (far from the minimum) the EDM equals r^T J (J^T J)^-1 J^T r, computed
    here from the whole Jacobian with numpy."""
    state, _ = _solve(1)  # its EDM is that of the starting point, where it stepped from
    v = jnp.array([0.0, 1.0, 0.0, 0.0, 0.0])
    J, r = np.asarray(jax.jacfwd(stacked)(v)), np.asarray(stacked(v))
    expected = r @ J @ np.linalg.solve(J.T @ J, J.T @ r)
    assert float(state.edm) == pytest.approx(expected, rel=1e-6)
    # The parameters' part: what the whole step promises beyond a step of the start states
    # (the last three unknowns) alone, r^T (P_J - P_Jx) r with P the projections.
    Jx = J[:, 2:]
    states_alone = r @ Jx @ np.linalg.solve(Jx.T @ Jx, Jx.T @ r)
    assert float(state.edm_params) == pytest.approx(expected - states_alone, rel=1e-6)
    assert 0.0 < float(state.edm_params) < float(state.edm)


def valley(z, x, inputs, meas, sigma):
    """Rosenbrock's valley, narrowed: z = (u, v) with v = u^2 along its floor, the minimum
    at (1, 1); the state x only fits its own datum."""
    return jnp.stack([1000.0 * (z[1] - z[0] ** 2), 1 - z[0], x[0] - meas[0]]) / sigma


def _valley(geodesic: bool, max_iter: int = 200):
    drv = driver(SegmentLM(valley))
    args = (jnp.zeros((1, 1)), (jnp.zeros((1,)),), 1.0)
    state = drv.init(jnp.array([-1.2, 1.0]), jnp.zeros((1, 1)), *args)
    switched = []
    state, it = iterate(
        drv.propose,
        drv.relinearize,
        state,
        args,
        max_iter,
        geodesic=drv.propose_geodesic if geodesic else None,
        on_switch=switched.append,
    )
    return state, it, switched


def test_lm_crawling_along_a_curved_valley_switches_to_geodesic_acceleration():
    """Plain LM alternates accepted and rejected steps along the curved floor and does not
    reach the minimum in 200 steps; once it has crawled (CRAWL_REJECTIONS rejected and as many
    accepted among CRAWL_WINDOW steps) :func:`iterate` switches to geodesic acceleration, which does."""
    plain, _, _ = _valley(False)
    assert not bool(plain.done)
    assert np.max(np.abs(np.asarray(plain.z) - 1.0)) > 0.1
    state, iterations, switched = _valley(True)
    assert len(switched) == 1 and switched[0] < 60
    assert bool(state.done) and iterations < 200
    np.testing.assert_allclose(np.asarray(state.z), [1.0, 1.0], atol=1e-3)


def test_a_well_posed_fit_never_switches():
    """The large-residual problem above converges with plain steps: no switch, so no
    geodesic program is compiled for it."""
    drv = driver(LM)
    args = (jnp.asarray(np.tile(T, (3, 1))), (jnp.asarray(Y),), SIGMA)
    state = drv.init(jnp.array([0.0, 1.0]), jnp.zeros((3, 1)), *args)
    switched = []
    state, _ = iterate(
        drv.propose, drv.relinearize, state, args, 200, geodesic=drv.propose_geodesic, on_switch=switched.append
    )
    assert bool(state.done) and switched == []


def _factorisations_in_order(jaxpr) -> list[bool]:
    """For each top-level equation of ``jaxpr`` that factorises a matrix (an ``lu`` at any
    depth), whether it depends, through the data, on the one before it."""

    def has_lu(eqn) -> bool:
        if eqn.primitive.name == "lu":
            return True
        subs = [getattr(p, "jaxpr", p) for p in eqn.params.values()]
        return any(has_lu(e) for s in subs if hasattr(s, "eqns") for e in s.eqns)

    depends: dict = {}  # variable -> the indices of the factorising equations it comes from
    chain, last = [], None
    for k, eqn in enumerate(jaxpr.eqns):
        before = set().union(*(depends.get(v, set()) for v in eqn.invars if not isinstance(v, Literal)))
        if has_lu(eqn):
            chain.append(last is None or last in before)
            last = k
            before = before | {k}
        for v in eqn.outvars:
            depends[v] = before
    return chain


@pytest.mark.parametrize("geodesic", [False, True])
def test_a_step_runs_its_lapack_factorisations_one_after_another(geodesic):
    """XLA's CPU runtime runs independent operations at once, and two LAPACK factorisations
    side by side, each waiting for the thread pool it splits its batch over, never return
    on a 2-thread pool (a vmap-ed bootstrap hung for an hour on jax 0.10.2).  So every
    factorisation of a step, the geodesic one's included, waits for the one before."""
    args = (jnp.asarray(np.tile(T, (3, 1))), (jnp.asarray(Y),), SIGMA)
    state = LM.relinearize(LM.init(jnp.array([0.0, 1.0]), jnp.zeros((3, 1)), *args), *args)
    jaxpr = jax.make_jaxpr(lambda s: LM.propose(s, *args, geodesic=geodesic))(state).jaxpr
    # C's and the reduced H's, twice with geodesic (the second pair inside the trial's loop).
    assert _count_lu(jaxpr) == (4 if geodesic else 2)
    # In order at the top level, and within every nested computation (the trial's loop and
    # its branch): each factorisation depends on the one before it.
    for sub in [jaxpr, *_nested(jaxpr)]:
        chain = _factorisations_in_order(sub)
        assert all(chain), chain


def _nested(jaxpr):
    """Every jaxpr nested in ``jaxpr``'s equations (loop bodies, branches), at any depth."""
    out = []
    for eqn in jaxpr.eqns:
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else [p]:
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    out += [sub, *_nested(sub)]
    return out


def _count_lu(jaxpr) -> int:
    return sum(e.primitive.name == "lu" for sub in [jaxpr, *_nested(jaxpr)] for e in sub.eqns)


def test_a_solve_read_back_from_the_exported_program_computes_the_same(tmp_path, monkeypatch):
    """Where the compilation cache is on, the compiled solve is kept traced and lowered
    (jax.export) beside it: a later process reads it instead of tracing (3 s a program on
    the bundled fit).  Written once, read back without exporting again, the same numbers
    bit for bit as the plain program."""
    from identification.fit import solver

    args = (jnp.asarray(np.tile(T, (3, 1))), (jnp.asarray(Y),), SIGMA)
    start = (np.array([0.0, 1.0]), np.zeros((3, 1)))
    monkeypatch.setattr(solver, "_exported_folder", lambda: None)
    plain = solver.solve(LM, *start, *args, max_steps=200)
    monkeypatch.setattr(solver, "_exported_folder", lambda: tmp_path)
    monkeypatch.setattr(solver, "_EXPORTED", {})
    written = solver.solve(LM, *start, *args, max_steps=200)
    files = list(tmp_path.glob("*.stablehlo"))
    assert len(files) == 1 and files[0].stat().st_size > 1000
    # As a new process would: nothing held in memory, and exporting again is an error.
    monkeypatch.setattr(solver, "_EXPORTED", {})

    class ExportedAgain(BaseException):  # not an Exception: the solver's fallback must not catch it
        pass

    def no_export(*a, **k):
        raise ExportedAgain("traced and exported again instead of reading the file")

    monkeypatch.setattr(jax.export, "export", no_export)
    read = solver.solve(LM, *start, *args, max_steps=200)
    for a, b, c in zip(*(jax.tree_util.tree_leaves(s) for s in (plain, written, read))):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
        np.testing.assert_array_equal(np.asarray(c), np.asarray(a))
    assert bool(read.lm.done) and int(read.iterations) < 200
