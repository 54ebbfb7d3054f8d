"""The Zenoh sink in-process against real Zenoh sessions on 127.0.0.1: hand-off, payloads, queries.

The service is constructed but not run: the sink is opened and fed ticks by the test, and the
control queryables call the real ``Service.handle_control``.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from pieso_hil.config import RunConfig, load_config
from pieso_hil.core.pipeline import TickRecord
from pieso_hil.runtime.service import Service
from pieso_hil.sinks.zenoh.keys import matching
from pieso_hil.sinks.zenoh.sink import ZenohSink
from tests.test_zenoh_helpers import (
    client_session,
    free_port,
    loopback_json5,
    run_config,
    wait_until,
)

DRIVE = "pme1r-demo"


def _service(tmp_path: Path, port: int, control: bool = True, **zenoh: Any) -> Service:
    section = {"config": str(loopback_json5(tmp_path / "z.json5", port)), **zenoh}
    return Service(
        load_config(run_config(tmp_path, section, control={"enabled": control}), RunConfig)
    )


@pytest.fixture
def opened(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[ZenohSink, int]]:
    control = getattr(request, "param", True)
    port = free_port()
    service = _service(tmp_path, port, control=control)
    sink = ZenohSink(service.config.sinks.zenoh, service)
    sink.open()
    try:
        yield sink, port
    finally:
        sink.close()


def _record(service: Service, tick: int) -> TickRecord:
    return TickRecord(tick, tick * 0.01, 0.0, service.pipeline.identification.snapshot(0.25))


def _ask(session: Any, key: str, payload: str | bytes | None = None) -> dict[str, Any]:
    import zenoh

    querier = session.declare_querier(key, timeout=5.0)
    wait_until(lambda: matching(querier), 10.0, what=f"a queryable on {key}")
    replies = list(querier.get(payload=payload) if payload is not None else querier.get())
    querier.undeclare()
    assert len(replies) == 1 and replies[0].ok is not None
    assert replies[0].ok.encoding == zenoh.Encoding.APPLICATION_JSON
    return json.loads(replies[0].ok.payload.to_bytes())


def test_a_stalled_worker_never_makes_offer_wait_and_drops_are_counted(tmp_path: Path) -> None:
    service = _service(tmp_path, free_port(), queue_capacity=8)
    sink = ZenohSink(service.config.sinks.zenoh, service)
    entered, release = threading.Event(), threading.Event()
    real_handle = sink.handle

    def stalled(items: list[Any]) -> None:
        entered.set()
        release.wait(30)  # the worker is stuck (a hung network call, say) until the test lets go
        real_handle(items)

    sink.handle = stalled  # type: ignore[method-assign]
    sink.open()
    try:
        sink.offer(_record(service, 0))
        wait_until(entered.is_set, 10.0, what="the worker to take the first tick")
        for tick in range(1, 101):  # 100 offers while the worker is stuck: none may wait
            sink.offer(_record(service, tick))
        assert (sink.offered, sink.dropped, len(sink._items)) == (101, 92, 8)
    finally:
        release.set()
        sink.close()
    stats = sink.stats()
    assert (stats["offered"], stats["handled"], stats["dropped"]) == (101, 9, 92)
    assert stats["handled"] + stats["dropped"] == stats["offered"]


def test_payloads_carry_schema_units_and_rates(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    received: dict[str, list[dict[str, Any]]] = {"state": [], "params": [], "status": []}
    with client_session(port) as session:

        def on_sample(sample: Any) -> None:
            received[str(sample.key_expr).rsplit("/", 1)[1]].append(
                json.loads(sample.payload.to_bytes())
            )

        session.declare_subscriber(f"pieso/{DRIVE}/*", on_sample)
        wait_until(lambda: matching(sink._publishers["state"]), 10.0, what="the subscriber")
        for tick in range(0, 200):
            sink.offer(_record(sink.service, tick))
        wait_until(
            lambda: (
                len(received["state"]) == 200
                and len(received["params"]) >= 20
                and len(received["status"]) >= 2
            ),
            10.0,
            what="200 ticks' samples",
        )
    state, params, status = received["state"][-1], received["params"][-1], received["status"][-1]
    assert [s["tick"] for s in received["state"]] == list(range(200))
    assert state["schema"] == params["schema"] == status["schema"] == 1
    assert set(state) == {
        "schema",
        "drive",
        "tick",
        "t_s",
        "loop_time_s",
        "position_rad",
        "velocity_rad_s",
        "position_est_rad",
        "velocity_est_rad_s",
        "disturbance_est",
        "command",
        "units",
    }
    assert (
        state["units"] == {"command": "V", "disturbance_est": "rad/s^2"}
        and state["command"] == 0.25
    )
    assert params["names"] == ["b", "d", "q"] and params["units"] == ["rad/s^2/V", "1/s", "rad/s^2"]
    assert {"theta_hat", "pe_rate_per_s", "verdict", "adapting", "final"} <= set(params)
    assert {
        "lifecycle",
        "fault",
        "loop",
        "samples",
        "sink",
        "control_enabled",
        "final",
        "reason",
    } <= set(status)
    # 200 ticks at 100 Hz: params every 10th tick (20), status every 100th (2), plus the warm-up ones
    assert sink.published == {"state": 200, "params": 21, "status": 3}


def test_result_query_returns_the_identified_document(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    with client_session(port) as session:
        document = _ask(session, f"pieso/{DRIVE}/result")
    assert document == json.loads(json.dumps(sink.service.identified_document(validation=False)))
    assert document["schema"] == 1 and document["parameter_names"] == ["b", "d", "q"]


def test_a_running_result_is_a_record_in_progress_and_not_for_the_ended_catch_up(
    opened: tuple[ZenohSink, int],
) -> None:
    sink, port = opened
    with client_session(port) as session:
        querier = session.declare_querier(f"pieso/{DRIVE}/result", timeout=5.0)
        wait_until(lambda: matching(querier), 10.0, what="the result queryable")
        running = [json.loads(r.ok.payload.to_bytes()) for r in querier.get(parameters="record")]
        ended = list(querier.get(parameters="record;ended"))
        querier.undeclare()
    assert [document["reason"] for document in running] == ["running"]
    assert ended == []


@pytest.mark.parametrize("opened", [False], indirect=True)
def test_control_is_refused_when_disabled(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/stop")
    assert reply == {
        "schema": 1,
        "drive": DRIVE,
        "command": "stop",
        "accepted": False,
        "reason": "remote control is disabled for this run (control.enabled: false)",
    }
    assert sink.service.control.log == [] and sink.service._stop_reason is None


@pytest.mark.parametrize(
    ("command", "payload", "reason"),
    [
        (
            "excitation",
            '{"amplitude": 5}',
            "excitation.amplitude: 5 V exceeds safety.max_command 2 V",
        ),
        (
            "excitation",
            '{"amplitude": "big"}',
            "excitation.amplitude: a finite number from 0 to 2 V",
        ),
        ("excitation", '{"amplitude": 1', "arguments are not valid JSON"),
        ("excitation", "[1, 2]", "arguments must be a JSON object, got list"),
        ("excitation", b"\xff\xfe", "arguments are not valid JSON"),
        ("excitation", "{" + " " * 5000 + "}", "arguments too long"),
        ("freeze", '{"now": true}', "freeze takes no arguments"),
    ],
)
def test_malformed_or_out_of_limit_control_is_refused_with_a_reason(
    opened: tuple[ZenohSink, int], command: str, payload: str | bytes, reason: str
) -> None:
    sink, port = opened
    with client_session(port) as session:
        reply = _ask(session, f"pieso/{DRIVE}/control/{command}", payload)
    assert reply["accepted"] is False and reason in reply["reason"]
    assert sink.service.control.log == []
    assert sink.queries["errors"] == 0


def test_control_within_limits_is_accepted_and_recorded(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    with client_session(port) as session:
        freeze = _ask(session, f"pieso/{DRIVE}/control/freeze")
        excitation = _ask(
            session, f"pieso/{DRIVE}/control/excitation", '{"amplitude": 1.5, "kind": "prbs"}'
        )
    assert freeze["accepted"] and excitation["accepted"]
    assert [(e["command"], e["arguments"]) for e in sink.service.control.log] == [
        ("freeze", {}),
        ("excitation", {"amplitude": 1.5, "kind": "prbs"}),
    ]


def test_a_wildcard_query_reaches_no_command(opened: tuple[ZenohSink, int]) -> None:
    sink, port = opened
    import zenoh

    with client_session(port) as session:
        # a querier on control/* never reported matching here (zenoh 1.10.2): wait on an exact key instead
        _ask(session, f"pieso/{DRIVE}/control/start", '{"bad": 1}')
        replies = [
            json.loads(r.ok.payload.to_bytes())
            for r in session.get(
                f"pieso/{DRIVE}/control/*", target=zenoh.QueryTarget.ALL, timeout=5.0
            )
            if r.ok is not None
        ]
    assert sorted(r["command"] for r in replies) == [
        "excitation",
        "freeze",
        "resume",
        "start",
        "stop",
    ]
    assert all(not r["accepted"] and "needs the exact key" in r["reason"] for r in replies)
    assert sink.service.control.log == [] and sink.service._stop_reason is None
