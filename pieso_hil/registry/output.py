"""What the registry's commands print: one-line messages on stderr, aligned tables, JSON."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from typing import Any

from pieso_hil.errors import escape_controls

__all__ = [
    "emit",
    "number",
    "plural",
    "print_json",
    "reason_text",
    "say",
    "short_id",
    "table",
]


def emit(line: str = "") -> None:
    """``line`` on stdout, its control characters escaped (:func:`escape_controls`): a record's
    text (a model formula, a fault message, another host's name) is shown, never obeyed."""
    print(escape_controls(line))


def say(message: str) -> None:
    """``message`` on stderr, as one ``pieso-hil: registry:`` line."""
    print(f"pieso-hil: registry: {escape_controls(message)}", file=sys.stderr)


def table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    """Aligned columns, two spaces apart, the header first."""
    widths = [max(len(str(c)) for c in column) for column in zip(headers, *rows)]
    return [
        "  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip() for row in (headers, *rows)
    ]


def number(value: float | None, half_width: float | None = None) -> str:
    """A value (and its interval's half-width) as tables show it; ``-`` for none."""
    if value is None:
        return "-"
    return f"{value:.5g}" + ("" if half_width is None else f" ± {half_width:.3g}")


def plural(count: int, noun: str) -> str:
    """``1 run``, ``2 runs``: a count with its noun (English ``s`` plural)."""
    return f"{count} {noun}" + ("" if count == 1 else "s")


def reason_text(reason: str | None) -> str:
    """How a run ended as tables show it: a running snapshot says it is unfinished."""
    from pieso_hil.registry.schema import RUNNING  # pydantic's import: only once a table is made

    if reason is None:
        return "-"
    return f"{reason} (unfinished)" if reason == RUNNING else reason


def short_id(run_id: str) -> str:
    """A run id as tables show it: enough to be unique in practice, and `show` takes a prefix."""
    scheme, colon, rest = run_id.partition(":")  # "sha256:...", "replay:...": 8 hex digits on
    return f"{scheme}:{rest[:8]}" if colon else run_id[:12]


def print_json(document: Any) -> None:
    """``document`` on stdout as indented JSON."""
    print(json.dumps(document, indent=1))
