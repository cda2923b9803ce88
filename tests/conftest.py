import os
import sys

import jax

import mecanum_jax

# The accuracy tests and the identification need float64; the library leaves the choice to us.
mecanum_jax.enable_x64()

# Strict numerics, as diffrax does: implicit rank promotion is a bug in library code.
jax.config.update("jax_numpy_rank_promotion", "raise")

sys.path.insert(0, os.path.dirname(__file__))
