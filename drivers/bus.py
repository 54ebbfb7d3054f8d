"""Open a python-can bus from a config mapping whose keys are python-can's own keyword arguments.

``interface`` is required (``socketcan``, ``virtual``, ``remote`` for python-can-remote, or any
interface python-can knows by name or entry point); every other key goes to ``can.Bus(**kwargs)``
unchanged (``channel``, ``bitrate``, ``can_filters``, ``receive_own_messages``, ...). Unless the config
sets ``ignore_config: false``, python-can's own config files and ``CAN_*`` environment variables are
ignored, so the YAML alone decides which bus a drive is on.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

import can

from drivers.errors import BusError

__all__ = ["open_bus"]

logger = logging.getLogger(__name__)


def open_bus(config: Mapping[str, Any]) -> can.BusABC:
    """A python-can bus for ``config``; :class:`BusError` (a ``DriveError``) names the failing field."""
    if not isinstance(config, Mapping):
        raise BusError(
            f"bus: must be a mapping of python-can arguments, got {type(config).__name__}"
        )
    kwargs = dict(config)
    interface = kwargs.pop("interface", None)
    if interface is None:
        raise BusError("bus.interface: required, missing (e.g. socketcan, virtual, remote)")
    if not isinstance(interface, str) or interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusError(f"bus.interface: unknown interface {interface!r} (known: {known})")
    kwargs.setdefault("ignore_config", True)
    try:
        bus = can.Bus(interface=interface, **kwargs)
    except Exception as error:
        channel = kwargs.get("channel")
        raise BusError(
            f"bus: cannot open interface {interface!r} on channel {channel!r}: {type(error).__name__}: {error}"
        ) from error
    if kwargs.get("can_filters"):
        _drop_backlog(bus)
    return bus


#: frames at most dropped at open (a 1 Mbit/s bus carries about 8,000 a second)
_BACKLOG_LIMIT = 10_000


def _drop_backlog(bus: can.BusABC) -> None:
    """Empty the receive queue of a bus just opened with ``can_filters``.

    python-can's socketcan binds the socket before it sets the kernel filters, and a kernel-filtered
    bus filters no more in software: frames of any id that arrived in between would reach ``recv``
    (the vcan guest caught a feedback frame on a heartbeat-only bus). Frames from before the open
    have no claim on it, so the bus starts empty and every frame it returns matches its filters.
    """
    try:
        for _ in range(_BACKLOG_LIMIT):
            if bus.recv(0.0) is None:
                return
    except (can.CanError, OSError) as error:  # a bus that fails now fails again at the first read
        logger.debug("dropping the backlog of a filtered bus: %s", error)
