"""What the Zenoh client commands share: their exit codes, a clean stop on a signal, the session
they open as clients, one-line failures and the checks of their options.

Importing this module does not import zenoh (the CLI imports it at every start).
"""

from __future__ import annotations

import argparse
import re
import signal
import sys
import threading
from types import FrameType
from typing import Any

from pieso_hil.errors import ConfigError
from pieso_hil.exit_codes import ExitCode
from pieso_hil.sinks.zenoh.keys import ZenohConfigError, check_endpoint

__all__ = [
    "EXIT_NO_ANSWER",
    "EXIT_OK",
    "EXIT_USAGE",
    "NoAnswer",
    "Stop",
    "check_drive",
    "check_positive",
    "fail",
    "interrupted",
    "open_client",
    "zenoh_message",
]

EXIT_OK = ExitCode.OK
EXIT_NO_ANSWER = ExitCode.FAILURE
EXIT_USAGE = ExitCode.USAGE
#: a signal that ended a command before its answer, as shells report it (docs/safety.md)
EXIT_SIGNAL = {"SIGINT": ExitCode.SIGINT, "SIGTERM": ExitCode.SIGTERM}
_DRIVE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
#: where in zenoh's Rust sources an error was raised: nothing a user can act on
_SOURCE = re.compile(r" at /\S+\.rs:\d+\.?")


class Stop:
    """Ctrl-C and SIGTERM end the command cleanly instead of raising in the middle of zenoh."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Stop:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signal.Signals(signum).name
        self.event.set()

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def check_positive(value: float | None, option: str) -> None:
    """``option``'s seconds, when given, are a number > 0 (NaN is not)."""
    if value is not None and not (value > 0 and value == value):
        raise ConfigError(f"{option}: must be a number of seconds > 0, got {value}")


def open_client(args: argparse.Namespace) -> tuple[Any, list[str]]:
    """A session from ``--zenoh-config``/``--connect``/``--client``, and the endpoints it targets."""
    import zenoh

    from pieso_hil.sinks.zenoh.keys import client_config

    try:
        for endpoint in args.connect or []:
            check_endpoint(endpoint, listen=False)
        config, targets = client_config(
            args.zenoh_config, args.connect, mode="client" if args.client else "peer"
        )
    except ZenohConfigError as error:
        raise ConfigError(str(error)) from None
    try:
        return zenoh.open(config), targets
    except zenoh.ZError as error:
        raise NoAnswer(f"cannot connect to {', '.join(targets)}: {zenoh_message(error)}") from None


class NoAnswer(Exception):
    """Nothing reachable or nothing answered: one line, exit code 1."""


def zenoh_message(error: BaseException) -> str:
    """A zenoh error as one line, without the Rust source locations it names."""
    return _SOURCE.sub("", " ".join(str(error).split()))


def interrupted(command: str, stop: Stop, what: str = "") -> int:
    """A signal ended ``command`` before its answer: one line on stderr (``what`` says what may
    have happened meanwhile); 130 for SIGINT, 143 for SIGTERM."""
    print(f"pieso-hil {command}: interrupted ({stop.signal}){what}", file=sys.stderr)
    return EXIT_SIGNAL.get(stop.signal or "", EXIT_SIGNAL["SIGINT"])


def fail(command: str, message: str) -> int:
    """``message`` as one line on stderr; the exit code of no answer."""
    print(f"pieso-hil {command}: {message}", file=sys.stderr)
    return EXIT_NO_ANSWER


def check_drive(drive: str) -> None:
    """A drive's name as a key expression's chunk: no wildcards, nothing that splits the key."""
    if not _DRIVE.match(drive):
        raise ConfigError(
            f"drive {drive!r}: a drive name is 1 to 64 letters, digits, '_' or '-' (no wildcards)"
        )
