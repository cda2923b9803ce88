"""Benchmarks of mecanum-jax against plain numpy, scipy and a C loop (``mecanum-jax bench``).

They live beside the packages, not inside them: they measure the library, they are not
part of it.  ``mecanum-jax bench`` runs them from a source checkout installed with
``pip install -e .``; the installed wheel does not carry them.
"""
