"""A finished run's records, handed to the fleet registry over Zenoh (docs/registry.md).

After the run's results are written, the service opens a Zenoh session once more (the sink's has
closed) and, for each drive's record:

1. puts it on ``pieso/<drive>/result``: a registry subscribed there stores it;
2. answers ``pieso/<drive>/result`` queries with it while this step lasts: a registry that starts
   or reconnects asks every service it reaches for the results it missed;
3. with ``registry_wait_s`` > 0, asks ``pieso/registry/store`` to store it and waits up to that
   long for the acknowledgement, asking again every :data:`RETRY_S` while no registry answers (one
   restarting in the meantime still gets it), and putting it again every :data:`PUT_AGAIN_S`.
4. when no registry answered for :data:`REOPEN_S`, closes the session and opens a new one (steps
   1 to 3 again), as often as that happens until the wait is over.

The asks do not wait for the querier's matching status, and the session is renewed, because a
session's view of the registry can go stale: in the three-rig test (twice in about 15 CI runs,
2026-12-24), two services that ended while the registry was down reached none of the registry
started again meanwhile for their whole 120 s wait, while new sessions of the same rigs reached it
at once. The cause inside zenoh (1.10.2) was not found; a new session clears whatever it was.

Idempotent by run id at the registry: a record that arrives by two of these paths is stored once.
What no registry acknowledged stays in the run folder, for ``pieso-hil registry import``.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from typing import Any

from pieso_hil.sinks.zenoh.config import ZenohSinkConfig
from pieso_hil.sinks.zenoh.keys import (
    drop_query,
    key,
    load_config,
    query_parameters,
    registry_key,
    to_json,
)

__all__ = ["PUT_AGAIN_S", "REOPEN_S", "RETRY_S", "Delivery", "deliver_records"]

log = logging.getLogger(__name__)

#: s between two requests to store while no registry acknowledged one
RETRY_S = 0.5
#: s between two puts of a record no registry acknowledged (a registry stores each once)
PUT_AGAIN_S = 5.0
#: s a registry's answer to one store request may take (SQLite commit included)
ANSWER_TIMEOUT_S = 5.0
#: s without any registry's answer after which the delivery opens a new Zenoh session
REOPEN_S = 10.0
#: how a registry's error reply begins when it could not write the record (not a refusal of it)
STORE_ERROR = "store_error:"


@dataclass
class Delivery:
    """What became of each record: run id -> "stored" (the registry has it), "refused: REASON" or
    "unacknowledged" (published, but no registry said it stored it)."""

    outcome: dict[str, str] = field(default_factory=dict)
    answered_queries: int = 0  # registries that asked for a record while this step lasted
    sessions: int = 0  # Zenoh sessions opened (more than one: reopened after REOPEN_S unanswered)
    store_errors: int = 0  # answers of a registry that could not write (locked, read-only)

    def summary(self) -> str:
        counts: dict[str, int] = {}
        for verdict in self.outcome.values():
            name = verdict.split(":", 1)[0]
            counts[name] = counts.get(name, 0) + 1
        return ", ".join(f"{n} {name}" for name, n in counts.items()) or "nothing to deliver"


def deliver_records(
    records: list[dict[str, Any]], config: ZenohSinkConfig, stop: Any = None
) -> Delivery:
    """Publish ``records`` and, if ``config.registry_wait_s`` > 0, wait for a registry to store
    each. ``stop``: an event that ends the wait early (a second Ctrl-C). Never raises for a
    network problem: the records are in the run folder whatever happens here."""
    delivery = Delivery({record["run_id"]: "unacknowledged" for record in records})
    if not records:
        return delivery
    try:
        link = _Link.open(records, config, delivery)
    except Exception as error:  # zenoh.ZError, a config gone since the start: said, not raised
        log.warning("registry: cannot open a Zenoh session to deliver the results: %s", error)
        return delivery
    if config.registry_wait_s > 0:
        _wait_for_store(link, records, config, delivery, stop)
    else:
        link.close()
    return delivery


class _Link:
    """One Zenoh session of the delivery: the records' ``result`` queryables, their first puts
    and the ``store`` querier."""

    def __init__(self, session: Any) -> None:
        self.session = session
        self.entities: list[Any] = []
        self.querier: Any = None

    @classmethod
    def open(
        cls, records: list[dict[str, Any]], config: ZenohSinkConfig, delivery: Delivery
    ) -> _Link:
        import zenoh

        link = cls(
            zenoh.open(
                load_config(
                    config.config, mode=config.mode, listen=config.listen, connect=config.connect
                )
            )
        )
        delivery.sessions += 1
        try:
            for drive, record in {record["drive"]["name"]: record for record in records}.items():
                link.entities.append(
                    link.session.declare_queryable(
                        key(drive, "result"), _answer(record, delivery), complete=True
                    )
                )
                _put(link.session, record)
            if config.registry_wait_s > 0:
                link.querier = link.session.declare_querier(
                    registry_key("store"),
                    target=zenoh.QueryTarget.ALL,
                    timeout=ANSWER_TIMEOUT_S,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                link.entities.append(link.querier)
        except BaseException:
            link.close()
            raise
        return link

    def close(self) -> None:
        for entity in self.entities:
            _quietly(entity.undeclare)
        self.entities.clear()
        _quietly(self.session.close)


def _answer(record: dict[str, Any], delivery: Delivery) -> Any:
    """The ``result`` queryable of a finished run: the record (``?record``) or its parameters."""
    import zenoh

    text = to_json(record)
    # the drive's own key: the query's may be a wildcard (the registry's catch-up asks pieso/*/result)
    reply_key = key(record["drive"]["name"], "result")

    def handler(query: Any) -> None:
        try:
            delivery.answered_queries += 1
            if "record" in query_parameters(query):
                query.reply(reply_key, text, encoding=zenoh.Encoding.APPLICATION_JSON)
            else:
                query.reply_err("the run has ended: ask with ?record for its run record")
        except Exception as error:  # never into zenoh's thread
            log.warning("registry: answering a result query failed: %s", str(error))
        finally:
            drop_query(query)

    return handler


def _put(session: Any, record: dict[str, Any]) -> None:
    import zenoh

    session.put(
        key(record["drive"]["name"], "result"),
        to_json(record),
        encoding=zenoh.Encoding.APPLICATION_JSON,
        congestion_control=zenoh.CongestionControl.BLOCK,  # after the loop: may wait
    )


def _wait_for_store(
    link: _Link,
    records: list[dict[str, Any]],
    config: ZenohSinkConfig,
    delivery: Delivery,
    stop: Any,
) -> None:
    """Ask until each record is acknowledged or ``registry_wait_s`` is over, on ``link`` and the
    links that replace it; closes the last."""
    deadline = time.monotonic() + config.registry_wait_s
    pending = list(records)
    put_at = answered_at = time.monotonic()
    current: _Link | None = link
    try:
        while pending and time.monotonic() < deadline:
            if stop is not None and stop.is_set():
                return
            if current is not None:
                still = []
                for record in pending:
                    errors = delivery.store_errors
                    verdict = _ask_store(current.querier, record, delivery)
                    if verdict is None:
                        still.append(record)
                    else:
                        delivery.outcome[record["run_id"]] = verdict
                    if verdict is not None or delivery.store_errors > errors:
                        answered_at = time.monotonic()  # a registry is reached: no new session
                pending = still
            if not pending:
                return
            now = time.monotonic()
            if now - answered_at >= REOPEN_S:
                # no answer for REOPEN_S: this session's view of the registry may be stale
                if current is not None:
                    current.close()
                    current = None
                try:
                    current = _Link.open(pending, config, delivery)
                except Exception as error:  # the router gone meanwhile: tried after REOPEN_S
                    log.warning("registry: cannot open a new Zenoh session: %s", error)
                put_at = answered_at = now
            elif current is not None and now - put_at >= PUT_AGAIN_S:
                for record in pending:
                    _quietly(lambda s=current.session, r=record: _put(s, r))
                put_at = now
            time.sleep(RETRY_S)  # no registry answered: none yet, or it is restarting
    finally:
        if current is not None:
            current.close()


def _ask_store(querier: Any, record: dict[str, Any], delivery: Delivery) -> str | None:
    """One store request; the registries' verdict: "stored" if one has it, "refused: ..." if one
    refused the record (a reason of :data:`REFUSAL_REASONS`), else None (none answered, or those
    that did could not write it: ``store_error``, a file locked or read-only, which may pass)."""
    from pieso_hil.registry.schema import REFUSAL_REASONS

    refusal = None
    for reply in querier.get(payload=to_json(record)):
        if reply.ok is None:
            text = reply.err.payload.to_string()
            if (
                text.split(":", 1)[0] in REFUSAL_REASONS
            ):  # the record itself: asking again is futile
                refusal = refusal or f"refused: {text}"
            elif text.startswith(STORE_ERROR):
                delivery.store_errors += 1
                if delivery.store_errors == 1:
                    log.warning("registry: %s (asking again)", text)
            # else zenoh's own ("Timeout": a registry that did not finish its answer): asked again
            continue  # another registry on the router may have stored it
        try:
            answer = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if answer.get("run_id") == record["run_id"]:
            return "stored"  # by this request or by an earlier path (the put): the registry has it
    return refusal


def _quietly(action: Any) -> None:
    try:
        action()
    except Exception:  # closing what may already be closed
        pass
