"""Studies built on the fitting core: sensitivities and sweeps, Monte Carlo, coverage of the
intervals, batched fits, experiment design, studies over several processes.

Imports :mod:`identification.fit` and this layer, never :mod:`identification.report`.
"""
