"""Sinks take the loop's snapshots without ever making it wait (see :mod:`pieso_hil.sinks.base`)."""

from .base import QueuedSink, Sink

__all__ = ["QueuedSink", "Sink"]
