"""The identification math: it knows no CAN, no clock, no files and no sinks.

Public surface: :class:`~pieso_hil.core.observer.PIESO` and its settings (``observer``), the exact
sampled model and gains (``discretisation``), the projection of the adaptation law
(``projection``), the safe formula language (``formula``), excitation signals (``excitation``), the
identification monitors (``identification``), validation on recorded data (``validation``), figures
of a run (``metrics``) and the pipeline shared by live, replay and offline runs (``pipeline``).
"""
