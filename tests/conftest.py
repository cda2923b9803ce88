import os
import sys

import jax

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
