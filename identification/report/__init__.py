"""What people look at: the plots of fits, calibrations, sweeps and studies
(:mod:`~identification.report.plots`), and the self-contained HTML report of a fit
(:mod:`~identification.report.html`).

Imports the layers below it (:mod:`identification.fit`, :mod:`identification.studies`).
"""
