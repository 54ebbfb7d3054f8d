"""The errors the drivers raise; ``str()`` is one line that names the field, frame or bus."""

from __future__ import annotations

from pieso_hil.errors import PiesoError

__all__ = ["BusError", "CommandRefused", "ConfigureError", "DecodeError", "DriveError"]


class DriveError(PiesoError):
    """Base of every error the drivers raise."""


class DecodeError(DriveError, ValueError):
    """A frame that cannot be decoded: unknown id, wrong length, non-finite or out-of-range value."""


class CommandRefused(DriveError, ValueError):
    """A command that was not sent: drive not ACTIVE, non-finite value, or beyond the input limit."""


class BusError(DriveError):
    """The bus failed to open, send or receive."""


class ConfigureError(DriveError):
    """The drive refused its setup at configure (an SDO abort, an unsupported mode, a refused
    mapping): a problem of the config or the drive's settings, so exit 3; nothing was enabled."""
