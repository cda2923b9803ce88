import os
import sys

import jax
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


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop every compiled program after each test module.  The fit's drivers are cached
    for the life of a process (a second fit of the same shapes compiles nothing), so one
    pytest process of the whole suite held thousands of executables; three full runs
    segfaulted inside XLA about two thirds of the way through (compiling, or reading the
    persistent cache), never a test on its own: the process neared Linux's limit of 65,530
    memory maps (about 18 per executable; clearing frees them).  Modules share few
    programs, so this costs little."""
    yield
    from identification import design, solver

    solver._compiled.cache_clear()
    design._design_programs.cache_clear()
    jax.clear_caches()
