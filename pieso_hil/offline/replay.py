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

import copy
import csv
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import can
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
    #: why the segment is one of its own: ``"start"`` (the log's first), ``"re-entry"`` (the drive
    #: left its enabled state and came back), ``"after a hole"`` (in the log, across which the
    #: drive's samples cannot be dated) or ``"after a restart"`` (the drive's sample counter
    #: started again)
    begins: str = "re-entry"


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
    #: the identified.yaml written of it (``verdict``: with the model check), once written
    identified: dict[str, Any] | None = None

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
    """Identify from a CAN log with the run config's drive and pipeline (``window``: s from the
    drive's first frame; other nodes' frames are counted, and their stamps are no clock of its)."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"{path}: no such file")
    counts = ReplayCounts()
    drive = drive_for(config, bus=_NoBus())  # type: ignore[arg-type]  # decodes only, never sends
    counts.lost_by = LOST_BY[drive.SAMPLE_DATING]
    counted = drive.SAMPLE_DATING == "drive counter"
    period = drive.sample_period
    begin, end = window
    first_stamp: float | None = None
    previous: float | None = None  # the stamp of the frame before
    previous_sent = False  # whether that frame was one the host sent
    last_frame: tuple[Any, ...] | None = None  # the drive's frame before, to tell a copy of it
    recent: deque[float] = deque(maxlen=64)  # the stamps of the frames before, newest last
    #: s the host's clock stepped by, taken off the stamps the drive is given (its counter ran on)
    offset = 0.0
    #: (where, s) of a step of the stamps the drive has not yet taken a sample across
    step: tuple[str, float] | None = None
    gaps = _Gaps(counts, period)
    uncounted = _UncountedSteps(counts)
    #: why the next sample begins a segment of its own, if it does (a counted drive's hole, its
    #: counter started again): see ReplaySegment.begins
    next_begins: str | None = None
    segments = _Segments(config)
    started = time.perf_counter()
    elapsed = 0.0

    def take(sample: Any, where: str) -> None:
        """One sample of the drive's, at ``where`` in the log."""
        nonlocal offset, elapsed, next_begins
        hole = uncounted.hole_before(sample)
        if hole or next_begins is not None:
            # what came between is unknown
            segments.close("after a hole" if hole or next_begins is None else next_begins)
            next_begins = None
            offset -= hole  # the stamps after it are the log's own again
            elapsed += hole
            if hole:  # the sample's stamps too (its sample time where they date it)
                changes: dict[str, float] = {"received_at": sample.received_at + hole}
                if sample.stamp is not None:
                    changes["stamp"] = round(sample.stamp + hole, 6)
                if drive.SAMPLE_DATING == "reception stamps":
                    changes["sample_time"] = sample.sample_time + hole
                sample = replace(sample, **changes)
        gaps.take(sample, where)
        if begin is None or elapsed >= begin:
            segments.take(sample, drive.enabled_sample(sample), period, counts, on_sample)
        elif segments.current is not None and not segments.current.started:
            segments.current.pass_sample(sample.counter)  # before the window: counts its period

    for where, message in read_frames(path, counts, on_error):
        counts.frames += 1
        if message.is_error_frame:
            counts.error_frames += 1
            continue
        if message.is_remote_frame:
            counts.requests += 1
            continue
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
        if command is None and not drive.owns(message):
            # another node's or protocol's frame: its stamps are no clock of this drive's
            counts.foreign_frames += 1
            continue
        stamp = float(message.timestamp)
        frame = (message.arbitration_id, message.is_extended_id, message.is_rx, message.data, stamp)
        if frame == last_frame:
            # the frame before recorded again (a logger listening twice, logs merged): the bus
            # carries no two frames of one id in a microsecond, and a command counted twice
            # would be held for no time, its share of the interval taken by the copy
            counts.duplicate_frames += 1
            continue
        last_frame = frame
        if first_stamp is None:
            first_stamp = stamp
        # A received frame recorded after a sent one may be stamped before it: the recorder
        # writes a sent frame when it is sent, the received ones when the loop reads them, up to
        # a tick later (a loop of several drives reads a drive's frames after it wrote another's
        # command). A step back so, of less than CLOCK_STEP_S, is the log's order, not the host's
        # clock (until 2026-12-24 taken for it: an ODrive's replay of a several-drive run came
        # out with b 6 % off); a step that shows first at a sent frame is judged there.
        in_order = (
            previous_sent
            and previous is not None
            and message.is_rx
            and -CLOCK_STEP_S <= stamp - previous < 0
        )
        if (
            previous is not None
            and not in_order
            and not -period <= stamp - previous <= CLOCK_STEP_S
        ):
            step = (where, stamp - previous)
            if not counted:
                # no counter to date the samples across it: the step is taken out here, the
                # interval across it taken as the one after the same frame a period before (the
                # traffic is cyclic); a jump forward may be a hole instead, which the first
                # sample after it tells
                spacing = _cyclic_spacing(recent, period)
                offset += step[1] - spacing
                uncounted.stepped(*step, spacing, stamp - offset)
                step = None
        previous, previous_sent = stamp, not message.is_rx
        recent.append(stamp)
        elapsed = stamp - offset - first_stamp
        if end is not None and elapsed > end:
            break
        if command is not None:
            counts.command_frames += 1
            if not math.isfinite(command):
                count_damaged(counts, on_error, where, f"non-finite command {command}")
                continue
            # the stamps without the steps taken out: the latencies as the live loop had them
            segments.sent(drive.wire_value(command), round(stamp - offset, 6))
            continue
        rejected, new = drive._counts["rejected"], drive._counts["new"]
        restarts = drive.counter_restarts
        taken = False
        if step is not None and step[1] > 0:
            # a jump forward: a counter that wraps (PME1R's every 2.56 s) fits a hole of many of
            # its wraps as well as the next sample, so the step is tried first
            judged = _forward_step(drive, message, stamp - offset - step[1], counts, step)
            taken = judged != "refused"
            if judged in ("step", "step or hole"):
                offset += step[1]
                elapsed -= step[1]
                if judged == "step or hole":
                    next_begins = "after a hole"
                step = None
        if not taken:
            # the frame's own stamp too (CiA 402 pairs its sets with the SYNCs by them, a sample
            # carries it for its latency): without the steps taken out, as every other stamp
            drive.ingest(_restamped(message, stamp - offset) if offset else message, stamp - offset)
        refused = drive._counts["rejected"] != rejected
        if refused and step is not None and step[1] < 0:
            # the drive's counter ran on where the stamps stepped back: the host's clock stepped
            # (the live loop times frames on the monotonic clock, which did not), so the drive is
            # given the stamps without the step
            unstepped = stamp - offset - step[1]
            drive.ingest(_restamped(message, unstepped), unstepped)
            refused = drive._counts["rejected"] != rejected + 1
            if not refused:
                offset += step[1]
                elapsed -= step[1]
                counts.clock_steps.append(_counted_step(*step, 0))
                step = None
        if refused:
            if not message.is_rx and not message.data:
                # the host's own request, recorded without its RTR flag (the service's recorder
                # copies sent frames so): the service's frame, not damage
                counts.requests += 1
                continue
            count_damaged(counts, on_error, where, _rejected(drive, message, step))
            continue
        if drive.counter_restarts != restarts:
            counts.counter_restarts.append(
                f"{where}: the drive's sample counter started again (a restart of the drive, or"
                " logs of two runs joined), taken up once its samples in a row told it from"
                " corrupted frames (those before, counted damaged or repeated); what follows is a"
                " segment of its own"
            )
            next_begins = "after a restart"
        if drive._counts["new"] != new:
            step = None  # the drive took a sample across it: a gap in the log, or no step at all
        for sample in drive.take_samples():
            take(sample, where)
    flush = getattr(drive, "flush", None)  # a sample still waiting for its cycle's report
    if flush is not None:
        flush()
        for sample in drive.take_samples():
            take(sample, "the log's end")
    segments.close()
    counts.lost_samples, counts.repeated_samples = drive._counts["lost"], drive._counts["repeated"]
    unusable = _unusable(path, config, counts, begin, elapsed, end) or gaps.period_mismatch(
        path, config
    )
    if unusable:
        raise ReplayError(unusable)
    wall = time.perf_counter() - started
    first = segments.first
    k = first.identification.observer.settings.parameter_count
    thetas = np.asarray(segments.thetas).reshape(-1, k)
    times = np.asarray(segments.times)
    return ReplayResult(path, config, first, counts, times, thetas, wall, segments.done)


#: s: a step of the stamps between two frames beyond this (or back by more than a sample period)
#: may be the host's clock stepping, as :mod:`pieso_hil.core.sample_dating` takes one over 1 s
CLOCK_STEP_S = 1.0


#: what tells a sample lost, by what dates a drive's samples (``Drive.SAMPLE_DATING``)
LOST_BY = {
    "drive counter": "the drive's counter",
    "reception stamps": "due at the drive's period against those received: it has no counter",
    "host sync count": "the host's SYNCs left unanswered",
}

#: rad: how far a sample's position may be from the one its neighbour's velocity gives across a
#: host clock step, beyond the velocity's own change over the interval (a count of a 12-bit encoder
#: is 1.5e-3 rad; ODrive's estimates are a PLL's, smoother than a count)
STEP_POSITION_TOLERANCE_RAD = 2e-3


def _restamped(message: can.Message, stamp: float) -> can.Message:
    """A copy of ``message`` stamped ``stamp`` (s)."""
    copied = copy.copy(message)
    copied.timestamp = stamp
    return copied


def _forward_step(
    drive: Any,
    message: can.Message,
    stepped_out: float,
    counts: ReplayCounts,
    step: tuple[str, float],
) -> Literal["step", "step or hole", "undecided", "refused"]:
    """``message`` (a frame of a drive with a sample counter, after the stamps jumped forward by
    ``step``) ingested at ``stepped_out``, the stamp without the jump, and what its counter says.

    ``"step"``: it ran on by one sample, a host clock step. ``"step or hole"``: by a few, a step
    with samples lost or a hole as long as a whole number of the counter's wraps and those few
    (the run's samples end there). ``"undecided"``: the frame is no sample (a heartbeat), ingested;
    the next sample decides. ``"refused"``: the drive refused it or found it repeated, and its
    counts are put back, for the caller to ingest it at its own stamp (a hole).
    """
    before = dict(drive._counts)
    drive.ingest(message, stepped_out)
    after = drive._counts
    if after["new"] > before["new"]:
        lost = after["lost"] - before["lost"]
        counts.clock_steps.append(_counted_step(*step, lost))
        return "step or hole" if lost else "step"
    if after["rejected"] == before["rejected"] and after["repeated"] == before["repeated"]:
        return "undecided"
    drive._counts.update(before)
    return "refused"


def _counted_step(where: str, jump: float, lost: int) -> str:
    """The summary's line for a step of the stamps that a drive's sample counter took out."""
    head = f"{where}: bus timestamps jump by {jump:.1f} s"
    if not lost:
        return f"{head} and the drive's sample counter runs on: a host clock step, taken out"
    return (
        f"{head} and the drive's sample counter runs on by {lost + 1}: a host clock step with"
        f" {lost} samples lost, or a hole whose length a wrapping counter cannot tell: taken out,"
        " and the run's samples end there (what follows is a segment of its own)"
    )


def _cyclic_spacing(stamps: deque[float], period: float) -> float:
    """s from the newest of ``stamps`` to the frame that followed it a period before: the interval
    across a step of the stamps after it, in cyclic traffic (0 with too short a history)."""
    newest = stamps[-1]
    best, spacing = period / 2, 0.0
    for index in range(len(stamps) - 1):
        miss = abs(newest - period - stamps[index])
        if miss < best:
            best, spacing = miss, stamps[index + 1] - stamps[index]
    return min(period, max(0.0, spacing))


class _UncountedSteps:
    """Steps of the stamps of a drive whose samples carry no counter of its own (ODrive's are
    dated by their reception, CiA 402's numbered by the host's SYNCs in log order, which a hole
    in the log does not show), taken out where they occur. Back: a host clock step (a log's
    frames are in the order they came). Forward: a clock step if the first sample after it moved
    from the sample before as one interval at their velocity does; otherwise a hole in the log,
    across which nothing can be known: the run's samples end there and what follows is a segment
    of its own."""

    def __init__(self, counts: ReplayCounts) -> None:
        self.counts = counts
        self._last: Any = None  # the newest sample the drive gave
        #: (where, s jumped, s taken across, the reception time (stamps without the jump) from which
        #: samples are after it)
        self._jump: tuple[str, float, float, float] | None = None

    def stepped(self, where: str, jump: float, spacing: float, after: float) -> None:
        taken = (
            f"taken out (the interval across it taken as {spacing * 1e3:.1f} ms, as after the same"
            " frame a period before)"
        )
        if jump < 0:
            self.counts.clock_steps.append(
                f"{where}: bus timestamps step back by {-jump:.1f} s: a host clock step, {taken}"
            )
        else:
            self._jump = (where, jump, spacing, after - 1e-9)

    def hole_before(self, sample: Any) -> float:
        """0.0, or the s of a hole in the log that ``sample`` is the first after: the interval the
        stamps' jump was taken out by, to be put back (the run's samples end at the hole)."""
        last, self._last = self._last, sample
        if self._jump is None or sample.received_at < self._jump[3]:
            return 0.0
        where, jump, spacing, _ = self._jump
        self._jump = None
        head = f"{where}: bus timestamps jump by {jump:.1f} s and the drive has no sample counter"
        if last is None:
            self.counts.clock_steps.append(f"{head}; before its first sample: taken out")
            return 0.0
        interval = sample.sample_time - last.sample_time
        moved = sample.position - last.position
        expected = 0.5 * (sample.velocity + last.velocity) * interval
        slack = STEP_POSITION_TOLERANCE_RAD + 0.5 * abs(sample.velocity - last.velocity) * interval
        motion = (
            f"the position moved {moved:.4g} rad across it, one interval at its velocity"
            f" {expected:.4g} rad"
        )
        if abs(moved - expected) <= slack:
            self.counts.clock_steps.append(f"{head}; {motion}: a host clock step, taken out")
            return 0.0
        self.counts.clock_steps.append(
            f"{head}; {motion}: a hole in the log, across which nothing can be known: the run's"
            " samples end there (what follows is a segment of its own)"
        )
        return jump - spacing


def _rejected(drive: Any, message: can.Message, step: tuple[str, float] | None) -> str:
    """Why the drive rejected a frame of its own ids (one line): it does not decode, or it decodes
    but cannot be the next sample (its counter or position), and the step of the stamps before it."""
    frame = f"frame 0x{message.arbitration_id:X} ({message.data.hex()})"
    codec = getattr(drive, "codec", None)
    try:
        if codec is not None:
            codec.decode(message)
    except Exception as error:  # the driver's DecodeError, or cantools' own
        return f"{frame} does not decode for this drive ({error})"
    reason = f"{frame} decodes but the drive rejects it: its counter or position cannot follow the sample before"
    if step is not None:
        reason += f" (the bus timestamps jump by {step[1]:.1f} s at {step[0]})"
    return reason


class _Gaps:
    """The largest gap between the drive's consecutive samples (its counter), and where it ends;
    and the bus stamps' spacing of the samples against the drive's period."""

    def __init__(self, counts: ReplayCounts, period: float) -> None:
        self.counts = counts
        self.period = period
        self._last: Any = None
        #: per pair of consecutive samples, the stamps' interval over the drive's (its counter's
        #: or SYNCs' periods): 1 where the config's period is the log's
        self.spacing: list[float] = []

    def take(self, sample: Any, where: str) -> None:
        last, self._last = self._last, sample
        if last is None:
            return
        gap = sample.sample_time - last.sample_time
        if gap > max(self.counts.largest_gap_s, 1.5 * self.period):
            self.counts.largest_gap_s, self.counts.largest_gap_at = gap, where
        if gap > 0:
            self.spacing.append((sample.received_at - last.received_at) / gap)

    def period_mismatch(self, path: Path, config: RunConfig) -> str | None:
        """Why the config's sample period is not the log's (one line), or None: the drive's
        samples, by the bus stamps, are further apart or closer than its counter (or the host's
        SYNCs) times the period say, which would scale every interval, and so ``b`` and ``d``, by
        that factor, silently (a 100 Hz log replayed with 50 Hz's period: b 6.9 for 24.6)."""
        if len(self.spacing) < MIN_SPACING_SAMPLES:
            return None
        ratio = float(np.median(self.spacing))
        if ratio <= 0 or 1 / PERIOD_TOLERANCE <= ratio <= PERIOD_TOLERANCE:
            return None  # a log without stamps (all alike) tells nothing
        apart = ratio * self.period
        return (
            f"{path}: the drive's samples are {apart * 1e3:.4g} ms apart by the bus timestamps"
            f" (the median of {len(self.spacing)}), but drive.sample_period_s is"
            f" {self.period * 1e3:.4g} ms: the config is not this log's drive (every interval"
            f" would be off by a factor {ratio:.3g}); give the drive's period (--set"
            f" drive.sample_period_s={apart:.4g})"
        )


#: the bus stamps' median spacing of the samples may differ from the config's period by this
#: factor either way (a drive's crystal is off by far less; a wrong period by 2 or more)
PERIOD_TOLERANCE = 1.25
#: consecutive sample pairs needed before the stamps' spacing is judged
MIN_SPACING_SAMPLES = 20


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
        self._begins = "start"  # the current segment's: see ReplaySegment.begins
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
            sample.stamp,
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

    def close(self, next_begins: str = "re-entry") -> None:
        """End the current segment (if it took samples); the next, if any, ``next_begins``."""
        begins, self._begins = self._begins, next_begins
        if self.current is not None and self._segment_times:
            ident = self.current.identification
            self.done.append(
                ReplaySegment(
                    float(self._segment_times[0]),
                    float(self._segment_times[-1]),
                    len(self._segment_times),
                    [float(v) for v in ident.observer.theta_hat],
                    str(ident.verdict),
                    begins,
                )
            )
        self.current, self._segment_times = None, []


def _unusable(
    path: Path,
    config: RunConfig,
    counts: ReplayCounts,
    begin: float | None = None,
    span_s: float = 0.0,
    end: float | None = None,
) -> str | None:
    """Why nothing can be identified from a log (one line), or None; ``begin``, ``end``: the
    window, ``span_s``: s from the log's first frame to the last one read."""
    drive = config.drive
    who = f"drive {drive.name} ({drive.protocol}, node {drive.node_id})"
    if counts.frames == 0:
        if counts.damaged:
            first = f" (first: {counts.errors[0]})" if counts.errors else ""
            return f"{path}: no readable CAN frame, {counts.damaged} damaged line(s){first}"
        return f"{path}: empty: no CAN frame in it"
    if counts.feedback_samples == 0 and begin is not None and begin > span_s:
        return f"{path}: --from {begin:g} s is past the log's end ({span_s:.3g} s after its first frame)"
    if end is not None and (counts.command_frames == 0 or counts.feedback_samples == 0):
        shown = ("" if begin is None else f"--from {begin:g} ") + f"--to {end:g}"
        return f"{path}: the window {shown} s holds no command frame or no feedback sample of {who}"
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
                pipeline.sent(held)  # the row's period found it: an input delay pairs with it
                pipeline.pass_sample()
                held = values["u"]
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
