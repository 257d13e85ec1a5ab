"""Every figure of cltune (matplotlib is imported only inside the functions that draw).

:mod:`tuner.plots.common` holds the shared style (the 2 % band, the voltage limit, envelopes,
legends, :func:`~tuner.plots.common.save_figure`) and the response figures; one module per
analysis holds its own figures (:mod:`tuner.plots.pareto`, :mod:`tuner.plots.high_fidelity`, ...).
"""
