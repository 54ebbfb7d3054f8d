"""The fleet registry as a fleet's user meets it (acceptance pass of 2026-12-25): a registry whose
file is locked while a service delivers, odd selectors, drives that share a serial across
models. Real Zenoh sessions on 127.0.0.1 and real SQLite files."""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from pieso_hil.registry.server import RegistryServer, _BadQuery
from pieso_hil.registry.store import Registry
from tests.test_registry_store import _record
from tests.test_zenoh_helpers import free_port, loopback_json5, wait_until


@contextmanager
def serving(db: Path, port: int, timeout: float = 5.0) -> Iterator[RegistryServer]:
    """A registry server in this process: a peer listening on 127.0.0.1:PORT only."""
    import zenoh

    from pieso_hil.sinks.zenoh.keys import load_config

    config = load_config(loopback_json5(db.parent / f"registry-{port}.json5", port))
    with Registry(db, timeout=timeout) as store:
        session = zenoh.open(config)
        server = RegistryServer(store, session)
        try:
            server.open()
            yield server
        finally:
            server.close()
            session.close()


def test_a_record_delivered_while_the_registry_s_file_is_locked_is_stored_once_it_is_free(
    tmp_path: Path,
) -> None:
    """The registry answers a store request it cannot write (another writer holds the file) with
    ``store_error: ... locked ...; try again``: the service took that for a refusal, gave up at
    once and warned "refused", though the registry could store it a moment later. Now it asks
    again until the wait is over."""
    from pieso_hil.registry.deliver import deliver_records
    from pieso_hil.sinks.zenoh.config import ZenohSinkConfig

    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    Registry(db).close()
    record = _record("joint-l", 25.0)
    other = sqlite3.connect(db, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")  # another writer (an import) holds the write lock
    with serving(db, port, timeout=0.2) as server:
        config = ZenohSinkConfig(
            mode="peer", listen=[], connect=[f"tcp/127.0.0.1:{port}"], registry_wait_s=120.0
        )
        outcome: dict[str, Any] = {}
        worker = threading.Thread(
            target=lambda: outcome.update(deliver_records([record], config).outcome)
        )
        worker.start()
        try:
            wait_until(
                lambda: server.counts["store_errors"] >= 2 or not worker.is_alive(),
                60.0,
                what="the locked registry's store errors",
            )
        finally:
            other.execute("COMMIT")
            other.close()
        worker.join(120.0)
        assert not worker.is_alive()
        assert outcome == {record["run_id"]: "stored"}, outcome
        assert server.registry.count() == 1 and server.counts["stored"] == 1


def test_a_store_request_the_registry_cannot_write_is_answered_at_once_and_only_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The query was finalised only when Python collected it: a log record that keeps the
    store error (and through its traceback the handler's frame and query) left the querier
    waiting for its whole time-out, then added a second, "Timeout" error reply."""
    import zenoh

    from tests.test_zenoh_helpers import client_session

    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    Registry(db).close()
    other = sqlite3.connect(db, isolation_level=None)
    other.execute("BEGIN IMMEDIATE")
    try:
        with serving(db, port, timeout=0.2), client_session(port) as session:
            querier = session.declare_querier(
                "pieso/registry/store", target=zenoh.QueryTarget.ALL, timeout=60.0
            )
            wait_until(lambda: querier.matching_status.matching, 20.0, what="the registry")
            replies = list(querier.get(payload=json.dumps(_record("joint-m", 25.0))))
            querier.undeclare()
    finally:
        other.execute("ROLLBACK")
        other.close()
    texts = [r.err.payload.to_string() for r in replies if r.err is not None]
    assert len(replies) == 1 and len(texts) == 1, texts
    assert texts[0].startswith("store_error: ") and "locked by another writer" in texts[0]


def test_a_finished_run_answers_the_registry_s_wildcard_catch_up_on_its_own_key(
    tmp_path: Path,
) -> None:
    """The registry asks ``pieso/*/result?record``; the finished run replied on the query's key
    expression, the wildcard itself, so a client could not tell from the key whose it was."""
    import zenoh

    from pieso_hil.registry import deliver
    from pieso_hil.sinks.zenoh.keys import load_config
    from tests.test_zenoh_helpers import client_session

    port = free_port()
    record = _record("joint-k", 25.0)
    session = zenoh.open(load_config(loopback_json5(tmp_path / "service.json5", port)))
    try:
        session.declare_queryable(
            "pieso/joint-k/result", deliver._answer(record, deliver.Delivery()), complete=True
        )
        with client_session(port) as client:
            querier = client.declare_querier("pieso/joint-k/result", timeout=20.0)
            wait_until(lambda: querier.matching_status.matching, 20.0, what="the result")
            querier.undeclare()
            replies = list(
                client.get("pieso/*/result?record", target=zenoh.QueryTarget.ALL, timeout=20.0)
            )
    finally:
        session.close()
    assert [str(r.ok.key_expr) for r in replies if r.ok is not None] == ["pieso/joint-k/result"]
    assert json.loads(replies[0].ok.payload.to_bytes())["run_id"] == record["run_id"]


def _shared_serial_registry(db: Path) -> None:
    """Serial 1001 on a PME1R and on an ODrive (serials are unique per maker, not per fleet)."""
    with Registry(db) as store:
        store.add(_record("left", 25.0, model="PME1R", serial="1001"), "folder")
        store.add(
            _record("left", 27.0, model="PME1R", serial="1001", started="2026-02-01T00:00:00Z"),
            "folder",
        )
        odrive = _record("wheel", 900.0, model="ODrive", serial="1001")
        odrive["parameters"]["b"]["unit"] = "rad/s^2/Nm"
        store.add(odrive, "folder")


def test_the_history_of_a_serial_two_models_share_is_refused_and_model_picks_one(
    tmp_path: Path,
) -> None:
    """Serial 1001 of a PME1R and 1001 of an ODrive are two drives; ``history 1001`` was one
    history of both (b in V and b in Nm in one table, the ODrive's runs as the PME1R's wear)."""
    from tests.conftest import run_cli

    db = tmp_path / "fleet.sqlite3"
    _shared_serial_registry(db)
    mixed = run_cli("registry", "history", "1001", "--db", str(db), timeout=120)
    assert mixed.returncode == 1, mixed.stdout
    assert mixed.stderr.count("\n") == 1 and "Traceback" not in mixed.stderr
    assert "'1001' names 2 drives (1001 of model ODrive, 1001 of model PME1R)" in mixed.stderr
    assert "--model" in mixed.stderr
    one = run_cli(
        "registry", "history", "1001", "--model", "PME1R", "--json", "--db", str(db), timeout=120
    )
    assert one.returncode == 0, one.stderr
    assert [row["parameters"]["b"]["value"] for row in json.loads(one.stdout)] == [25.0, 27.0]
    with Registry(db, read_only=True) as store:
        server = RegistryServer(store, session=None)
        with pytest.raises(_BadQuery, match="2 drives"):
            server.answer("history/1001", {})
        answer = server.answer("history/1001", {"model": "ODrive"})
        assert [r["drive"]["name"] for r in answer["runs"]] == ["wheel"]
        with pytest.raises(_BadQuery, match="no runs"):
            server.answer("history/1001", {"model": "NOSUCH"})


@pytest.mark.parametrize("selector", [{"drive": ""}, {"model": ""}])
def test_a_list_filter_given_empty_is_an_error_not_the_whole_fleet(
    tmp_path: Path, selector: dict[str, str]
) -> None:
    """``list?drive=`` (a client's template with an empty name) answered every run of the fleet
    as if it were that drive's; the CLI's ``--drive ''`` finds none."""
    db = tmp_path / "fleet.sqlite3"
    _shared_serial_registry(db)
    with Registry(db, read_only=True) as store:
        server = RegistryServer(store, session=None)
        (name,) = selector
        with pytest.raises(_BadQuery, match=f"list: {name}: .* got an empty one"):
            server.answer("list", selector)
        assert len(server.answer("list", {})["runs"]) == 3
