"""A protocol as the emulated drive speaks it: the interface every personality implements."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import can

if TYPE_CHECKING:
    from sim.emulator import Emulator

__all__ = ["FrameOwner", "Personality"]


class FrameOwner(Protocol):
    """Which frames a personality takes (a DBC codec, or CiA 402's COB-IDs)."""

    def owns(self, message: can.Message) -> bool: ...


class Personality:
    """A protocol as the emulated drive speaks it (frames in, frames out)."""

    input_unit: str
    codec: FrameOwner
    #: False: the emulator samples on its own clock and its plant follows the event clock; True:
    #: the drive's cycle is the host's SYNC (CiA 402): the personality samples at each SYNC and
    #: advances the plant by the cycle period it counts (``Emulator.advance_plant``)
    sync_clock: bool = False

    def __init__(self, emulator: Emulator, node_id: int) -> None:
        raise NotImplementedError

    def on_frame(self, frame: can.Message) -> None:
        raise NotImplementedError

    def feedback_frames(self, index: int, position: float, velocity: float) -> list[can.Message]:
        raise NotImplementedError

    def invalid_feedback_frames(
        self, index: int, position: float, velocity: float, variant: int
    ) -> list[can.Message]:
        """A feedback sample with a value outside the protocol's ranges (``variant`` 0..3)."""
        raise NotImplementedError

    def heartbeat_frames(self) -> list[can.Message]:
        raise NotImplementedError

    def heartbeat_period(self, default: float) -> float:
        """The period of the next heartbeat, s (the protocol's own setting, else ``default``)."""
        return default

    def on_latch(self, fault: int) -> None:
        """The shared state machine latched ``fault`` (a protocol that reports it at once does)."""

    def advance_torque(self, dt: float) -> None:
        """Advance the enabled plant ``dt`` s under the torque the drive applies (torque input)."""
        raise NotImplementedError
