"""Running the Levenberg-Marquardt step of :mod:`identification.fit.lm`: the compiled solve, its
exported-program cache, and the per-method driver the studies still use.

:func:`solve` runs a whole solve as one compiled program per layout: the states-only
warm-up, the damped step, acceptance, the EDM test, relinearisation after an accepted
step and the switch to geodesic acceleration (where plain LM crawls along a curved
valley: weak excitation, m0, J0 and J1 correlated above 0.99, steps accepted and rejected
in turn; :data:`~identification.fit.lm.GEODESIC_STEP`) are one ``lax.while_loop`` over a
:class:`SolveState` carry of fixed dtypes, its limits data (:class:`SolveControl`), so
that every budget and every chunk of progress runs the same program.
:class:`~identification.fit.lm.FitResiduals` is the fit's residual function, with the free set
and the mounting as data, so that every free set runs that program too.  Where the
compilation cache is on, the program is kept traced and lowered beside it
(``jax.export``), so that a new process does not trace it again.

The single steps of :class:`~identification.fit.lm.SegmentLM` (``init``, ``propose``,
``relinearize``) are what the studies still drive from Python (:func:`driver` compiles
them once per method and layout, :func:`iterate` drives them).  The fit pads its shapes to
bucket sizes (:func:`identification.fit.stages.padded`), so that recordings of other lengths
have the same shapes.

The building blocks (:class:`~identification.fit.lm.SegmentLM`, its state and blocks, the
residual functions, :func:`~identification.fit.lm.information`) live in
:mod:`identification.fit.lm`; every public name of it is re-exported here, so that
``from identification.fit.solver import SegmentLM`` works as it always has.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import mecanum_jax as mj
from mecanum_jax._atomic import atomic_path

from .lm import EDM_DAMPING as EDM_DAMPING
from .lm import EDM_TOL as EDM_TOL
from .lm import GEODESIC_ALPHA as GEODESIC_ALPHA
from .lm import GEODESIC_STEP as GEODESIC_STEP
from .lm import LAMBDA_MAX as LAMBDA_MAX
from .lm import MAX_PARAM_STEP as MAX_PARAM_STEP
from .lm import STATES_EDM_TOL as STATES_EDM_TOL
from .lm import (
    Blocks,
    DynamicsResiduals,
    FitResiduals,
    LMState,
    SegmentLM,
    fresh_state,
    information,
    normal_blocks,
    segment_contributions,
)
from .types import Array

__all__ = [
    "Blocks",
    "LMState",
    "SegmentLM",
    "DynamicsResiduals",
    "FitResiduals",
    "SolveState",
    "SolveControl",
    "solve",
    "Driver",
    "driver",
    "information",
    "iterate",
    "segment_contributions",
]

#: :func:`iterate` turns geodesic acceleration on for the rest of a solve once a member not
#: yet done has had at least :data:`CRAWL_REJECTIONS` rejected and as many accepted steps
#: among its last :data:`CRAWL_WINDOW`.  Only then: its step computes the Jacobian again (forward mode)
#: and two more rollouts, and on a well-posed fit it saves no iterations (the bundled run,
#: geodesic throughout: 42 iterations instead of 28, compiling 143 s instead of 117 s with
#: the cache off while another job ran).
CRAWL_WINDOW = 20
CRAWL_REJECTIONS = 5
#: No switch before this many steps of a solve: well-posed stages converge within it
#: (the bundled run: 28 over all its stages), and near a minimum reached to rounding LM
#: can accept and reject in turn too, where a switch would only cost compiles.
CRAWL_START = 30


@functools.cache
def _compiled(method: str, in_axes: tuple | None, states_only: bool = False, geodesic: bool = False):
    """``SegmentLM.<method>`` jitted with the LM static, vmapped over ``in_axes`` of the
    arguments after it (None: not vmapped); built once per (method, in_axes, states_only,
    geodesic), so that jax's cache of compiled programs (keyed on the LM and the shapes)
    is kept."""
    fn = getattr(SegmentLM, method)
    if states_only or geodesic:
        fn = functools.partial(fn, states_only=states_only, geodesic=geodesic)

    def run(lm, *args):
        bound = functools.partial(fn, lm)
        return bound(*args) if in_axes is None else jax.vmap(bound, in_axes=in_axes)(*args)

    return jax.jit(run, static_argnums=0)


class Driver(NamedTuple):
    """The methods of one :class:`SegmentLM`, compiled (see :func:`driver`); each takes
    the method's own arguments."""

    init: Callable
    propose: Callable
    propose_states: Callable  # propose with states_only=True
    propose_geodesic: Callable  # propose with geodesic=True
    relinearize: Callable
    residuals: Callable
    linearize: Callable
    cost: Callable


def driver(lm: SegmentLM, batched: tuple[bool, bool, bool] | None = None) -> Driver:
    """``lm``'s methods jitted (and vmapped) once per layout and reused by every LM of the
    same static configuration and shapes: a second fit of a same-shaped problem traces
    and compiles nothing.

    ``batched``: None for one problem; else which of (inputs, meas, sigma) carry the batch
    axis that z, xs and the LM state carry: ``(False, False, False)`` for starting points
    sharing the data, ``(True, False, False)`` for candidates with their own torques,
    ``(False, True, True)`` for noise realisations of one torque programme."""
    if batched is None:
        point = stateful = None
    else:
        extra = tuple(0 if b else None for b in batched)
        point, stateful = (0, 0) + extra, (0,) + extra

    def bind(method, axes, states_only=False, geodesic=False):
        return functools.partial(_compiled(method, axes, states_only, geodesic), lm)

    return Driver(
        init=bind("init", point),
        propose=bind("propose", stateful),
        propose_states=bind("propose", stateful, True),
        propose_geodesic=bind("propose", stateful, False, True),
        relinearize=bind("relinearize", stateful),
        residuals=bind("residuals", point),
        linearize=bind("linearize", point),
        cost=bind("cost", point),
    )


def iterate(
    propose, relinearize, state: LMState, args: tuple, max_iter: int, on_iteration=None, geodesic=None, on_switch=None
):
    """Drive LM from ``state`` until it is done or ``max_iter`` steps: ``propose`` and
    ``relinearize`` are :class:`SegmentLM`'s (jitted, and ``vmap``-ed over a batch or not;
    the batch runs until every member is done), ``args`` what they take after the state.
    A Jacobian is computed only where the last step was accepted, and once more at the end
    where the blocks are stale, so the returned blocks belong to the returned point (what
    :func:`information` needs).  ``on_iteration(it, state)`` is called after each step.

    ``geodesic``: the propose with geodesic acceleration (:attr:`Driver.propose_geodesic`),
    used for the rest of the budget once a member crawls (:data:`CRAWL_REJECTIONS`);
    ``on_switch(it)`` is then called once.  Returns ``(state, iterations)``."""
    it = 0
    history: list[np.ndarray] = []
    for it in range(1, max_iter + 1):
        if np.asarray(state.accepted).any():
            state = relinearize(state, *args)
        state = propose(state, *args)
        if on_iteration is not None:
            on_iteration(it, state)
        done = np.asarray(state.done)
        if done.all():
            break
        if geodesic is not None and propose is not geodesic:
            # Crawling is steps accepted and rejected in turn; rejections alone are a minimum
            # reached to rounding (noise-free data), where the damping rises to LAMBDA_MAX.
            history = (history + [np.asarray(state.accepted)])[-CRAWL_WINDOW:]
        if geodesic is not None and propose is not geodesic and it >= CRAWL_START:
            accepted = np.sum(history, axis=0)
            crawling = (len(history) - accepted >= CRAWL_REJECTIONS) & (accepted >= CRAWL_REJECTIONS) & ~done
            if crawling.any():
                propose = geodesic
                if on_switch is not None:
                    on_switch(it)
    if np.asarray(state.accepted).any():
        state = relinearize(state, *args)
    return state, it


# ------------------------------------------------------------------ the compiled solve


class SolveState(NamedTuple):
    """The carry of the compiled solve (:func:`solve`): the LM state and what the loop
    itself decides from (every entry strongly typed, so that one program serves every
    call).

    Attributes:
        lm: the :class:`LMState`.
        iterations: steps taken in all (the states-only warm-up included).
        warmup: steps taken in the warm-up (start states alone, z held).
        in_warmup: whether the next step moves the start states alone.
        accepted_history: (CRAWL_WINDOW,) bool, the last steps' acceptance (ring buffer,
            slot ``steps % CRAWL_WINDOW``) while plain LM runs.
        geodesic: whether steps carry geodesic acceleration (:data:`GEODESIC_STEP`).
        switched_at: the step after which geodesic acceleration came on (-1: never).
        Jz, Jx: (S, k, p), (S, k, n) the Jacobian where ``lm.blocks`` were formed (what
            geodesic acceleration needs, kept so that it costs no second Jacobian).
        r: (S, k) the weighted residuals at the current point (after :func:`solve`).
    """

    lm: LMState
    iterations: Array
    warmup: Array
    in_warmup: Array
    accepted_history: Array
    geodesic: Array
    switched_at: Array
    Jz: Array
    Jx: Array
    r: Array

    @property
    def steps(self) -> Array:
        """Steps of the solve proper (the warm-up not counted)."""
        return self.iterations - self.warmup


class SolveControl(NamedTuple):
    """The traced limits of one call of the compiled solve (int32 scalars, bool): data,
    so that every budget, chunk and choice runs the same program."""

    warmup: Array  # steps of the states-only warm-up (0: none)
    max_steps: Array  # steps of the solve proper
    stop: Array  # the call returns once ``iterations`` reaches this (a chunk's end)
    allow_geodesic: Array  # whether crawling switches geodesic acceleration on


def start_state(
    lm: SegmentLM, z, xs, inputs, meas, sigma, batched: tuple[bool, bool, bool] | None = None
) -> SolveState:
    """The carry at (z, xs), built on the host: not yet linearised, its cost set by the
    first relinearisation.  ``batched`` as in :func:`solve` (z (B, p), xs (B, S, n))."""
    z, xs = np.asarray(z, float), np.asarray(xs, float)
    k = _residual_size(lm, z.shape[-1], xs.shape[-1], inputs, meas, sigma, batched)
    S, n = xs.shape[-2:]
    p = z.shape[-1]
    lead = z.shape[:-1]

    def zeros(*shape, dtype=float):
        return np.zeros(lead + shape, dtype)

    blocks = Blocks(zeros(S, p, p), zeros(S, p, n), zeros(S, n, n), zeros(S, p), zeros(S, n))
    state = LMState(
        z,
        xs,
        np.full(lead, 1e-3),
        np.full(lead, 2.0),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        np.full(lead, np.inf),
        zeros(dtype=bool),
        np.ones(lead, bool),
        blocks,
    )
    ints = zeros(dtype=np.int32)
    return SolveState(
        state,
        ints,
        ints,
        zeros(dtype=bool),
        zeros(CRAWL_WINDOW, dtype=bool),
        zeros(dtype=bool),
        ints - 1,
        zeros(S, k, p),
        zeros(S, k, n),
        zeros(S, k),
    )


def _residual_size(lm, p: int, n: int, inputs, meas, sigma, batched) -> int:
    """Residuals per segment, from their shape (:func:`jax.eval_shape`: traced once per
    layout, compiles nothing)."""
    lead = [1 + bool(b) for b in (batched or (False, False, False))]

    def per_segment(skip):
        return lambda a: jax.ShapeDtypeStruct(np.shape(a)[skip:], _dtype(a))

    one_input = jax.tree_util.tree_map(per_segment(lead[0]), inputs)
    one_meas = jax.tree_util.tree_map(per_segment(lead[1]), meas)
    one_sigma = jax.tree_util.tree_map(per_segment(lead[2] - 1), sigma)
    leaves, tree = jax.tree_util.tree_flatten((one_input, one_meas, one_sigma))
    key = (lm, p, n, tree, tuple((a.shape, a.dtype) for a in leaves))
    if key not in _SIZES:
        out = jax.eval_shape(
            lm.segment_fn,
            jax.ShapeDtypeStruct((p,), np.float64),
            jax.ShapeDtypeStruct((n,), np.float64),
            one_input,
            one_meas,
            one_sigma,
        )
        _SIZES[key] = int(out.shape[0])
    return _SIZES[key]


def _dtype(a):
    """``a``'s dtype without copying a device array to the host (Python scalars included)."""
    return a.dtype if hasattr(a, "dtype") else np.asarray(a).dtype


#: Residuals per segment of each layout seen (:func:`_residual_size`).
_SIZES: dict = {}


def _relinearize(lm: SegmentLM, carry: SolveState, inputs, meas, sigma) -> SolveState:
    """Fresh blocks, Jacobian and residuals at the current point; the first time, the
    cost too (the start state's is a placeholder)."""
    st = carry.lm
    r, Jz, Jx = lm.values_and_jacobians(st.z, st.xs, inputs, meas, sigma)
    first = jnp.isinf(st.cost) & (carry.iterations == 0)
    cost = jnp.where(first, jnp.sum(r**2), st.cost)
    st = st._replace(blocks=normal_blocks(Jz, Jx, r), accepted=jnp.zeros((), bool), cost=cost)
    return carry._replace(lm=st, Jz=Jz, Jx=Jx, r=r)


def _maybe_relinearize(lm, carry, inputs, meas, sigma):
    return jax.lax.cond(carry.lm.accepted, lambda c: _relinearize(lm, c, inputs, meas, sigma), lambda c: c, carry)


def _solve_step(lm: SegmentLM, carry: SolveState, inputs, meas, sigma, control: SolveControl) -> SolveState:
    """One LM step of the compiled solve: the damped step (with geodesic acceleration once
    on), then the loop's own decisions (the warm-up's end, the switch to geodesic
    acceleration).  The blocks must belong to the current point (relinearised after an
    accepted step)."""
    new = lm._propose(carry.lm, inputs, meas, sigma, carry.in_warmup, carry.geodesic, (carry.Jz, carry.Jx, carry.r))
    iterations = carry.iterations + 1
    warmup = carry.warmup + carry.in_warmup.astype(jnp.int32)
    # The warm-up ends when it has converged or used its steps; the solve proper then
    # starts afresh from its states, as a new LM would (damping, convergence tests).
    end_warmup = carry.in_warmup & (new.done | (warmup >= control.warmup))
    restart = fresh_state(new.z, new.xs, new.cost, new.blocks)._replace(accepted=new.accepted)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(end_warmup, a, b), restart, new)
    in_warmup = carry.in_warmup & ~end_warmup
    # Crawling (CRAWL_REJECTIONS) turns geodesic acceleration on for the rest of the solve.
    steps = iterations - warmup
    counted = ~carry.in_warmup & ~carry.geodesic
    slot = jnp.mod(steps - 1, CRAWL_WINDOW)
    history = jnp.where(counted, carry.accepted_history.at[slot].set(new.accepted), carry.accepted_history)
    accepted = jnp.sum(history.astype(jnp.int32))
    window = jnp.minimum(steps, CRAWL_WINDOW)
    crawling = (window - accepted >= CRAWL_REJECTIONS) & (accepted >= CRAWL_REJECTIONS) & ~new.done
    switch = counted & control.allow_geodesic & (steps >= CRAWL_START) & crawling
    return carry._replace(
        lm=new,
        iterations=iterations,
        warmup=warmup,
        in_warmup=in_warmup,
        accepted_history=history,
        geodesic=carry.geodesic | switch,
        switched_at=jnp.where(switch, steps, carry.switched_at),
    )


def _advance(lm: SegmentLM, carry: SolveState, inputs, meas, sigma, control: SolveControl) -> SolveState:
    """Steps until done, out of steps, or at ``control.stop``; then the blocks, Jacobian
    and residuals of the point reached (so that they belong to it, as :func:`information`
    needs)."""

    def going(c):
        steps_left = c.in_warmup | (c.steps < control.max_steps)
        return ~c.lm.done & steps_left & (c.iterations < control.stop)

    def body(c):
        # The Jacobian appears once in the program: the pass after the last step only
        # relinearises (the loop runs while a step is due or the blocks are stale).
        c = _maybe_relinearize(lm, c, inputs, meas, sigma)
        return jax.lax.cond(going(c), lambda c: _solve_step(lm, c, inputs, meas, sigma, control), lambda c: c, c)

    carry = carry._replace(in_warmup=carry.in_warmup | ((carry.iterations == 0) & (control.warmup > 0)))
    return jax.lax.while_loop(lambda c: going(c) | c.lm.accepted, body, carry)


@functools.cache
def _compiled_solve(in_axes: tuple | None):
    def run(lm, carry, inputs, meas, sigma, control):
        if in_axes is None:
            return _advance(lm, carry, inputs, meas, sigma, control)
        return jax.vmap(functools.partial(_advance, lm), in_axes=in_axes + (None,))(carry, inputs, meas, sigma, control)

    return jax.jit(run, static_argnums=0)


#: Steps per call of the compiled solve: the host reports progress between calls.
CHUNK = 5


def _program(lm: SegmentLM, in_axes, args) -> Callable:
    """The compiled solve for ``lm``, ``in_axes`` and the shapes of ``args`` (carry,
    inputs, meas, sigma): ``program(carry, inputs, meas, sigma, control) -> carry``.

    Where JAX's persistent compilation cache is on (the command line turns it on), the
    program is also kept traced and lowered (``jax.export``, StableHLO) in a folder
    beside it, keyed on the layout and on the source of both packages: XLA's cache saves
    the backend compile only, and tracing this program took 3 s a new process, on every
    fit (the bundled run's: two such programs).  A program read back computes the same
    numbers (bit for bit, tested)."""
    jitted = functools.partial(_compiled_solve(in_axes), lm)
    folder = _exported_folder()
    if folder is None:
        return jitted
    leaves, treedef = jax.tree_util.tree_flatten((*args, _CONTROL_SHAPE))
    key = _export_key(lm, in_axes, treedef, leaves)
    if key in _EXPORTED:
        return _EXPORTED[key]
    path = folder / f"{key}.stablehlo"
    exported = None
    try:
        exported = jax.export.deserialize(bytearray(path.read_bytes())) if path.exists() else None
    except Exception:  # a damaged or foreign entry: trace and write it again
        exported = None
    if exported is None:

        def flat(*leaves_):
            carry, inputs, meas, sigma, control = jax.tree_util.tree_unflatten(treedef, leaves_)
            return jax.tree_util.tree_leaves(_compiled_solve(in_axes)(lm, carry, inputs, meas, sigma, control))

        shapes = [jax.ShapeDtypeStruct(np.shape(a), _dtype(a)) for a in leaves]
        try:
            exported = jax.export.export(jax.jit(flat))(*shapes)
            folder.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:  # a fit beside this one never reads half a program
                tmp.write_bytes(exported.serialize())
        except Exception:  # export or serialisation unavailable here: the plain program
            _EXPORTED[key] = jitted
            return jitted
    call = jax.jit(exported.call)
    out_tree = jax.tree_util.tree_structure(args[0])

    device = jax.devices()[0]

    def program(carry, inputs, meas, sigma, control):
        # Committed to the device every time: a host array's first call and a device
        # array's later ones would otherwise lower with other shardings, compiling twice.
        leaves_ = jax.device_put(jax.tree_util.tree_leaves((carry, inputs, meas, sigma, control)), device)
        return jax.tree_util.tree_unflatten(out_tree, call(*leaves_))

    _EXPORTED[key] = program
    return program


#: A :class:`SolveControl`'s leaves, for the exported program's signature.
_CONTROL_SHAPE = SolveControl(np.int32(0), np.int32(0), np.int32(0), np.asarray(False))
#: Exported programs read or written in this process, by key.
_EXPORTED: dict = {}


def _exported_folder():
    """Where exported programs are kept: beside JAX's persistent compilation cache (None
    where that is off)."""
    from pathlib import Path

    folder = jax.config.jax_compilation_cache_dir
    return Path(folder) / "mecanum-jax-exported" if folder else None


@functools.cache
def _source_digest() -> str:
    """A digest of every Python source file of both packages, of the JAX and jaxlib
    versions and of the settings that change a program (float64, XLA's flags): an
    exported program is read back only by the code that wrote it."""
    import hashlib
    import os
    from pathlib import Path

    import jaxlib

    h = hashlib.sha256()
    for package in (Path(mj.__file__).parent, Path(__file__).parent.parent):
        for f in sorted(package.rglob("*.py")):
            h.update(str(f.relative_to(package.parent)).encode())
            h.update(f.read_bytes())
    x64 = jax.config.read("jax_enable_x64")
    h.update(f"{jax.__version__} {jaxlib.__version__} {x64} {os.environ.get('XLA_FLAGS', '')}".encode())
    return h.hexdigest()


def _export_key(lm, in_axes, treedef, leaves) -> str:
    import hashlib

    signature = repr((lm, in_axes, str(treedef), [(np.shape(a), str(_dtype(a))) for a in leaves]))
    return hashlib.sha256((_source_digest() + signature).encode()).hexdigest()[:32]


def solve(
    lm: SegmentLM,
    z,
    xs,
    inputs,
    meas,
    sigma,
    max_steps: int,
    warmup: int = 0,
    batched: tuple[bool, bool, bool] | None = None,
    geodesic: bool = True,
    on_chunk=None,
    chunk: int = CHUNK,
) -> SolveState:
    """LM from (z, xs) in one compiled program per layout: an optional states-only
    warm-up of ``warmup`` steps (z held: the start states fitted to the start's
    parameters first), then up to ``max_steps`` steps of everything, switching to
    geodesic acceleration where plain LM crawls (``geodesic``; :data:`CRAWL_REJECTIONS`).

    The loop runs inside ``lax.while_loop``; the host calls it every ``chunk`` steps
    (the same program: the limits are data, :class:`SolveControl`) and calls
    ``on_chunk(carry)`` after each, for progress.  ``batched`` as in :func:`driver`
    (None: one problem, where the loop's branches are real; a batch runs until every
    member is done).  A second solve of the same layout, with any budget, compiles
    nothing.  Returns the final :class:`SolveState` (its blocks, Jacobian and residuals
    at its point)."""
    if batched is None:
        in_axes = None
    else:
        in_axes = (0,) + tuple(0 if b else None for b in batched)
    carry = start_state(lm, z, xs, inputs, meas, sigma, batched)
    program = _program(lm, in_axes, (carry, inputs, meas, sigma))
    total = max_steps + warmup
    stop = 0
    while True:
        stop = min(stop + chunk, total) if on_chunk is not None else total
        control = SolveControl(
            np.asarray(warmup, np.int32),
            np.asarray(max_steps, np.int32),
            np.asarray(stop, np.int32),
            np.asarray(geodesic),
        )
        carry = program(carry, inputs, meas, sigma, control)
        if on_chunk is not None:
            on_chunk(carry)
        # Members still going stopped at the chunk's end; the others are done or out of steps.
        going = (np.asarray(carry.iterations) >= stop) & ~np.asarray(carry.lm.done)
        if stop >= total or not going.any():
            return carry
