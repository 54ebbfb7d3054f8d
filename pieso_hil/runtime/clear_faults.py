"""``pieso-hil clear-faults CONFIG``: ask a drive to clear its latched faults; report the result.

A deliberate operator act, kept out of ``run`` (which never clears faults itself): the drive is
configured (never activated: nothing moves), its newest heartbeat read, the protocol's clear frame
sent, and the next heartbeat read back. Exit 0 if the drive then reports no fault, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from typing import Any

__all__ = ["ClearResult", "add_commands", "clear_drive_faults"]

#: s between reads while waiting for a heartbeat (PME1R, ODrive: 10 Hz)
POLL_S = 0.01


@dataclass(frozen=True)
class ClearResult:
    before: int | None  # fault bits of the heartbeat before the clear; None: none seen
    after: int | None  # of the first heartbeat after it
    described_before: str
    described_after: str

    @property
    def cleared(self) -> bool:
        return self.after == 0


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


def clear_drive_faults(config: Any, timeout_s: float = 1.0, bus: Any = None) -> ClearResult:
    """Clear the latched faults of ``config``'s drive (on ``bus``, or the config's own)."""
    from pieso_hil.runtime.wiring import drive_for

    drive = drive_for(config, bus=bus)
    drive.configure()
    try:
        before = _next_fault_bits(drive, timeout_s)
        drive.clear_faults()  # forgets the old heartbeat: the next one tells
        after = _next_fault_bits(drive, timeout_s)
    finally:
        drive.close()

    def describe(bits: int | None) -> str:
        return "no heartbeat" if bits is None else drive.describe_fault(bits)

    return ClearResult(before, after, describe(before), describe(after))


def _clear_faults(args: argparse.Namespace) -> int:
    from drivers.errors import DriveError
    from pieso_hil.config import RunConfig, load_config
    from pieso_hil.exit_codes import ExitCode

    config = load_config(args.config, RunConfig)
    drive = config.drive
    try:
        result = clear_drive_faults(config, args.timeout)
    except DriveError as error:
        print(f"pieso-hil: clear-faults: {error}", file=sys.stderr)
        return ExitCode.FAILURE
    print(
        f"{drive.name} ({drive.protocol}, node {drive.node_id}): faults {result.described_before}"
        f" -> {result.described_after}"
    )
    if not result.cleared:
        still = result.described_after
        print(f"pieso-hil: clear-faults: the drive still reports {still}", file=sys.stderr)
        return ExitCode.FAILURE
    return ExitCode.OK


def add_commands(commands: Any) -> None:
    """Register ``clear-faults`` on the CLI's subparsers."""
    parser = commands.add_parser(
        "clear-faults", help="ask the config's drive to clear its latched faults"
    )
    parser.add_argument("config", help="run YAML (its drive and bus)")
    parser.add_argument(
        "--timeout", type=float, default=1.0, help="s to wait for each heartbeat (default 1)"
    )
    parser.set_defaults(handler=_clear_faults)
