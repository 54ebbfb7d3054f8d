"""The web viewer's time cursors, read over DevTools from its own state.

The page that ``serve_web_viewer`` serves keeps the viewer's ``WebHandle`` as ``window._handle``;
``viewer_state()`` returns the encoded ``GetStateResponse`` of Rerun's Viewer Control API
(protobuf: recordings, their timelines, each with its name and its cursor). This reads the
cursor of every timeline by the message's shape, without the .proto: a timeline is a message
whose field 1 holds a message with the name (field 1, a string) and whose field 3 holds the
cursor (field 2, a varint: ticks on a sequence timeline, ns on a duration one).
"""

from __future__ import annotations

from typing import Any

__all__ = ["STATE_EXPRESSION", "timeline_cursors"]

#: the DevTools expression: the state's bytes as a JSON array
STATE_EXPRESSION = "Array.from(window._handle.viewer_state())"

Field = tuple[int, int, Any]  # (number, wire type, value: int or bytes)


def _varint(data: bytes, index: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = data[index]
        index += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, index


def _fields(data: bytes) -> list[Field]:
    """The message's fields; ValueError if ``data`` is not one."""
    index, fields = 0, []
    try:
        while index < len(data):
            key, index = _varint(data, index)
            number, wire = key >> 3, key & 7
            if wire == 0:
                value, index = _varint(data, index)
                fields.append((number, wire, value))
            elif wire == 2:
                size, index = _varint(data, index)
                if index + size > len(data):
                    raise ValueError("length beyond the message")
                fields.append((number, wire, data[index : index + size]))
                index += size
            elif wire in (1, 5):
                index += 8 if wire == 1 else 4
            else:
                raise ValueError(f"wire type {wire}")
    except IndexError as error:
        raise ValueError("truncated") from error
    if number_zero := [f for f in fields if f[0] == 0]:
        raise ValueError(f"field number 0: {number_zero[0]}")
    return fields


def _timeline(fields: list[Field]) -> tuple[str, int] | None:
    name = cursor = None
    for number, wire, value in fields:
        if number == 1 and wire == 2:
            try:
                inner = _fields(value)
                if inner and inner[0][:2] == (1, 2):
                    name = bytes(inner[0][2]).decode()
            except (ValueError, UnicodeDecodeError):
                pass
        elif number == 3 and wire == 2:
            try:
                cursor = next((v for n, w, v in _fields(value) if (n, w) == (2, 0)), None)
            except ValueError:
                pass
    return (name, cursor) if name is not None and cursor is not None else None


def timeline_cursors(state: bytes, depth: int = 8) -> dict[str, int]:
    """Each timeline's cursor found in ``state``, by timeline name (the first of each name)."""
    found: dict[str, int] = {}

    def walk(data: bytes, level: int) -> None:
        try:
            fields = _fields(data)
        except ValueError:
            return
        timeline = _timeline(fields)
        if timeline is not None:
            found.setdefault(*timeline)
        if level < depth:
            for _, wire, value in fields:
                if wire == 2:
                    walk(value, level + 1)

    walk(state, 0)
    return found
