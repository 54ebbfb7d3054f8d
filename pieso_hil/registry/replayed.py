"""``pieso-hil replay --registry DB``: each replay folder's records into the fleet registry."""

from __future__ import annotations

import sys
from pathlib import Path

from pieso_hil.exit_codes import ExitCode
from pieso_hil.registry.record import record_from_folder
from pieso_hil.registry.schema import RecordRefused
from pieso_hil.registry.store import Registry, RegistryError

__all__ = ["ReplayRecorder"]


class ReplayRecorder:
    """Stores the records of replay folders (source ``replay``); opening the database may raise
    :class:`~pieso_hil.registry.store.RegistryError` (one line naming the file)."""

    def __init__(self, db: str | Path) -> None:
        self.db = str(db)
        self._store = Registry(db)
        self.stored = 0
        self.duplicate = 0
        self.refused = 0  # folders whose records were not stored

    def summary(self) -> str:
        """``registry DB: N stored, M already there, K refused``."""
        return (
            f"registry {self.db}: {self.stored} stored, {self.duplicate} already there,"
            f" {self.refused} refused"
        )

    def record(self, run_dir: Path) -> int:
        """Store one replay folder's records; the exit code (RESULTS if one was refused)."""
        try:
            for record in record_from_folder(run_dir):
                added = self._store.add(record, "replay")
                self.stored += added.stored
                self.duplicate += added.duplicate
        except (RecordRefused, RegistryError) as error:  # this log's line; the batch goes on
            print(f"pieso-hil: registry {self.db}: {run_dir}: {error}", file=sys.stderr)
            self.refused += 1
            return ExitCode.RESULTS
        return ExitCode.OK
