"""``pieso-hil registry serve``: the command that runs :class:`~pieso_hil.registry.server.RegistryServer`
until Ctrl-C, SIGTERM or ``--duration``."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pieso_hil.errors import ConfigError, PiesoError
from pieso_hil.exit_codes import ExitCode
from pieso_hil.registry.output import say
from pieso_hil.registry.server import CONNECTION_POLL_S, RegistryServer, default_db
from pieso_hil.sinks.zenoh.keys import (
    DEFAULT_CONFIG,
    ZenohConfigError,
    check_endpoint,
    listen_endpoints,
    load_config,
    to_json,
)

__all__ = ["add_arguments", "main"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``registry serve``'s options (``--db`` is the registry command's own)."""
    parser.add_argument(
        "--zenoh-config",
        default=DEFAULT_CONFIG,
        metavar="FILE",
        help=f"Zenoh JSON5 config (default {DEFAULT_CONFIG}); its mode, listen and connect endpoints",
    )
    parser.add_argument(
        "--mode",
        choices=("peer", "client"),
        help="override the config's mode (client: through a router)",
    )
    parser.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="listen here (repeatable)"
    )
    parser.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="connect here (repeatable), e.g. tcp/127.0.0.1:7447 (a router)",
    )
    parser.add_argument(
        "--duration", type=float, metavar="S", help="stop after this many seconds (default: never)"
    )


def main(args: argparse.Namespace) -> int:
    """Serve until Ctrl-C, SIGTERM or ``--duration``; one JSON line when ready, one at the end."""
    import zenoh

    from pieso_hil.registry.store import Registry
    from pieso_hil.sinks.zenoh.client_base import Stop

    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: a number of seconds > 0, got {args.duration}")
    try:
        for endpoint in args.listen or []:
            check_endpoint(endpoint, listen=True)
        for endpoint in args.connect or []:
            check_endpoint(endpoint, listen=False)
        # a client listens nowhere: the config's listeners are for a peer registry
        listen = [] if args.mode == "client" and args.listen is None else args.listen
        config = load_config(args.zenoh_config, mode=args.mode, listen=listen, connect=args.connect)
    except ZenohConfigError as error:
        raise ConfigError(str(error)) from None
    db = Path(getattr(args, "db", None) or default_db())
    try:
        registry = Registry(db)
    except PiesoError as error:  # the file, not the command line: as every registry command's
        say(str(error))
        return ExitCode.FAILURE
    with Stop() as stop:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            print(
                f"pieso-hil: registry serve: cannot open a Zenoh session: {' '.join(str(error).split())}",
                flush=True,
            )
            return ExitCode.FAILURE
        server = RegistryServer(registry, session)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        try:
            server.open()
            print(
                to_json(
                    {
                        "serving": str(db),
                        "zid": str(session.zid()),
                        "listen": listen_endpoints(config),
                        "records": registry.count(),
                    }
                ),
                flush=True,
            )
            while not stop.event.wait(CONNECTION_POLL_S):
                if deadline is not None and time.monotonic() >= deadline:
                    break
                server.watch_connections()
        finally:
            server.close()
            session.close()
        print(
            to_json(
                {"stopped": stop.signal or "duration", "records": registry.count()}
                | {"counts": server.counts}
            ),
            flush=True,
        )
    return ExitCode.OK
