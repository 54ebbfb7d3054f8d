"""Result files, written atomically: a reader sees the old file or the whole new one, never half.

A run's folder is ``<results.dir>/<UTC time>-<drive>/`` with ``identified.yaml`` (the model) and
``run.json`` (loop statistics, faults, excitation, versions). Both are rewritten periodically
during a run, so even a killed service leaves complete files behind.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import json
import os
import platform
import re
import tempfile
import time
from importlib import metadata
from pathlib import Path
from typing import Any

import yaml

from pieso_hil.errors import PiesoError
from pieso_hil.jsonsafe import plain

__all__ = [
    "ResultsError",
    "check_results_root",
    "new_run_dir",
    "results_root",
    "versions",
    "write_atomic",
    "write_json",
    "write_yaml",
    "yaml_text",
]


class ResultsError(PiesoError, OSError):
    """The results folder cannot be written; the message names the path and the reason."""


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in the same folder and ``os.replace``."""
    handle, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(handle, 0o644)  # mkstemp's 0600 would hide results from the lab's other users
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_json(path: Path, document: Any) -> None:
    write_atomic(path, json.dumps(plain(document), indent=1, allow_nan=False) + "\n")


_Dumper = getattr(
    yaml, "CSafeDumper", yaml.SafeDumper
)  # libyaml: ~10x faster, less time holding the GIL


def yaml_text(document: Any) -> str:
    """``document`` as identified.yaml holds it."""
    return yaml.dump(plain(document), Dumper=_Dumper, sort_keys=False, allow_unicode=True)


def write_yaml(path: Path, document: Any) -> None:
    write_atomic(path, yaml_text(document))


def results_root(out: Path | str | None, results_dir: str) -> tuple[Path, str]:
    """The folder run folders go in, and what gave it, for errors: ``--out`` if given, else the
    config's ``results.dir``."""
    return (Path(out), "--out") if out else (Path(results_dir), "results.dir")


def check_results_root(root: Path, named: str = "results.dir") -> None:
    """Raise :class:`ResultsError` (naming ``named``, the option or field that gave ``root``) if
    run folders cannot be made in ``root``: checked before work whose results would be lost.
    Creates nothing: the nearest folder of ``root`` that exists is tried with a folder made and
    removed at once."""
    existing = root
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    try:
        if not existing.is_dir():  # a file where a folder of the path would go
            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
        os.rmdir(tempfile.mkdtemp(prefix=".write-probe-", dir=existing))
    except OSError as error:
        raise ResultsError(
            f"{named} {root}: cannot create a run folder ({error.strerror or error})"
        ) from None


def new_run_dir(root: Path, drive: str, named: str = "results.dir") -> Path:
    """Create ``root/<UTC time>-<drive>`` (with a suffix if it exists); checks that it is writable.
    ``named``: the option or field that gave ``root`` (``--out``), for the error."""
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", drive) or "drive"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        root.mkdir(parents=True, exist_ok=True)
        for suffix in [""] + [f"-{i}" for i in range(2, 100)]:
            candidate = root / f"{stamp}-{safe}{suffix}"
            try:
                candidate.mkdir()
            except FileExistsError:
                continue
            probe = candidate / ".write-probe"
            try:
                probe.write_text("ok")
                probe.unlink()
            except OSError:
                # a full disk creates the file and then refuses its bytes: leave no empty run behind
                with contextlib.suppress(OSError):
                    probe.unlink(missing_ok=True)
                    candidate.rmdir()
                raise
            return candidate
    except OSError as error:
        raise ResultsError(
            f"{named} {root}: cannot create a run folder ({error.strerror or error})"
        ) from None
    raise ResultsError(f"{named} {root}: too many runs named {stamp}-{safe}")


@functools.lru_cache(maxsize=1)
def versions() -> dict[str, str]:
    """Versions of Python and the packages a run depends on (looked up once: the lookup is slow)."""
    found = {"python": platform.python_version()}
    for package in (
        "pieso-hil",
        "numpy",
        "scipy",
        "python-can",
        "cantools",
        "pydantic",
        "eclipse-zenoh",
        "rerun-sdk",
    ):
        try:
            found[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            continue
    return found
