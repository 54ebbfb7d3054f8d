"""An axis's frame costs in the loop, each beside its reference in the same process.

* decoding one PME1R feedback frame with :class:`drivers.dbc.DbcCodec` (cantools' decode, the
  length and range checks) beside cantools' own ``Message.decode`` of the same bytes;
* encoding one command with the codec beside cantools' strict ``Message.encode`` (the frame's
  ``can.Message`` is the difference);
* one read of N drives' ports on a :class:`drivers.shared_bus.SharedBus` over a virtual bus, with
  the loop's one drain a read (``begin_read``/``end_read``) beside a poll of the bus by every
  port whose queue is empty (reads outside the loop's read).

The two of each pair run in alternating batches, so the machine's swings of speed (this shared VM
runs at half speed for minutes at a time) fall on both alike: min and median over the batches.
"""

from __future__ import annotations

import time
import timeit
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from drivers.pme1r import PME1RCodec
from drivers.shared_bus import SharedBus

CHANNEL = "bench-axis-frames"


def _alternate(pair: dict[str, Callable[[], float]], batches: int) -> dict[str, dict[str, float]]:
    """Each callable returns us per call of one batch; min and median of each over the batches."""
    taken: dict[str, list[float]] = {name: [] for name in pair}
    for _ in range(batches):
        for name, batch in pair.items():
            taken[name].append(batch())
    return {
        name: {"min_us": float(np.min(v)), "median_us": float(np.median(v))}
        for name, v in taken.items()
    }


def _per_call(function: Callable[[], object], number: int) -> Callable[[], float]:
    return lambda: timeit.timeit(function, number=number) / number * 1e6


def codec_costs(batches: int, number: int = 2000) -> dict[str, dict[str, dict[str, float]]]:
    codec = PME1RCodec(1)
    feedback = codec.encode(
        "PME1R_Feedback", {"Position": 1.25, "Velocity": -3.5, "Counter": 7, "Status": 1}
    )
    message = codec.database.get_message_by_name("PME1R_Feedback")
    data = bytes(feedback.data)
    command = codec.database.get_message_by_name("PME1R_Command")
    signals = {"Voltage": 0.5, "Sequence": 3}
    return {
        "decode_feedback": _alternate(
            {
                "codec": _per_call(lambda: codec.decode(feedback), number),
                "cantools": _per_call(
                    lambda: message.decode(data, decode_choices=False, scaling=True), number
                ),
            },
            batches,
        ),
        "encode_command": _alternate(
            {
                "codec": _per_call(lambda: codec.encode("PME1R_Command", signals), number),
                "cantools": _per_call(
                    lambda: command.encode(dict(signals), scaling=True, strict=True), number
                ),
            },
            batches,
        ),
    }


def shared_bus_read(drives: int, batches: int, reads: int = 50) -> dict[str, dict[str, float]]:
    """us for one read of every drive's port, one feedback frame each waiting on the bus."""
    with (
        can.Bus(interface="virtual", channel=CHANNEL) as sender,
        can.Bus(interface="virtual", channel=CHANNEL) as real,
    ):
        shared = SharedBus(real)
        codecs = [PME1RCodec(node) for node in range(drives)]
        ports = [shared.port(codec.owns, f"j{node}") for node, codec in enumerate(codecs)]
        frames = [
            codec.encode(
                "PME1R_Feedback", {"Position": 0.0, "Velocity": 0.0, "Counter": 1, "Status": 1}
            )
            for codec in codecs
        ]

        def batch(one_drain: bool) -> float:
            spent = 0.0
            for _ in range(reads):
                for frame in frames:
                    sender.send(frame)
                began = time.thread_time()
                if one_drain:
                    shared.begin_read()
                for port in ports:
                    while port.recv(0.0) is not None:
                        pass
                if one_drain:
                    shared.end_read()
                spent += time.thread_time() - began
            return spent / reads * 1e6

        try:
            return _alternate(
                {"one_drain": lambda: batch(True), "poll_per_port": lambda: batch(False)}, batches
            )
        finally:
            shared.shutdown()


def main(batches: int = 30, drives: int = 16) -> dict[str, Any]:
    costs = codec_costs(batches)
    read = shared_bus_read(drives, batches)
    decode, encode = costs["decode_feedback"], costs["encode_command"]
    print(f"An axis's frames ({batches} alternating batches each; us, min / median):")
    print(
        f"  decode a PME1R feedback frame: DbcCodec {decode['codec']['min_us']:.1f} /"
        f" {decode['codec']['median_us']:.1f}, cantools' Message.decode alone"
        f" {decode['cantools']['min_us']:.1f} / {decode['cantools']['median_us']:.1f}"
    )
    print(
        f"  encode a command: DbcCodec {encode['codec']['min_us']:.1f} /"
        f" {encode['codec']['median_us']:.1f}, cantools' strict Message.encode alone"
        f" {encode['cantools']['min_us']:.1f} / {encode['cantools']['median_us']:.1f}"
    )
    print(
        f"  a read of {drives} ports of one shared virtual bus: one drain a read"
        f" {read['one_drain']['min_us']:.0f} / {read['one_drain']['median_us']:.0f},"
        f" a poll per empty port {read['poll_per_port']['min_us']:.0f} /"
        f" {read['poll_per_port']['median_us']:.0f}"
    )
    return {"batches": batches, "drives": drives, **costs, "shared_bus_read": read}
