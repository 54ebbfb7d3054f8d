"""``pieso-hil registry list``, ``show``, ``history`` and ``compare``: the stored runs as text
tables (or JSON with ``--json``), from the registry opened read-only."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import yaml

from pieso_hil.errors import ConfigError, load_yaml_mapping
from pieso_hil.exit_codes import ExitCode
from pieso_hil.registry.output import (
    emit,
    number,
    plural,
    print_json,
    reason_text,
    say,
    short_id,
    table,
)

__all__ = ["compare_model", "drive_history", "list_runs", "show_run"]


def _open(args: argparse.Namespace) -> Any:
    """The registry ``--db`` names, read-only."""
    from pieso_hil.registry.store import Registry

    return Registry(args.db, timeout=args.timeout, read_only=True)


def _parameters_text(record: dict[str, Any]) -> str:
    return "  ".join(
        f"{name} {number(p['value'], p['half_width'])}" for name, p in record["parameters"].items()
    )


def list_runs(args: argparse.Namespace) -> int:
    """``registry list``: the stored runs, newest first."""
    if args.limit is not None and args.limit < 1:
        say(f"--limit: a number of runs >= 1, got {args.limit}")
        return ExitCode.USAGE
    with _open(args) as registry:
        records = registry.runs(drive=args.drive, model=args.model, limit=args.limit)
        total = registry.count()
    if args.json:
        print_json(records)
        return ExitCode.OK
    rows = [
        (
            short_id(r["run_id"]),
            r["started_utc"] or "-",
            r["drive"]["name"],
            r["drive"]["model"] or "-",
            r["drive"]["serial"] or "-",
            r["host"] or "-",
            reason_text(r["reason"]),
            r["verdict"] or "-",
            _parameters_text(r),
        )
        for r in records
    ]
    headers = (
        "run",
        "started (UTC)",
        "drive",
        "model",
        "serial",
        "host",
        "reason",
        "verdict",
        "parameters",
    )
    for line in table(headers, rows):
        emit(line)
    emit(f"{len(records)} of {plural(total, 'run')}")
    return ExitCode.OK


def _stopped_by(by: Any) -> str | None:
    """``stopped_by`` as ``show`` prints it: the drive whose fault stopped this one, and the fault."""
    if not isinstance(by, dict):
        return None
    fault = ", ".join(f"{k} {v}" for k, v in by.items() if k != "drive")
    return f"{by.get('drive')}'s fault ({fault})"


def show_run(args: argparse.Namespace) -> int:
    """``registry show``: one run's record, its fields and its parameters."""
    if not args.run.strip():
        say("show: a run id (or a unique prefix of one) is needed; `registry list` shows them")
        return ExitCode.USAGE
    with _open(args) as registry:
        record = registry.get(args.run)
    if record is None:
        say(f"{args.db}: no run {args.run!r} (`registry list` shows the ids)")
        return ExitCode.FAILURE
    if args.json:
        print_json(record)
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
        ("reason", reason_text(record["reason"])),
        ("fault", None if not record["fault"] else json.dumps(record["fault"])),
        ("stopped by", _stopped_by(record.get("stopped_by"))),
        ("verdict", record["verdict"]),
        ("formula", record["model"]),
        (
            "source",
            f"{record['registry']['source']}, received {record['registry']['received_utc']}",
        ),
    ]
    for line in table(("field", "value"), [(k, "-" if v is None else str(v)) for k, v in fields])[
        1:
    ]:
        emit(line)
    level = record["confidence_level"]
    true = record["emulator_true"] or {}
    rows = [
        (
            name,
            number(p["value"]),
            number(p["half_width"]),
            p["unit"] or "",
            number(true.get(name)),
        )
        for name, p in record["parameters"].items()
    ] + [
        (name, number(d["value"]), number(d["half_width"]), d["unit"] or "", f"= {d['formula']}")
        for name, d in record["derived"].items()
    ]
    interval = f"± ({level:.0%})" if level else "±"
    emit()
    for line in table(("parameter", "value", interval, "unit", "emulator true"), rows):
        emit(line)
    if record["validation"]:
        shown = ", ".join(f"{k} {v:.4g}" for k, v in record["validation"].items() if v is not None)
        emit(f"validation: {shown}")
    if record["model_check"]:
        emit(
            f"model check: {record['model_check'].get('verdict', json.dumps(record['model_check']))}"
        )
    return ExitCode.OK


def drive_history(args: argparse.Namespace) -> int:
    """``registry history``: a drive's parameters with intervals over time (and a PNG of them)."""
    from pieso_hil.registry.queries import history, history_columns, one_drive

    if args.png and Path(args.png).suffix.lower() != ".png":
        raise ConfigError(f"--png {args.png}: a file name ending in .png expected")
    model = getattr(args, "model", None)
    with _open(args) as registry:
        records = registry.history(args.drive, model=model)
    if not records:
        of_model = "" if model is None else f" of model {model!r}"
        say(f"{args.db}: no runs of a drive named or with serial {args.drive!r}{of_model}")
        return ExitCode.FAILURE
    try:
        records = one_drive(records, args.drive)
    except ValueError as error:
        say(f"{args.db}: {error}")
        return ExitCode.FAILURE
    rows = history(records)
    if args.png:
        from pieso_hil.registry.plot import history_png

        try:
            history_png(records, args.png, title=args.drive)
        except OSError as error:
            say(f"--png {args.png}: cannot write ({error.strerror})")
            return ExitCode.FAILURE
    if args.json:
        print_json(rows)
        return ExitCode.OK
    columns = history_columns(rows)
    cells = [
        (
            row["started_utc"] or "-",
            short_id(row["run_id"]),
            row["host"] or "-",
            reason_text(row["reason"]),
            row["verdict"] or "-",
            *(
                number(p["value"], p["half_width"])
                if (p := row["parameters"].get(n)) and p["unit"] == unit
                else "-"
                for n, unit in columns
            ),
        )
        for row in rows
    ]
    headers = (
        "started (UTC)",
        "run",
        "host",
        "reason",
        "verdict",
        *(f"{n} [{unit or ''}]" for n, unit in columns),
    )
    for line in table(headers, cells):
        emit(line)
    emit(
        f"{plural(len(rows), 'run')} of {args.drive}" + (f"; plot: {args.png}" if args.png else "")
    )
    return ExitCode.OK


def _yaml_document(path: str) -> Any:
    """The YAML document of file ``path``, whatever its top level (an empty file's: None)."""
    try:
        return yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return load_yaml_mapping(path)  # it raises, naming the file and what is wrong (a line)


def compare_model(args: argparse.Namespace) -> int:
    """``registry compare``: the outliers among the drives of one model."""
    from pieso_hil.registry.queries import compare, pass_band_from_mapping

    if not (args.threshold > 0 and math.isfinite(args.threshold)):
        say(f"--threshold: a number > 0 (|z| above it is an outlier), got {args.threshold}")
        return ExitCode.USAGE
    bands = None
    if args.pass_band:
        bands = pass_band_from_mapping(_yaml_document(args.pass_band), str(args.pass_band))
    with _open(args) as registry:
        records = registry.runs(model=args.model)
    if not records:
        say(f"{args.db}: no runs of model {args.model!r} (`registry list` shows the models)")
        return ExitCode.FAILURE
    try:
        result = compare(
            records,
            method=args.method,
            threshold=args.threshold,
            pass_band=bands,
            newest_only=not args.all_runs,
        )
    except ConfigError as error:
        raise ConfigError(f"{args.pass_band}: {error}") from None
    if args.json:
        print_json(result.as_dict())
        return ExitCode.OK
    emit(
        f"model {args.model}: {plural(len(result.rows), 'run' if args.all_runs else 'drive')},"
        f" method {result.method}, outlier when |z| > {result.threshold:g}"
    )
    fleet_rows = [
        (
            name,
            str(f.n),
            number(f.median),
            number(f.mad),
            "-" if f.band is None else f"[{f.band[0]:.5g}, {f.band[1]:.5g}] ({f.band_source})",
            f.unit or "",
        )
        for name, f in result.fleet.items()
    ]
    for line in table(("parameter", "n", "median", "MAD", "pass band", "unit"), fleet_rows):
        emit("  " + line)
    emit()
    rows = [
        (
            row.drive,
            short_id(row.run_id),
            reason_text(row.reason),
            *(
                (
                    number(c.value)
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
    headers = ("drive", "run", "reason", *result.parameters, "outlier in", "out of band")
    for line in table(headers, rows):
        emit(line)
    emit("* outlier (|z| above the threshold)   ! outside the pass band")
    for note in result.notes:
        emit(f"note: {note}")
    return ExitCode.OK
