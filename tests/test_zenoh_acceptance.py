"""Remote control as an outside client uses it (acceptance pass of 2026-12-25): real Zenoh
sessions on 127.0.0.1 against the sink of a constructed service, requests by the documented keys
and JSON, and what the run's results make of them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from pieso_hil.runtime.results import write_json
from pieso_hil.sinks.zenoh.sink import ZenohSink
from tests.test_zenoh_helpers import client_session
from tests.test_zenoh_sink import DRIVE, _ask, opened

__all__ = ["opened"]  # the fixture, imported for its use here


def test_a_stop_whose_arguments_nest_deeply_still_leaves_a_run_json(
    opened: tuple[ZenohSink, int], tmp_path: Path
) -> None:
    """``stop`` is never refused and its arguments are recorded: 1.2 kB of ``[`` (600 levels,
    within the 4 kB limit) made run.json's writer raise RecursionError at the run's end, a
    traceback and no run.json (exit code 1). Now the log keeps what it can write."""
    sink, port = opened
    nested = '{"why": ' + "[" * 600 + "]" * 600 + "}"
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/stop", nested)
    assert reply["accepted"] is True and reply["reason"] == "stopping"
    service = sink.service
    assert service.stop_reason == "remote stop"
    write_json(tmp_path / "run.json", {"control": list(service.control.log)})
    (entry,) = json.loads((tmp_path / "run.json").read_text())["control"]
    assert entry["command"] == "stop"
    assert entry["arguments"] == {"not_recorded": "arguments nested deeper than 8 levels"}


def test_a_shallow_stop_keeps_its_arguments(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/stop", '{"why": {"by": ["operator"]}}')
    assert reply["accepted"] is True
    assert [e["arguments"] for e in sink.service.control.log] == [{"why": {"by": ["operator"]}}]


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (
            '{"amplitude": NaN}',
            "excitation.amplitude: a finite number from 0 to 2 V (safety.max_command), got nan",
        ),
        (
            '{"amplitude": -Infinity}',
            "excitation.amplitude: a finite number from 0 to 2 V (safety.max_command), got -inf",
        ),
        (
            '{"amplitude": "1.0"}',
            "excitation.amplitude: a finite number from 0 to 2 V (safety.max_command), got '1.0'",
        ),
        (
            '{"amplitude": -1}',
            "excitation.amplitude: a finite number from 0 to 2 V (safety.max_command), got -1",
        ),
        (
            '{"amplitude": ' + "9" * 4000 + "}",
            "excitation.amplitude: an integer of 13288 bits exceeds safety.max_command 2 V",
        ),
        ('{"amplitude": 1e400}', "excitation.amplitude: a finite number from 0 to 2 V"),
        (
            '{"amplitude": 9, "amplitude": 1}',
            "arguments give the key 'amplitude' twice",
        ),
    ],
)
def test_a_bad_amplitude_is_refused_naming_the_field_and_its_range(
    opened: tuple[ZenohSink, int], payload: str, reason: str
) -> None:
    """Before: "must be a finite number >= 0 V" (no upper bound), "an integer of 13288 bits V
    exceeds ...", and a key given twice was read as its last value (a client that keeps the first
    thinks 9 was accepted)."""
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/excitation", payload)
    assert reply["accepted"] is False
    assert reply["reason"].startswith(reason) and "\n" not in reply["reason"], reply["reason"]
    assert sink.service.control.log == [] and sink.queries["errors"] == 0


def test_a_client_that_asks_again_and_again_is_counted_beyond_the_listed_requests() -> None:
    """run.json lists the first MAX_LOGGED_REQUESTS accepted requests and counts the rest: a client
    asking ``freeze`` in a loop for an hour would otherwise grow the run's memory and its run.json,
    rewritten every periodic write, without bound."""
    from pieso_hil.config import RunConfig, load_config
    from pieso_hil.runtime.control import MAX_LOGGED_REQUESTS, RemoteControl

    config = load_config("configs/pme1r_demo.yaml", RunConfig)
    stops: list[str] = []
    control = RemoteControl(config, lambda: 1.0, stops.append)
    for _ in range(MAX_LOGGED_REQUESTS + 5):
        assert control.handle("freeze", None)["accepted"]
    assert len(control.log) == MAX_LOGGED_REQUESTS and control.unlogged == 5
    assert control.pending()  # every accepted request still reaches the loop
    assert control.handle("stop", None)["accepted"] and stops == ["remote stop"]
    assert control.unlogged == 6


def test_an_unknown_command_is_refused_by_name_and_known_ones_still_get_one_reply(
    opened: tuple[ZenohSink, int],
) -> None:
    """Every request gets a reply (docs/zenoh.md): before, ``pieso/<drive>/control/bogus`` had no queryable, so
    a client waited for its time-out (``pieso-hil query`` exits 1 with "no reply") and could not
    tell a typo from a service that is down. Now it is refused, naming the commands there are."""
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/bogus", '{"amplitude": 1}')
        freeze = _ask(session, f"pieso/{DRIVE}/control/freeze")  # exactly one reply, its own
    assert reply == {
        "schema": 1,
        "drive": DRIVE,
        "command": "bogus",
        "accepted": False,
        "reason": "unknown command 'bogus' (allowed: start, stop, freeze, resume, excitation)",
    }
    assert freeze["command"] == "freeze" and freeze["accepted"] is True
    service: Any = sink.service  # the Service the fixture built
    assert [e["command"] for e in service.control.log] == ["freeze"]
    assert sink.queries["control_refused"] == 1 and sink.queries["errors"] == 0


@pytest.mark.parametrize(
    ("payload", "why"),
    [
        ("{not json", "arguments are not valid JSON"),
        ("[1, 2]", "arguments must be a JSON object, got list"),
        (b"\xff\xfe", "arguments are not valid JSON"),
        ('{"why": "' + "x" * 5000 + '"}', "arguments too long (5011 bytes, at most 4096)"),
        ('{"why": 1, "why": 2}', "arguments give the key 'why' twice"),
    ],
)
def test_a_stop_is_never_refused_for_its_payload(
    opened: tuple[ZenohSink, int], payload: str | bytes, why: str
) -> None:
    """docs/zenoh.md: ``stop`` "is never refused: its arguments are recorded and ignored". Before,
    a stop whose payload was not JSON, not an object or over 4 kB was refused and the run went on
    to its duration. Now it stops the run; run.json records why its arguments were not."""
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/stop", payload)
    assert reply["accepted"] is True and reply["reason"] == "stopping", reply
    service: Any = sink.service  # the Service the fixture built
    assert service.stop_reason == "remote stop"
    (entry,) = service.control.log
    assert entry["command"] == "stop"
    assert entry["arguments"]["not_recorded"].startswith(why), entry
