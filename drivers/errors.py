"""The errors the drivers raise; ``str()`` is one line that names the field, frame or bus."""

from __future__ import annotations

from pieso_hil.errors import PiesoError

__all__ = ["BusError", "CommandRefused", "DecodeError", "DriveError"]


class DriveError(PiesoError):
    """Base of every error the drivers raise."""


class DecodeError(DriveError, ValueError):
    """A frame that cannot be decoded: unknown id, wrong length, non-finite or out-of-range value."""


class CommandRefused(DriveError, ValueError):
    """A command that was not sent: drive not ACTIVE, non-finite value, or beyond the input limit."""


class BusError(DriveError):
    """The bus failed to open, send or receive."""
