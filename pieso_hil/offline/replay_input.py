"""What a replay reads and counts: a CAN log's frames in order, and the damaged input on the way.

Damaged input is never a traceback: a line that does not parse, or a frame with this drive's id
that does not decode, is skipped and counted (``on_error="skip"``) or stops the replay with the
file, line and reason (``"stop"``). Line-based formats resume on the line after a damaged one; a
binary log ends at its first unreadable frame.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import can

from pieso_hil.errors import PiesoError

__all__ = [
    "LINE_FORMATS",
    "OnError",
    "ReplayCounts",
    "ReplayError",
    "count_damaged",
    "read_frames",
]

OnError = Literal["skip", "stop"]
MAX_REPORTED_ERRORS = 20
MAX_DAMAGED = 10_000

#: python-can's line-based readers, resumable after a damaged line
LINE_FORMATS = {".log": can.CanutilsLogReader, ".asc": can.ASCReader, ".csv": can.CSVReader}


class ReplayError(PiesoError):
    """A replay stopped by damaged input; ``str()`` names the file, the line and the reason."""


@dataclass
class ReplayCounts:
    """What a replay saw: frames and samples by kind, what it skipped, the first few errors."""

    frames: int = 0
    command_frames: int = 0
    feedback_samples: int = 0
    processed: int = 0
    foreign_frames: int = 0  # other ids: other nodes' traffic
    requests: int = 0  # remote requests (RTR), any host's
    error_frames: int = 0  # CAN error frames in the log
    damaged: int = 0  # unparsable lines, undecodable frames of this drive
    duplicate_frames: int = 0  # the drive's frame before recorded again (same stamp), skipped
    lost_samples: int = 0
    #: what tells a sample lost: the drive's own counter, or (no counter) the samples due at its
    #: period against those received
    lost_by: str = "the drive's counter"
    #: s, the largest gap between consecutive samples the drive's counter shows (0: none), and the
    #: ``file:line`` of the sample after it
    largest_gap_s: float = 0.0
    largest_gap_at: str = ""
    repeated_samples: int = 0
    non_positive_dt: int = 0
    #: processed samples observed with the input the drive reported applying (ODrive's
    #: Get_Torques), not the host's command
    drive_reported_input: int = 0
    errors: list[str] = field(default_factory=list)  # the first few, with file, line and reason
    #: host clock steps taken out of the stamps, each with its file and line
    clock_steps: list[str] = field(default_factory=list)
    #: where the drive's sample counter started again, each with its file and line
    counter_restarts: list[str] = field(default_factory=list)


class _Lines(io.StringIO):
    """Lines for a python-can reader, counting which one it is reading (1-based file lines)."""

    def __init__(self, text: str, first_line: int) -> None:
        super().__init__(text)
        self.line = first_line - 1

    def __iter__(self) -> _Lines:  # type: ignore[override]  # a text stream yields str lines
        return self

    def __next__(self) -> str:  # type: ignore[override]
        line = super().__next__()
        self.line += 1
        return line


def count_damaged(counts: ReplayCounts, on_error: OnError, where: str, reason: str) -> None:
    """Count damaged input at ``where`` (``file:line``, ``file:#frame``), or stop there
    (``on_error="stop"``); too much of it stops the replay either way."""
    counts.damaged += 1
    message = f"{where}: {reason}"
    if on_error == "stop":
        raise ReplayError(message)
    if len(counts.errors) < MAX_REPORTED_ERRORS:
        counts.errors.append(message)
    if counts.damaged > MAX_DAMAGED:
        raise ReplayError(
            f"{where}: more than {MAX_DAMAGED} damaged lines or frames: not a usable log"
        )


def read_frames(
    path: Path, counts: ReplayCounts, on_error: OnError
) -> Iterator[tuple[str, can.Message]]:
    """``(where, frame)`` for every frame of the log; ``where`` is ``file:line`` or ``file:#frame``."""
    suffix = path.suffix.lower()
    reader_class = LINE_FORMATS.get(suffix)
    if reader_class is None:
        yield from _read_binary(path, counts, on_error)
        return
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
    except OSError as error:
        raise ReplayError(f"{path}: cannot read ({error.strerror or error})") from None
    header = lines[:1] if suffix == ".csv" else []  # python-can's CSV reader skips its header line
    start = 0
    while start < len(lines):
        prefix = (
            header if start > 0 else []
        )  # the header is read first and numbered as line `start`
        first = start + 1 - len(prefix)
        source = _Lines("".join(prefix + lines[start:]), first)
        try:
            for message in reader_class(source):
                yield f"{path}:{source.line}", message
            return
        except Exception as error:  # python-can's parsers raise ValueError, IndexError, ...
            bad = max(source.line, first)
            count_damaged(
                counts,
                on_error,
                f"{path}:{bad}",
                f"unparsable line ({type(error).__name__}: {error})",
            )
            start = max(
                bad, start + 1
            )  # resume on the line after the damaged one (lines is 0-based)


def _read_binary(
    path: Path, counts: ReplayCounts, on_error: OnError
) -> Iterator[tuple[str, can.Message]]:
    """A binary log's frames (``file:#frame``), through python-can's reader for its suffix."""
    try:
        reader = can.LogReader(str(path))
    except NotImplementedError as error:  # python-can's .mf4 reader without asammdf installed
        if path.suffix.lower() == ".mf4":
            needs = "reading .mf4 needs the asammdf package (pip install asammdf)"
            raise ReplayError(f"{path}: {needs}") from None
        raise ReplayError(f"{path}: {error}") from None
    except OSError as error:
        raise ReplayError(f"{path}: cannot read ({error.strerror or error})") from None
    except Exception as error:  # its header cut or not this format: struct.error, BLFParseError
        if _size(path) == 0:
            raise ReplayError(f"{path}: empty: no CAN frame in it") from None
        kind = path.suffix.lower() or "binary"
        raise ReplayError(
            f"{path}: not a readable {kind} log, its header cut or of another format"
            f" ({type(error).__name__}: {error})"
        ) from None
    index = 0
    try:
        for message in reader:
            index += 1
            yield f"{path}:#{index}", message
    except Exception as error:  # a truncated or corrupt binary log ends here
        count_damaged(
            counts,
            on_error,
            f"{path}:#{index + 1}",
            f"cannot read on ({type(error).__name__}: {error}); the rest is skipped",
        )
    else:
        cut = _cut_blf(path, reader)
        if cut:
            count_damaged(counts, on_error, f"{path}:#{index + 1}", cut)
    finally:
        reader.stop()


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0


def _cut_blf(path: Path, reader: object) -> str | None:
    """Why a BLF log read to its end is cut short (one line), or None: python-can's reader ends
    silently where the file does, inside a container; the header a closed file was given says
    how long it was (a logger that never closed it, 144 bytes there, tells nothing)."""
    recorded = getattr(reader, "file_size", None) if isinstance(reader, can.BLFReader) else None
    size = _size(path)
    if not isinstance(recorded, int) or recorded <= BLF_HEADER_SIZE or size >= recorded:
        return None
    return (
        f"the file ends after {size} of the {recorded} bytes its header records (cut off):"
        " the frames after that are lost"
    )


#: bytes: python-can's BLF file header, all an unclosed file's header records as its size
BLF_HEADER_SIZE = 144
