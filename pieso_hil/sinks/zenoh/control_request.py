"""What a remote-control query asks for, read with suspicion: its exact key, whether control is on,
and its payload (at most ``MAX_CONTROL_PAYLOAD`` bytes of a JSON object), else a one-line refusal.
``stop`` is never refused for its payload: one it cannot read is recorded as
``{"not_recorded": why}`` and the stop goes ahead (docs/zenoh.md, "Remote control").

Pure: the Zenoh sink passes the query (anything with ``key_expr`` and ``payload``) and replies;
the service judges the arguments (:class:`~pieso_hil.runtime.control.RemoteControl`).
"""

from __future__ import annotations

from typing import Any

from pieso_hil.jsonsafe import RepeatedKey, loads_once_each

__all__ = ["MAX_CONTROL_PAYLOAD", "control_arguments"]

#: Largest control payload read (bytes); anything longer is refused unread.
MAX_CONTROL_PAYLOAD = 4096


def control_arguments(
    query: Any, reply_key: str, enabled: bool, lenient: bool = False
) -> dict[str, Any] | str:
    """The arguments ``query`` (on the key ``reply_key``) carries, or why it is refused.

    ``lenient`` (``stop``'s): a payload that is not a JSON object of at most 4 kB is not a
    refusal but the arguments ``{"not_recorded": why}``; the key and ``enabled`` still decide."""
    asked = str(query.key_expr)
    if asked != reply_key:
        # a wildcard query (pieso/**) would otherwise reach every command at once
        return f"control needs the exact key {reply_key}, got the key expression {asked}"
    if not enabled:
        return "remote control is disabled for this run (control.enabled: false)"
    arguments = _payload_arguments(query.payload)
    if isinstance(arguments, str) and lenient:
        return {"not_recorded": arguments}
    return arguments


def _payload_arguments(payload: Any) -> dict[str, Any] | str:
    """The JSON object ``payload`` holds, or why it does not hold one (one line)."""
    raw = b"" if payload is None else payload.to_bytes()
    if len(raw) > MAX_CONTROL_PAYLOAD:
        return f"arguments too long ({len(raw)} bytes, at most {MAX_CONTROL_PAYLOAD})"
    arguments: Any = {}
    if raw.strip():
        try:
            arguments = loads_once_each(raw.decode("utf-8"))
        except RepeatedKey as error:
            return f"arguments give the key {error} twice (which one is meant?)"
        except (UnicodeDecodeError, ValueError) as error:
            return f"arguments are not valid JSON: {error}"
        except RecursionError:  # 4 kB of "[" nest deeper than the parser's recursion limit
            return "arguments nest too deeply"
    if not isinstance(arguments, dict):
        return f"arguments must be a JSON object, got {type(arguments).__name__}"
    return arguments
