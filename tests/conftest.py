import os
import sys

import jax
import jax.monitoring
import pytest

import mecanum_jax

# The accuracy tests and the identification need float64; the library leaves the choice to us.
mecanum_jax.enable_x64()

# No persistent compilation cache in the suite: JAX 0.10's CPU executables were twice seen
# to crash (a segfault in deserialize_executable) when this long process read entries back,
# a JAX bug (jax-ml/jax#28908 is alike) the tests should not hang on.  The tests of the
# cache point it at folders of their own.
os.environ["MECANUM_JAX_CACHE"] = "off"

# Strict numerics, as diffrax does: implicit rank promotion is a bug in library code.
jax.config.update("jax_numpy_rank_promotion", "raise")

sys.path.insert(0, os.path.dirname(__file__))


#: Compiled programs the suite may hold before it releases them (see below).
MAX_PROGRAMS_HELD = 600
_compiles = {"since_release": 0}


def _count_compile(event, duration, **_):
    if event.endswith("backend_compile_duration"):
        _compiles["since_release"] += 1


jax.monitoring.register_event_duration_secs_listener(_count_compile)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after a test module once the process has compiled
    MAX_PROGRAMS_HELD since the last release.  One pytest process once held thousands of
    executables (a fit compiled some 60, many of them single operations), and three full
    runs segfaulted inside XLA about two thirds of the way through: the process neared
    Linux's limit of 65,530 memory maps (about 18 per executable; clearing frees them).
    A fit now compiles a few programs shared by every fit of the same bucketed shapes,
    so modules keep what earlier ones compiled until the count says otherwise."""
    yield
    if _compiles["since_release"] < MAX_PROGRAMS_HELD:
        return
    from identification.fit import solver
    from identification.studies import design

    solver._compiled.cache_clear()
    solver._compiled_solve.cache_clear()
    design._design_programs.cache_clear()
    design._information_program.cache_clear()
    design._open_loop_extent_program.cache_clear()
    jax.clear_caches()
    _compiles["since_release"] = 0
