"""Identification, sensitivity and Monte Carlo studies on top of :mod:`mecanum_jax`."""
