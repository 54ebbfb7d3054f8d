"""Several emulated drives on one bus, served by one thread (a multi-axis rig on one CAN cable).

One :class:`~sim.emulator.Emulator` per node id; the rig receives every frame once and hands it to
the drive whose id it carries (sim-only control frames to all: they name their target), then runs
each drive's events up to now. One
thread and one bus connection however many drives: N emulators with a thread and a python-can-remote
connection each would cost the remote server N-fold fan-out of every frame.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import can

from drivers.frame_link import clock_pair, host_time
from drivers.protocols import protocol
from sim.config import EmulatorConfig
from sim.emulator import MAX_WAIT, Emulator, receive_all

__all__ = ["EmulatorRig", "check_rig", "rig_configs"]

logger = logging.getLogger(__name__)


def rig_configs(config: EmulatorConfig, drives: int) -> list[EmulatorConfig]:
    """``drives`` copies of ``config`` with node ids ``node_id, node_id + 1, ...`` and seeds ``seed + i``."""
    highest = protocol(config.protocol).HIGHEST_NODE_ID
    if not 1 <= drives <= highest + 1 - config.node_id:
        raise ValueError(
            f"drives: {config.protocol} node ids run {config.node_id}..{highest} on one bus: 1..{highest + 1 - config.node_id} drives, got {drives}"
        )
    return [
        config.model_copy(update={"node_id": config.node_id + i, "seed": config.seed + i})
        for i in range(drives)
    ]


def check_rig(configs: list[EmulatorConfig], names: list[str] | None = None) -> None:
    """Refuse drives that cannot share one bus: another bus named, or a frame id that two drives
    would both use (two CiA 402 nodes share NMT and SYNC: one per bus). ``names``: what to call
    each config in the message (default ``drive i``)."""
    labels = names or [f"drive {i + 1}" for i in range(len(configs))]
    ids = [protocol(c.protocol).frame_ids(c.node_id) for c in configs]
    for index, config in enumerate(configs):
        if config.bus != configs[0].bus:
            raise ValueError(
                f"{labels[index]}: bus {config.bus} is not {labels[0]}'s {configs[0].bus}: one bus per rig"
            )
        for other in range(index):
            shared = ids[index] & ids[other]
            if shared:
                raise ValueError(
                    f"{labels[index]} ({config.protocol} node {config.node_id}): frame id "
                    f"0x{min(shared)[0]:03x} is also {labels[other]}'s "
                    f"({configs[other].protocol} node {configs[other].node_id})"
                )


class EmulatorRig:
    """Emulators for ``configs`` sharing ``bus``; ``start()`` runs them in real time on one thread."""

    def __init__(self, configs: list[EmulatorConfig], bus: can.BusABC) -> None:
        self.bus = bus
        self.emulators = [Emulator(config, bus) for config in configs]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._routes: dict[tuple[int, bool], list[Emulator]] = {}
        self.failed = False

    def start(self) -> None:
        now = time.monotonic()
        for emulator in self.emulators:
            emulator.start_clock(now)
        self._thread = threading.Thread(target=self._run, name="emulator-rig", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                alive = [e for e in self.emulators if not e.dead]
                if not alive:
                    return
                due = min((e.next_event_time() for e in alive), default=math.inf)
                self._serve(
                    alive,
                    receive_all(
                        self.bus,
                        max(0.0, min(due, time.monotonic() + MAX_WAIT) - time.monotonic()),
                        self._stop,
                        10000,
                    ),
                )
            # what arrived before the stop is handled, as Emulator.stop() does for one drive
            self._serve(
                [e for e in self.emulators if not e.dead],
                receive_all(self.bus, 0.0, self._stop, 10000),
            )
        except Exception:
            logger.exception("emulator rig failed")
            self.failed = True

    def _serve(self, alive: list[Emulator], frames: list[can.Message]) -> None:
        """Route ``frames`` to the drives still alive and run each up to now."""
        now, wall = clock_pair()
        mine: dict[int, list[tuple[float, can.Message]]] = {id(e): [] for e in alive}
        for frame in frames:
            stamped = (host_time(frame, now, wall), frame)
            for emulator in self._route(frame):
                if id(emulator) in mine:
                    mine[id(emulator)].append(stamped)
        for emulator in alive:
            emulator.step(now, mine[id(emulator)])

    def _route(self, frame: can.Message) -> list[Emulator]:
        """The drives a frame is for (asked once per distinct id: N drives cost one lookup, not N)."""
        key = (frame.arbitration_id, bool(frame.is_extended_id))
        route = self._routes.get(key)
        if route is None:
            route = self._routes[key] = [e for e in self.emulators if e.owns(frame)]
        return route
