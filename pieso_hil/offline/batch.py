"""Replay of many logs at once: a folder (recursively), a glob or a list of logs, one result folder each.

Each log is replayed exactly as a single ``pieso-hil replay`` of it would be (:func:`replay_one` is
the same config loading, :func:`~pieso_hil.offline.replay.replay_log` and
:func:`~pieso_hil.offline.replay_results.write_replay_results`), so its result does not depend on
the batch it ran in. The logs run in worker processes (``jobs``; forked where the platform allows, so
the workers share the parent's imports instead of paying them again), longest first so the cores
finish together; outcomes come back in the order given. A log that fails (damaged, no config, an
unwritable folder) is one line; the others go on.
"""

from __future__ import annotations

import multiprocessing
import os
import re
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pieso_hil.errors import ConfigError, PiesoError
from pieso_hil.exit_codes import ExitCode

__all__ = [
    "LOG_SUFFIXES",
    "BadOverride",
    "BatchOptions",
    "LogOutcome",
    "NothingToReplay",
    "apply_overrides",
    "duplicate_line",
    "find_logs",
    "is_sample_csv",
    "load_replay_config",
    "lost_line",
    "names_one_log",
    "replay_many",
    "replay_one",
]

#: what a folder is searched for: python-can's text and binary logs and CSVs (frames or samples)
LOG_SUFFIXES = frozenset({".log", ".asc", ".blf", ".csv"})
#: the CSVs a run or replay folder writes as results: never logs of their own
RESULT_FILES = frozenset({"trajectory.csv"})
_GLOB_CHARACTERS = frozenset("*?[")


class NothingToReplay(PiesoError):
    """A folder without a log or a glob that matches nothing; ``str()`` names it."""


class BadOverride(ConfigError):
    """A ``--set`` that is malformed or that the config refuses; ``str()`` names the ``--set``."""


def find_logs(arguments: Sequence[str]) -> list[Path]:
    """The logs named by ``arguments``: files as given, folders searched recursively (sorted), globs
    (``**`` recursive) expanded; each path once, in the order found.

    A path that does not exist and is no glob is kept: its replay reports it as one failed log.
    """
    found: list[Path] = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            logs = _logs_in(path)
            if not logs:
                suffixes = ", ".join(sorted(LOG_SUFFIXES))
                raise NothingToReplay(f"{path}: no log ({suffixes}) in this folder")
            found += logs
        elif names_one_log(argument):
            found.append(path)
        else:
            import glob

            matches = [Path(m) for m in sorted(glob.glob(argument, recursive=True))]
            logs = [log for m in matches for log in (_logs_in(m) if m.is_dir() else [m])]
            if not logs:
                raise NothingToReplay(f"{argument}: no log matches")
            found += logs
    unique: dict[Path, Path] = {}
    for path in found:
        unique.setdefault(path.resolve(), path)
    return list(unique.values())


def names_one_log(argument: str) -> bool:
    """Whether ``argument`` names one log file (present or not), not a folder or a glob."""
    path = Path(argument)
    return not path.is_dir() and (path.exists() or not _GLOB_CHARACTERS & set(argument))


def _logs_in(folder: Path) -> list[Path]:
    return sorted(
        path
        for path in folder.rglob("*")
        if path.suffix.lower() in LOG_SUFFIXES and path.name not in RESULT_FILES and path.is_file()
    )


def apply_overrides(document: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """``--set section.key=VALUE`` (VALUE read as YAML) applied to a config document."""
    import yaml

    for override in overrides:
        key, sep, text = override.partition("=")
        if not sep or not key.strip():
            raise BadOverride(
                f"--set {override!r}: expected section.key=VALUE (e.g. observer.bandwidth=20)"
            )
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise BadOverride(f"--set {key}: the value {text!r} is not valid YAML") from None
        node = document
        parts = key.strip().split(".")
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise BadOverride(f"--set {key}: {part} is not a section")
            node = child
        node[parts[-1]] = value
    return document


def load_replay_config(source: Path, config: Path | None, overrides: Iterable[str]) -> Any:
    """The RunConfig a log replays with: ``config``, else the ``config.yaml`` beside the log, with
    ``overrides`` applied and the emulator dropped (a replay talks to no bus)."""
    from pydantic import ValidationError

    from pieso_hil.config import RunConfig
    from pieso_hil.errors import format_validation_error, load_yaml_mapping

    config_path = config if config is not None else source.parent / "config.yaml"
    if config is None and not config_path.is_file():
        there = "is not a file" if config_path.exists() else "is not there"
        raise ConfigError(
            f"--config: none given, and {config_path} beside the log {there} (a run folder has one)"
        )
    overrides = tuple(overrides)
    document = apply_overrides(load_yaml_mapping(config_path), overrides)
    document.pop("emulator", None)
    try:
        run_config = RunConfig.model_validate(document)
    except ValidationError as error:
        # a value --set gave is the command line's, not the file's: a key under it, or the
        # unknown section or key it names (pydantic places an unknown key at its first part)
        field = ".".join(str(part) for part in error.errors()[0]["loc"])
        for override in overrides:
            key = override.partition("=")[0].strip()
            if field == key or field.startswith(key + ".") or key.startswith(field + "."):
                raise BadOverride(
                    format_validation_error(error, RunConfig, f"--set {override}")
                ) from None
        raise ConfigError(format_validation_error(error, RunConfig, str(config_path))) from None
    if run_config.drives is not None:
        raise ConfigError(
            f"{config_path}: drives: a log is one drive's; replay it with that drive's config"
            " (a run of several drives keeps it in the drive's folder, beside its can.log)"
        )
    return run_config


def is_sample_csv(path: Path) -> bool:
    """A CSV of samples (t, u, position, ...) rather than python-can's CSV of frames."""
    try:
        with path.open(encoding="utf-8", errors="replace") as stream:
            header = stream.readline().lower().replace(" ", "").strip().split(",")
    except OSError:
        return False
    return "position" in header and "t" in header


@dataclass(frozen=True)
class BatchOptions:
    """What every log of a batch is replayed with (the command line's options); picklable."""

    config: Path | None = None
    overrides: tuple[str, ...] = ()
    window: tuple[float | None, float | None] = (None, None)
    on_error: str = "skip"
    out: Path | None = None


@dataclass
class LogOutcome:
    """How one log's replay ended: ``line`` is its one-line summary (or why it failed)."""

    source: Path
    code: int
    line: str
    run_dir: Path | None = None
    samples: int = 0
    replay_s: float = 0.0  # the replay loop (ReplayResult.wall_s)
    total_s: float = 0.0  # config, replay, validation and the result files
    theta_hat: list[float] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.code == ExitCode.OK


def replay_one(source: Path, options: BatchOptions) -> LogOutcome:
    """Replay one log as ``pieso-hil replay LOG`` would and write its result folder; never raises
    for a bad log (the outcome's ``line`` says why)."""
    from pieso_hil.offline.replay import ReplayError, replay_csv, replay_log
    from pieso_hil.offline.replay_results import write_replay_results
    from pieso_hil.runtime.results import ResultsError, check_results_root, results_root

    began = time.perf_counter()

    def failed(code: int, reason: str) -> LogOutcome:
        return LogOutcome(source, code, f"{source}: {reason}", total_s=time.perf_counter() - began)

    if not source.is_file():
        return failed(ExitCode.FAILURE, "no such file")
    try:
        config = load_replay_config(source, options.config, options.overrides)
    except ConfigError as error:
        return failed(ExitCode.CONFIG, "config error: " + _one_line(str(error)))
    out_root, out_named = results_root(options.out, config.results.dir)
    try:
        check_results_root(out_root, out_named)  # before the replay, whose results it would lose
    except ResultsError as error:
        return failed(ExitCode.RESULTS, _one_line(str(error)))
    replay = replay_csv if source.suffix.lower() == ".csv" and is_sample_csv(source) else replay_log
    try:
        result = replay(source, config, window=options.window, on_error=options.on_error)  # type: ignore[arg-type]
    except ReplayError as error:  # it names the file and where in it: kept whole, as for one log
        reason = _one_line(str(error))
        at = re.match(rf"{re.escape(str(source))}(:#?\d+)?: ", reason)  # file:line, file:#frame
        where, rest = (at.group(1) or "", reason[at.end() :]) if at else ("", reason)
        line = f"{source}{where}: replay stopped: {rest}"
        return LogOutcome(source, ExitCode.FAILURE, line, total_s=time.perf_counter() - began)
    except Exception as error:  # a bug must not cost the batch its other logs
        return failed(ExitCode.FAILURE, f"replay failed ({type(error).__name__}: {error})")
    counts = result.counts
    drive = config.drive
    if counts.processed == 0:
        return failed(
            ExitCode.FAILURE,
            f"no sample of drive {drive.name} ({drive.protocol}, node {drive.node_id})",
        )
    try:
        run_dir = write_replay_results(result, out_root, out_named=out_named)
    except (ResultsError, OSError) as error:
        return failed(ExitCode.RESULTS, _one_line(str(error)))
    observer = result.pipeline.identification.observer
    theta = [float(v) for v in observer.theta_hat]
    values = "  ".join(f"{n} {v:.6g}" for n, v in zip(observer.settings.parameter_names, theta))
    identified = result.identified or {}
    notes = [str(identified.get("verdict", result.pipeline.identification.verdict))]
    if len(result.segments) > 1:
        notes.append(f"{len(result.segments)} segments")
    if counts.lost_samples:
        notes.append(lost_line(counts))
    if counts.clock_steps:
        notes.append(
            f"{len(counts.clock_steps)} jump(s) of the bus timestamps taken out (run.json: clock_steps)"
        )
    if counts.duplicate_frames:
        notes.append(duplicate_line(counts))
    if counts.damaged:
        notes.append(f"{counts.damaged} damaged skipped")
    line = f"{source}: {counts.processed} samples, {values} ({', '.join(notes)}) -> {run_dir}"
    return LogOutcome(
        source,
        ExitCode.OK,
        line,
        run_dir,
        counts.processed,
        result.wall_s,
        time.perf_counter() - began,
        theta,
    )


def lost_line(counts: Any) -> str:
    """``N samples lost (the drive's counter); the largest gap S s, before FILE:LINE``."""
    return (
        f"{counts.lost_samples} samples lost ({counts.lost_by}); the largest gap"
        f" {counts.largest_gap_s:.2f} s, before {counts.largest_gap_at}"
    )


def duplicate_line(counts: Any) -> str:
    """``N duplicate frames skipped (...)``: frames of the drive recorded twice in a row."""
    return (
        f"{counts.duplicate_frames} duplicate frames skipped (the frame before recorded again,"
        " the same stamp)"
    )


def check_overrides(sources: Sequence[Path], options: BatchOptions) -> None:
    """Raise :class:`BadOverride` for a ``--set`` some log's config refuses, before any replay: it
    would fail every log alike; the logs' other config errors are their own lines."""
    if not options.overrides:
        return
    seen: set[Path] = set()
    for source in sources:
        config = options.config if options.config is not None else source.parent / "config.yaml"
        if config.resolve() in seen:
            continue
        seen.add(config.resolve())
        try:
            load_replay_config(source, options.config, options.overrides)
        except BadOverride:
            raise
        except ConfigError:
            continue


def _one_line(text: str) -> str:
    return text.replace("\r", "\\r").replace("\n", "\\n")


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def replay_many(
    sources: Sequence[Path],
    options: BatchOptions,
    jobs: int | None = None,
    on_outcome: Callable[[LogOutcome], None] | None = None,
) -> list[LogOutcome]:
    """Replay every log, ``jobs`` worker processes at a time (default: the cores; 1: in this
    process); ``on_outcome`` sees each outcome in the order of ``sources`` as soon as it is known."""
    jobs = max(1, jobs or os.cpu_count() or 1)
    outcomes: list[LogOutcome] = []
    for outcome in _outcomes(list(sources), options, min(jobs, len(sources))):
        outcomes.append(outcome)
        if on_outcome is not None:
            on_outcome(outcome)
    return outcomes


def _outcomes(sources: list[Path], options: BatchOptions, jobs: int) -> Iterator[LogOutcome]:
    if jobs <= 1:
        for source in sources:
            yield replay_one(source, options)
        return
    # fork: the workers start with this process's imports (about a second of numpy, scipy,
    # pydantic and python-can each would otherwise pay)
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if "fork" in methods else None)
    with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
        futures: dict[int, Future[LogOutcome]] = {}
        # the largest logs first: the cores then finish at about the same time
        for index in sorted(range(len(sources)), key=lambda i: -_size(sources[i])):
            futures[index] = pool.submit(replay_one, sources[index], options)
        for index, source in enumerate(sources):
            try:
                yield futures[index].result()
            except Exception as error:  # the worker died (killed, out of memory)
                reason = f"{source}: replay failed ({type(error).__name__}: {error})"
                yield LogOutcome(source, ExitCode.FAILURE, _one_line(reason))


def preload() -> None:
    """Import what a replay needs and look up the versions run.json names, before the workers fork
    from this process (each would pay about a second for them otherwise)."""
    import importlib

    from pieso_hil.runtime.startup import import_ahead

    for module in (
        "pieso_hil.offline.replay",
        "pieso_hil.offline.replay_results",
        "pieso_hil.runtime.documents",
    ):
        importlib.import_module(module)
    # what a run imports where it first needs it (the model check's scipy.signal: a second in
    # every worker's first log otherwise)
    import_ahead()
    from pieso_hil.runtime.results import versions

    versions()  # cached: package metadata lookups, about 0.1 s
