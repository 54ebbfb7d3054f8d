"""The registry's store: records in one SQLite file (WAL mode), the schema versioned by migrations.

``PRAGMA user_version`` is the number of :data:`MIGRATIONS` applied; opening a file applies the
missing ones in order, each in its own transaction, and refuses a file of a newer schema. One
connection, guarded by a lock, serves every thread (a Zenoh callback's and the main one).
Every SQLite failure is a :class:`RegistryError`: one line that names the file.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from pieso_hil.errors import PiesoError
from pieso_hil.registry.schema import RUNNING, validate_record

__all__ = ["MIGRATIONS", "SOURCES", "AddResult", "Registry", "RegistryError"]

#: where a record came from
SOURCES = ("zenoh", "folder", "replay")

#: migration N (1-based) brings ``user_version`` N-1 to N; append, never edit a released one
MIGRATIONS: tuple[tuple[str, ...], ...] = (
    # 1: the initial schema: a run per row, its parameters beside it for queries by value
    (
        """CREATE TABLE runs (
            run_id TEXT PRIMARY KEY,
            run_group TEXT,
            drive TEXT NOT NULL,
            protocol TEXT,
            model TEXT,
            serial TEXT,
            firmware TEXT,
            node_id INTEGER,
            host TEXT,
            config_sha256 TEXT,
            started_utc TEXT,
            ended_utc TEXT,
            reason TEXT,
            verdict TEXT,
            source TEXT NOT NULL CHECK (source IN ('zenoh', 'folder', 'replay')),
            received_utc TEXT NOT NULL,
            record TEXT NOT NULL
        )""",
        """CREATE TABLE parameters (
            run_id TEXT NOT NULL REFERENCES runs (run_id) ON DELETE CASCADE,
            name TEXT NOT NULL,
            value REAL,
            unit TEXT,
            half_width REAL,
            PRIMARY KEY (run_id, name)
        )""",
        "CREATE INDEX runs_by_drive ON runs (drive, started_utc)",
        "CREATE INDEX runs_by_model ON runs (model, drive)",
        "CREATE INDEX runs_by_serial ON runs (serial)",
    ),
)

_ORDER = "COALESCE(started_utc, received_utc)"  # old folders may lack a start time
#: a drive by its name, its serial or, without a serial, ``NAME@HOST`` (as ``compare`` labels it)
_DRIVE = "(drive = ? OR serial = ? OR (COALESCE(serial, '') = '' AND drive || '@' || host = ?))"


class RegistryError(PiesoError, OSError):
    """The registry's file cannot be used (locked, read-only, not SQLite, newer schema)."""


@dataclass(frozen=True)
class AddResult:
    """What :meth:`Registry.add` did: stored the record, or found its run id already there;
    ``updated``: stored in place of the run's running snapshot."""

    run_id: str
    stored: bool
    duplicate: bool
    updated: bool = False


class Registry:
    """The records of one SQLite file at ``path``.

    ``timeout`` (s) is how long a write waits for another writer's lock before it is a
    :class:`RegistryError`. ``read_only`` opens an existing file for queries only.
    """

    def __init__(
        self,
        path: Path | str,
        timeout: float = 5.0,
        read_only: bool = False,
        _migrations: Sequence[Sequence[str]] = MIGRATIONS,
    ) -> None:
        self.path = Path(path)
        self.timeout = timeout
        self.read_only = read_only
        self._migrations = tuple(tuple(m) for m in _migrations)
        self._lock = threading.RLock()
        if read_only and not self.path.is_file():
            raise RegistryError(f"{self.path}: no registry there (make one with `registry import`)")
        if self.path.is_dir():
            raise RegistryError(f"{self.path}: a folder, not a registry file")
        try:
            self._open("ro" if read_only else None)
        except RegistryError as error:
            refused = "cannot open" in str(error) or "read-only" in str(error)
            if not (read_only and refused):
                raise
            if not self._checkpointed():
                raise RegistryError(
                    f"{self.path}: cannot read it from here: its folder is not writable and a"
                    " write-ahead log is beside it (a writer has it open, or did not close it);"
                    " query it where its folder is writable, or once its writer has closed it"
                ) from None
            # a folder this process cannot write: SQLite cannot make the WAL's index beside the
            # file. With no write-ahead log there, the file alone holds every run: read it as is.
            self._open("ro&immutable=1")

    def _open(self, mode: str | None) -> None:
        """Connect (``mode``: the URI's ``mode=...`` of a read-only connection) and check the file."""
        target = str(self.path) if mode is None else f"file:{quote(str(self.path))}?mode={mode}"
        try:
            # isolation_level None: transactions are this class's own BEGIN ... COMMIT
            self._db = sqlite3.connect(
                target,
                timeout=self.timeout,
                isolation_level=None,
                check_same_thread=False,
                uri=mode is not None,
            )
        except sqlite3.Error as error:
            raise self._failure(error) from None
        try:
            with self._guard():
                self._db.execute("PRAGMA foreign_keys = ON")
                if not self.read_only:
                    journal = self._db.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                    if str(journal).lower() != "wal":
                        raise RegistryError(f"{self.path}: cannot use WAL mode (got {journal})")
                self._migrate()
        except BaseException:
            self._db.close()
            raise

    def _checkpointed(self) -> bool:
        """No write-ahead log beside the file (or an empty one): every run is in the file itself."""
        wal = self.path.with_name(self.path.name + "-wal")
        try:
            return wal.stat().st_size == 0
        except FileNotFoundError:
            return True
        except OSError:
            return False

    # --- plumbing -------------------------------------------------------------------------
    def _failure(self, error: sqlite3.Error) -> RegistryError:
        """``error`` as one line that names the file and what to do."""
        text = str(error)
        if "locked" in text or "busy" in text:
            return RegistryError(
                f"{self.path}: locked by another writer (waited {self.timeout:g} s); try again"
                " when it has finished"
            )
        if "readonly" in text or "read-only" in text:
            return RegistryError(
                f"{self.path}: read-only: cannot store runs (the file and its folder must be writable)"
            )
        if "not a database" in text or "malformed" in text:
            return RegistryError(f"{self.path}: not an SQLite database (or a damaged one)")
        if "unable to open" in text:
            return RegistryError(
                f"{self.path}: cannot open (does its folder exist, and is it writable?)"
            )
        return RegistryError(f"{self.path}: SQLite: {text}")

    @contextmanager
    def _guard(self) -> Iterator[sqlite3.Connection]:
        """The connection, held by this thread, its failures as :class:`RegistryError`."""
        with self._lock:
            try:
                yield self._db
            except sqlite3.Error as error:
                raise self._failure(error) from None

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """BEGIN IMMEDIATE (the write lock at once, waited for up to ``timeout``) ... COMMIT."""
        with self._guard() as db:
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    @property
    def schema_version(self) -> int:
        """The file's ``PRAGMA user_version``: how many migrations it has."""
        with self._guard() as db:
            return int(db.execute("PRAGMA user_version").fetchone()[0])

    def _migrate(self) -> None:
        latest = len(self._migrations)
        version = self.schema_version
        if version > latest:
            raise RegistryError(
                f"{self.path}: schema version {version} is newer than this pieso-hil reads"
                f" (up to {latest}); use a newer pieso-hil"
            )
        if version < latest and self.read_only:
            raise RegistryError(
                f"{self.path}: schema version {version} needs migrating to {latest}; open it"
                " writable once (e.g. `registry import`)"
            )
        for number in range(version + 1, latest + 1):
            with self._transaction() as db:
                # another process may have migrated meanwhile: the version is read under the lock
                if int(db.execute("PRAGMA user_version").fetchone()[0]) >= number:
                    continue
                for statement in self._migrations[number - 1]:
                    db.execute(statement)
                db.execute(f"PRAGMA user_version = {number:d}")

    def close(self) -> None:
        """Close the file (further calls fail)."""
        with self._lock:
            self._db.close()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- writing --------------------------------------------------------------------------
    def add(self, record: dict[str, Any], source: str) -> AddResult:
        """Store ``record`` (checked by :func:`validate_record`) once: a run id already there is
        a duplicate and changes nothing, unless the stored record is the run's running snapshot
        and this one is not (``updated``). Runs and parameters rows in one transaction."""
        if source not in SOURCES:
            raise ValueError(f"source: {source!r} is not one of {SOURCES}")
        record = validate_record(record)
        drive = record["drive"]
        received = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        with self._transaction() as db:
            stored = db.execute(
                "SELECT reason FROM runs WHERE run_id = ?", (record["run_id"],)
            ).fetchone()
            updated = stored is not None and stored[0] == RUNNING and record["reason"] != RUNNING
            if stored is not None and not updated:
                return AddResult(record["run_id"], stored=False, duplicate=True)
            if updated:  # the run had ended: its final record replaces the snapshot
                db.execute("DELETE FROM runs WHERE run_id = ?", (record["run_id"],))  # cascades
            db.execute(
                "INSERT INTO runs (run_id, run_group, drive, protocol, model, serial,"
                " firmware, node_id, host, config_sha256, started_utc, ended_utc, reason, verdict,"
                " source, received_utc, record) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?,"
                " ?, ?, ?)",
                (
                    record["run_id"],
                    record["run_group"],
                    drive["name"],
                    drive["protocol"],
                    drive["model"],
                    drive["serial"],
                    drive["firmware"],
                    drive["node_id"],
                    record["host"],
                    record["config_sha256"],
                    record["started_utc"],
                    record["ended_utc"],
                    record["reason"],
                    record["verdict"],
                    source,
                    received,
                    json.dumps(record, separators=(",", ":")),
                ),
            )
            db.executemany(
                "INSERT INTO parameters (run_id, name, value, unit, half_width)"
                " VALUES (?, ?, ?, ?, ?)",
                [
                    (record["run_id"], name, p["value"], p["unit"], p["half_width"])
                    for name, p in record["parameters"].items()
                ],
            )
        return AddResult(record["run_id"], stored=True, duplicate=False, updated=updated)

    # --- queries --------------------------------------------------------------------------
    def _records(self, where: str, arguments: Sequence[Any], order: str) -> list[dict[str, Any]]:
        with self._guard() as db:
            rows = db.execute(
                f"SELECT record, source, received_utc FROM runs {where} ORDER BY {order}",
                tuple(arguments),
            ).fetchall()
        return [
            json.loads(text) | {"registry": {"source": source, "received_utc": received}}
            for text, source, received in rows
        ]

    def runs(
        self, drive: str | None = None, model: str | None = None, limit: int | None = None
    ) -> list[dict[str, Any]]:
        """Records, newest first, of one drive (its name, serial or ``NAME@HOST``) and/or one model;
        each with ``registry: {source, received_utc}`` added."""
        clauses: list[str] = []
        arguments: list[Any] = []
        if drive is not None:
            clauses.append(_DRIVE)
            arguments += [drive, drive, drive]
        if model is not None:
            clauses.append("model = ?")
            arguments.append(model)
        where = ("WHERE " + " AND ".join(clauses)) if clauses else ""
        if limit is not None:
            arguments.append(int(limit))
        return self._records(
            where, arguments, f"{_ORDER} DESC, run_id" + (" LIMIT ?" if limit is not None else "")
        )

    def get(self, run_id: str) -> dict[str, Any] | None:
        """The record of ``run_id`` or of the one run whose id starts with it; None for none.
        Raises :class:`RegistryError` for a prefix that more than one run id starts with."""
        # a prefix may leave out an id's scheme ("sha256:", "replay:"), as one reads it
        found = self._records(
            "WHERE run_id = ? OR substr(run_id, 1, ?) = ?"
            " OR (instr(run_id, ':') > 0 AND substr(run_id, instr(run_id, ':') + 1, ?) = ?)",
            (run_id, len(run_id), run_id, len(run_id), run_id),
            "run_id LIMIT 10",
        )
        exact = [r for r in found if r["run_id"] == run_id]
        if exact:
            return exact[0]
        if len(found) > 1:
            shown = ", ".join(r["run_id"] for r in found[:3]) + (", ..." if len(found) > 3 else "")
            raise RegistryError(
                f"{self.path}: run {run_id!r} is ambiguous: {len(found)}{'+' if len(found) == 10 else ''}"
                f" runs start with it ({shown}); give more of the id"
            )
        return found[0] if found else None

    def history(self, drive_or_serial: str, model: str | None = None) -> list[dict[str, Any]]:
        """The runs of the drive of this name, serial or ``NAME@HOST`` (and of ``model``, which
        tells apart drives of several models that share a serial), oldest first."""
        if model is None:
            return self._records(f"WHERE {_DRIVE}", (drive_or_serial,) * 3, f"{_ORDER}, run_id")
        return self._records(
            f"WHERE {_DRIVE} AND model = ?", (drive_or_serial,) * 3 + (model,), f"{_ORDER}, run_id"
        )

    def models(self) -> list[dict[str, Any]]:
        """Each model with its number of drives (names) and runs; unknown model as None."""
        with self._guard() as db:
            rows = db.execute(
                "SELECT model, COUNT(DISTINCT drive), COUNT(*) FROM runs GROUP BY model"
                " ORDER BY model IS NULL, model"
            ).fetchall()
        return [{"model": m, "drives": d, "runs": n} for m, d, n in rows]

    def count(self) -> int:
        """How many runs are stored."""
        with self._guard() as db:
            return int(db.execute("SELECT COUNT(*) FROM runs").fetchone()[0])
