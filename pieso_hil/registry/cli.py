"""``pieso-hil registry``: import run folders, list, show, history, compare; ``serve`` over Zenoh.

Every sub-command takes ``--db PATH`` (default ``$PIESO_REGISTRY``, else ``registry.sqlite3`` in
the working directory). Queries open the file read-only; ``--json`` prints machine output.
A bad path, a locked or read-only file is one line on stderr and a non-zero exit code.
This module builds the parsers; the commands' bodies are ``importing`` and ``reports``.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable

from pieso_hil.errors import PiesoError
from pieso_hil.exit_codes import ExitCode
from pieso_hil.registry.importing import import_folders
from pieso_hil.registry.output import say
from pieso_hil.registry.reports import compare_model, drive_history, list_runs, show_run

__all__ = ["DEFAULT_DB", "add_commands", "default_db"]

DEFAULT_DB = "registry.sqlite3"
ENV_DB = "PIESO_REGISTRY"

#: a sub-command's body: the parsed arguments in, the exit code out
Handler = Callable[[argparse.Namespace], int]


def default_db() -> str:
    """``$PIESO_REGISTRY``, else ``registry.sqlite3`` (in the working directory)."""
    return os.environ.get(ENV_DB) or DEFAULT_DB


def _serve_unavailable(args: argparse.Namespace) -> int:
    say("serve: not available in this build (pieso_hil.registry.serve is missing)")
    return ExitCode.FAILURE


def _guarded(handler: Handler) -> Handler:
    """``handler`` with the registry's errors as one line and exit code 1 (config errors go on
    to the CLI's own handler, exit code 3)."""
    from pieso_hil.errors import ConfigError

    def run(args: argparse.Namespace) -> int:
        if not args.timeout >= 0:  # also NaN
            say(f"--timeout: a number of seconds >= 0, got {args.timeout}")
            return ExitCode.USAGE
        try:
            return int(handler(args))
        except ConfigError:
            raise
        except PiesoError as error:
            say(str(error))
            return ExitCode.FAILURE

    return run


def add_commands(commands: argparse._SubParsersAction) -> None:
    """Register ``registry`` and its sub-commands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--db",
        default=default_db(),
        metavar="PATH",
        help=f"the registry's SQLite file (default ${ENV_DB}, else {DEFAULT_DB} here)",
    )
    common.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        help="seconds to wait for another writer's lock (default 5)",
    )
    registry = commands.add_parser(
        "registry", help="the fleet's memory: store, list and compare identified runs"
    )
    sub = registry.add_subparsers(dest="registry_command", required=True, metavar="COMMAND")

    imported = sub.add_parser(
        "import", parents=[common], help="store run folders (or folders of them, or globs)"
    )
    imported.add_argument("paths", nargs="+", metavar="PATH")
    imported.add_argument("--json", action="store_true", help="print the counts as JSON")
    imported.set_defaults(handler=_guarded(import_folders))

    listed = sub.add_parser("list", parents=[common], help="the stored runs, newest first")
    listed.add_argument("--drive", help="only this drive (its name or serial)")
    listed.add_argument("--model", help="only this model")
    listed.add_argument("--limit", type=int, help="at most this many runs")
    listed.add_argument("--json", action="store_true", help="print the records as JSON")
    listed.set_defaults(handler=_guarded(list_runs))

    show = sub.add_parser("show", parents=[common], help="one run's record")
    show.add_argument("run", metavar="RUN", help="a run id or a unique prefix of one")
    show.add_argument("--json", action="store_true", help="print the record as JSON")
    show.set_defaults(handler=_guarded(show_run))

    history = sub.add_parser(
        "history", parents=[common], help="a drive's parameters with intervals over time"
    )
    history.add_argument("drive", metavar="DRIVE", help="the drive's name or serial")
    history.add_argument(
        "--model", metavar="M", help="the drive's model (for a serial several models share)"
    )
    history.add_argument("--png", metavar="FILE", help="also plot it into this PNG")
    history.add_argument("--json", action="store_true", help="print the rows as JSON")
    history.set_defaults(handler=_guarded(drive_history))

    compared = sub.add_parser(
        "compare", parents=[common], help="outliers among the drives of one model"
    )
    compared.add_argument("--model", required=True, help="the model whose drives to compare")
    compared.add_argument("--method", choices=("robust_z", "weighted"), default="robust_z")
    compared.add_argument(
        "--threshold", type=float, default=3.5, help="outlier when |z| > this (default 3.5)"
    )
    compared.add_argument(
        "--pass-band",
        metavar="FILE",
        help="YAML {model: {param: [low, high]}} (default: from the fleet)",
    )
    compared.add_argument(
        "--all-runs", action="store_true", help="every run, not only each drive's newest"
    )
    compared.add_argument("--json", action="store_true", help="print the comparison as JSON")
    compared.set_defaults(handler=_guarded(compare_model))

    serve = sub.add_parser(
        "serve", help="store the runs services publish over Zenoh; answer queries there"
    )
    try:
        from pieso_hil.registry import serve as serve_module  # type: ignore[attr-defined, unused-ignore]
    except ImportError:
        serve.set_defaults(handler=_serve_unavailable)
        return
    serve_module.add_arguments(serve)
    if "--db" not in serve._option_string_actions:  # the server's own options may have it
        serve.add_argument(
            "--db", default=default_db(), metavar="PATH", help="the registry's SQLite file"
        )
    serve.set_defaults(handler=serve_module.main)
