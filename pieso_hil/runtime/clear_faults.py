"""``pieso-hil clear-faults CONFIG``: ask a drive to clear its latched faults; report the result.

A deliberate operator act, kept out of ``run`` (which never clears faults itself). For each drive
of the config (``--drive`` picks some): the bus is first only listened to, and a drive that
another host is commanding (a run) is left alone, nothing sent to it; otherwise the drive is
configured (never activated: nothing moves, no command is sent), its newest heartbeat read, the
protocol's clear frame sent and the next heartbeat read back. A drive that sends no heartbeat is
sent nothing. Exit 0 if every drive then reports no fault, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Any

__all__ = ["ClearRefused", "ClearResult", "add_commands", "clear_drive_faults"]

#: s between reads while waiting for a heartbeat (PME1R, ODrive: 10 Hz)
POLL_S = 0.01
#: s the bus is listened to before anything is sent: a run commands its drives at its loop rate
#: (100 Hz), so it shows within this even on a loaded machine
LISTEN_S = 0.5


@dataclass(frozen=True)
class ClearResult:
    before: int | None  # fault bits of the heartbeat before the clear; None: none seen
    after: int | None  # of the first heartbeat after it; None: none seen (or nothing sent)
    described_before: str
    described_after: str
    sent: bool = True  # whether the clear frame was sent (not without a heartbeat before it)

    @property
    def cleared(self) -> bool:
        return self.after == 0


class ClearRefused(Exception):
    """Another host commands the drive: nothing was sent to it."""


def _next_fault_bits(drive: Any, timeout_s: float) -> int | None:
    """The fault bits of the next heartbeat within ``timeout_s`` s (None if none came)."""
    deadline = time.monotonic() + timeout_s
    while True:
        result = drive.read()
        if result.drive_fault is not None:
            return int(result.drive_fault)
        if time.monotonic() >= deadline:
            return None
        time.sleep(POLL_S)  # polling the drive's bus, as the service's first-feedback wait does


def _other_host(config: Any, bus: Any, listen_s: float) -> str | None:
    """What another host sent ``config``'s drive on ``bus`` within ``listen_s`` s (only listening),
    as a phrase; None if nothing."""
    from drivers.protocols import protocol

    cls = protocol(config.drive.protocol)
    node = config.drive.node_id
    host_ids = cls.frame_ids(node) - cls.received_ids(node)  # what only a host sends this node
    seen: dict[int, int] = {}
    deadline = time.monotonic() + listen_s
    while (remaining := deadline - time.monotonic()) > 0:
        message = bus.recv(remaining)
        if message is None:
            break
        if (message.arbitration_id, bool(message.is_extended_id)) in host_ids:
            seen[message.arbitration_id] = seen.get(message.arbitration_id, 0) + 1
    if not seen:
        return None
    ids = ", ".join(f"0x{i:03X} x{n}" for i, n in sorted(seen.items()))
    return f"another host is commanding node {node} ({ids} in {listen_s:g} s: a run?)"


def clear_drive_faults(
    config: Any, timeout_s: float = 1.0, bus: Any = None, listen_s: float = LISTEN_S
) -> ClearResult:
    """Clear the latched faults of ``config``'s drive (on ``bus``, or the config's own).

    Raises :class:`ClearRefused`, having sent nothing, when another host commands the drive.
    """
    from drivers.bus import open_bus
    from pieso_hil.runtime.wiring import drive_for

    own = bus is None
    # without the config's can_filters: they pass only the drive's frames, not another host's
    link = open_bus({k: v for k, v in config.bus.items() if k != "can_filters"}) if own else bus
    try:
        # before configure: a CiA 402 configure alone (NMT, PDO mapping) would stop a run's drive
        other = _other_host(config, link, listen_s)
        if other is not None:
            raise ClearRefused(f"{other}: nothing sent; stop it first")
        drive = drive_for(config, bus=link)
        drive.configure()
        try:
            before = _next_fault_bits(drive, timeout_s)
            after = None
            if before is not None:  # a drive that does not answer is not sent anything
                drive.clear_faults()  # forgets the old heartbeat: the next one tells
                after = _next_fault_bits(drive, timeout_s)
        finally:
            drive.close()
    finally:
        if own:
            link.shutdown()

    def describe(bits: int | None) -> str:
        return "no heartbeat" if bits is None else drive.describe_fault(bits)

    return ClearResult(before, after, describe(before), describe(after), sent=before is not None)


def _report(config: Any, timeout_s: float, several: bool) -> bool:
    """Clear one drive and say what happened (stdout: the faults; stderr: what failed, naming the
    drive if ``several``); True if it reports no fault after."""
    from drivers.errors import DriveError

    drive = config.drive
    label = f"{drive.name} ({drive.protocol}, node {drive.node_id})"
    try:
        result = clear_drive_faults(config, timeout_s)
    except (DriveError, ClearRefused) as error:
        print(f"pieso-hil: clear-faults: {f'{label}: ' * several}{error}", file=sys.stderr)
        return False
    if not result.sent:
        print(f"{label}: no heartbeat within {timeout_s:g} s: nothing sent, nothing cleared")
        print(
            f"pieso-hil: clear-faults: {label}: no heartbeat within {timeout_s:g} s"
            + (
                " (the config's emulator runs only inside `pieso-hil run`)"
                if config.emulator is not None
                else " (check the bus, its bitrate, drive.node_id and that the drive is powered;"
                " --timeout)"
            ),
            file=sys.stderr,
        )
        return False
    print(f"{label}: faults {result.described_before} -> {result.described_after}")
    if result.after is None:
        print(
            f"pieso-hil: clear-faults: {label}: the clear was sent, but no heartbeat followed"
            f" within {timeout_s:g} s: not known whether it cleared",
            file=sys.stderr,
        )
    elif not result.cleared:
        print(
            f"pieso-hil: clear-faults: {label}: the drive still reports {result.described_after}",
            file=sys.stderr,
        )
    return result.cleared


def _clear_faults(args: argparse.Namespace) -> int:
    from pieso_hil.config import RunConfig, load_config
    from pieso_hil.exit_codes import ExitCode

    if not (args.timeout > 0 and args.timeout == args.timeout):  # NaN is not
        print(
            f"pieso-hil: clear-faults: --timeout: must be a number of seconds > 0, got {args.timeout}",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    config = load_config(args.config, RunConfig)
    axes = config.axes()
    names = [axis.drive.name for axis in axes]
    unknown = [name for name in args.drive or [] if name not in names]
    if unknown:
        print(
            f"pieso-hil: clear-faults: --drive {unknown[0]!r}: not a drive of {args.config}"
            f" (its drives: {', '.join(names)})",
            file=sys.stderr,
        )
        return ExitCode.USAGE
    chosen = [axis for axis in axes if not args.drive or axis.drive.name in args.drive]
    ok = [
        _report(axis, args.timeout, len(axes) > 1) for axis in chosen
    ]  # every drive, even after a failure
    return ExitCode.OK if all(ok) else ExitCode.FAILURE


def add_commands(commands: Any) -> None:
    """Register ``clear-faults`` on the CLI's subparsers."""
    parser = commands.add_parser(
        "clear-faults", help="ask the config's drives to clear their latched faults"
    )
    parser.add_argument("config", help="run YAML (its drives and bus)")
    parser.add_argument(
        "--drive",
        action="append",
        metavar="NAME",
        help="only this drive of the config (repeatable; default: every drive)",
    )
    parser.add_argument(
        "--timeout", type=float, default=1.0, help="s to wait for each heartbeat (default 1)"
    )
    parser.set_defaults(handler=_clear_faults)
