"""Sinks take the loop's snapshots without ever making it wait (see :mod:`pieso_hil.sinks.base`)."""

from pieso_hil.sinks.base import QueuedSink, Sink

__all__ = ["QueuedSink", "Sink"]
