"""``pieso-hil registry``: import run folders, list, show, history, compare; ``serve`` over Zenoh.

Every sub-command takes ``--db PATH`` (default ``$PIESO_REGISTRY``, else ``registry.sqlite3`` in
the working directory). Queries open the file read-only; ``--json`` prints machine output.
A bad path, a locked or read-only file is one line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from pieso_hil.errors import PiesoError, load_yaml_mapping
from pieso_hil.exit_codes import ExitCode

__all__ = ["DEFAULT_DB", "add_commands", "default_db"]

DEFAULT_DB = "registry.sqlite3"
ENV_DB = "PIESO_REGISTRY"


def default_db() -> str:
    """``$PIESO_REGISTRY``, else ``registry.sqlite3`` (in the working directory)."""
    return os.environ.get(ENV_DB) or DEFAULT_DB


def _say(message: str) -> None:
    print(f"pieso-hil: registry: {message}", file=sys.stderr)


# --- plain text ---------------------------------------------------------------------------


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Aligned columns, two spaces apart, the header first."""
    widths = [max(len(str(c)) for c in column) for column in zip(headers, *rows)]
    return [
        "  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in (headers, *rows)
    ]


def _number(value: float | None, half_width: float | None = None) -> str:
    if value is None:
        return "-"
    return f"{value:.5g}" + ("" if half_width is None else f" ± {half_width:.3g}")


def _short(run_id: str) -> str:
    """A run id as tables show it: enough to be unique in practice, and `show` takes a prefix."""
    return run_id[:15] if run_id.startswith("sha256:") else run_id[:12]


def _print_json(document: Any) -> None:
    print(json.dumps(document, indent=1))


# --- import -------------------------------------------------------------------------------


def _expand(arguments: Sequence[str]) -> Iterator[tuple[str, Path | None]]:
    """Each argument as paths (a glob's matches, else itself); (argument, None) for no match."""
    for argument in arguments:
        if Path(argument).exists() or not glob.has_magic(argument):
            yield argument, Path(argument)
            continue
        matches = sorted(glob.glob(argument))
        if not matches:
            yield argument, None
        for match in matches:
            yield argument, Path(match)


def _run_folders(path: Path, seen: set[Path] | None = None) -> Iterator[Path]:
    """The run folders at or under ``path`` (a folder with a run.json; not looked inside)."""
    seen = set() if seen is None else seen
    real = path.resolve()
    if real in seen:  # a link back up the tree
        return
    seen.add(real)
    if (path / "run.json").is_file():
        yield path
        return
    try:
        children = sorted(p for p in path.iterdir() if p.is_dir())
    except OSError:
        return
    for child in children:
        yield from _run_folders(child, seen)


def _import(args: argparse.Namespace) -> int:
    from pieso_hil.registry.record import RecordRefused, record_from_folder, several_drives
    from pieso_hil.registry.store import Registry

    counts: Counter[str] = Counter()
    refused: Counter[str] = Counter()

    def refuse(reason: str, message: str) -> None:
        refused[reason] += 1
        _say(message)

    with Registry(args.db, timeout=args.timeout) as registry:
        for argument, path in _expand(args.paths):
            if path is None or not path.exists():
                refuse("missing", f"{argument}: no such file or folder")
                continue
            if not path.is_dir():
                refuse("missing", f"{path}: not a folder (give run folders or folders of them)")
                continue
            found = list(_run_folders(path))
            if not found:
                refuse("missing", f"{path}: no run folder (with a run.json) in it")
            for folder in found:
                try:
                    # several drives: each drive's folder on its own, so one bad drive costs one
                    drives = several_drives(folder) or [folder]
                except RecordRefused as error:
                    refuse(error.reason, error.message)
                    continue
                for drive_folder in drives:
                    try:
                        (record,) = record_from_folder(drive_folder)
                    except RecordRefused as error:
                        refuse(error.reason, error.message)
                        continue
                    result = registry.add(
                        record, "replay" if _is_replay(drive_folder) else "folder"
                    )
                    counts["stored" if result.stored else "duplicate"] += 1
        total = registry.count()
    reasons = ", ".join(f"{reason} {n}" for reason, n in sorted(refused.items()))
    summary = {
        "stored": counts["stored"],
        "duplicate": counts["duplicate"],
        "refused": sum(refused.values()),
        "refused_by_reason": dict(refused),
        "runs_in_registry": total,
        "db": str(args.db),
    }
    if args.json:
        _print_json(summary)
    else:
        print(
            f"{counts['stored']} stored, {counts['duplicate']} duplicate,"
            f" {summary['refused']} refused{f' ({reasons})' if reasons else ''};"
            f" {total} runs in {args.db}"
        )
    return ExitCode.FAILURE if refused else ExitCode.OK


def _is_replay(folder: Path) -> bool:
    try:
        return "replay_of" in json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False


# --- queries ------------------------------------------------------------------------------


def _open(args: argparse.Namespace) -> Any:
    from pieso_hil.registry.store import Registry

    return Registry(args.db, timeout=args.timeout, read_only=True)


def _parameters_text(record: dict[str, Any]) -> str:
    return "  ".join(
        f"{name} {_number(p['value'], p['half_width'])}" for name, p in record["parameters"].items()
    )


def _list(args: argparse.Namespace) -> int:
    if args.limit is not None and args.limit < 1:
        _say(f"--limit: a number of runs >= 1, got {args.limit}")
        return ExitCode.USAGE
    with _open(args) as registry:
        records = registry.runs(drive=args.drive, model=args.model, limit=args.limit)
        total = registry.count()
    if args.json:
        _print_json(records)
        return ExitCode.OK
    rows = [
        (
            _short(r["run_id"]),
            r["started_utc"] or "-",
            r["drive"]["name"],
            r["drive"]["model"] or "-",
            r["drive"]["serial"] or "-",
            r["host"] or "-",
            r["verdict"] or "-",
            _parameters_text(r),
        )
        for r in records
    ]
    headers = ("run", "started (UTC)", "drive", "model", "serial", "host", "verdict", "parameters")
    for line in _table(headers, rows):
        print(line)
    print(f"{len(records)} of {total} runs")
    return ExitCode.OK


def _show(args: argparse.Namespace) -> int:
    with _open(args) as registry:
        record = registry.get(args.run)
    if record is None:
        _say(f"{args.db}: no run {args.run!r} (`registry list` shows the ids)")
        return ExitCode.FAILURE
    if args.json:
        _print_json(record)
        return ExitCode.OK
    drive = record["drive"]
    fields = [
        ("run", record["run_id"]),
        ("group", record["run_group"]),
        ("drive", drive["name"]),
        ("protocol", drive["protocol"]),
        ("model", drive["model"]),
        ("serial", drive["serial"]),
        ("firmware", drive["firmware"]),
        ("node", drive["node_id"]),
        ("host", record["host"]),
        ("config", record["config_sha256"]),
        ("started", record["started_utc"]),
        ("ended", record["ended_utc"]),
        ("reason", record["reason"]),
        ("fault", None if not record["fault"] else json.dumps(record["fault"])),
        ("verdict", record["verdict"]),
        ("formula", record["model"]),
        (
            "source",
            f"{record['registry']['source']}, received {record['registry']['received_utc']}",
        ),
    ]
    for line in _table(("field", "value"), [(k, "-" if v is None else str(v)) for k, v in fields])[
        1:
    ]:
        print(line)
    level = record["confidence_level"]
    true = record["emulator_true"] or {}
    rows = [
        (
            name,
            _number(p["value"]),
            _number(p["half_width"]),
            p["unit"] or "",
            _number(true.get(name)),
        )
        for name, p in record["parameters"].items()
    ] + [
        (name, _number(d["value"]), _number(d["half_width"]), d["unit"] or "", f"= {d['formula']}")
        for name, d in record["derived"].items()
    ]
    interval = f"± ({level:.0%})" if level else "±"
    print()
    for line in _table(("parameter", "value", interval, "unit", "emulator true"), rows):
        print(line)
    if record["validation"]:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in record["validation"].items() if v is not None)
        print(f"validation: {shown}")
    if record["model_check"]:
        print(
            f"model check: {record['model_check'].get('verdict', json.dumps(record['model_check']))}"
        )
    return ExitCode.OK


def _history(args: argparse.Namespace) -> int:
    from pieso_hil.registry.queries import history

    with _open(args) as registry:
        records = registry.history(args.drive)
    if not records:
        _say(f"{args.db}: no runs of a drive named or with serial {args.drive!r}")
        return ExitCode.FAILURE
    rows = history(records)
    if args.png:
        from pieso_hil.registry.plot import history_png

        try:
            history_png(records, args.png, title=args.drive)
        except OSError as error:
            _say(f"--png {args.png}: cannot write ({error.strerror})")
            return ExitCode.FAILURE
    if args.json:
        _print_json(rows)
        return ExitCode.OK
    names: list[str] = []
    for row in rows:
        names += [n for n in row["parameters"] if n not in names]
    table = [
        (
            row["started_utc"] or "-",
            _short(row["run_id"]),
            row["host"] or "-",
            row["verdict"] or "-",
            *(
                _number(p["value"], p["half_width"]) if (p := row["parameters"].get(n)) else "-"
                for n in names
            ),
        )
        for row in rows
    ]
    units = {
        n: next((r["parameters"][n]["unit"] for r in rows if n in r["parameters"]), "")
        for n in names
    }
    headers = ("started (UTC)", "run", "host", "verdict", *(f"{n} [{units[n]}]" for n in names))
    for line in _table(headers, table):
        print(line)
    print(f"{len(rows)} runs of {args.drive}" + (f"; plot: {args.png}" if args.png else ""))
    return ExitCode.OK


def _compare(args: argparse.Namespace) -> int:
    from pieso_hil.registry.queries import compare, pass_band_from_mapping

    if not (args.threshold > 0 and math.isfinite(args.threshold)):
        _say(f"--threshold: a number > 0 (|z| above it is an outlier), got {args.threshold}")
        return ExitCode.USAGE
    bands = None
    if args.pass_band:
        bands = pass_band_from_mapping(load_yaml_mapping(args.pass_band), str(args.pass_band))
    with _open(args) as registry:
        records = registry.runs(model=args.model)
    if not records:
        _say(f"{args.db}: no runs of model {args.model!r} (`registry list` shows the models)")
        return ExitCode.FAILURE
    result = compare(
        records,
        method=args.method,
        threshold=args.threshold,
        pass_band=bands,
        newest_only=not args.all_runs,
    )
    if args.json:
        _print_json(result.as_dict())
        return ExitCode.OK
    print(
        f"model {args.model}: {len(result.rows)} {'runs' if args.all_runs else 'drives'},"
        f" method {result.method}, outlier when |z| > {result.threshold:g}"
    )
    fleet_rows = [
        (
            name,
            str(f.n),
            _number(f.median),
            _number(f.mad),
            "-" if f.band is None else f"[{f.band[0]:.5g}, {f.band[1]:.5g}] ({f.band_source})",
            f.unit or "",
        )
        for name, f in result.fleet.items()
    ]
    for line in _table(("parameter", "n", "median", "MAD", "pass band", "unit"), fleet_rows):
        print("  " + line)
    print()
    rows = [
        (
            row.drive,
            _short(row.run_id),
            *(
                (
                    _number(c.value)
                    + (" (z -)" if c.z is None else f" (z {c.z:+.2f})")
                    + ("*" if c.outlier else "")
                    + ("!" if c.in_band is False else "")
                )
                for c in row.cells.values()
            ),
            ", ".join(row.outliers) or "-",
            ", ".join(row.out_of_band) or "-",
        )
        for row in result.rows
    ]
    headers = ("drive", "run", *result.parameters, "outlier in", "out of band")
    for line in _table(headers, rows):
        print(line)
    print("* outlier (|z| above the threshold)   ! outside the pass band")
    for note in result.notes:
        print(f"note: {note}")
    return ExitCode.OK


def _serve_unavailable(args: argparse.Namespace) -> int:
    _say("serve: not available in this build (pieso_hil.registry.serve is missing)")
    return ExitCode.FAILURE


def _guarded(handler: Any) -> Any:
    """``handler`` with the registry's errors as one line and exit code 1 (config errors go on
    to the CLI's own handler, exit code 3)."""
    from pieso_hil.errors import ConfigError

    def run(args: argparse.Namespace) -> int:
        if not args.timeout >= 0:  # also NaN
            _say(f"--timeout: a number of seconds >= 0, got {args.timeout}")
            return ExitCode.USAGE
        try:
            return int(handler(args))
        except ConfigError:
            raise
        except PiesoError as error:
            _say(str(error))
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
    imported.set_defaults(handler=_guarded(_import))

    listed = sub.add_parser("list", parents=[common], help="the stored runs, newest first")
    listed.add_argument("--drive", help="only this drive (name)")
    listed.add_argument("--model", help="only this model")
    listed.add_argument("--limit", type=int, help="at most this many runs")
    listed.add_argument("--json", action="store_true", help="print the records as JSON")
    listed.set_defaults(handler=_guarded(_list))

    show = sub.add_parser("show", parents=[common], help="one run's record")
    show.add_argument("run", metavar="RUN", help="a run id or a unique prefix of one")
    show.add_argument("--json", action="store_true", help="print the record as JSON")
    show.set_defaults(handler=_guarded(_show))

    history = sub.add_parser(
        "history", parents=[common], help="a drive's parameters with intervals over time"
    )
    history.add_argument("drive", metavar="DRIVE", help="the drive's name or serial")
    history.add_argument("--png", metavar="FILE", help="also plot it into this PNG")
    history.add_argument("--json", action="store_true", help="print the rows as JSON")
    history.set_defaults(handler=_guarded(_history))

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
    compared.set_defaults(handler=_guarded(_compare))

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
