"""mecanum_jax.CompileClock: compile time counted apart from run time."""

import jax
import jax.numpy as jnp

import mecanum_jax as mj


def test_a_first_call_compiles_and_a_second_does_not():
    @jax.jit
    def f(x):
        return jnp.sin(x) * 2.0 + x**3

    x = jnp.arange(7.0)
    with mj.CompileClock() as first:
        f(x).block_until_ready()
    with mj.CompileClock() as second:
        f(x).block_until_ready()
    assert first.programs >= 1 and first.compile_s > 0
    assert first.compile_s <= first.wall_s + 1e-6
    assert second.programs == 0 and second.compile_s == 0.0
    assert set(first.to_dict()) == {"wall_s", "compile_s", "run_s", "programs_compiled", "programs_from_cache"}
    assert "programs" in first.summary()


def test_nested_clocks_both_count():
    @jax.jit
    def g(x):
        return jnp.cos(x) - x

    with mj.CompileClock() as outer:
        with mj.CompileClock() as inner:
            g(jnp.ones(5)).block_until_ready()
    assert inner.programs >= 1 and outer.programs >= inner.programs


def test_progress_lines_go_to_the_logger_when_not_printed(caplog, capsys):
    """From Python, progress=False keeps stderr quiet and hands the lines to the
    ``identification`` logger at INFO; progress=True prints them."""
    import logging

    from identification.fit.stages import log_progress

    with caplog.at_level(logging.INFO, logger="identification"):
        log_progress(False, "  segment states iter 1")
    assert "segment states iter 1" in caplog.text and capsys.readouterr().err == ""
    log_progress(True, "  single shooting iter 2")
    assert "single shooting iter 2" in capsys.readouterr().err


def test_the_compilation_cache_is_locked_and_can_be_turned_off(tmp_path, monkeypatch):
    """enable_compilation_cache sets a size limit, which is what makes JAX lock each read and
    write of the folder (a half-written entry read by a second process crashed it); the
    environment variable moves the folder or turns the cache off."""
    import jax

    from mecanum_jax.timing import CACHE_ENV, CACHE_MAX_BYTES

    before = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir", "jax_compilation_cache_max_size")}
    try:
        monkeypatch.setenv(CACHE_ENV, "off")
        assert mj.compilation_cache_dir() is None and mj.enable_compilation_cache() is None
        monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
        assert mj.enable_compilation_cache() == tmp_path / "cache" and (tmp_path / "cache").is_dir()
        assert jax.config.jax_compilation_cache_max_size == CACHE_MAX_BYTES
        # An entry written without a size limit has no access-time file, and JAX's eviction
        # then failed every later write: enabling the cache adds the missing ones.
        (tmp_path / "cache" / "jit_f-123-cache").write_bytes(b"x")
        mj.enable_compilation_cache()
        assert (tmp_path / "cache" / "jit_f-123-atime").stat().st_size == 8
        import filelock  # noqa: F401  (JAX needs it for the lock; a dependency of ours)
    finally:
        from jax.experimental.compilation_cache import compilation_cache

        for k, v in before.items():
            jax.config.update(k, v)
        compilation_cache.reset_cache()  # the rest of the suite runs without the cache
