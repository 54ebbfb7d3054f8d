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
        self.duplicate = 0  # records stored before this batch
        #: records identical to one that another log of this batch stored (a replay's run id is a
        #: digest of its identified.yaml and config: logs that identify alike give one record)
        self.identical = 0
        self.refused = 0  # folders whose records were not stored
        self._stored_ids: set[str] = set()

    def summary(self) -> str:
        """``registry DB: N stored, M already there[, I identical to ...], K refused``."""
        identical = (
            f" {self.identical} identical to another log's record of this batch (the same"
            " identified model and config),"
            if self.identical
            else ""
        )
        return (
            f"registry {self.db}: {self.stored} stored, {self.duplicate} already there,"
            f"{identical} {self.refused} refused"
        )

    def record(self, run_dir: Path) -> int:
        """Store one replay folder's records; the exit code (RESULTS if one was refused)."""
        try:
            for record in record_from_folder(run_dir):
                added = self._store.add(record, "replay")
                self.stored += added.stored
                if added.stored:
                    self._stored_ids.add(added.run_id)
                elif added.run_id in self._stored_ids:
                    self.identical += 1
                else:
                    self.duplicate += 1
        except (RecordRefused, RegistryError) as error:  # this log's line; the batch goes on
            print(f"pieso-hil: registry {self.db}: {run_dir}: {error}", file=sys.stderr)
            self.refused += 1
            return ExitCode.RESULTS
        return ExitCode.OK
