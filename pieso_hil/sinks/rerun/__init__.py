"""Rerun: the dashboard's names and blueprint (``layout``), viewer processes (``viewer``), the sink's
config (``config``, importable without rerun), the sink itself (``sink``) and ``pieso-hil view``
(``clients``).
"""
