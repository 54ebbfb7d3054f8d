"""The fleet registry (docs/registry.md): every run's identified model, stored and compared.

``schema`` is what a record may hold and checks one, ``record`` makes the record of one drive's
run, ``store`` keeps records in SQLite, ``queries`` compares them (pure functions), ``plot`` draws
a drive's history; ``cli`` is ``pieso-hil registry`` (the commands' bodies in ``importing`` and
``reports``, their text in ``output``), ``server`` and ``serve`` its Zenoh side, ``deliver`` what
a service does at its end, ``replayed`` ``pieso-hil replay --registry``.
"""
