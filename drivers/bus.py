"""Open a python-can bus from a config mapping whose keys are python-can's own keyword arguments.

``interface`` is required (``socketcan``, ``virtual``, ``remote`` for python-can-remote, or any
interface python-can knows by name or entry point); every other key goes to ``can.Bus(**kwargs)``
unchanged (``channel``, ``bitrate``, ``can_filters``, ``receive_own_messages``, ...). Unless the config
sets ``ignore_config: false``, python-can's own config files and ``CAN_*`` environment variables are
ignored, so the YAML alone decides which bus a drive is on.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import can

from drivers.base import BusError

__all__ = ["open_bus"]


def open_bus(config: Mapping[str, Any]) -> can.BusABC:
    """A python-can bus for ``config``; :class:`BusError` (a ``DriveError``) names the failing field."""
    if not isinstance(config, Mapping):
        raise BusError(f"bus: must be a mapping of python-can arguments, got {type(config).__name__}")
    kwargs = dict(config)
    interface = kwargs.pop("interface", None)
    if interface is None:
        raise BusError("bus.interface: required, missing (e.g. socketcan, virtual, remote)")
    if not isinstance(interface, str) or interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusError(f"bus.interface: unknown interface {interface!r} (known: {known})")
    kwargs.setdefault("ignore_config", True)
    try:
        return can.Bus(interface=interface, **kwargs)
    except Exception as error:  # noqa: BLE001 - backends raise CanError, OSError, TypeError, AssertionError...
        channel = kwargs.get("channel")
        raise BusError(
            f"bus: cannot open interface {interface!r} on channel {channel!r}: {type(error).__name__}: {error}"
        ) from error
