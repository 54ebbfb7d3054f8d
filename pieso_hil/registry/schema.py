"""The record's schema: what a record of one drive's one run may hold, and the checks of one.

A record is a JSON object (docs/registry.md, "The record"). :func:`validate_record` checks one
against the schema, :func:`parse_record` one received from the network, :func:`record_payload`
is one as a service sends it. Every refusal is a :class:`RecordRefused` whose ``reason`` is one
of :data:`REFUSAL_REASONS` (the server counts refusals by it) and whose ``str()`` is one line
naming the file or field.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import sys
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StringConstraints
from pydantic import ValidationError as _ValidationError

from pieso_hil.errors import CONTROL_CHARACTERS, PiesoError, format_validation_error
from pieso_hil.jsonsafe import RepeatedKey, loads_once_each

__all__ = [
    "HUGE_INTEGER",
    "MAX_RECORD_BYTES",
    "RECORD_SCHEMA",
    "REFUSAL_REASONS",
    "RUNNING",
    "RecordRefused",
    "parse_record",
    "record_payload",
    "validate_record",
]

RECORD_SCHEMA = 1
MAX_RECORD_BYTES = 1_000_000  # bytes of JSON: a real record is a few kB
#: the ``reason`` of a record made while its run was still going: a provisional snapshot
RUNNING = "running"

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

#: why JSON or YAML with an integer Python does not convert (sys.get_int_max_str_digits) is refused
HUGE_INTEGER = f"an integer of more than {sys.get_int_max_str_digits()} digits"
_MAX_DEPTH = 8  # nesting of a record's free-form parts (fault, model_check, reported)
_MAX_ENTRIES = 256  # entries of any one object or list
_MAX_TEXT = 4096  # characters of any one string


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


def _printable(text: str) -> str:
    """``text`` if it has no control character: the queries print it in a table's cell, which a
    NUL, a line break or a terminal's escape sequence would break or rewrite."""
    found = CONTROL_CHARACTERS.search(text)
    if found is not None:
        raise ValueError(
            f"a control character (U+{ord(found.group()):04X}) at character {found.start() + 1}:"
            " only one line of printable text"
        )
    return text


#: a name, unit or reason, printed in the queries' tables
Short = Annotated[str, StringConstraints(max_length=256), AfterValidator(_printable)]
Text = Annotated[str, StringConstraints(max_length=_MAX_TEXT)]


def _a_time(text: str) -> str:
    """``text`` if its date and time exist (2026-13-45T99:99:99Z fits the pattern, not a calendar):
    a registry orders a drive's history by them."""
    try:
        dt.datetime.strptime(text[:19], "%Y-%m-%dT%H:%M:%S")
    except ValueError:
        raise ValueError(f"no such date and time: {text}") from None
    return text


Utc = Annotated[
    str,
    StringConstraints(pattern=r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d{1,9})?Z$"),
    AfterValidator(_a_time),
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


RunId = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9:_-]{8,80}$")]


class Record(_Strict):
    """One drive's one run (without ``schema``, which :func:`validate_record` checks first)."""

    run_id: RunId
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
    replay_of_run_id: RunId | None = None  # a replay's: the run whose log it replayed
    #: a drive of a run of several that another drive's fault stopped: that drive and its fault
    stopped_by: FreeForm | None = None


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
    document = {"schema": RECORD_SCHEMA, **model.model_dump(mode="json")}
    for optional in ("replay_of_run_id", "stopped_by"):
        if document[optional] is None:
            # only the records it applies to have the key: the others stay as registries before
            # it read them
            del document[optional]
    return document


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
        # a second run_id would otherwise replace the first unseen
        document = loads_once_each(text)
    except RepeatedKey as error:
        raise RecordRefused("invalid", f"record: the key {error} is given twice") from None
    except UnicodeDecodeError as error:
        raise RecordRefused("not_json", f"record: not UTF-8 (byte {error.start})") from None
    except json.JSONDecodeError as error:
        raise RecordRefused(
            "not_json",
            f"record: not JSON: {error.msg} at line {error.lineno}, column {error.colno}",
        ) from None
    except RecursionError:
        raise RecordRefused("invalid", "record: nested too deeply") from None
    except ValueError:  # JSON, but an integer of more digits than Python converts
        raise RecordRefused("invalid", f"record: {HUGE_INTEGER}") from None
    return validate_record(document)


def record_payload(record: dict[str, Any]) -> bytes:
    """``record`` as the compact UTF-8 JSON a service sends (strict JSON: no NaN)."""
    return json.dumps(record, separators=(",", ":"), allow_nan=False).encode("utf-8")
