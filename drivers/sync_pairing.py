"""Which of the host's SYNCs a drive's synchronous TPDO set answers (CANopen, the host the SYNC master).

A drive answers every SYNC it receives while OPERATIONAL with one set of synchronous TPDOs, in
order; a TPDO carries no counter. So the sets are paired with the SYNCs in turn, first in, first
out, from the NMT start: no clock decides the pairing, however late either end runs. The stamps
(wall-clock s, to the microsecond as ``can.log`` records them, so that a replay pairs every set as
the run did) decide one thing only: a set stamped before the oldest unanswered SYNC was sent is a
repeat. A set lost whole (every frame of it) is not seen: the later sets pair one SYNC older. No
rule on the stamps can tell that from a drive that answers a cycle late, which a loaded host's
emulator does for seconds on end (docs/cia402.md).

The number of a SYNC (1, 2, ...) is the sample counter, and its 1-byte SYNC counter (CiA 301,
0x1019) is that number modulo the overflow value.
"""

from __future__ import annotations

from collections import deque

__all__ = ["MAX_UNANSWERED", "SyncPairing", "sync_counter"]

#: unanswered SYNCs kept; older ones count as lost (a drive that stopped answering)
MAX_UNANSWERED = 1000


def sync_counter(number: int, overflow: int) -> bytes:
    """The data of SYNC ``number`` (1, 2, ...): its counter byte 1..``overflow``; none if 0."""
    if not overflow:
        return b""
    return bytes([(number - 1) % overflow + 1])


def microseconds(stamp: float) -> float:
    """``stamp`` (s) as ``can.log`` writes it: to the microsecond."""
    return float(f"{stamp:.6f}")


class SyncPairing:
    """The SYNCs a host sent, the targets they applied, and the TPDO sets that answer them."""

    def __init__(self) -> None:
        self.sent = 0  # SYNCs sent (recorded ones in a replay)
        self._answering = False  # the drive answers SYNCs (NMT start sent, no stop since)
        #: (number, stamp s) of the SYNCs sent that no set has answered yet
        self._unanswered: deque[tuple[int, float]] = deque(maxlen=MAX_UNANSWERED)
        self._target_of: dict[int, float] = {}  # SYNC number -> the target it applied

    def nmt(self, started: bool) -> None:
        """The host sent an NMT command: after a start the drive answers the SYNCs that follow."""
        self._answering = started
        self._unanswered.clear()

    def sync(self, stamp: float, target: float) -> int:
        """A SYNC left at ``stamp`` (wall-clock s); the drive applies ``target`` at it. Its number."""
        self.sent += 1
        entry = (self.sent, microseconds(stamp))
        self._target_of[self.sent] = target  # held over the cycle to the next SYNC
        self._target_of.pop(self.sent - MAX_UNANSWERED, None)  # never answered (not operational)
        if self._answering:
            self._unanswered.append(entry)
        return self.sent

    def answered(self, stamp: float) -> int | None:
        """The SYNC a set stamped ``stamp`` (wall-clock s; 0: none) answers; None for a repeat."""
        stamp = microseconds(stamp)
        unanswered = self._unanswered
        if not unanswered or (stamp > 0 and unanswered[0][1] > stamp):
            return None
        number, _ = unanswered.popleft()
        return number

    def held_target(self, number: int) -> float | None:
        """The target held over the cycle that SYNC ``number``'s sample ends (applied at the SYNC
        before it), None where unknown; forgotten once asked."""
        return self._target_of.pop(number - 1, None)
