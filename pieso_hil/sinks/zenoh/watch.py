"""``pieso-hil watch``: a live table of the params and status of one or many drives over Zenoh.

It subscribes to ``pieso/<drive>/{state,params,status}`` (or ``--key``), counts what arrives per
drive (:class:`Board`, written on zenoh's threads) and redraws :func:`drives_table` at most 4 times
a second; nothing within ``--timeout`` is one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

from pieso_hil.errors import ConfigError
from pieso_hil.sinks.zenoh import client_base
from pieso_hil.sinks.zenoh.keys import SCHEMA, key

__all__ = ["Board", "drives_table", "main"]


class Board:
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


def drives_table(drives: dict[str, dict[str, Any]]) -> Any:
    """A rich table of :meth:`Board.snapshot`, a row a drive."""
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


def main(args: argparse.Namespace) -> int:
    """Subscribe and redraw until a signal, ``--duration``, ``--exit-when-finished`` or ``--timeout``."""
    from rich.console import Console
    from rich.live import Live
    from rich.measure import Measurement

    for value, option in ((args.timeout, "--timeout"), (args.duration, "--duration")):
        client_base.check_positive(value, option)
    if args.drive and args.key is not None:
        raise ConfigError("watch: give a DRIVE or --key, not both")
    if args.drive:
        client_base.check_drive(args.drive)
    if args.key is not None:
        _check_key(args.key)
    if args.summary:  # now, not after the watch: what it received would be lost
        folder = Path(args.summary).parent
        if not folder.is_dir():
            raise ConfigError(f"--summary {args.summary}: no such folder {folder}")
    drive = args.drive or "*"
    keys = (
        [args.key]
        if args.key is not None
        else [key(drive, leaf) for leaf in ("state", "params", "status")]
    )
    board = Board()
    console = Console()
    try:
        session, targets = client_base.open_client(args)
    except client_base.NoAnswer as error:
        return client_base.fail("watch", str(error))
    code: int = client_base.EXIT_OK
    started = time.monotonic()
    with client_base.Stop() as stop, session:
        subscribers = [session.declare_subscriber(k, board.on_sample) for k in keys]
        print(
            f"pieso-hil watch: {', '.join(keys)} via {', '.join(targets)} (Ctrl-C to stop)",
            file=sys.stderr,
            flush=True,
        )
        live = (
            Live(drives_table({}), console=console, refresh_per_second=4, transient=False)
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
                    live.update(drives_table(board.snapshot()))
                if board.received == 0 and now - started > args.timeout:
                    code = client_base.fail(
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
        # not a terminal: as wide as the table needs (a log or a pipe cuts no names, no values)
        table = drives_table(drives)
        wide = console.options.update(width=10_000)
        Console(width=Measurement.get(console, wide, table).maximum).print(table)
    if args.summary:
        summary = {
            "schema": SCHEMA,
            "keys": keys,
            "received": board.received,
            "undecodable": board.undecodable,
            "signal": stop.signal,
            "drives": drives,
        }
        try:
            Path(args.summary).write_text(json.dumps(summary, indent=1), encoding="utf-8")
        except OSError as error:
            return client_base.fail("watch", f"--summary {args.summary}: cannot write: {error}")
    return code


def _check_key(expression: str) -> None:
    """``--key`` is a key expression zenoh accepts (ConfigError naming it otherwise)."""
    import zenoh

    try:
        zenoh.KeyExpr(expression)
    except (zenoh.ZError, ValueError) as error:
        raise ConfigError(
            f"--key {expression!r}: not a key expression ({client_base.zenoh_message(error)}),"
            " e.g. 'pieso/**'"
        ) from None
