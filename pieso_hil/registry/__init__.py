"""The fleet registry (docs/registry.md): every run's identified model, stored and compared.

``record`` makes and checks the record of one drive's run, ``store`` keeps records in SQLite,
``queries`` compares them (pure functions), ``plot`` draws a drive's history, ``cli`` is
``pieso-hil registry``.
"""
