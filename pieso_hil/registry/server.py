"""The fleet registry on Zenoh (``pieso-hil registry serve``, docs/registry.md).

Stores every finished run's record it is given, once per run id, from three paths:

- a service's put on ``pieso/<drive>/result`` at the end of its run (subscribed);
- a service's request on ``pieso/registry/store`` (acknowledged: the service may wait for it);
- the answers to ``pieso/*/result?record``, asked on start and whenever a new peer or router
  connects, and (``?record;ended``) every :data:`CATCH_UP_EVERY_S`: what services still up at
  their end hold, so a registry restarted mid-way loses nothing they could still give (what they
  could not is in their run folders, for ``import``).

And answers JSON on ``pieso/registry/**``: ``list`` (``?drive=D;model=M;limit=N``),
``show/RUN``, ``history/DRIVE`` (``?model=M``), ``compare/MODEL``
(``?method=robust_z|weighted;threshold=X``) and ``stats``. A record is validated before it touches the store; a refused one is counted by
reason (``stats``) and answered with the reason. Records of runs still running (reason
``running``) are counted as in progress, not stored; a run's final record replaces its running
snapshot that ``import`` stored (``updated``). An unknown parameter, run, drive or model is an
error reply.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

from pieso_hil.errors import PiesoError
from pieso_hil.jsonsafe import plain
from pieso_hil.registry.deliver import STORE_ERROR
from pieso_hil.sinks.zenoh.keys import (
    REGISTRY_PREFIX,
    RESULTS,
    drop_query,
    query_parameters,
    to_json,
)

__all__ = ["CONNECTION_POLL_S", "RegistryServer", "default_db"]

log = logging.getLogger(__name__)

#: s the services have to answer a catch-up query (each answers from memory)
CATCH_UP_TIMEOUT_S = 5.0
#: s between two looks at the session's connections (a new one: catch up)
CONNECTION_POLL_S = 0.5
#: s between two catch-ups for the runs that have ended (``?record;ended``), whatever connects:
#: a session's query can go out before it has learned every service's queryable (zenoh #2767: in
#: 20 runs of the three-rig test the start's catch-up got one of the three records that arrived
#: within 0.5 s of it), and a service can begin to wait at any moment
CATCH_UP_EVERY_S = 5.0
#: rows a ``list`` answer holds at most unless asked for fewer
LIST_LIMIT = 1000


def default_db() -> Path:
    """The registry database: ``$PIESO_REGISTRY``, else ``registry.sqlite3`` here."""
    return Path(os.environ.get("PIESO_REGISTRY") or "registry.sqlite3")


class RegistryServer:
    """The registry's Zenoh side: a subscriber, one queryable and the catch-up; thread-safe (zenoh
    calls the handlers on its own threads)."""

    def __init__(self, registry: Any, session: Any) -> None:
        from pieso_hil.registry.schema import REFUSAL_REASONS

        self.registry = registry
        self.session = session
        self._lock = threading.Lock()
        self.counts: dict[str, Any] = {
            "stored": 0,
            "updated": 0,
            "duplicate": 0,
            "in_progress": 0,
            "store_errors": 0,
            "queries": 0,
            "catch_ups": 0,
            "refused": dict.fromkeys(REFUSAL_REASONS, 0),
        }
        self._entities: list[Any] = []
        self._connected: set[str] = set()
        self._caught_up_at = 0.0

    # -- lifecycle -----------------------------------------------------------------------------
    def open(self) -> None:
        """Subscribe, declare the queryable, then ask the services reachable now."""
        self._entities.append(self.session.declare_subscriber(RESULTS, self._on_put))
        self._entities.append(
            self.session.declare_queryable(f"{REGISTRY_PREFIX}/**", self._on_query)
        )
        self._connected = self._connections()
        self.catch_up()

    def close(self) -> None:
        for entity in self._entities:
            try:
                entity.undeclare()
            except Exception:  # the session may be closing already
                pass
        self._entities.clear()

    def watch_connections(self) -> bool:
        """Catch up when a peer or router connected since the last look, else for the ended runs
        every :data:`CATCH_UP_EVERY_S`; whether one connected."""
        now = self._connections()
        fresh = now - self._connected
        self._connected = now
        if fresh:
            self.catch_up()
        elif time.monotonic() - self._caught_up_at >= CATCH_UP_EVERY_S:
            self.catch_up(ended_only=True)
        return bool(fresh)

    def _connections(self) -> set[str]:
        info = self.session.info
        return {str(zid) for zid in list(info.peers_zid()) + list(info.routers_zid())}

    def catch_up(self, timeout_s: float = CATCH_UP_TIMEOUT_S, ended_only: bool = False) -> int:
        """Ask every service reachable for its result as a record (``ended_only``: only those
        whose run has ended answer); the records stored."""
        import zenoh

        with self._lock:
            self.counts["catch_ups"] += 1
        self._caught_up_at = time.monotonic()
        stored = 0
        selector = f"{RESULTS}?record;ended" if ended_only else f"{RESULTS}?record"
        replies = self.session.get(selector, target=zenoh.QueryTarget.ALL, timeout=timeout_s)
        for reply in replies:
            if reply.ok is not None:
                answer = self.receive(reply.ok.payload.to_bytes(), "zenoh")
                stored += bool(answer.get("stored"))
        return stored

    # -- records -------------------------------------------------------------------------------
    def receive(self, payload: bytes | str, source: str) -> dict[str, Any]:
        """Validate and store one record; the answer a store request gets (JSON-able)."""
        from pieso_hil.registry.schema import RUNNING, RecordRefused

        try:
            record = self._parse(payload)
        except RecordRefused as refusal:
            return self._refused(refusal)
        run_id = record["run_id"]
        if record.get("reason") == RUNNING:
            with self._lock:
                self.counts["in_progress"] += 1
            return {"stored": False, "run_id": run_id, "in_progress": True}
        try:
            added = self.registry.add(record, source)
        except RecordRefused as refusal:  # the store's own check of what it keeps
            return self._refused(refusal)
        except PiesoError as error:  # locked, read-only: said, counted, the server goes on
            with self._lock:
                self.counts["store_errors"] += 1
            log.warning("registry: %s", str(error))  # the text: the error holds frames
            return {"stored": False, "run_id": run_id, "error": str(error)}
        with self._lock:
            self.counts[
                "duplicate" if added.duplicate else "updated" if added.updated else "stored"
            ] += 1
        return {
            "stored": bool(added.stored),
            "duplicate": bool(added.duplicate),
            "updated": bool(added.updated),
            "run_id": run_id,
        }

    def _refused(self, refusal: Any) -> dict[str, Any]:
        with self._lock:
            refused = self.counts["refused"]
            refused[refusal.reason] = refused.get(refusal.reason, 0) + 1
        return {"stored": False, "refused": refusal.reason, "message": refusal.message}

    @staticmethod
    def _parse(payload: bytes | str) -> dict[str, Any]:
        from pieso_hil.registry.schema import parse_record

        return parse_record(payload)

    def _on_put(self, sample: Any) -> None:
        try:
            self.receive(sample.payload.to_bytes(), "zenoh")
        except Exception as error:  # never into zenoh's thread
            log.warning("registry: a published result could not be handled: %s", error)

    # -- queries -------------------------------------------------------------------------------
    def _on_query(self, query: Any) -> None:
        try:
            self._answer_query(query)
        finally:
            drop_query(query)

    def _answer_query(self, query: Any) -> None:
        import zenoh

        asked = str(query.key_expr)
        leaf = asked[len(REGISTRY_PREFIX) + 1 :]
        if not asked.startswith(f"{REGISTRY_PREFIX}/") or "*" in asked or "$" in asked:
            # a wildcard (a watcher's pieso/**, a catch-up's pieso/*/result): nothing to answer
            # for every leaf at once
            return
        with self._lock:
            self.counts["queries"] += 1
        try:
            if leaf == "store":
                payload = query.payload
                if payload is None:
                    query.reply_err("store: the record goes in the query's payload (JSON)")
                    return
                answer = self.receive(payload.to_bytes(), "zenoh")
                if "refused" in answer:
                    query.reply_err(f"{answer['refused']}: {answer['message']}")
                    return
                if "error" in answer:
                    # the service asks again: the file may be free (or writable) a moment later
                    query.reply_err(f"{STORE_ERROR} {answer['error']}")
                    return
            else:
                answer = self.answer(leaf, query_parameters(query))
            query.reply(asked, to_json(answer), encoding=zenoh.Encoding.APPLICATION_JSON)
        except _BadQuery as error:
            _reply_err(query, str(error))
        except Exception as error:  # a failed answer must not reach zenoh's thread
            log.warning("registry: query %s failed: %s", asked, error)
            _reply_err(query, f"{type(error).__name__}: {error}")

    def answer(self, leaf: str, parameters: dict[str, str]) -> dict[str, Any]:
        """What ``pieso/registry/<leaf>`` answers (``leaf``: list, show/RUN, history/DRIVE,
        compare/MODEL, stats)."""
        head, _, name = leaf.partition("/")
        allowed = _PARAMETERS.get(head, ())
        unknown = sorted(set(parameters) - set(allowed))
        if unknown:
            raise _BadQuery(
                f"{head}: unknown parameter {', '.join(unknown)}"
                f" (allowed: {', '.join(allowed) if allowed else 'none'})"
            )
        if head in ("stats", "list") and name:  # pieso/registry/list/x is no key it answers
            raise _BadQuery(
                f"{REGISTRY_PREFIX}/{leaf}: ask list, stats, show/RUN, history/DRIVE or compare/MODEL"
            )
        if head == "stats":
            with self._lock:
                counts = json.loads(json.dumps(self.counts))
            return {"schema": 1, "records": self.registry.count(), "counts": counts}
        if head == "list":
            limit = _number(parameters.get("limit"), "limit", 1, LIST_LIMIT, int) or LIST_LIMIT
            for field in ("drive", "model"):
                if parameters.get(field) == "":  # ?drive= with nothing: no drive, not every one
                    raise _BadQuery(f"list: {field}: a {field}'s name, got an empty one")
            runs = self.registry.runs(
                drive=parameters.get("drive"), model=parameters.get("model"), limit=limit
            )
            return {"schema": 1, "runs": [_summary(record) for record in runs]}
        if not name:
            raise _BadQuery(
                f"{REGISTRY_PREFIX}/{leaf}: ask list, stats, show/RUN, history/DRIVE or compare/MODEL"
            )
        if head == "show":
            record = self.registry.get(name)
            if record is None:
                raise _BadQuery(f"show: no run {name!r} in the registry")
            return record
        if head == "history":
            from pieso_hil.registry.queries import one_drive

            model = parameters.get("model")
            if model == "":  # ?model= with nothing: no model, not "any model"
                raise _BadQuery("history: model: a model's name, got an empty one")
            records = self.registry.history(name, model=model)
            if not records:
                of_model = "" if model is None else f" of model {model!r}"
                raise _BadQuery(
                    f"history: no runs of a drive named or with serial {name!r}{of_model}"
                )
            try:
                records = one_drive(records, name)  # a name several drives share: which one?
            except ValueError as error:
                raise _BadQuery(f"history: {error}") from None
            return {"schema": 1, "drive": name, "runs": records}
        if head == "compare":
            from pieso_hil.registry import queries

            method = parameters.get("method") or "robust_z"
            if method not in ("robust_z", "weighted"):
                raise _BadQuery(f"compare: method is robust_z or weighted, got {method!r}")
            threshold = _number(parameters.get("threshold"), "threshold", 1e-6, 1e6)
            records = self.registry.runs(model=name)
            if not records:
                raise _BadQuery(f"compare: no runs of model {name!r}")
            options: dict[str, Any] = {"method": method}
            if threshold is not None:
                options["threshold"] = threshold
            comparison = queries.compare(records, **options)
            return {"schema": 1, "model": name, "comparison": _document(comparison)}
        raise _BadQuery(
            f"{REGISTRY_PREFIX}/{leaf}: ask list, stats, show/RUN, history/DRIVE or compare/MODEL"
        )


#: the selector parameters each query takes; any other is an error reply
_PARAMETERS: dict[str, tuple[str, ...]] = {
    "list": ("drive", "model", "limit"),
    "history": ("model",),
    "compare": ("method", "threshold"),
}


class _BadQuery(ValueError):
    """A query the registry cannot answer; its message is the reply's error."""


def _reply_err(query: Any, message: str) -> None:
    try:
        query.reply_err(message)
    except Exception:  # the querier may be gone
        pass


def _number(text: str | None, name: str, low: float, high: float, kind: type = float) -> Any:
    """A query parameter as ``kind`` within [low, high]; None if absent."""
    if text is None or text == "":
        return None
    what = "an integer" if kind is int else "a number"
    try:
        # int() and float() take "1_0" and " 5": a selector's number is written plainly
        if text != text.strip() or "_" in text:
            raise ValueError(text)
        value = kind(text)
    except ValueError:
        raise _BadQuery(f"{name}: {what} {low:g}..{high:g}, got {text!r}") from None
    if not low <= value <= high:
        raise _BadQuery(f"{name}: {what} {low:g}..{high:g}, got {value}")
    return value


def _summary(record: dict[str, Any]) -> dict[str, Any]:
    """One run as ``list`` shows it."""
    drive = record.get("drive") or {}
    return {
        "run_id": record.get("run_id"),
        "drive": drive.get("name"),
        "model": drive.get("model"),
        "serial": drive.get("serial"),
        "host": record.get("host"),
        "started_utc": record.get("started_utc"),
        "reason": record.get("reason"),
        "verdict": record.get("verdict"),
        "parameters": {
            name: {"value": entry.get("value"), "half_width": entry.get("half_width")}
            for name, entry in (record.get("parameters") or {}).items()
        },
    }


def _document(value: Any) -> Any:
    if callable(getattr(value, "as_dict", None)):
        return plain(value.as_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain(dataclasses.asdict(value))
    document = getattr(value, "document", None)
    return plain(document() if callable(document) else value)
