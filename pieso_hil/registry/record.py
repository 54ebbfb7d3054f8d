"""The registry's record: one drive's one run, as the registry stores it and services send it.

A record is a JSON object (docs/registry.md, "The record"). :func:`run_record` makes one from a
drive's ``identified.yaml`` and ``run.json`` documents, :func:`record_from_folder` from a run
folder on disk, :func:`parse_record` checks one received from the network. Every refusal is a
:class:`RecordRefused` whose ``reason`` is one of :data:`REFUSAL_REASONS` (the server counts
refusals by it) and whose ``str()`` is one line naming the file or field.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import re
from pathlib import Path
from typing import Annotated, Any

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints
from pydantic import ValidationError as _ValidationError

from pieso_hil.errors import PiesoError, format_validation_error

__all__ = [
    "MAX_RECORD_BYTES",
    "RECORD_SCHEMA",
    "REFUSAL_REASONS",
    "RecordRefused",
    "parse_record",
    "record_from_folder",
    "record_payload",
    "run_record",
    "validate_record",
]

RECORD_SCHEMA = 1
MAX_RECORD_BYTES = 1_000_000  # bytes of JSON: a real record is a few kB

#: why a record is refused; a fixed set, so a server can count refusals by reason
REFUSAL_REASONS = (
    "oversized",  # more than MAX_RECORD_BYTES
    "not_json",  # not UTF-8 JSON
    "schema",  # no "schema" or another schema than RECORD_SCHEMA
    "invalid",  # a field missing, of the wrong type, out of range or too long
    "non_finite",  # NaN or infinity anywhere
    "missing",  # a run folder's file is not there
    "unreadable",  # a run folder's file cannot be read
    "malformed",  # a run folder's file is not the document it should be
)

_MAX_DEPTH = 8  # nesting of a record's free-form parts (fault, model_check, reported)
_MAX_ENTRIES = 256  # entries of any one object or list
_MAX_TEXT = 4096  # characters of any one string
_FOLDER_TIME = re.compile(r"^(\d{4})(\d{2})(\d{2})T(\d{2})(\d{2})(\d{2})Z")


class RecordRefused(PiesoError, ValueError):
    """A record that cannot be stored; ``reason`` is one of :data:`REFUSAL_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        if reason not in REFUSAL_REASONS:
            raise ValueError(f"RecordRefused: reason {reason!r} is not one of {REFUSAL_REASONS}")
        # one line whatever a payload held (a key with a newline would start a second)
        message = message.replace("\r", "\\r").replace("\n", "\\n")[:1000]
        super().__init__(message)
        self.reason = reason
        self.message = message


# --- the model of a record --------------------------------------------------------------------


class _Strict(BaseModel):
    """Unknown keys, NaN, infinity and type coercion ("1.5" for 1.5) are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


Key = Annotated[str, StringConstraints(pattern=r"^\w[\w.:+-]{0,63}$")]  # parameter, signal names
DriveName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9_-]{1,64}$")]  # as DriveConfig
Short = Annotated[str, StringConstraints(max_length=256)]
Text = Annotated[str, StringConstraints(max_length=_MAX_TEXT)]
Utc = Annotated[
    str, StringConstraints(pattern=r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,9})?Z$")
]
Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Scalar = str | int | float | bool | None


def _bounded(value: Any, depth: int = 0) -> Any:
    """A free-form JSON part: at most _MAX_DEPTH deep, _MAX_ENTRIES wide, _MAX_TEXT long."""
    if depth > _MAX_DEPTH:
        raise ValueError(f"nested deeper than {_MAX_DEPTH} levels")
    if isinstance(value, str) and len(value) > _MAX_TEXT:
        raise ValueError(f"a string of {len(value)} characters (at most {_MAX_TEXT})")
    if isinstance(value, (dict, list)):
        if len(value) > _MAX_ENTRIES:
            raise ValueError(f"{len(value)} entries (at most {_MAX_ENTRIES})")
        items = value.items() if isinstance(value, dict) else enumerate(value)
        for key, item in items:
            if isinstance(key, str) and len(key) > 64:
                raise ValueError(f"a key of {len(key)} characters (at most 64)")
            _bounded(item, depth + 1)
    return value


FreeForm = Annotated[dict[str, Any], AfterValidator(_bounded)]


class DriveIdentity(_Strict):
    """Who the drive is: its name in the config, protocol, model, serial, firmware, node."""

    name: DriveName
    protocol: Short | None
    model: Short | None
    serial: Short | None
    firmware: Short | None
    node_id: Annotated[int, Field(ge=0, le=2**31)] | None
    reported: Annotated[dict[Key, Scalar], Field(max_length=64)]  # what the drive said


class ParameterEntry(_Strict):
    """One identified parameter: theta_hat's value, its unit, the half-width of its interval."""

    value: Finite | None  # None: not finite at the end of the run (diverged)
    unit: Short | None
    half_width: NonNegative | None  # None before the first interval fit


class DerivedEntry(_Strict):
    """A derived quantity (a formula of the parameters) with its value and interval."""

    formula: Text | None
    unit: Short | None
    value: Finite | None
    half_width: NonNegative | None


class Record(_Strict):
    """One drive's one run (without ``schema``, which :func:`validate_record` checks first)."""

    run_id: Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9:_-]{8,80}$")]
    run_group: Short | None
    drive: DriveIdentity
    host: Short | None
    config_sha256: Annotated[str, StringConstraints(pattern=r"^[0-9a-f]{64}$")] | None
    started_utc: Utc | None
    ended_utc: Utc | None
    reason: Short | None
    fault: FreeForm | None
    verdict: Short | None
    model: Text | None  # the model's formula, e.g. "x2' = b u + d x2 + q"
    confidence_level: Annotated[float, Field(gt=0, lt=1, allow_inf_nan=False)] | None
    parameters: Annotated[dict[Key, ParameterEntry], Field(min_length=1, max_length=64)]
    derived: Annotated[dict[Key, DerivedEntry], Field(max_length=64)]
    model_check: FreeForm | None
    validation: Annotated[dict[Key, int | Finite | None], Field(max_length=64)] | None
    emulator_true: Annotated[dict[Key, Finite | None], Field(max_length=64)] | None


def _non_finite(value: Any, where: str = "") -> str | None:
    """Where in ``value`` the first NaN or infinity is (``.parameters.b.value``), else None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else (where or "(top)")
    if isinstance(value, dict):
        items: Any = value.items()
    elif isinstance(value, list):
        items = enumerate(value)
    else:
        return None
    for key, item in items:
        found = _non_finite(item, f"{where}[{key}]" if isinstance(key, int) else f"{where}.{key}")
        if found is not None:
            return found
    return None


def validate_record(record: Any) -> dict[str, Any]:
    """``record`` checked against the schema and returned as plain JSON data (a new dict).

    Raises :class:`RecordRefused` ("schema", "non_finite" or "invalid").
    """
    if not isinstance(record, dict):
        raise RecordRefused(
            "invalid", f"record: a JSON object expected, got {type(record).__name__}"
        )
    schema = record.get("schema")
    if type(schema) is not int or schema != RECORD_SCHEMA:
        shown = "missing" if "schema" not in record else repr(schema)[:40]
        raise RecordRefused(
            "schema", f"record: schema: {shown} (this registry reads {RECORD_SCHEMA})"
        )
    try:
        where = _non_finite(record)
        if where is not None:
            raise RecordRefused("non_finite", f"record: {where.lstrip('.')}: not a finite number")
        model = Record.model_validate({k: v for k, v in record.items() if k != "schema"})
    except _ValidationError as error:
        message = format_validation_error(error, Record, "record")
        raise RecordRefused("invalid", message[:600]) from None
    except RecursionError:
        raise RecordRefused("invalid", "record: nested too deeply") from None
    return {"schema": RECORD_SCHEMA, **model.model_dump(mode="json")}


def parse_record(payload: bytes | str) -> dict[str, Any]:
    """A record received from the network (UTF-8 JSON), checked: see :func:`validate_record`.

    Raises :class:`RecordRefused`: "oversized" (more than :data:`MAX_RECORD_BYTES`), "not_json",
    "schema", "non_finite", "invalid".
    """
    if not isinstance(payload, (bytes, str)):
        payload = bytes(payload)  # a bytearray, memoryview or Zenoh's ZBytes
    size = len(payload.encode("utf-8") if isinstance(payload, str) else payload)
    if size > MAX_RECORD_BYTES:
        raise RecordRefused("oversized", f"record: {size} bytes (at most {MAX_RECORD_BYTES} bytes)")
    try:
        text = payload.decode("utf-8") if isinstance(payload, bytes) else payload
        document = json.loads(text)
    except UnicodeDecodeError as error:
        raise RecordRefused("not_json", f"record: not UTF-8 (byte {error.start})") from None
    except json.JSONDecodeError as error:
        raise RecordRefused(
            "not_json",
            f"record: not JSON: {error.msg} at line {error.lineno}, column {error.colno}",
        ) from None
    except RecursionError:
        raise RecordRefused("invalid", "record: nested too deeply") from None
    return validate_record(document)


def record_payload(record: dict[str, Any]) -> bytes:
    """``record`` as the compact UTF-8 JSON a service sends (strict JSON: no NaN)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode("utf-8")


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
            n: {k: entry.get(k) for k in ("value", "unit", "half_width")}
            if isinstance(entry, dict)
            else entry
            for n, entry in parameters.items()
        },
        "derived": {
            n: {k: entry.get(k) for k in ("formula", "unit", "value", "half_width")}
            if isinstance(entry, dict)
            else entry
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
    }
    try:
        # a service's in-memory documents may hold numpy numbers: as JSON would carry them
        plain = json.loads(json.dumps(record, default=_numpy_plain))
    except (TypeError, ValueError) as error:
        raise RecordRefused("invalid", f"record: not JSON data ({error})") from None
    return validate_record(plain)


# --- records from run folders ---------------------------------------------------------------


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise RecordRefused("missing", f"{path}: missing (not a run folder?)") from None
    except OSError as error:
        raise RecordRefused("unreadable", f"{path}: cannot read ({error.strerror})") from None


def _json_mapping(path: Path, data: bytes) -> dict[str, Any]:
    try:
        document = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as error:
        detail = getattr(error, "msg", "not UTF-8 JSON")
        raise RecordRefused("malformed", f"{path}: not valid JSON ({detail})") from None
    if not isinstance(document, dict):
        raise RecordRefused("malformed", f"{path}: a JSON object expected")
    return document


def _yaml_mapping(path: Path, data: bytes) -> dict[str, Any]:
    try:
        document = yaml.safe_load(data.decode("utf-8"))
    except (UnicodeDecodeError, yaml.YAMLError):
        raise RecordRefused("malformed", f"{path}: not valid YAML") from None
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
    if not run.get("started_utc"):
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
