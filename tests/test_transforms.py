"""jit, vmap, grad, jacfwd, chunking and sharding go through the rollout unchanged."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_params

import mecanum_jax as mj

DT = 0.01


def _torques(seed, n=80):
    rng = np.random.default_rng(seed)
    return np.repeat(rng.normal(scale=0.5, size=(n // 20, 4)), 20, axis=0)


def _loss(params, x0, torques):
    traj = mj.simulate(params, x0, torques, DT)
    return (
        jnp.sum(traj.pose[-1] ** 2)
        + 0.1 * jnp.sum(traj.pose[:, :2] ** 2) * DT
        + 1e-3 * jnp.sum(traj.wheel_angles[-1] ** 2)
    )


def test_grad_matches_central_differences_for_every_parameter():
    rng = np.random.default_rng(0)
    p = random_params(rng, friction=True, omega_s=0.5).replace(b_roller=0.2)
    x0 = mj.State(jnp.array([0.0, 0.0, 0.1]), jnp.array([0.2, 0.1, 0.3]), jnp.zeros(4))
    torques = _torques(1)
    loss = jax.jit(_loss)
    grad = jax.grad(loss)(p, x0, torques)
    for name in mj.PARAM_NAMES:
        value = float(getattr(p, name))
        h = 1e-5 * abs(value)
        fd = (
            float(loss(p.replace(**{name: value + h}), x0, torques))
            - float(loss(p.replace(**{name: value - h}), x0, torques))
        ) / (2 * h)
        g = float(getattr(grad, name))
        assert g == pytest.approx(fd, rel=1e-5, abs=1e-9 * abs(float(loss(p, x0, torques))) / abs(value)), name


def test_jacfwd_wrt_initial_state_matches_differences():
    p = mj.nexus_params(rho1=0.15, b=0.002, tau_c=0.02)
    torques = _torques(2)

    def final_pose(velocity):
        x0 = mj.State(jnp.zeros(3), velocity, jnp.zeros(4))
        return mj.simulate(p, x0, torques, DT).pose[-1]

    v0 = jnp.array([0.3, -0.2, 0.4])
    jac = jax.jacfwd(final_pose)(v0)
    h = 1e-6
    fd = np.stack([(final_pose(v0.at[i].add(h)) - final_pose(v0.at[i].add(-h))) / (2 * h) for i in range(3)], axis=1)
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)


def test_jit_and_vmap_equal_unbatched_in_any_combination():
    rng = np.random.default_rng(3)
    ps = [random_params(rng, friction=True) for _ in range(3)]
    x0s = [
        mj.State(jnp.array([0.0, 0.1 * i, 0.2 * i]), jnp.array([0.1 * i, 0.0, -0.2]), jnp.zeros(4)) for i in range(3)
    ]
    taus = [_torques(10 + i) for i in range(3)]
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    run = lambda p, x0, tq: mj.simulate(p, x0, tq, DT).pose  # noqa: E731
    single = [np.asarray(run(ps[i], x0s[i], taus[i])) for i in range(3)]
    # jit fuses operations (e.g. into FMAs), so eager and compiled agree to rounding.
    np.testing.assert_allclose(jax.jit(run)(ps[1], x0s[1], taus[1]), single[1], rtol=1e-13, atol=1e-13)
    all_batched = jax.vmap(run)(stack(ps), stack(x0s), jnp.stack(taus))
    for i in range(3):
        np.testing.assert_allclose(all_batched[i], single[i], rtol=1e-13, atol=1e-13)
    params_only = jax.vmap(run, in_axes=(0, None, None))(stack(ps), x0s[0], taus[0])
    np.testing.assert_allclose(params_only[2], run(ps[2], x0s[0], taus[0]), rtol=1e-13, atol=1e-13)
    torques_only = jax.vmap(run, in_axes=(None, None, 0))(ps[0], x0s[0], jnp.stack(taus))
    np.testing.assert_allclose(torques_only[1], run(ps[0], x0s[0], taus[1]), rtol=1e-13, atol=1e-13)


def test_second_call_with_new_values_does_not_recompile():
    traces = []

    @jax.jit
    def final(p, tq):
        traces.append(1)
        return mj.simulate(p, mj.rest_state(), tq, DT).pose[-1]

    a = final(mj.nexus_params(rho1=0.2), _torques(4))
    b = final(mj.nexus_params(rho1=0.17, b=0.01), _torques(5))
    assert len(traces) == 1
    assert not np.allclose(a, b)


def _variants(n, seed=0):
    rng = np.random.default_rng(seed)
    base = mj.nexus_params(b=0.002, tau_c=0.01)
    params = base.replace(
        rho1=jnp.asarray(rng.uniform(0.1, 0.3, n)),
        m0=jnp.asarray(rng.uniform(15, 25, n)),
        b=jnp.full(n, 0.002),
        **{
            k: jnp.full(n, float(getattr(base, k)))
            for k in ("m1", "J0", "J1", "J2", "rho2", "l", "R", "tau_c", "omega_s", "b_roller", "k_y", "k_psi")
        },
    )
    return params


def _final_pose(p):
    sc = mj.paper_scenario("forward-right", dt=0.02)
    return mj.simulate(p, mj.rest_state(), sc.torques, sc.dt).pose[-1]


BLOCK = 4


def test_chunked_batches_are_bit_identical_to_one_call():
    params = _variants(10)
    one_call = mj.map_batched(_final_pose, params, block_size=BLOCK)
    for chunk in (3, 7, 10):
        np.testing.assert_array_equal(mj.map_batched(_final_pose, params, chunk_size=chunk, block_size=BLOCK), one_call)
    # A plain vmap of one block is the same program: bit for bit.
    first_block = jax.tree_util.tree_map(lambda x: x[:BLOCK], params)
    np.testing.assert_array_equal(jax.jit(jax.vmap(_final_pose))(first_block), one_call[:BLOCK])
    # A plain vmap over all 10 is compiled for another length: equal to rounding.
    plain = np.asarray(jax.jit(jax.vmap(_final_pose))(params))
    np.testing.assert_allclose(one_call, plain, rtol=1e-14, atol=1e-15)
    total = mj.map_batched(
        _final_pose,
        params,
        chunk_size=4,
        block_size=BLOCK,
        reduce=lambda acc, x: x.sum(0) if acc is None else acc + x.sum(0),
    )
    np.testing.assert_allclose(total, plain.sum(0), rtol=1e-13)


def test_sharded_batches_on_two_cpu_devices_are_bit_identical():
    """Runs in a subprocess: the device count is fixed when JAX starts."""
    code = textwrap.dedent(
        f"""
        import jax, numpy as np, mecanum_jax as mj, sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_transforms import _variants, _final_pose, BLOCK
        assert len(jax.devices()) == 2, jax.devices()
        params = _variants(10)
        single = mj.map_batched(_final_pose, params, devices=jax.devices()[:1], block_size=BLOCK)
        for chunk in (4, 10):
            sharded = mj.map_batched(_final_pose, params, chunk_size=chunk, block_size=BLOCK)
            assert np.array_equal(sharded, single), np.max(np.abs(sharded - single))
        plain = np.asarray(jax.jit(jax.vmap(_final_pose))(jax.tree_util.tree_map(lambda x: x[:BLOCK], params)))
        assert np.array_equal(plain, single[:BLOCK])
        print("OK")
    """
    )
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-3000:]


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("m0", 0.0, "m0 must be positive"),
        ("m1", -0.3, "m1 must be positive"),
        ("J1", 0.0, "J1 must be positive"),
        ("R", -0.05, "R must be positive"),
        ("l", 0.0, "l must be positive"),
        ("rho1", -0.01, "rho1 must be non-negative"),
        ("b", -1e-3, "b must be non-negative"),
        ("tau_c", -0.1, "tau_c must be non-negative"),
        ("J0", float("nan"), "J0 must be finite"),
        ("rho2", float("inf"), "rho2 must be finite"),
    ],
)
def test_invalid_parameters_raise_naming_field_and_value(field, value, words):
    with pytest.raises(mj.ParameterError, match=words):
        mj.nexus_params(**{field: value})
    with pytest.raises(mj.ParameterError, match=words):
        mj.nexus_params().replace(**{field: value})


def test_unknown_parameter_name_is_rejected():
    with pytest.raises(mj.ParameterError, match="unknown parameter"):
        mj.nexus_params().replace(mass=3.0)


def test_gradients_are_not_validated_as_parameters():
    # A gradient pytree may hold negative "masses"; it must not trip the validation.
    g = jax.grad(lambda p: -p.m0 - p.R)(mj.nexus_params())
    assert float(g.m0) == -1.0 and float(g.R) == -1.0
