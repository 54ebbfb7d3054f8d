"""Zenoh: key expressions and payloads (``keys``), the sink's config (``config``, importable without
zenoh), the sink itself (``sink``) and the CLI's clients ``watch``, ``query`` and ``router``
(``clients``).
"""
