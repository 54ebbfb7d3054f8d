"""What the registry's commands print: one-line messages on stderr, aligned tables, JSON."""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["number", "print_json", "say", "short_id", "table"]


def say(message: str) -> None:
    """``message`` on stderr, as one ``pieso-hil: registry:`` line."""
    print(f"pieso-hil: registry: {message}", file=sys.stderr)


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


def short_id(run_id: str) -> str:
    """A run id as tables show it: enough to be unique in practice, and `show` takes a prefix."""
    scheme, colon, rest = run_id.partition(":")  # "sha256:...", "replay:...": 8 hex digits on
    return f"{scheme}:{rest[:8]}" if colon else run_id[:12]


def print_json(document: Any) -> None:
    """``document`` on stdout as indented JSON."""
    print(json.dumps(document, indent=1))
