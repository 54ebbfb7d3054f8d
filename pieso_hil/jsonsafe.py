"""Documents made plain for JSON and YAML (numpy to Python, non-finite numbers to null), and JSON
read from the network with one reading only (a key given twice is refused)."""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["RepeatedKey", "loads_once_each", "plain"]


def plain(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as Python data, non-finite floats as None, keys as str.

    JSON has no NaN or infinity: a number that is not finite is unknown, and says so as null.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return plain(value.tolist())
    return str(value)


class RepeatedKey(Exception):
    """A JSON object gives one key twice: json keeps the last value, another client's parser may
    keep the first, so the two ends would read different documents. ``str()``: the key's repr."""


def loads_once_each(text: str | bytes) -> Any:
    """``json.loads(text)``, refusing an object that gives a key twice (:class:`RepeatedKey`)."""
    return json.loads(text, object_pairs_hook=_once_each)


def _once_each(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    document: dict[str, Any] = {}
    for key, value in pairs:
        if key in document:
            raise RepeatedKey(repr(key)[:80])
        document[key] = value
    return document
