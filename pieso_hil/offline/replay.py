"""Offline identification from recorded data: CAN logs (any format python-can reads) and CSV samples.

A CAN log is decoded by the drive's own driver (:meth:`drivers.base.Drive.ingest`) and fed, frame
by frame in the log's order, to the same pipeline as the live loop: every feedback sample is
observed with the command the drive held over its interval (the last host command frame before
it), the run starts at the first sample the drive reports enabled, and intervals come from the
drive's sample counter. Replaying a run's own ``can.log`` therefore reproduces its estimates.
The run's samples end where the drive reports itself no longer enabled (ODrive: left closed loop
or an error); a later re-entry is a second segment, identified afresh and reported as such.
Remote requests (RTR) are counted as requests. A log from which no command or no feedback of the
configured drive can be used is a :class:`ReplayError`, never a silent result.

Damaged input is skipped and counted or stops the replay (:mod:`pieso_hil.offline.replay_input`);
:mod:`pieso_hil.offline.replay_results` writes a replay's result folder.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pieso_hil.config import RunConfig
from pieso_hil.offline.replay_input import (
    OnError,
    ReplayCounts,
    ReplayError,
    count_damaged,
    read_frames,
)
from pieso_hil.runtime.wiring import build_pipeline, drive_for

__all__ = [
    "ReplayError",  # what replay_log and replay_csv raise, named here with them
    "ReplayResult",
    "ReplaySegment",
    "replay_csv",
    "replay_log",
]

#: called after each processed sample with the pipeline and what the sample took (s)
OnSample = Callable[[Any, float], None]


@dataclass
class ReplaySegment:
    """One stretch of samples the drive reported enabled: its times (s, drive clock) and result."""

    start_s: float
    end_s: float
    processed: int
    theta_hat: list[float]
    verdict: str


@dataclass
class ReplayResult:
    """A replay's outcome: its first segment's pipeline and estimates, counts and timing."""

    source: Path
    config: RunConfig
    pipeline: Any
    counts: ReplayCounts
    t: np.ndarray  # sample times (s, drive clock) of the processed samples
    theta_hat: np.ndarray  # (processed, k) after each processed sample
    wall_s: float
    #: every enabled stretch of the log, the first (``pipeline``, ``t``, ``theta_hat``) included
    segments: list[ReplaySegment] = field(default_factory=list)

    @property
    def samples_per_s(self) -> float:
        return self.counts.processed / self.wall_s if self.wall_s > 0 else math.inf


class _NoBus:
    """Stands in for the bus of a drive that only decodes recorded frames."""

    channel_info = "replay"


def replay_log(
    path: str | Path,
    config: RunConfig,
    *,
    window: tuple[float | None, float | None] = (None, None),
    on_error: OnError = "skip",
    on_sample: OnSample | None = None,
) -> ReplayResult:
    """Identify from a CAN log with the run config's drive and pipeline (``window``: s from the first frame)."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    counts = ReplayCounts()
    drive = drive_for(config, bus=_NoBus())  # type: ignore[arg-type]  # decodes only, never sends
    period = drive.sample_period
    begin, end = window
    first_stamp: float | None = None
    segments = _Segments(config)
    started = time.perf_counter()
    elapsed = 0.0
    for where, message in read_frames(path, counts, on_error):
        counts.frames += 1
        if message.is_error_frame:
            counts.error_frames += 1
            continue
        if message.is_remote_frame:
            counts.requests += 1
            continue
        stamp = float(message.timestamp)
        if first_stamp is None:
            first_stamp = stamp
        elapsed = stamp - first_stamp
        if end is not None and elapsed > end:
            break
        try:
            command = drive.input_value(message)
        except Exception as error:  # the driver's DecodeError, or cantools' own
            count_damaged(
                counts,
                on_error,
                where,
                f"command frame 0x{message.arbitration_id:X} does not decode ({error})",
            )
            continue
        if command is not None:
            counts.command_frames += 1
            if not math.isfinite(command):
                count_damaged(counts, on_error, where, f"non-finite command {command}")
                continue
            segments.sent(drive.wire_value(command), round(stamp, 6))
            continue
        if not drive.owns(message):
            counts.foreign_frames += 1
            continue
        rejected = drive._counts["rejected"]
        drive.ingest(message, stamp)
        if drive._counts["rejected"] != rejected:
            count_damaged(
                counts,
                on_error,
                where,
                f"frame 0x{message.arbitration_id:X} ({message.data.hex()}) does not decode for this drive",
            )
            continue
        for sample in drive.take_samples():
            if begin is None or elapsed >= begin:
                segments.take(sample, drive.enabled_sample(sample), period, counts, on_sample)
    flush = getattr(drive, "flush", None)  # a sample still waiting for its cycle's report
    if flush is not None:
        flush()
        for sample in drive.take_samples():
            if begin is None or elapsed >= begin:
                segments.take(sample, drive.enabled_sample(sample), period, counts, on_sample)
    segments.close()
    counts.lost_samples, counts.repeated_samples = drive._counts["lost"], drive._counts["repeated"]
    unusable = _unusable(path, config, counts, begin, elapsed)
    if unusable:
        raise ReplayError(unusable)
    wall = time.perf_counter() - started
    first = segments.first
    k = first.identification.observer.settings.parameter_count
    thetas = np.asarray(segments.thetas).reshape(-1, k)
    times = np.asarray(segments.times)
    return ReplayResult(path, config, first, counts, times, thetas, wall, segments.done)


class _Segments:
    """The enabled stretches of a log: the first feeds the result's pipeline, each later one a fresh
    pipeline of its own (a re-entry after the drive left its enabled state)."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self.first = build_pipeline(config)
        self.current: Any = self.first  # None between segments
        self.done: list[ReplaySegment] = []
        self.times: list[float] = []  # the first segment's processed samples
        self.thetas: list[np.ndarray] = []
        self._segment_times: list[float] = []
        #: (drive time, stamp) of the newest sample used since a command, s
        self._answered: tuple[float, float] | None = None

    def sent(self, u_wire: float, stamp: float) -> None:
        """A command frame at ``stamp`` s; it answers the newest sample used since the one before
        (as the live loop decides from the tick's newest sample), its latency from that sample's."""
        answered, self._answered = self._answered, None
        if self.current is not None:
            latency = None if answered is None else self.current.command_latency(stamp, *answered)
            self.current.sent(u_wire, latency)

    def take(
        self,
        sample: Any,
        enabled: bool,
        period: float,
        counts: ReplayCounts,
        on_sample: OnSample | None = None,
    ) -> None:
        counts.feedback_samples += 1
        before = time.perf_counter()
        if self.current is not None and self.current.started and not enabled:
            self.close()  # the drive left its enabled state: the run's samples end here
            return
        if self.current is None:
            if not enabled:
                return
            self.current = build_pipeline(self.config)
        use = self.current.take_sample(
            sample.sample_time,
            sample.position,
            sample.velocity,
            sample.counter,
            period,
            enabled,
            sample.applied_input,
        )
        if use == "not advanced":
            counts.non_positive_dt += 1
        if use not in ("started", "observed"):
            return
        self._answered = None if sample.stamp is None else (sample.sample_time, sample.stamp)
        self._segment_times.append(sample.sample_time)
        if self.current is self.first:
            counts.processed += 1
            if use == "observed" and sample.applied_input is not None:
                counts.drive_reported_input += 1
            self.times.append(sample.sample_time)
            self.thetas.append(self.first.identification.observer.theta_hat)
            if on_sample is not None:  # the dashboard draws the run's own (first) segment
                on_sample(self.first, time.perf_counter() - before)

    def close(self) -> None:
        """End the current segment (if it took samples)."""
        if self.current is not None and self._segment_times:
            ident = self.current.identification
            self.done.append(
                ReplaySegment(
                    float(self._segment_times[0]),
                    float(self._segment_times[-1]),
                    len(self._segment_times),
                    [float(v) for v in ident.observer.theta_hat],
                    str(ident.verdict),
                )
            )
        self.current, self._segment_times = None, []


def _unusable(
    path: Path,
    config: RunConfig,
    counts: ReplayCounts,
    begin: float | None = None,
    span_s: float = 0.0,
) -> str | None:
    """Why nothing can be identified from a log (one line), or None; ``begin``: the window's
    start, ``span_s``: s from the log's first frame to the last one read."""
    drive = config.drive
    who = f"drive {drive.name} ({drive.protocol}, node {drive.node_id})"
    if counts.frames == 0:
        if counts.damaged:
            first = f" (first: {counts.errors[0]})" if counts.errors else ""
            return f"{path}: no readable CAN frame, {counts.damaged} damaged line(s){first}"
        return f"{path}: empty: no CAN frame in it"
    if counts.feedback_samples == 0 and begin is not None and begin > span_s:
        return f"{path}: --from {begin:g} s is past the log's end ({span_s:.3g} s after its first frame)"
    if counts.command_frames == 0:
        return f"{path}: no command frame of {who}: the samples cannot be paired with an input"
    if counts.feedback_samples == 0:
        return f"{path}: no feedback sample of {who}"
    if counts.processed == 0:
        return f"{path}: no sample of {who} while it reported itself enabled"
    return None


CSV_COLUMNS = ("t", "u", "position")


def replay_csv(
    path: str | Path,
    config: RunConfig,
    *,
    window: tuple[float | None, float | None] = (None, None),
    on_error: OnError = "skip",
    on_sample: OnSample | None = None,
) -> ReplayResult:
    """Identify from a CSV of samples: ``t`` (s), ``u`` (held from this sample to the next, the
    drive's input unit), ``position`` (rad) and optionally ``velocity`` (rad/s), with a header row."""
    path = Path(path)
    counts = ReplayCounts()
    try:
        stream = path.open(newline="", encoding="utf-8", errors="replace")
    except OSError as error:
        raise ReplayError(f"{path}: cannot read ({error.strerror or error})") from None
    pipeline = build_pipeline(config)
    observer = pipeline.identification.observer
    begin, end = window
    times: list[float] = []
    thetas: list[np.ndarray] = []
    started = time.perf_counter()
    with stream:
        reader = csv.reader(stream)
        header = next(reader, None)
        columns = [c.strip().lower() for c in header] if header else []
        missing = [c for c in CSV_COLUMNS if c not in columns]
        if missing:
            raise ReplayError(
                f"{path}:1: header must name the columns t, u, position (and optionally velocity); missing {', '.join(missing)}"
            )
        index = {
            name: columns.index(name) for name in (*CSV_COLUMNS, "velocity") if name in columns
        }
        last_t: float | None = None
        held = 0.0
        for line, row in enumerate(reader, start=2):
            counts.frames += 1
            try:
                values = {name: float(row[i]) for name, i in index.items()}
            except (IndexError, ValueError) as error:
                count_damaged(
                    counts, on_error, f"{path}:{line}", f"unparsable row {row!r} ({error})"
                )
                continue
            bad = [name for name, v in values.items() if not math.isfinite(v)]
            if bad:
                count_damaged(counts, on_error, f"{path}:{line}", f"non-finite {', '.join(bad)}")
                continue
            t, position, velocity = (
                values["t"],
                values["position"],
                values.get("velocity", math.nan),
            )
            if begin is not None and t < begin:
                continue
            if end is not None and t > end:
                break
            if last_t is not None and t <= last_t:
                count_damaged(
                    counts,
                    on_error,
                    f"{path}:{line}",
                    f"t = {t} does not increase (previous {last_t})",
                )
                continue
            counts.feedback_samples += 1
            before = time.perf_counter()
            pipeline.sent(held)
            pipeline.observe(t, position, velocity, None if last_t is None else t - last_t)
            held = values["u"]
            last_t = t
            counts.processed += 1
            times.append(t)
            thetas.append(observer.theta_hat)
            if on_sample is not None:
                on_sample(pipeline, time.perf_counter() - before)
    wall = time.perf_counter() - started
    k = observer.settings.parameter_count
    return ReplayResult(
        path, config, pipeline, counts, np.asarray(times), np.asarray(thetas).reshape(-1, k), wall
    )
