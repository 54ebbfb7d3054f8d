"""Zenoh clients of the CLI: ``watch``, ``query result`` / ``query control`` and ``router``, their
options registered here, each command in its own module (``watch``, ``query``, ``router``).

Each opens its own Zenoh session from ``--zenoh-config`` (default configs/zenoh/loopback.json5,
turned into a non-listening peer that connects to the endpoint the file listens on) or
``--connect``. Nothing answering within ``--timeout`` is one line on stderr and exit code 1.
"""

from __future__ import annotations

import argparse

from pieso_hil.sinks.zenoh import query as query_client
from pieso_hil.sinks.zenoh import router as router_client
from pieso_hil.sinks.zenoh import watch as watch_client
from pieso_hil.sinks.zenoh.keys import CONTROL_COMMANDS, DEFAULT_CONFIG

__all__ = ["add_commands"]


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
    watch.set_defaults(handler=watch_client.main)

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
        sub.set_defaults(handler=query_client.main)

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
    router.set_defaults(handler=router_client.main)
