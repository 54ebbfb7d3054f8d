"""The python-canopen stack as a CiA 402 drive runs it: in the drive's own thread.

The stack's frames go out through the drive (:class:`DriveNetwork`: counted, tapped for
``can.log``), its SDO client waits by pumping the drive's bus (:class:`PumpedResponses`), and
:class:`SdoAccess` reads and writes objects keeping what it asked last, so a failure names the
object and the abort code in one line (and what the responses on the wire said: a replay's units).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can
import canopen
from canopen.sdo import SdoAbortedError

__all__ = ["DriveNetwork", "PumpedResponses", "SdoAccess"]


class DriveNetwork(canopen.Network):
    """A canopen Network whose frames go out through ``send`` (the drive's ``_send``)."""

    def __init__(self, send: Callable[[can.Message], None]) -> None:
        super().__init__()
        self._send_frame = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send_frame(
            can.Message(
                arbitration_id=can_id,
                is_extended_id=can_id > 0x7FF,
                data=bytes(data),
                is_remote_frame=remote,
            )
        )


class PumpedResponses:
    """The SDO client's response queue, filled by pumping the bus in the waiting thread.

    Stands in for ``SdoClient.responses`` (a ``queue.Queue`` the notifier thread fills): ``get``
    receives frames (each through the drive's ``_handle``, which feeds the stack) until a response
    is queued or the time-out passes. ``empty`` drops what is stale, as the client itself would.
    """

    def __init__(self, pump: Callable[[float], bool]) -> None:
        self._pump = pump
        self._items: deque[bytes] = deque()

    def put(self, item: bytes) -> None:
        self._items.append(item)

    def empty(self) -> bool:
        self._items.clear()  # request_response replaces a non-empty queue: stale responses go
        return True

    def get(self, block: bool = True, timeout: float | None = None) -> bytes:
        import queue

        deadline = time.monotonic() + (timeout or 0.0)
        while not self._items:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or not block:
                raise queue.Empty
            self._pump(remaining)
        return self._items.popleft()


class SdoAccess:
    """SDO reads and writes of one node's objects, and one-line messages for their failures."""

    def __init__(self, node: canopen.RemoteNode) -> None:
        self.node = node
        self.last_request: tuple[str, int, int] | None = None  # (upload/download, index, sub)
        #: (index, sub, code) of the newest abort seen on the wire (the drive clears it per request)
        self.last_abort: tuple[int, int, int] | None = None
        #: (index, sub) -> value of the expedited uploads seen on the wire (a replay's units)
        self.uploaded: dict[tuple[int, int], int] = {}

    def on_response(self, data: bytes) -> None:
        """Keep what an SDO response on the wire says: the object an abort refused, or the value
        an expedited upload read."""
        if len(data) == 8 and data[0] == 0x80:  # an abort names the object it refused
            self.last_abort = (
                int.from_bytes(data[1:3], "little"),
                data[3],
                int.from_bytes(data[4:8], "little"),
            )
        elif len(data) == 8 and data[0] & 0xE2 == 0x42:  # an expedited upload: the value read
            size = 4 - (data[0] >> 2 & 3) if data[0] & 0x01 else 4
            key = (int.from_bytes(data[1:3], "little"), data[3])
            self.uploaded[key] = int.from_bytes(data[4 : 4 + size], "little")

    def read(self, index: int, subindex: int = 0) -> int:
        """The object's value (an SDO upload)."""
        self.last_request = ("upload", index, subindex)
        return int(
            self.node.sdo[index].raw
            if subindex == 0 and not self.is_record(index)
            else self.node.sdo[index][subindex].raw
        )

    def write(self, index: int, subindex: int, value: int) -> None:
        """Set the object (an SDO download)."""
        self.last_request = ("download", index, subindex)
        variable = (
            self.node.sdo[index]
            if subindex == 0 and not self.is_record(index)
            else self.node.sdo[index][subindex]
        )
        variable.raw = value

    def is_record(self, index: int) -> bool:
        return not isinstance(
            self.node.object_dictionary[index], canopen.objectdictionary.ODVariable
        )

    def failure(self, error: Exception) -> str:
        """One line naming the object and the abort code (the wire's, else the request's)."""
        if isinstance(error, SdoAbortedError):
            index, subindex = (self.last_abort or (None, None, 0))[:2]
            if index is None and self.last_request is not None:
                _, index, subindex = self.last_request
            text = SdoAbortedError.CODES.get(error.code, "unknown abort code")
            return (
                f"configure: node {self.node.id} aborted the SDO of "
                f"{self.object_name(index, subindex)}: 0x{error.code:08X} ({text})"
            )
        kind, index, subindex = self.last_request or ("request", 0, 0)
        return (
            f"configure: node {self.node.id} does not answer the SDO {kind} of "
            f"{self.object_name(index, subindex)}: {error} "
            "(check drive.node_id, the bus and its bitrate)"
        )

    def object_name(self, index: int | None, subindex: int | None) -> str:
        if index is None:
            return "an object"
        variable = self.node.object_dictionary.get_variable(index, subindex or 0)
        name = f" {variable.name}" if variable is not None else ""
        parent = self.node.object_dictionary.get(index)
        if variable is not None and parent is not None and parent is not variable:
            name = f" {parent.name}: {variable.name}"
        return f"0x{index:04X}:{subindex or 0:02X}{name}"
