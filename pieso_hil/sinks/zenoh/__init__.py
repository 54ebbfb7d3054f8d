"""Zenoh: key expressions and payloads (``keys``), the sink's config (``config``, importable without
zenoh), the sink itself (``sink``) with its reading of control queries (``control_request``), and
the CLI's clients (``clients`` registers them): ``watch``, ``query`` and ``router``, each in its
module, on what they share (``client_base``).
"""
