"""The project's user-facing errors: one clear line that names the file or field, never a traceback."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

__all__ = ["ConfigError", "PiesoError", "format_validation_error", "load_yaml_mapping"]


class PiesoError(Exception):
    """Base of the project's own errors; ``str()`` is the one line shown to the user.

    Subclasses keep the stdlib base that says what kind of failure it is (``OSError``, ``ValueError``).
    """


class ConfigError(PiesoError):
    """A config that cannot be used; ``str()`` is the one line shown to the user."""


def _location(loc: tuple[Any, ...]) -> str:
    text = ""
    for part in loc:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            part = str(part)
            if not part or not part.isprintable() or any(c.isspace() for c in part):
                part = repr(
                    part
                )  # a key with a newline or control character must stay on one line, visibly
            text += f".{part}" if text else part
    return text


def _describe(error: dict[str, Any], model_fields: dict[str, list[str]]) -> str:
    where = _location(tuple(error.get("loc", ())))
    kind = error.get("type", "")
    if kind == "value_error":
        cause = error.get("ctx", {}).get("error")
        message = str(cause) if cause is not None else error.get("msg", "")
        return message if not where else f"{where}: {message}"
    if kind == "extra_forbidden":
        parent = _location(tuple(error["loc"][:-1]))
        allowed = model_fields.get(parent)
        hint = f" (allowed: {', '.join(allowed)})" if allowed else ""
        return f"{where}: unknown key{hint}"
    if kind == "missing":
        return f"{where}: required, missing"
    got = error.get("input")
    shown = (
        repr(got)
        if not isinstance(got, (dict, list)) or len(repr(got)) < 60
        else type(got).__name__
    )
    return f"{where}: {error.get('msg', 'invalid')} (got {shown})"


def _fields_by_location(
    model: type, prefix: str = "", out: dict[str, list[str]] | None = None
) -> dict[str, list[str]]:
    """Map each nested model's location to its field names, for 'unknown key' hints."""
    out = {} if out is None else out
    fields = getattr(model, "model_fields", None)
    if not fields:
        return out
    out[prefix] = list(fields)
    for name, info in fields.items():
        annotation = info.annotation
        for candidate in (annotation, *getattr(annotation, "__args__", ())):
            if isinstance(candidate, type) and hasattr(candidate, "model_fields"):
                _fields_by_location(candidate, f"{prefix}.{name}" if prefix else name, out)
    return out


def format_validation_error(error: ValidationError, model: type, source: str) -> str:
    """One line for all of a pydantic error's parts: ``SOURCE: field: reason; field: reason``."""
    fields = _fields_by_location(model)
    parts = [_describe(dict(item), fields) for item in error.errors(include_url=False)]
    return f"{source}: " + "; ".join(parts)


def load_yaml_mapping(path: str | Path) -> dict[str, Any]:
    """Read a YAML file whose top level is a mapping; every failure is a :class:`ConfigError`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{path}: cannot read ({error})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(error, "problem", None) or "not valid YAML"
        raise ConfigError(f"{path}: YAML error{where}: {problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: the top level must be a mapping of sections, got {type(data).__name__}"
        )
    return data


def shown(value: Any, limit: int = 80) -> str:
    """A request's value in a one-line refusal: its repr, cut short, whatever its size or type."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 64:
        return f"an integer of {value.bit_length()} bits"  # repr of a huge int is slow, or refused
    try:
        text = repr(value)
    except Exception:  # a huge int nested inside, a recursive structure
        text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


#: C0 and C1 control characters and DEL: what a line shown to a user must not carry as such (a
#: NUL, a line break, a terminal's escape sequence)
CONTROL_CHARACTERS = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def escape_controls(text: str) -> str:
    """``text`` with every control character written as ``\\xNN``: printed, it cannot break the
    line or move the cursor of the terminal it is shown on."""
    return CONTROL_CHARACTERS.sub(lambda m: f"\\x{ord(m.group()):02x}", text)
