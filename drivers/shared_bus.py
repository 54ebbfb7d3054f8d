"""Several drives on one python-can bus: frames routed by arbitration id to each drive's port.

A :class:`Drive` drains its bus on every ``read()``; drives that shared one bus object would take
each other's frames. :class:`SharedBus` drains the real bus once and queues every frame on the
:class:`BusPort` of the drive that owns its id (each port a ``can.BusABC``, so a drive is given its
port as its ``bus`` and is otherwise unchanged). Sends pass straight through. One thread only: the
loop that reads the drives (ros2_control's single read-update-write thread).

A port whose queue is empty pumps the bus. In the loop's read of a tick (between
:meth:`SharedBus.begin_read` and :meth:`SharedBus.end_read`), one pump that emptied the bus serves
every port: the next ports' reads take what it queued and do not pump again, so N drives on one bus
cost one drain a tick, not N; a frame that arrives later in that read is read in the next tick.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from typing import Any

import can

__all__ = ["BusPort", "SharedBus"]

#: Upper bound on frames one pump drains, so a flooding bus cannot stall the caller's tick.
MAX_FRAMES_PER_PUMP = 8000


class SharedBus:
    """Routes the frames of one bus to the ports of the drives on it (see the module docstring).

    ``owns`` of each port decides, once per distinct ``(arbitration_id, is_extended_id)``, which
    port a frame goes to; frames no port owns are counted in :attr:`unrouted` and dropped.
    """

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self._ports: list[BusPort] = []
        self._routes: dict[tuple[int, bool], BusPort | None] = {}
        self.received = 0  # frames drained from the bus
        self.unrouted = 0  # frames no port owns
        self._reading = False  # inside the loop's read (begin_read .. end_read)
        self._emptied = False  # a pump of this read emptied the bus

    def port(self, owns: Callable[[can.Message], bool], name: str = "") -> BusPort:
        """A new port receiving the frames for which ``owns(frame)`` is true (first port wins)."""
        port = BusPort(self, owns, name or f"port-{len(self._ports)}")
        self._ports.append(port)
        self._routes.clear()  # a new port may own ids that went unrouted so far
        return port

    def begin_read(self) -> None:
        """The loop's read of a tick begins: the first port that finds its queue empty pumps."""
        self._reading, self._emptied = True, False

    def end_read(self) -> None:
        """The loop's read is over: from now on every read of an empty port pumps again (a
        drive's stop, waiting for its heartbeat, polls its port)."""
        self._reading, self._emptied = False, False

    @property
    def emptied_in_this_read(self) -> bool:
        """Whether a pump of the loop's current read emptied the bus (then no port pumps again)."""
        return self._emptied

    def pump(self, timeout: float = 0.0) -> int:
        """Drain the bus (waiting up to ``timeout`` s for the first frame) into the ports; frames moved.

        Receive errors propagate (``can.CanError``, ``OSError``): the drive whose read caused the
        pump sees them as its own bus failing.
        """
        moved = drained = 0
        message = self.bus.recv(timeout)
        while message is not None:
            self.received += 1
            drained += 1
            key = (message.arbitration_id, bool(message.is_extended_id))
            try:
                port = self._routes[key]
            except KeyError:
                port = self._routes[key] = next(
                    (p for p in self._ports if not p.closed and p.owns(message)), None
                )
            if port is None:
                self.unrouted += 1
            else:
                port.queue.append(message)
                moved += 1
            if drained >= MAX_FRAMES_PER_PUMP:
                return moved  # frames may be left: the next empty port pumps again
            message = self.bus.recv(0.0)
        self._emptied = self._reading
        return moved

    def _detach(self, port: BusPort) -> None:
        self._routes.clear()

    def shutdown(self) -> None:
        """Shut every port and the real bus down."""
        for port in self._ports:
            port.shutdown()
        self.bus.shutdown()


class BusPort(can.BusABC):
    """One drive's view of a :class:`SharedBus`: its own frames in arrival order; sends go through."""

    def __init__(self, shared: SharedBus, owns: Callable[[can.Message], bool], name: str) -> None:
        self.shared = shared
        self.owns = owns
        self.queue: deque[can.Message] = deque()
        self.closed = False
        super().__init__(channel=name)
        self.channel_info = f"{name} on {shared.bus.channel_info}"

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.closed:
            raise can.CanOperationError(f"{self.channel_info}: the port is shut down")
        if not self.queue and (timeout != 0 or not self.shared.emptied_in_this_read):
            # a blocking wait on the shared bus may pull other ports' frames: they stay queued there
            self.shared.pump(0.0 if not timeout else timeout)
        if self.queue:
            return self.queue.popleft(), False
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.closed:
            raise can.CanOperationError(f"{self.channel_info}: the port is shut down")
        self.shared.bus.send(msg, timeout)

    def shutdown(self) -> None:
        """Detach this port (the shared bus stays open for the others)."""
        if not self.closed:
            self.closed = True
            self.shared._detach(self)
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list[Any]:
        return []
