"""The fitting core: the problem and its residuals, the compiled solver, the stages a fit is
made of and how it decides between them, intervals and diagnostics; kinematic calibration.

Imports only :mod:`mecanum_jax` and modules of this layer.  The public names are
re-exported by :mod:`identification`.
"""
