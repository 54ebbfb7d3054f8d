"""Zenoh clients of the CLI: ``watch``, ``query result`` / ``query control`` and ``router``.

Each opens its own Zenoh session from ``--zenoh-config`` (default configs/zenoh/loopback.json5,
turned into a non-listening peer that connects to the endpoint the file listens on) or
``--connect``. Nothing answering within ``--timeout`` is one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
import threading
import time
from pathlib import Path
from types import FrameType
from typing import Any

from pieso_hil.errors import ConfigError
from pieso_hil.sinks.zenoh.keys import (
    CONTROL_COMMANDS,
    DEFAULT_CONFIG,
    SCHEMA,
    ZenohConfigError,
    check_endpoint,
    control_key,
    key,
    matching,
)

__all__ = ["add_commands"]

EXIT_OK = 0
EXIT_NO_ANSWER = 1
EXIT_USAGE = 2
_DRIVE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _connection_options(parser: argparse.ArgumentParser, mode_help: str) -> None:
    parser.add_argument(
        "--zenoh-config",
        default=DEFAULT_CONFIG,
        metavar="FILE",
        help=f"Zenoh JSON5 config (default {DEFAULT_CONFIG}); {mode_help}",
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect here instead (repeatable), e.g. tcp/127.0.0.1:7447",
    )


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Register ``watch``, ``query`` and ``router``."""
    client_help = "used as a non-listening client of the endpoints it names"

    watch = commands.add_parser(
        "watch", help="live table of params and status of one or many drives over Zenoh"
    )
    watch.add_argument("drive", nargs="?", help="drive name (default: every drive)")
    watch.add_argument(
        "--key", metavar="KEYEXPR", help="subscribe to this key expression instead, e.g. 'pieso/**'"
    )
    _connection_options(watch, client_help)
    watch.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        help="give up when nothing arrives within this many seconds (default 10)",
    )
    watch.add_argument("--duration", type=float, help="stop after this many seconds")
    watch.add_argument(
        "--exit-when-finished",
        action="store_true",
        help="stop once every drive seen has published its final status",
    )
    watch.add_argument(
        "--summary",
        metavar="FILE",
        help="write what was received (counts, last params and status) as JSON at exit",
    )
    watch.add_argument(
        "--client",
        action="store_true",
        help="open in client mode (through a router that is already up)",
    )
    watch.set_defaults(handler=_watch)

    query = commands.add_parser("query", help="ask a running service over Zenoh")
    what = query.add_subparsers(dest="what", required=True, metavar="WHAT")
    result = what.add_parser(
        "result", help="print the identified model of DRIVE (as in identified.yaml)"
    )
    result.add_argument("drive")
    result.add_argument("--json", action="store_true", help="print JSON instead of YAML")
    control = what.add_parser(
        "control", help="send a remote-control command to DRIVE and print the verdict"
    )
    control.add_argument("drive")
    control.add_argument("command", choices=CONTROL_COMMANDS)
    control.add_argument(
        "arguments",
        nargs="?",
        default="",
        help="JSON object, e.g. '{\"amplitude\": 1.0}' for excitation",
    )
    for sub in (result, control):
        _connection_options(sub, client_help)
        sub.add_argument(
            "--timeout", type=float, default=5.0, help="seconds to wait for an answer (default 5)"
        )
        sub.add_argument(
            "--client",
            action="store_true",
            help="open in client mode (through a router that is already up)",
        )
        sub.set_defaults(handler=_query)

    router = commands.add_parser(
        "router", help="run a Zenoh router (eclipse-zenoh's own) that services and watchers meet at"
    )
    router.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="listen here (repeatable; default: the config's), e.g. tcp/127.0.0.1:7447",
    )
    router.add_argument(
        "--zenoh-config",
        default="configs/zenoh/router.json5",
        metavar="FILE",
        help="Zenoh JSON5 config (default configs/zenoh/router.json5)",
    )
    router.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect to another router (repeatable)",
    )
    router.set_defaults(handler=_router)


# -- shared --------------------------------------------------------------------------------------
class _Stop:
    """Ctrl-C and SIGTERM end the command cleanly instead of raising in the middle of zenoh."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: str | None = None
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> _Stop:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signal.Signals(signum).name
        self.event.set()

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def _check_positive(value: float | None, option: str) -> None:
    if value is not None and not (value > 0 and value == value):
        raise ConfigError(f"{option}: must be a number of seconds > 0, got {value}")


def _open_client(args: argparse.Namespace) -> tuple[Any, list[str]]:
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
        raise _NoAnswer(
            f"cannot connect to {', '.join(targets)}: {' '.join(str(error).split())}"
        ) from None


class _NoAnswer(Exception):
    """Nothing reachable or nothing answered: one line, exit code 1."""


def _fail(command: str, message: str) -> int:
    print(f"pieso-hil {command}: {message}", file=sys.stderr)
    return EXIT_NO_ANSWER


def _check_drive(drive: str) -> None:
    if not _DRIVE.match(drive):
        raise ConfigError(
            f"drive {drive!r}: a drive name is 1 to 64 letters, digits, '_' or '-' (no wildcards)"
        )


# -- watch ---------------------------------------------------------------------------------------
class _Board:
    """What the watcher has received, per drive (written by zenoh's threads, read by the main one)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.drives: dict[str, dict[str, Any]] = {}
        self.received = 0
        self.undecodable = 0
        self.changed = threading.Event()

    def on_sample(self, sample: Any) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) != 3 or parts[0] != "pieso" or parts[2] not in ("state", "params", "status"):
            return
        try:
            document = json.loads(sample.payload.to_bytes())
        except ValueError:
            with self.lock:
                self.undecodable += 1
            return
        if not isinstance(document, dict):
            return
        drive, leaf = parts[1], parts[2]
        with self.lock:
            self.received += 1
            entry = self.drives.setdefault(
                drive,
                {
                    "state_received": 0,
                    "state_first_tick": None,
                    "state_last_tick": None,
                    "state_gaps": 0,
                    "params": None,
                    "status": None,
                    "finished": False,
                },
            )
            if leaf == "state":
                tick = document.get("tick")
                if isinstance(tick, int):
                    last = entry["state_last_tick"]
                    if last is not None and tick > last + 1:
                        entry["state_gaps"] += 1
                    if entry["state_first_tick"] is None:
                        entry["state_first_tick"] = tick
                    entry["state_last_tick"] = tick
                entry["state_received"] += 1
                entry["state"] = document
            elif leaf == "params":
                entry["params"] = document
            else:
                entry["status"] = document
                if document.get("final"):
                    entry["finished"] = True
        self.changed.set()

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self.lock:
            return json.loads(json.dumps(self.drives))

    def all_finished(self) -> bool:
        with self.lock:
            return bool(self.drives) and all(entry["finished"] for entry in self.drives.values())


def _table(drives: dict[str, dict[str, Any]]) -> Any:
    from rich.table import Table

    table = Table(title="pieso-hil watch", expand=False)
    for column in (
        "drive",
        "state",
        "parameters (theta_hat)",
        "PE 1/s",
        "verdict",
        "status",
        "loop",
    ):
        table.add_column(column)
    for name in sorted(drives):
        entry = drives[name]
        params = entry.get("params") or {}
        status = entry.get("status") or {}
        theta = ", ".join(
            f"{n} {v:.5g} {u}"
            for n, v, u in zip(
                params.get("names", []),
                params.get("theta_hat", []),
                params.get("units", []) or [""] * 99,
            )
            if isinstance(v, (int, float))
        )
        loop = status.get("loop") or {}
        fault = status.get("fault")
        lifecycle = str(status.get("lifecycle", "?")) + (
            f" ({status.get('reason')})" if status.get("final") else ""
        )
        if fault:
            lifecycle += f" fault {fault.get('code')}"
        pe = params.get("pe_rate_per_s")
        table.add_row(
            name,
            f"{entry['state_received']} samples",
            theta or "-",
            "-" if not isinstance(pe, (int, float)) else f"{pe:.3g}",
            str(params.get("verdict", "-")) + ("" if params.get("adapting", True) else " (frozen)"),
            lifecycle,
            f"{loop.get('ticks', '-')} ticks, {loop.get('missed_deadlines', '-')} missed"
            if loop
            else "-",
        )
    return table


def _watch(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.live import Live

    for value, option in ((args.timeout, "--timeout"), (args.duration, "--duration")):
        _check_positive(value, option)
    if args.drive and args.key:
        raise ConfigError("watch: give a DRIVE or --key, not both")
    if args.drive:
        _check_drive(args.drive)
    drive = args.drive or "*"
    keys = [args.key] if args.key else [key(drive, leaf) for leaf in ("state", "params", "status")]
    board = _Board()
    console = Console()
    try:
        session, targets = _open_client(args)
    except _NoAnswer as error:
        return _fail("watch", str(error))
    code = EXIT_OK
    started = time.monotonic()
    with _Stop() as stop, session:
        subscribers = [session.declare_subscriber(k, board.on_sample) for k in keys]
        print(
            f"pieso-hil watch: {', '.join(keys)} via {', '.join(targets)} (Ctrl-C to stop)",
            file=sys.stderr,
            flush=True,
        )
        live = (
            Live(_table({}), console=console, refresh_per_second=4, transient=False)
            if console.is_terminal
            else None
        )
        try:
            if live is not None:
                live.start()
            while not stop.event.is_set():
                board.changed.wait(0.25)  # redraw at most 4 times a second
                board.changed.clear()
                now = time.monotonic()
                if live is not None:
                    live.update(_table(board.snapshot()))
                if board.received == 0 and now - started > args.timeout:
                    code = _fail(
                        "watch",
                        f"nothing published on {', '.join(keys)} within {args.timeout:g} s (is a service running and reachable at {', '.join(targets)}?)",
                    )
                    break
                if args.exit_when_finished and board.all_finished():
                    break
                if args.duration is not None and now - started > args.duration:
                    break
        finally:
            if live is not None:
                live.stop()
            for subscriber in subscribers:
                subscriber.undeclare()
    drives = board.snapshot()
    if live is None and drives:
        console.print(_table(drives))
    if args.summary:
        summary = {
            "schema": SCHEMA,
            "keys": keys,
            "received": board.received,
            "undecodable": board.undecodable,
            "signal": stop.signal,
            "drives": drives,
        }
        Path(args.summary).write_text(json.dumps(summary, indent=1), encoding="utf-8")
    return code


# -- query ---------------------------------------------------------------------------------------
def _query(args: argparse.Namespace) -> int:
    import yaml
    import zenoh

    _check_positive(args.timeout, "--timeout")
    _check_drive(args.drive)
    command_name = f"query {args.what}"
    selector = (
        key(args.drive, "result")
        if args.what == "result"
        else control_key(args.drive, args.command)
    )
    try:
        session, targets = _open_client(args)
    except _NoAnswer as error:
        return _fail(command_name, str(error))
    deadline = time.monotonic() + args.timeout
    with _Stop() as stop, session:
        querier = session.declare_querier(
            selector, target=zenoh.QueryTarget.ALL, timeout=args.timeout
        )
        # wait until a queryable is known, so that a query sent before the link is up is not lost
        while not matching(querier) and time.monotonic() < deadline and not stop.event.is_set():
            stop.event.wait(0.02)
        if stop.event.is_set():
            return EXIT_OK
        if not matching(querier):
            return _fail(
                command_name,
                f"no reply from {selector} within {args.timeout:g} s (is the service running, reachable at {', '.join(targets)} and are you allowed to ask?)",
            )
        payload = args.arguments if args.what == "control" else None
        replies = list(querier.get(payload=payload) if payload else querier.get())
        querier.undeclare()
    documents: list[Any] = []
    for reply in replies:
        if reply.ok is None:
            return _fail(
                command_name, f"{selector} answered with an error: {reply.err.payload.to_string()}"
            )
        try:
            documents.append(json.loads(reply.ok.payload.to_bytes()))
        except ValueError:
            return _fail(command_name, f"{selector} answered with something that is not JSON")
    if not documents:
        return _fail(command_name, f"no reply from {selector} within {args.timeout:g} s")
    document = documents[0]
    if args.what == "result":
        print(
            json.dumps(document, indent=1)
            if args.json
            else yaml.safe_dump(document, sort_keys=False).rstrip()
        )
        return EXIT_OK
    print(json.dumps(document))
    return EXIT_OK if isinstance(document, dict) and document.get("accepted") else EXIT_NO_ANSWER


# -- router --------------------------------------------------------------------------------------
def _router(args: argparse.Namespace) -> int:
    import zenoh

    from pieso_hil.sinks.zenoh.keys import listen_endpoints, load_config

    try:
        for endpoint in args.listen or []:
            check_endpoint(endpoint, listen=True)
        for endpoint in args.connect or []:
            check_endpoint(endpoint, listen=False)
        config = load_config(
            args.zenoh_config, mode="router", listen=args.listen, connect=args.connect
        )
    except ZenohConfigError as error:
        raise ConfigError(str(error)) from None
    endpoints = listen_endpoints(config)
    if not endpoints:
        raise ConfigError(
            f"router: {args.zenoh_config} listens nowhere; give --listen tcp/127.0.0.1:7447"
        )
    with _Stop() as stop:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            return _fail(
                "router", f"cannot listen on {', '.join(endpoints)}: {' '.join(str(error).split())}"
            )
        with session:
            print(
                f"pieso-hil router {session.zid()} listening on {', '.join(endpoints)} (Ctrl-C to stop)",
                flush=True,
            )
            stop.event.wait()
        print(f"pieso-hil router: stopped ({stop.signal})", flush=True)
    return EXIT_OK
