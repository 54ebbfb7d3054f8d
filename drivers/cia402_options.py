"""What the host asks of a CiA 402 drive: the mode, the PDO mapping, the units' overrides."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from drivers.cia402_profile import MODES
from drivers.errors import DriveError

__all__ = ["Cia402Options"]


@dataclass(frozen=True)
class Cia402Options:
    """What the host asks of a CiA 402 drive (``drive.cia402`` in the run config).

    ``mode``: ``auto`` (cst if 0x6502 has it, else tq), ``cst`` (mode 10) or ``tq`` (mode 4).
    ``rpdo``/``tpdo``: the objects mapped (RPDO1; TPDO1, TPDO2, ...), by index, sub-index 0.
    The ``*_per_unit`` and ``rated_torque_nm`` overrides replace what the objects say;
    ``heartbeat_ms`` is written to 0x1017 when given; ``heartbeat_timeout_s`` replaces 2.5 producer
    periods as the consumer's time-out; ``eds``: the drive's own EDS file.
    """

    mode: str = "auto"
    rpdo: tuple[int, ...] = (0x6040, 0x6071)
    tpdo: tuple[tuple[int, ...], ...] = ((0x6041, 0x6064), (0x606C, 0x6077))
    rated_torque_nm: float | None = None
    position_rad_per_unit: float | None = None
    velocity_rad_s_per_unit: float | None = None
    heartbeat_ms: int | None = None
    heartbeat_timeout_s: float | None = None
    eds: str | None = None

    def check(self) -> None:
        """Raise :class:`DriveError` naming the option that cannot work."""
        if self.mode not in ("auto", *MODES):
            raise DriveError(f"cia402.mode: one of auto, cst, tq, got {self.mode!r}")
        for index in (0x6040, 0x6071):
            if index not in self.rpdo:
                raise DriveError(f"cia402.rpdo: must map 0x{index:04X}, got {_hexes(self.rpdo)}")
        mapped = [index for objects in self.tpdo for index in objects]
        for index in (0x6041, 0x6064, 0x606C):
            if index not in mapped:
                raise DriveError(
                    f"cia402.tpdo: must map 0x{index:04X}, got {[_hexes(t) for t in self.tpdo]}"
                )
        if not 1 <= len(self.tpdo) <= 4 or any(not objects for objects in self.tpdo):
            raise DriveError("cia402.tpdo: 1 to 4 TPDOs, each with at least one object")


def _hexes(indices: Sequence[int]) -> list[str]:
    return [f"0x{index:04X}" for index in indices]
