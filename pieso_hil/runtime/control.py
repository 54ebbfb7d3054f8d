"""Remote control of a running service: requests validated in any thread, applied by the loop.

A request is ``(command, arguments)``; the answer is ``{"accepted": bool, "reason": str}``, one
line. Nothing reaches the motor before the loop applies an accepted request at its next tick, and
then only through the same clamps as every command (docs/zenoh.md, "Remote control").
"""

from __future__ import annotations

import math
import queue
import time
import typing
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from pieso_hil.config import ExcitationConfig, RunConfig
from pieso_hil.core.pipeline import Pipeline
from pieso_hil.errors import format_validation_error, shown
from pieso_hil.sinks.zenoh.keys import CONTROL_COMMANDS

__all__ = [
    "MAX_LOGGED_REQUESTS",
    "MAX_RECORDED_DEPTH",
    "REMOTE_EXCITATION_FIELDS",
    "RemoteControl",
]

#: the excitation fields a remote request may change (the rest stay as the run config set them)
REMOTE_EXCITATION_FIELDS = ("amplitude", "kind")
#: nesting of a request's arguments that run.json records (``stop``'s, which are never refused)
MAX_RECORDED_DEPTH = 8
#: accepted requests run.json lists; later ones are counted (``unlogged``): a client that asks
#: again and again must not grow the run's memory and its run.json without bound
MAX_LOGGED_REQUESTS = 1000
_KINDS: tuple[str, ...] = typing.get_args(ExcitationConfig.model_fields["kind"].annotation)


class RemoteControl:
    """Validates requests (any thread), logs the accepted ones, and hands them to the loop."""

    def __init__(
        self, config: RunConfig, clock_s: Callable[[], float], request_stop: Callable[[str], None]
    ) -> None:
        self.config = config
        self._clock_s = clock_s
        self._request_stop = request_stop
        self.log: list[dict[str, Any]] = []  # the first MAX_LOGGED_REQUESTS accepted
        self.unlogged = 0  # accepted after those: counted, not listed
        self._actions: queue.SimpleQueue[tuple[str, dict[str, Any]]] = queue.SimpleQueue()

    def handle(self, command: str, payload: dict[str, Any] | None) -> dict[str, Any]:
        """Validate one request and queue it for the loop; never raises."""
        payload = {} if payload is None else payload
        if command not in CONTROL_COMMANDS:
            return _refused(
                f"unknown command {shown(command)} (allowed: {', '.join(CONTROL_COMMANDS)})"
            )
        if not isinstance(payload, dict):
            return _refused("arguments must be a JSON object")
        if command == "excitation":
            reason = self._check_excitation(payload)
            if reason:
                return _refused(reason)
        elif payload and command != "stop":
            return _refused(f"{command} takes no arguments, got {shown(sorted(payload, key=str))}")
        entry = {
            "command": command,
            "arguments": _recordable(payload),
            "t_s": round(self._clock_s(), 6),
            "wall_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }
        if len(self.log) < MAX_LOGGED_REQUESTS:
            self.log.append(entry)
        else:
            self.unlogged += 1
        if command == "stop":
            self._request_stop("remote stop")
            return {"accepted": True, "reason": "stopping"}
        self._actions.put((command, payload))
        return {"accepted": True, "reason": "queued for the next tick"}

    def _check_excitation(self, payload: dict[str, Any]) -> str:
        unknown = sorted(set(payload) - set(REMOTE_EXCITATION_FIELDS), key=str)  # keys of any type
        if unknown:
            return f"excitation: unknown argument(s) {shown(unknown)} (allowed: {sorted(REMOTE_EXCITATION_FIELDS)})"
        unit, limit = self.config.input_unit, self.config.safety.max_command
        if "kind" in payload and payload["kind"] not in _KINDS:
            return f"excitation.kind: {shown(payload['kind'])} is not one of {', '.join(_KINDS)}"
        if "amplitude" in payload:
            amplitude = payload["amplitude"]
            # JSON integers have any length: math.isfinite(10**400) raises OverflowError, so only
            # floats are asked; an int is finite and compares exactly at any size
            if (
                isinstance(amplitude, bool)
                or not isinstance(amplitude, (int, float))
                or (isinstance(amplitude, float) and not math.isfinite(amplitude))
                or amplitude < 0
            ):
                return (
                    f"excitation.amplitude: a finite number from 0 to {limit:g} {unit}"
                    f" (safety.max_command), got {shown(amplitude)}"
                )
            if amplitude > limit:
                value = shown(amplitude) if isinstance(amplitude, int) else format(amplitude, "g")
                # "an integer of N bits" carries no unit: "... bits V exceeds" read as nonsense
                shown_value = value if value.startswith("an integer") else f"{value} {unit}"
                return f"excitation.amplitude: {shown_value} exceeds safety.max_command {limit:g} {unit}"
        # the file's own model has the last word: every rule of a config file holds remotely too
        try:
            ExcitationConfig.model_validate(self.config.excitation.model_dump() | payload)
        except ValidationError as error:
            return format_validation_error(error, ExcitationConfig, "excitation")
        return ""

    def pending(self) -> bool:
        return not self._actions.empty()

    def apply(self, pipeline: Pipeline) -> None:
        """Apply the queued requests (the loop's thread, between ticks)."""
        while not self._actions.empty():
            command, payload = self._actions.get()
            observer = pipeline.identification.observer
            if command == "freeze":
                observer.freeze()
            elif command == "resume":
                observer.resume()
            elif command == "start":
                pipeline.paused = False
            elif command == "excitation":
                pipeline.change_excitation(payload)


def _recordable(arguments: dict[str, Any]) -> dict[str, Any]:
    """``arguments`` as run.json records them: as given, unless nested deeper than
    :data:`MAX_RECORDED_DEPTH` (4 kB of ``[`` parse, but the result writers recurse per level and
    would raise RecursionError at the run's end, losing run.json)."""
    level: list[Any] = [arguments]
    for _ in range(MAX_RECORDED_DEPTH):  # breadth-first: no recursion of its own
        level = [
            item
            for value in level
            if isinstance(value, (dict, list))
            for item in (value.values() if isinstance(value, dict) else value)
        ]
        if not level:
            return arguments
    if any(isinstance(value, (dict, list)) for value in level):
        return {"not_recorded": f"arguments nested deeper than {MAX_RECORDED_DEPTH} levels"}
    return arguments


def _refused(reason: str) -> dict[str, Any]:
    return {"accepted": False, "reason": reason}
