"""The registry's record of one drive's one run, made from its documents or its run folder.

:func:`run_record` makes a record from a drive's ``identified.yaml`` and ``run.json`` documents,
:func:`record_from_folder` from a run folder on disk (older folders' missing parts filled from
their config and name); both check it against the schema (:mod:`pieso_hil.registry.schema`) and
refuse with a :class:`~pieso_hil.registry.schema.RecordRefused` naming the file or field.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import re
from pathlib import Path
from typing import Any

import yaml

from pieso_hil.registry.schema import (
    HUGE_INTEGER,
    RECORD_SCHEMA,
    RUNNING,
    RecordRefused,
    validate_record,
)

__all__ = ["record_from_folder", "run_record", "several_drives"]

_FOLDER_TIME = re.compile(r"^(\d{4})(\d{2})(\d{2})T(\d{2})(\d{2})(\d{2})Z")
#: what the validation section of an ended run's identified.yaml always holds, its last line last
_VALIDATION_KEYS = ("samples", "position_fit_percent", "velocity_fit_percent")


# --- records from run documents -------------------------------------------------------------


def _numpy_plain(value: Any) -> Any:
    """A numpy scalar or array (a service's in-memory document) as Python data, for JSON."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _firmware(reported: dict[str, Any]) -> str | None:
    """The firmware version the drive reported: Get_Version's numbers, else its firmware line."""
    major, minor = reported.get("Fw_Version_Major"), reported.get("Fw_Version_Minor")
    if major is not None and minor is not None:
        revision = reported.get("Fw_Version_Revision")
        return f"{major}.{minor}" + ("" if revision is None else f".{revision}")
    firmware = reported.get("firmware")
    return None if firmware is None else str(firmware)


def _mapping(document: Any, key: str, where: str) -> dict[str, Any]:
    value = document.get(key)
    if not isinstance(value, dict):
        shown = "missing" if value is None else f"a mapping expected, got {type(value).__name__}"
        raise RecordRefused("malformed", f"{where}: {key}: {shown}")
    return value


def run_record(
    identified: dict[str, Any], run: dict[str, Any], fallback_id: str | None = None
) -> dict[str, Any]:
    """The record of one drive's run from its ``identified.yaml`` and ``run.json`` documents.

    ``fallback_id`` is the run id where ``run`` has none (folders written before run.json had
    ``run_id``). Raises :class:`RecordRefused` ("malformed" for a document without the parts
    every run has; those of :func:`validate_record` for values out of range).
    """
    parameters = _mapping(identified, "parameters", "identified.yaml")
    _check_complete(identified, parameters, ended=run.get("reason") not in (None, RUNNING))
    run_id = run.get("run_id") or fallback_id
    if run_id is None:
        raise RecordRefused("malformed", "run.json: run_id: missing (and no fallback id given)")
    identity = run.get("identity") or {}
    reported = identity.get("reported") or {}
    # a protocol that reports a serial (CiA 402's identity object) fills in where the config has none
    serial = identity.get("serial")
    if serial is None:
        serial = reported.get("serial")
    name = run.get("drive") if isinstance(run.get("drive"), str) else identified.get("drive")
    confidence = identified.get("confidence") or {}
    convergence = identified.get("convergence") or {}
    # a run that observed no sample (refused at its enable, a fault first) identified nothing: its
    # parameters are the observer's initial values, stored as none, not as a drive's parameters
    observed = convergence.get("samples") != 0
    validation = identified.get("validation")
    true = {
        n: entry.get("emulator_true")
        for n, entry in parameters.items()
        if isinstance(entry, dict) and "emulator_true" in entry
    }
    record = {
        "schema": RECORD_SCHEMA,
        "run_id": run_id,
        "run_group": run.get("run_group"),
        "drive": {
            "name": name,
            "protocol": run.get("protocol"),
            "model": identity.get("model"),
            "serial": None if serial is None else str(serial),
            "firmware": _firmware(reported),
            "node_id": identity.get("node_id"),
            "reported": reported,
        },
        "host": run.get("host"),
        "config_sha256": run.get("config_sha256"),
        "started_utc": run.get("started_utc"),
        "ended_utc": run.get("ended_utc"),
        "reason": run.get("reason"),
        "fault": run.get("fault"),
        "verdict": identified.get("verdict", convergence.get("verdict")),
        "model": identified.get("model"),
        "confidence_level": confidence.get("level"),
        "parameters": {
            n: _identified(entry, ("value", "unit", "half_width"), observed)
            for n, entry in parameters.items()
        },
        "derived": {
            n: _identified(entry, ("formula", "unit", "value", "half_width"), observed)
            for n, entry in (identified.get("derived") or {}).items()
        },
        "model_check": identified.get("model_check"),
        # the summary numbers only: the fit percentages, the window and its sample count
        "validation": None
        if not isinstance(validation, dict)
        else {
            k: v
            for k, v in validation.items()
            if isinstance(v, numbers.Real) and not isinstance(v, bool)  # numpy's too
        },
        "emulator_true": true or None,
        "replay_of_run_id": run.get("replay_of_run_id"),
        "stopped_by": run.get("stopped_by"),
    }
    try:
        # a service's in-memory documents may hold numpy numbers: as JSON would carry them
        plain = json.loads(json.dumps(record, default=_numpy_plain))
    except (TypeError, ValueError) as error:
        raise RecordRefused("invalid", f"record: not JSON data ({error})") from None
    return validate_record(plain)


def _check_complete(identified: dict[str, Any], parameters: dict[str, Any], ended: bool) -> None:
    """Refuse ("malformed") an ``identified.yaml`` without a part every run writes: a file cut off
    (a copy, a full disk) still parses as YAML, and would be stored as a record with parts lost.
    ``ended``: the run has ended, so the file ends with its validation section (a running
    snapshot's has none)."""
    missing = [key for key in ("model",) if key not in identified]
    convergence = identified.get("convergence")
    if "verdict" not in identified and not (
        isinstance(convergence, dict) and "verdict" in convergence  # older files: only there
    ):
        missing.append("verdict")
    names = identified.get("parameter_names")
    if isinstance(names, list):
        lacking = [str(n) for n in names if str(n) not in parameters]
        if lacking:
            missing.append(
                f"{', '.join(f'parameters.{n}' for n in lacking)} (parameter_names lists"
                f" {', '.join(map(str, names))})"
            )
    # a parameter cut off after its name parses as an entry without a value
    missing += [
        f"parameters.{n}.value"
        for n, entry in parameters.items()
        if isinstance(entry, dict) and "value" not in entry
    ]
    if ended:  # the last section, cut first: each of its lines is there (a value may be null)
        validation = identified.get("validation")
        if not isinstance(validation, dict):
            missing.append("validation")
        else:
            missing += [f"validation.{k}" for k in _VALIDATION_KEYS if k not in validation]
    if missing:
        raise RecordRefused(
            "malformed", f"identified.yaml: incomplete (cut off?): missing {'; '.join(missing)}"
        )


def _identified(entry: Any, keys: tuple[str, ...], observed: bool) -> Any:
    """A parameter's (derived quantity's) entry of the record: its ``keys``; without a sample
    observed, no value and no interval."""
    if not isinstance(entry, dict):
        return entry  # the schema names what is wrong with it
    chosen = {k: entry.get(k) for k in keys}
    if not observed:
        chosen["value"] = chosen["half_width"] = None
    return chosen


# --- records from run folders ---------------------------------------------------------------


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        # beside the other document, the folder is a run folder that lost this one
        damaged = any((path.parent / n).is_file() for n in ("run.json", "identified.yaml"))
        where = "" if damaged else " (not a run folder?)"
        raise RecordRefused("missing", f"{path}: missing{where}") from None
    except OSError as error:
        raise RecordRefused("unreadable", f"{path}: cannot read ({error.strerror})") from None


def _json_mapping(path: Path, data: bytes) -> dict[str, Any]:
    try:
        document = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        detail = getattr(error, "msg", "not UTF-8 JSON")
        raise RecordRefused("malformed", f"{path}: not valid JSON ({detail})") from None
    except ValueError:  # JSON, but an integer of more digits than Python converts
        raise RecordRefused("malformed", f"{path}: {HUGE_INTEGER}") from None
    if not isinstance(document, dict):
        raise RecordRefused("malformed", f"{path}: a JSON object expected")
    return document


def _yaml_mapping(path: Path, data: bytes) -> dict[str, Any]:
    try:
        document = yaml.safe_load(data.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError):
        raise RecordRefused("malformed", f"{path}: not valid YAML") from None
    except ValueError:  # YAML, but an integer of more digits than Python converts
        raise RecordRefused("malformed", f"{path}: {HUGE_INTEGER}") from None
    if not isinstance(document, dict):
        raise RecordRefused("malformed", f"{path}: a mapping expected")
    return document


def _older_run(folder: Path, run: dict[str, Any]) -> dict[str, Any]:
    """``run`` of a folder written before run.json named the drive: filled from config.yaml and
    the folder's name (``YYYYmmddTHHMMSSZ-drive``)."""
    run = dict(run)
    if "identity" not in run:
        try:
            config = yaml.safe_load((folder / "config.yaml").read_text(encoding="utf-8"))
            drive = config.get("drive") if isinstance(config, dict) else None
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            drive = None  # the identity stays unknown; the parameters are what matters
        if isinstance(drive, dict):
            run["identity"] = {k: drive.get(k) for k in ("model", "serial", "node_id")}
            run.setdefault("protocol", drive.get("protocol"))
    if "started_utc" not in run:  # a replay's is the recorded run's, None if unknown
        for name in (folder.name, folder.parent.name):  # a drive's sub-folder: the top one's name
            match = _FOLDER_TIME.match(name)
            if match:
                y, mo, d, h, mi, s = match.groups()
                run["started_utc"] = f"{y}-{mo}-{d}T{h}:{mi}:{s}Z"
                break
    return run


def _drive_record(folder: Path) -> dict[str, Any]:
    identified_bytes = _read(folder / "identified.yaml")
    run_bytes = _read(folder / "run.json")
    identified = _yaml_mapping(folder / "identified.yaml", identified_bytes)
    run = _json_mapping(folder / "run.json", run_bytes)
    if not identified_bytes.endswith(b"\n"):  # the writer ends every line: the last one was cut
        raise RecordRefused(
            "malformed",
            f"{folder}: identified.yaml: incomplete (cut off?): its last line has no newline",
        )
    # the same files give the same id: importing an old folder twice stores it once
    fallback = "sha256:" + hashlib.sha256(identified_bytes + run_bytes).hexdigest()[:32]
    try:
        return run_record(identified, _older_run(folder, run), fallback_id=fallback)
    except RecordRefused as error:
        raise RecordRefused(error.reason, f"{folder}: {error.message}") from None


def several_drives(folder: Path) -> list[Path] | None:
    """The drives' sub-folders of a several-drives run folder (its run.json has ``drives``), else
    None. Raises :class:`RecordRefused` for a run.json that cannot be read."""
    path = Path(folder) / "run.json"
    run = _json_mapping(path, _read(path))
    drives = run.get("drives")
    if not isinstance(drives, dict):
        return None
    return [
        Path(folder) / str(entry.get("folder", name) if isinstance(entry, dict) else name)
        for name, entry in drives.items()
    ]


def record_from_folder(path: Path) -> list[dict[str, Any]]:
    """The records of a run folder: one for a drive's folder, one per drive for the top folder of
    a several-drives run. Raises :class:`RecordRefused` naming the file at fault."""
    folder = Path(path)
    if not folder.is_dir():
        raise RecordRefused("missing", f"{folder}: no such folder")
    subfolders = several_drives(folder)
    if subfolders is None:
        return [_drive_record(folder)]
    return [_drive_record(sub) for sub in subfolders]
