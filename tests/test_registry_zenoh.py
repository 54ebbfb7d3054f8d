"""The fleet registry on Zenoh (issue 21): services deliver their records through a router to
``pieso-hil registry serve``, which stores each once, answers queries, refuses bad payloads and
loses nothing when it restarts. Real processes, real Zenoh sessions, real SQLite files."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.conftest import REPO, run_cli
from tests.test_zenoh_helpers import (
    client_session,
    free_port,
    read_json,
    run_config,
    start_cli,
    stop_process,
    wait_until,
)

#: s a service waits at its end for the registry's acknowledgement in these tests: far beyond a
#: registry restart on a loaded machine (its imports take seconds), not the subject here
DELIVERY_WAIT_S = 120.0


@contextmanager
def router(
    folder: Path, port: int, config: Path | None = None, scheme: str = "tcp"
) -> Iterator[subprocess.Popen]:
    """``pieso-hil router`` listening on SCHEME/127.0.0.1:PORT (with ``config``, if given)."""
    options = ["--zenoh-config", str(config)] if config is not None else []
    process = start_cli(
        "router", *options, "--listen", f"{scheme}/127.0.0.1:{port}", log=folder / "router.log"
    )
    try:
        wait_until(
            lambda: (
                "listening on" in (folder / "router.log").read_text() or process.poll() is not None
            ),
            60.0,
            poll=0.05,
            what="the router",
        )
        assert process.poll() is None, (folder / "router.log").read_text()
        yield process
    finally:
        stop_process(process)


def start_registry(
    folder: Path,
    port: int,
    db: Path,
    log_name: str,
    config: Path | None = None,
    scheme: str = "tcp",
) -> subprocess.Popen:
    """``registry serve`` as a client of the router on PORT; returns once it said it serves."""
    log = folder / log_name
    options = ["--zenoh-config", str(config)] if config is not None else []
    process = start_cli(
        "registry",
        "serve",
        "--db",
        str(db),
        *options,
        "--mode",
        "client",
        "--connect",
        f"{scheme}/127.0.0.1:{port}",
        log=log,
    )
    wait_until(
        lambda: '"serving"' in log.read_text() or process.poll() is not None,
        60.0,
        poll=0.05,
        what="the registry",
    )
    assert process.poll() is None, log.read_text()
    return process


def service_config(folder: Path, port: int, name: str, **zenoh: Any) -> Path:
    """The demo run, publishing through the router on PORT (client), results under ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    settings = {"mode": "client", "connect": [f"tcp/127.0.0.1:{port}"], "listen": []} | zenoh
    path = run_config(folder, settings, name=f"{name}.yaml")
    document = yaml.safe_load(path.read_text())
    document["drive"]["name"] = name
    document["drive"]["serial"] = f"SN-{name}"
    path.write_text(yaml.safe_dump(document))
    return path


def stored_run_ids(db: Path) -> list[str]:
    with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as connection:
        return [row[0] for row in connection.execute("SELECT run_id FROM runs")]


def ask(port: int, selector: str, payload: str | None = None, timeout: float = 20.0) -> list[Any]:
    """Query the registry through the router: each reply's JSON, or ("error", text)."""
    import zenoh

    answers: list[Any] = []
    with client_session(port, mode="client") as session:
        querier = session.declare_querier(
            selector.split("?")[0], target=zenoh.QueryTarget.ALL, timeout=timeout
        )
        wait_until(lambda: querier.matching_status.matching, timeout, poll=0.02, what=selector)
        parameters = selector.split("?", 1)[1] if "?" in selector else None
        for reply in querier.get(parameters=parameters, payload=payload):
            if reply.ok is not None:
                answers.append(json.loads(reply.ok.payload.to_bytes()))
            else:
                answers.append(("error", reply.err.payload.to_string()))
        querier.undeclare()
    return answers


def final_line(log: Path) -> dict[str, Any]:
    lines = [line for line in log.read_text().splitlines() if line.startswith("{")]
    return json.loads(lines[-1])


def test_a_run_delivers_its_record_through_a_router_and_the_registry_answers_queries(
    tmp_path: Path,
) -> None:
    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        config = service_config(tmp_path / "rig", port, "joint-a", registry_wait_s=DELIVERY_WAIT_S)
        done = run_cli("run", str(config), "--duration", "3", timeout=300)
        assert done.returncode == 0, done.stderr
        assert "registry: 1 stored" in done.stdout, done.stdout
        (run_json,) = (tmp_path / "rig" / "runs").glob("*/run.json")
        run_id = json.loads(run_json.read_text())["run_id"]
        assert stored_run_ids(db) == [run_id]

        (listing,) = ask(port, "pieso/registry/list")
        assert [row["run_id"] for row in listing["runs"]] == [run_id]
        assert listing["runs"][0]["drive"] == "joint-a"
        (shown,) = ask(port, f"pieso/registry/show/{run_id}")
        assert shown["run_id"] == run_id and shown["drive"]["serial"] == "SN-joint-a"
        (stats,) = ask(port, "pieso/registry/stats")
        assert stats["records"] == 1 and stats["counts"]["stored"] == 1
        (unknown,) = ask(port, "pieso/registry/show/nosuchrun")
        assert unknown[0] == "error" and "no run" in unknown[1]
        assert stop_process(registry) == 0
    assert final_line(tmp_path / "registry.log")["records"] == 1


def test_bad_payloads_are_refused_with_a_counted_reason_and_never_stored(tmp_path: Path) -> None:
    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        from pieso_hil.registry.schema import MAX_RECORD_BYTES

        (not_json,) = ask(port, "pieso/registry/store", payload="{not json")
        assert not_json[0] == "error" and not_json[1].startswith("not_json"), not_json
        (oversized,) = ask(port, "pieso/registry/store", payload="x" * (MAX_RECORD_BYTES + 1))
        assert oversized[0] == "error" and oversized[1].startswith("oversized"), oversized
        (wrong,) = ask(port, "pieso/registry/store", payload=json.dumps({"schema": 1}))
        assert wrong[0] == "error", wrong
        with client_session(port, mode="client") as session:  # a put nobody acknowledges
            publisher = session.declare_publisher("pieso/rogue/result")
            wait_until(lambda: publisher.matching_status.matching, 20.0, what="the registry")
            publisher.put(b"\xff\xfe garbage")
            publisher.undeclare()

        def refused() -> int:
            (stats,) = ask(port, "pieso/registry/stats")
            return sum(stats["counts"]["refused"].values())

        wait_until(lambda: refused() >= 4, 30.0, poll=0.2, what="four refusals counted")
        (stats,) = ask(port, "pieso/registry/stats")
        assert stats["records"] == 0 and stats["counts"]["refused"]["oversized"] == 1
        assert stats["counts"]["refused"]["not_json"] >= 2, stats  # the store's and the put's
    assert stored_run_ids(db) == []


def test_queries_for_nothing_are_error_replies_and_a_final_record_replaces_a_running_one(
    tmp_path: Path,
) -> None:
    """As the CLI: a drive, model or query parameter the registry does not know is an error reply
    naming it (before: ok with no runs, a comparison of nothing, the parameter ignored). A run's
    final record sent to the registry replaces its running snapshot that an import stored."""
    from pieso_hil.registry.schema import record_payload
    from pieso_hil.registry.store import Registry
    from tests.test_registry_store import _record

    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    final = _record("joint-e", 25.0, model="PME1R")
    with Registry(db) as store:
        store.add(final | {"reason": "running", "ended_utc": None}, "folder")
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        for selector, named in (
            ("pieso/registry/history/nosuch", "'nosuch'"),
            ("pieso/registry/compare/NOSUCH", "'NOSUCH'"),
            ("pieso/registry/list?bogus=1", "bogus"),
            ("pieso/registry/compare/PME1R?method=weighted;bogus=1", "bogus"),
        ):
            (answer,) = ask(port, selector)
            assert isinstance(answer, tuple) and named in answer[1], (selector, answer)
        (listing,) = ask(port, "pieso/registry/list?drive=joint-e;limit=5")
        assert [row["reason"] for row in listing["runs"]] == ["running"]
        (stored,) = ask(port, "pieso/registry/store", payload=record_payload(final).decode())
        assert stored == {
            "stored": True,
            "duplicate": False,
            "updated": True,
            "run_id": final["run_id"],
        }
        (listing,) = ask(port, "pieso/registry/list?drive=joint-e")
        assert [row["reason"] for row in listing["runs"]] == ["completed"]
        (stats,) = ask(port, "pieso/registry/stats")
        assert stats["records"] == 1 and stats["counts"]["updated"] == 1
        assert stop_process(registry) == 0


def test_serve_on_a_file_that_is_no_registry_exits_1_in_one_line(tmp_path: Path) -> None:
    """A database problem is exit code 1, as for every registry command (before: 3, the code of
    a bad config file)."""
    done = run_cli("registry", "serve", "--db", str(tmp_path), "--duration", "1", timeout=120)
    assert done.returncode == 1, done.stderr
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert str(tmp_path) in done.stderr and "not a registry file" in done.stderr


def test_a_registry_started_after_the_run_ended_still_gets_its_record(tmp_path: Path) -> None:
    """The run ends while no registry is up: the service waits, publishing; the registry, when it
    starts, asks for what it missed (or the service's next store request reaches it)."""
    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    with router(tmp_path, port), ExitStack() as stack:
        config = service_config(tmp_path / "rig", port, "joint-b", registry_wait_s=DELIVERY_WAIT_S)
        service = start_cli("run", str(config), "--duration", "2", log=tmp_path / "run.log")
        stack.callback(stop_process, service)

        def ended() -> bool:
            found = list((tmp_path / "rig" / "runs").glob("*/run.json"))
            document = read_json(found[0]) if found else None
            return bool(document and document.get("ended_utc"))

        wait_until(ended, 120.0, poll=0.1, what="the run's end")
        assert service.poll() is None  # waiting for a registry
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        assert service.wait(DELIVERY_WAIT_S) == 0, (tmp_path / "run.log").read_text()
        assert "registry: 1 stored" in (tmp_path / "run.log").read_text()
        (run_json,) = (tmp_path / "rig" / "runs").glob("*/run.json")
        assert stored_run_ids(db) == [json.loads(run_json.read_text())["run_id"]]


def test_a_delivery_whose_session_reaches_no_registry_opens_a_new_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """What two services of the three-rig test met (2026-12-24): a session from which no ask and
    no put reached the registry for the whole wait. Here the first session is a peer connected to
    nothing; after REOPEN_S unanswered the delivery opens a new one, whose ask is acknowledged."""
    from pieso_hil.registry import deliver
    from pieso_hil.sinks.zenoh.config import ZenohSinkConfig
    from tests.test_registry_store import _record

    port, nowhere = free_port(), free_port()
    db = tmp_path / "fleet.sqlite3"
    config = ZenohSinkConfig(
        mode="client",
        listen=[],
        connect=[f"tcp/127.0.0.1:{port}"],
        registry_wait_s=DELIVERY_WAIT_S,
    )
    stranded = config.model_copy(update={"mode": "peer", "connect": [f"tcp/127.0.0.1:{nowhere}"]})
    configs = iter([stranded])
    real_open = deliver._Link.open.__func__  # type: ignore[attr-defined]

    def first_one_stranded(cls: Any, records: Any, config: Any, delivery: Any) -> Any:
        return real_open(cls, records, next(configs, config), delivery)

    monkeypatch.setattr(deliver._Link, "open", classmethod(first_one_stranded))
    monkeypatch.setattr(deliver, "REOPEN_S", 2.0)
    record = _record("joint-c", 25.0)
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        delivery = deliver.deliver_records([record], config)
        assert delivery.outcome == {record["run_id"]: "stored"}, delivery
        assert delivery.sessions == 2
        assert stored_run_ids(db) == [record["run_id"]]


def test_a_result_that_appears_after_the_registry_started_is_caught_up(tmp_path: Path) -> None:
    """A finished run's result queryable that appears after the registry's start (no new
    connection at the registry), with no ask and no put reaching it: the registry's periodic
    catch-up (``?record;ended``) stores the record."""
    from pieso_hil.registry import deliver
    from tests.test_registry_store import _record

    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    record = _record("joint-d", 25.0)
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry.log")
        stack.callback(stop_process, registry)
        with client_session(port, mode="client") as session:
            answered = deliver.Delivery()
            queryable = session.declare_queryable(
                "pieso/joint-d/result", deliver._answer(record, answered), complete=True
            )
            wait_until(
                lambda: stored_run_ids(db) == [record["run_id"]], 60.0, poll=0.2, what="catch-up"
            )
            queryable.undeclare()
        assert answered.answered_queries >= 1
        assert stop_process(registry) == 0
    assert final_line(tmp_path / "registry.log")["counts"]["catch_ups"] >= 2


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_three_rigs_thirty_runs_a_registry_killed_and_restarted_midway_stores_all_once(
    tmp_path: Path,
) -> None:
    """Issue 21's scale-out on one machine: three rigs (a service process with its emulator each,
    ten runs in turn), one router, one registry, SIGKILLed after the first runs are in and started
    again on the same file once three more ended without it. 30 runs: 30 stored, none twice."""
    port = free_port()
    db = tmp_path / "fleet.sqlite3"
    runs_per_rig = 10
    with router(tmp_path, port), ExitStack() as stack:
        registry = start_registry(tmp_path, port, db, "registry-1.log")
        rigs = []
        for i in range(3):
            name = f"rig{i + 1}-joint"
            config = service_config(tmp_path / name, port, name, registry_wait_s=DELIVERY_WAIT_S)
            script = " && ".join(
                [f"{' '.join(_cli())} run {config} --duration 1 >> {tmp_path / name}.log 2>&1"]
                * runs_per_rig
            )
            rig = subprocess.Popen(["sh", "-c", script], cwd=REPO, start_new_session=True)
            stack.callback(_kill_group, rig)
            rigs.append(rig)

        def ended_runs() -> int:
            return sum(
                bool((read_json(path) or {}).get("ended_utc"))
                for path in tmp_path.glob("rig*/runs/*/run.json")
            )

        wait_until(lambda: len(stored_run_ids(db)) >= 6, 600.0, poll=0.2, what="six runs stored")
        os.kill(registry.pid, signal.SIGKILL)
        registry.wait(30)
        down_at = ended_runs()
        wait_until(lambda: ended_runs() >= down_at + 3, 600.0, poll=0.2, what="3 runs unstored")
        registry = start_registry(tmp_path, port, db, "registry-2.log")
        stack.callback(stop_process, registry)
        for rig in rigs:
            assert rig.wait(900) == 0, [p.read_text()[-2000:] for p in tmp_path.glob("*.log")]
        run_ids = [
            json.loads(path.read_text())["run_id"] for path in tmp_path.glob("rig*/runs/*/run.json")
        ]
        assert len(run_ids) == 30
        stored = stored_run_ids(db)
        assert len(stored) == len(set(stored)) == 30 and set(stored) == set(run_ids)
        logs = "".join(p.read_text() for p in tmp_path.glob("rig*-joint.log"))
        assert logs.count("registry: 1 stored") == 30 and "Traceback" not in logs
        (comparison,) = ask(port, "pieso/registry/compare/PME1R")
        assert comparison["model"] == "PME1R"
        assert stop_process(registry) == 0


def _cli() -> list[str]:
    import sys

    return [sys.executable, "-m", "pieso_hil"]


def _kill_group(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(30)


# --- across hosts: TLS and access control -----------------------------------------------------------
def make_certificates(folder: Path) -> None:
    """A CA and the router's certificate for 127.0.0.1 and localhost, signed by it (PEM):
    ``ca.pem``, ``router.pem``, ``router-key.pem`` in ``folder``, as tls_*.json5 expect them."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    folder.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "pieso-hil test CA")])
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    import ipaddress

    certificate = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "pieso-router")]))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    (folder / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    (folder / "router.pem").write_bytes(certificate.public_bytes(serialization.Encoding.PEM))
    (folder / "router-key.pem").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )


def secured_configs(folder: Path) -> Path:
    """configs/zenoh's tls_*.json5 and acl_users.txt in ``folder`` with fresh certificates."""
    import shutil

    source = REPO / "configs" / "zenoh"
    for name in ("tls_router.json5", "tls_service.json5", "tls_registry.json5", "tls_viewer.json5"):
        shutil.copy(source / name, folder / name)
    shutil.copy(source / "acl_users.txt", folder / "acl_users.txt")
    make_certificates(folder / "tls")
    return folder


@contextmanager
def session_as(config: Path, endpoint: str) -> Iterator[Any]:
    """A client session opened with ``config`` (a tls_*.json5), connected to ``endpoint``."""
    import zenoh

    from pieso_hil.sinks.zenoh.keys import load_config

    session = zenoh.open(load_config(config, mode="client", listen=[], connect=[endpoint]))
    try:
        yield session
    finally:
        session.close()


def ask_session(session: Any, selector: str, payload: str | None = None) -> list[Any]:
    """One query on an open session: each reply's JSON, or ("error", text)."""
    answers: list[Any] = []
    for reply in session.get(selector, payload=payload, timeout=15.0):
        if reply.ok is not None:
            answers.append(json.loads(reply.ok.payload.to_bytes()))
        else:
            answers.append(("error", reply.err.payload.to_string()))
    return answers


def test_tls_router_keeps_the_access_control_of_acl_router() -> None:
    from pieso_hil.sinks.zenoh.keys import load_config

    zenoh_configs = REPO / "configs" / "zenoh"
    tls = load_config(zenoh_configs / "tls_router.json5")
    plain_tcp = load_config(zenoh_configs / "acl_router.json5")
    assert tls.get_json("access_control") == plain_tcp.get_json("access_control")
    assert tls.get_json("listen/endpoints") == '["tls/127.0.0.1:7447"]'


def test_over_tls_services_store_results_viewers_only_ask(tmp_path: Path) -> None:
    """Router, two service runs, registry and a viewer over TLS with certificates made here, the
    access-control example applied: the services' records are stored; the viewer may list them
    but its store request and its put of a result never reach the registry (a service's same
    put does: the path is open to it)."""
    folder = secured_configs(tmp_path)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    db = tmp_path / "fleet.sqlite3"
    with (
        router(tmp_path, port, folder / "tls_router.json5", scheme="tls"),
        ExitStack() as stack,
    ):
        registry = start_registry(
            tmp_path, port, db, "registry.log", folder / "tls_registry.json5", scheme="tls"
        )
        stack.callback(stop_process, registry)
        for name in ("secure-a", "secure-b"):
            config = service_config(
                tmp_path / name,
                port,
                name,
                config=str(folder / "tls_service.json5"),
                connect=[endpoint],
                registry_wait_s=DELIVERY_WAIT_S,
            )
            done = run_cli("run", str(config), "--duration", "2", timeout=300)
            assert done.returncode == 0 and "registry: 1 stored" in done.stdout, (
                done.stdout + done.stderr
            )
        assert len(stored_run_ids(db)) == 2

        with session_as(folder / "tls_viewer.json5", endpoint) as viewer:
            (listing,) = ask_session(viewer, "pieso/registry/list")
            assert sorted(row["drive"] for row in listing["runs"]) == ["secure-a", "secure-b"]
            assert ask_session(viewer, "pieso/registry/store", payload="{}") == []  # denied
            viewer.put("pieso/forged/result", b"{not a record")
            (stats,) = ask_session(viewer, "pieso/registry/stats")  # after the put, on its link
        with session_as(folder / "tls_service.json5", endpoint) as service:
            service.put("pieso/forged/result", b"{not a record")

            def refused() -> int:
                (answer,) = ask_session(service, "pieso/registry/stats")
                return int(sum(answer["counts"]["refused"].values()))

            wait_until(lambda: refused() >= 1, 30.0, poll=0.1, what="the service's put refused")
            (stats,) = ask_session(service, "pieso/registry/stats")
        assert sum(stats["counts"]["refused"].values()) == 1, (
            stats
        )  # the service's, not the viewer's
        assert stats["records"] == 2 and len(stored_run_ids(db)) == 2


def test_the_server_refuses_leaves_under_list_or_stats_a_shared_name_s_history_and_a_huge_integer(
    tmp_path: Path,
) -> None:
    """Without Zenoh (the answers and the refusals are the server's own): ``list/extra`` was
    answered as ``list``, ``history/NAME`` mixed the drives sharing a name, and a 5000-digit
    integer was a ValueError reply, its refusal not counted."""
    from pieso_hil.registry.server import RegistryServer, _BadQuery
    from pieso_hil.registry.store import Registry
    from tests.test_registry_store import _record

    with Registry(tmp_path / "fleet.sqlite3") as store:
        store.add(_record("a", 25.0, serial="S1"), "folder")
        store.add(_record("a", 30.0, started="2026-01-02T00:00:00Z"), "folder")
        server = RegistryServer(store, session=None)
        for leaf, named in (
            ("list/extra", "list/extra"),
            ("stats/extra", "stats/extra"),
            ("history/a", "2 drives (S1, a@rig)"),
        ):
            with pytest.raises(_BadQuery, match=named.replace("(", r"\(").replace(")", r"\)")):
                server.answer(leaf, {})
        # Python's int() takes "1_0" and " 5"; a selector's number is digits (until 2026-12-25: 10)
        for limit in ("1_0", " 5", "5 "):
            with pytest.raises(_BadQuery, match=r"limit: an integer 1\.\.\d+, got "):
                server.answer("list", {"limit": limit})
        assert len(server.answer("list", {"limit": "1"})["runs"]) == 1
        assert [r["drive"]["serial"] for r in server.answer("history/S1", {})["runs"]] == ["S1"]
        assert len(server.answer("history/a@rig", {})["runs"]) == 1
        payload = json.dumps(_record("b", 1.0)).replace('"node_id": 1', '"node_id": ' + "7" * 5000)
        answer = server.receive(payload, "zenoh")
        assert answer["refused"] == "invalid" and "digits" in answer["message"], answer
        assert server.counts["refused"]["invalid"] == 1 and store.count() == 2
