"""One identification pipeline for the live loop, simulated time and replay.

:class:`Identification` takes each new sample with the input that was held over the interval it
ends: observer step, excitation measure, convergence verdict and a window of recent samples for
validation. :class:`Pipeline` adds the excitation and the hard command bound for runs that drive
the plant. Neither knows of CAN, clocks or files: the caller passes sample times and intervals.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from pieso_hil.core.amplitude import AmplitudeSearch
from pieso_hil.core.confidence import Confidence, Estimate, Intervals
from pieso_hil.core.delay import DelaySearch
from pieso_hil.core.excitation import Excitation
from pieso_hil.core.identification import ConvergenceMonitor, ExcitationMonitor, Verdict
from pieso_hil.core.observer import PIESO
from pieso_hil.core.sample_dating import SampleDating
from pieso_hil.core.validation import validate_model

#: What :meth:`Pipeline.take_sample` did with a sample.
SampleUse = Literal["started", "observed", "waiting", "not advanced"]

__all__ = ["Identification", "ObserverStep", "Pipeline", "Snapshot", "TickRecord"]


@dataclass(frozen=True)
class Snapshot:
    """What the sinks see of one processed sample (units: s, rad, rad/s, the drive's input unit)."""

    t: float
    position: float
    velocity: float
    x_hat: tuple[float, ...]
    total_disturbance: float
    theta_hat: tuple[float, ...]
    command: float
    pe_rate: float
    verdict: Verdict
    adapting: bool
    intervals: Intervals | None = None  # the last confidence fit (its verdict is ``verdict``)


@dataclass(frozen=True)
class ObserverStep:
    """A sample for the observer: ``position`` (rad) at drive time ``t`` (s) ends ``dt`` s held at
    ``u_held``; ``counter`` the drive's, ``gaps`` the observer's gap count before the step;
    ``input_step``: the command before the interval's less the one it held (the latency term's)."""

    t: float
    position: float
    velocity: float
    dt: float
    u_held: float
    counter: int
    gaps: int
    input_step: float = 0.0


@dataclass(frozen=True)
class TickRecord:
    """What every sink is offered once per tick of the live loop (after the command went out)."""

    tick: int
    loop_time_s: float  # tick * period, s since the loop started
    lateness_s: float  # of this tick's wake-up, s
    snapshot: Snapshot
    #: the record that carries the loop's own figures this tick (lateness, the compute of the
    #: tick before): one drive's of a run's several, so they are logged once, not once a drive
    of_loop: bool = True


class _Window:
    """The last ``capacity`` samples as numpy rows, oldest first on read; no growth."""

    def __init__(self, capacity: int, width: int) -> None:
        self._rows = np.zeros((capacity, width))
        self._next = 0
        self._count = 0

    def append(self, row: Sequence[float]) -> None:
        self._rows[self._next] = row
        self._next = (self._next + 1) % len(self._rows)
        self._count = min(self._count + 1, len(self._rows))

    def read(self) -> np.ndarray:
        if self._count < len(self._rows):
            return self._rows[: self._count].copy()
        return np.roll(self._rows, -self._next, axis=0)


class Identification:
    """Observer and evidence for one drive, fed sample by sample."""

    def __init__(
        self,
        observer: PIESO,
        excitation_monitor: ExcitationMonitor,
        convergence: ConvergenceMonitor,
        sample_period_s: float,
        validation_window_s: float = 20.0,
        history_s: float = 0.0,
        confidence: Confidence | None = None,
    ) -> None:
        self.observer = observer
        self.excitation_monitor = excitation_monitor
        self.convergence = convergence
        self.confidence = confidence
        if confidence is not None and confidence.input_gain is None:
            confidence.input_gain = self.input_gain  # the latency term's scale, at each fit
        order = observer.settings.order
        # rows: t, u_held, position, velocity, x_hat (order), delta_hat, theta_hat (the model check's)
        # validation reads the last validation_window_s of it; the model check all of history_s
        self.sample_period_s = sample_period_s
        self._validation_rows = max(3, int(math.ceil(validation_window_s / sample_period_s)) + 1)
        capacity = max(self._validation_rows, int(math.ceil(history_s / sample_period_s)) + 1)
        self._window = _Window(capacity, 5 + order + observer.settings.parameter_count)
        self.samples = 0
        self.t: float | None = None
        self.last_velocity = 0.0
        self._last_position: float | None = None  # rad, the sample before, for the evidence's rows
        self.pe_rate = 0.0  # 1/s, the excitation measure as last computed
        self.delay_search: DelaySearch | None = None  # the Pipeline's, when its input delay is auto
        self.amplitude_search: AmplitudeSearch | None = None  # the Pipeline's, amplitude: auto

    def input_gain(self) -> float:
        """The acceleration per unit input as identified so far (the observer's, whichever it is)."""
        return self.observer.input_gain()

    def update(
        self,
        t: float,
        position: float,
        velocity: float,
        dt: float,
        u_held: float,
        input_step: float = 0.0,
    ) -> None:
        """Take the sample at drive time ``t`` (s) that ends an interval of ``dt`` s held at
        ``u_held`` (``input_step``: see :class:`ObserverStep`)."""
        gaps = self.observer.gaps
        self.observer.step(position, u_held, dt)
        self.stepped(t, position, velocity, dt, u_held, gaps, input_step)

    def stepped(
        self,
        t: float,
        position: float,
        velocity: float,
        dt: float,
        u_held: float,
        gaps: int,
        input_step: float = 0.0,
    ) -> None:
        """The rest of :meth:`update` once the observer took the sample (``gaps``: its count before)."""
        observer = self.observer
        # a gap (an interval the observer predicted in sub-steps) adapted nothing: it adds no excitation
        used = observer.gaps == gaps
        self.excitation_monitor.update(observer.regressor_row, dt, None if used else 0.0)
        if self.confidence is not None:
            psi, delta_hat = observer.regressor_row, observer.total_disturbance
            interval = (
                None
                if self._last_position is None
                else observer.interval_evidence(self._last_position, position, u_held, dt)
            )
            self.confidence.update(
                observer.t, psi, observer._theta, delta_hat, dt, used, interval, input_step
            )
        self._last_position = position
        self.samples += 1
        self.t = t
        self.last_velocity = velocity
        if self.samples % 10 == 0:  # an eigenvalue problem: at a tenth of the sample rate
            self.pe_rate = self.excitation_monitor.rate
        self.convergence.update(observer.t, observer._theta, self.pe_rate)
        self._window.append((t, u_held, position, velocity, *observer._z, *observer._theta))

    @property
    def estimate_source(self) -> Estimate:
        """Which estimate :attr:`reported_theta` is: "low_band_fit" (``estimate: low_band_fit``,
        once the window has a fit) or "observer"."""
        fit = None if self.confidence is None else self.confidence.intervals
        return "observer" if fit is None else fit.estimate

    @property
    def reported_theta(self) -> np.ndarray:
        """The identified parameters (a copy): the estimate :attr:`estimate_source` names."""
        if self.estimate_source == "low_band_fit":
            assert self.confidence is not None and self.confidence.intervals is not None
            return np.array(self.confidence.intervals.value, dtype=float)
        return self.observer.theta_hat

    @property
    def verdict(self) -> str:
        """The verdict: the confidence intervals', or without them the estimates' spread's; never
        "converged" while the input delay is being searched."""
        verdict = (
            self.confidence.verdict if self.confidence is not None else self.convergence.verdict
        )
        if verdict == "converged" and self.delay_undecided:
            # the estimates pair the samples with a delay not yet found: not a result to trust
            return "insufficient excitation"
        return verdict

    @property
    def delay_undecided(self) -> bool:
        """True while ``input_delay_ticks: auto`` has not found the delay (the input's steps have
        not yet told the delays apart: :mod:`pieso_hil.core.delay`)."""
        return self.delay_search is not None and self.delay_search.found is None

    @property
    def converged_since(self) -> float | None:
        if self.delay_undecided:
            return None
        source = self.confidence if self.confidence is not None else self.convergence
        return source.converged_since

    def prepare(self, dt: float) -> None:
        """Compute now what the first sample of ``dt`` s would (the sampled models): a loop
        serving many drives then starts without a long first tick."""
        observers = [self.observer]
        if self.delay_search is not None:
            observers += list(self.delay_search.observers)
        for observer in observers:
            observer.model(dt)
        if self.confidence is not None:
            self.confidence.prepare(dt)

    def start(self, t: float, position: float, velocity: float) -> None:
        """The first sample: it sets the clock and the state estimate, the observer takes no step."""
        self.t = t
        self.last_velocity = velocity
        self._window.append((t, 0.0, position, velocity, *self.observer._z, *self.observer._theta))

    def window_rows(self) -> np.ndarray:
        """The recent samples, oldest first: t, u_held, position, velocity, x_hat..., delta_hat, theta_hat..."""
        return self._window.read()

    def validation(
        self, regressor: Callable[[float, ArrayLike, float], Sequence[float]]
    ) -> dict[str, Any]:
        """Fit of the identified model over the recent window (paper, Fig. 12)."""
        rows = self._window.read()[-self._validation_rows :]
        order = self.observer.settings.order
        if len(rows) < 3:
            return {
                "samples": int(len(rows)),
                "velocity_fit_percent": None,
                "position_fit_percent": None,
            }
        t, u_held, position, velocity = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]
        x0 = rows[0, 4 : 4 + order].copy()
        x0[0] = position[0]
        if order >= 2:
            x0[1] = velocity[0]
        # the observer's clock starts at 0 where the drive's does not
        offset = self.observer.t - float(t[-1])
        result = validate_model(
            regressor,
            order,
            self.observer.settings.input_gain,
            self.reported_theta,
            t + offset,
            u_held,
            position,
            velocity,
            x0,
        )
        return result

    def snapshot(self, command: float) -> Snapshot:
        observer = self.observer
        return Snapshot(
            t=float(self.t or 0.0),
            position=float(
                self._window._rows[(self._window._next - 1) % len(self._window._rows), 2]
            ),
            velocity=self.last_velocity,
            x_hat=tuple(float(v) for v in observer._z[: observer.settings.order]),
            total_disturbance=observer.total_disturbance,
            theta_hat=tuple(float(v) for v in observer._theta),
            command=command,
            pe_rate=self.pe_rate,
            verdict=self.verdict,  # type: ignore[arg-type]
            adapting=observer.adapting,
            intervals=None if self.confidence is None else self.confidence.intervals,
        )


class Pipeline:
    """Identification plus the excitation that drives the plant, with a hard bound on the command.

    ``observe`` takes each new sample with the input the drive held over its interval (the last
    command sent, or with an input delay of L periods the newest when the sample L periods before
    it came); ``decide`` computes
    the next command; ``sent`` records what went on the wire.
    The live loop observes every sample a tick drains and decides once per tick.
    """

    def __init__(
        self,
        identification: Identification,
        excitation: Excitation,
        command_limit: float,
        input_delay_ticks: int = 0,
        delay_search: DelaySearch | None = None,
        amplitude_search: AmplitudeSearch | None = None,
        applied_at_sample: bool = False,
    ) -> None:
        if not command_limit >= 0 or not math.isfinite(command_limit):
            raise ValueError(f"command limit must be a finite number >= 0, got {command_limit}")
        if input_delay_ticks < 0:
            raise ValueError(f"input delay must be >= 0 ticks, got {input_delay_ticks}")
        self.identification = identification
        self.excitation = excitation
        self.command_limit = float(command_limit)
        self.command = 0.0  # the command on the wire: the newest sent
        # What each sample period found sent, newest last, as (the newest command, the newest at
        # the period before, s after the sample before that the newest went out, the periods it
        # holds for: 1, or a run held throughout after a sample's first period): a sample that
        # reaches the host input_delay_ticks periods late ends an interval over which the drive
        # held what the sample that many periods before it found. One entry per period of the
        # drive's counter, not per command sent nor per sample taken: a tick without a new sample
        # sends its command again, a late tick takes two samples before it sends one, a lost
        # sample's period found what the next one's did (until 2026-12-25 a resend or a late tick
        # shifted the pairing by one: a command's latency blend and step were lost, or counted
        # twice). Samples not taken (before the drive is enabled, before a replay's window) count
        # their periods too (pass_sample).
        self._newest_command = 0.0
        self._newest_latency_s = 0.0  # after the sample it answers, the newest went out
        self._newest_at_sample = 0.0  # the newest command when the last sample was taken
        self._sent_since_sample = False
        self.input_delay_ticks = input_delay_ticks
        #: a drive's applied input is its value as it sampled (``Drive.APPLIED_INPUT_AT_SAMPLE``):
        #: the interval held the one before for the command's latency (the latency term's step)
        self.applied_at_sample = applied_at_sample
        self._applied_before: float | None = None  # the applied input of the sample before
        # input_delay_ticks: auto (pieso_hil.core.delay): every candidate's commands, then the winner's
        self.delay_search = identification.delay_search = delay_search
        most = max(input_delay_ticks, delay_search.max_ticks if delay_search else 0) + 1
        # a sample adds at most two entries: the delay's periods and the interval's own are kept
        self._at_samples: deque[tuple[float, float, float, int]] = deque(maxlen=2 * most + 2)
        self._search_periods = most  # the periods the search's candidates look back over
        # when each sample a command answers was taken: its frame's stamp less the frame's delay
        self.sample_dating = SampleDating()
        #: (drive time, stamp, dated host time) of the newest sample dated, s
        self._dated: tuple[float, float, float] | None = None
        # excitation.amplitude: auto (pieso_hil.core.amplitude): sets the excitation's amplitude
        self.amplitude_search = identification.amplitude_search = amplitude_search
        self._excited_s = 0.0  # s the excitation has run (the amplitude search's clock)
        self._excited_until: float | None = None  # the run's time at the last excited decision
        self.paused = False  # excitation held at zero (remote control's start)
        self.resting = False  # excitation held at zero by a schedule (several drives, round robin)
        self._t0: float | None = None
        self._last_counter: int | None = None  # the drive's counter of the newest sample passed

    @property
    def started(self) -> bool:
        return self._t0 is not None

    def observe(
        self,
        t: float,
        position: float,
        velocity: float,
        dt: float | None,
        applied: float | None = None,
        periods: int = 1,
    ) -> None:
        """Take a new sample at drive time ``t`` (s); ``dt`` None (or the first call) starts it.

        ``applied``: the input the drive reports it applied over the interval (after its own
        limiting); the observer's input then, instead of the command held. ``periods``: the
        drive's sample periods since the sample before (a source without a counter, a CSV's
        rows: one each, whatever its time stamps' jitter)."""
        if self._t0 is None or dt is None:
            self._t0 = t
            self._take_commands(periods)
            self.identification.start(t, position, velocity)
        else:
            u, step = self._interval_input(applied, dt, periods)
            self.identification.update(t, position, velocity, dt, u, step)
            self._after_observe(position, dt)

    def _after_observe(self, position: float, dt: float) -> None:
        search = self.delay_search
        if search is not None and search.found is None:
            found = search.update(position, self._commands_by_period(), dt)
            if found is not None:
                self._adopt_delay(found)

    def _adopt_delay(self, ticks: int) -> None:
        """The search decided: go on with its observer for ``ticks`` (it saw every sample so far)."""
        assert self.delay_search is not None
        self.identification.observer = self.delay_search.observers[ticks]
        confidence = self.identification.confidence
        if confidence is not None:
            # its filters hold the losing observer's signals: the intervals start from the winner's
            self.identification.confidence = confidence.fresh()
        self.input_delay_ticks = ticks

    def take_sample(
        self,
        t: float,
        position: float,
        velocity: float,
        counter: int,
        sample_period_s: float,
        enabled: bool = True,
        applied: float | None = None,
        stamp: float | None = None,
    ) -> SampleUse:
        """Observe a drive's sample numbered ``counter`` (its extended sample counter) at drive time ``t``.

        The run starts at the first ``enabled`` sample; after it the interval is the counter's
        advance times ``sample_period_s`` (exact: the drive samples on its own clock, and each
        distinct advance is one cached observer model). ``applied``: see :meth:`observe`;
        ``stamp``: its frame's bus stamp (s), which dates it (:meth:`command_latency`). Returns
        what became of the sample.
        """
        taken = self.begin_sample(
            t, position, velocity, counter, sample_period_s, enabled, applied, stamp
        )
        if isinstance(taken, str):
            return taken
        self.identification.observer.step(taken.position, taken.u_held, taken.dt)
        return self.end_sample(taken)

    def begin_sample(
        self,
        t: float,
        position: float,
        velocity: float,
        counter: int,
        sample_period_s: float,
        enabled: bool = True,
        applied: float | None = None,
        stamp: float | None = None,
    ) -> SampleUse | ObserverStep:
        """:meth:`take_sample` up to the observer's step: what became of the sample, or the step
        to take (then :meth:`end_sample`); an observer bank takes several axes' steps at once."""
        if self._t0 is None:
            if not enabled:
                self.pass_sample(counter)
                return "waiting"
            self.observe(t, position, velocity, None, periods=self._periods_to(counter))
            self._applied_before = applied
            self._last_counter = counter
            self._date(t, stamp)
            return "started"
        last = self._last_counter
        assert last is not None  # set by the first sample
        dt = (counter - last) * sample_period_s
        if dt <= 0:
            return "not advanced"
        self._date(t, stamp)
        u, step = self._interval_input(applied, dt, counter - last)
        return ObserverStep(
            t, position, velocity, dt, u, counter, self.identification.observer.gaps, step
        )

    def end_sample(self, step: ObserverStep) -> SampleUse:
        """The rest of :meth:`take_sample` once the observer took ``step``."""
        self.identification.stepped(
            step.t, step.position, step.velocity, step.dt, step.u_held, step.gaps, step.input_step
        )
        self._after_observe(step.position, step.dt)
        self._last_counter = step.counter
        return "observed"

    def decide(self, t: float, position: float, velocity: float) -> float:
        """The next command (bounded, finite) for the newest sample; not yet sent."""
        elapsed = 0.0 if self._t0 is None else t - self._t0
        if self.paused or self.resting:
            u = 0.0
            self._excited_until = None
        else:
            search, excitation = self.amplitude_search, self.excitation
            if search is not None:
                # the search's clock runs only while it excites (not paused, not resting)
                if self._excited_until is not None:
                    self._excited_s += elapsed - self._excited_until
                self._excited_until = elapsed
                amplitude = search.update(
                    self._excited_s, self.identification.pe_rate, excitation.guard_activations
                )
                if amplitude != excitation.settings.amplitude:
                    excitation.settings = replace(excitation.settings, amplitude=amplitude)
            u = excitation.next(elapsed, position, velocity, self.input_sign)
        if not math.isfinite(u):
            u = 0.0
        return min(self.command_limit, max(-self.command_limit, u))

    def input_sign(self) -> float:
        """The sign of the acceleration a positive input gives, as identified so far (0 while
        it is none): the observer's input gain plus ``theta_hat``'s share of the regressor's
        response to ``u`` = +1 against -1, at the current state estimate."""
        gain = self.identification.observer.input_gain()
        return 0.0 if gain == 0.0 or not math.isfinite(gain) else math.copysign(1.0, gain)

    def change_excitation(self, changes: dict[str, Any]) -> None:
        """Change the excitation's settings (validated by the caller); an amplitude set this way
        ends an automatic search, which keeps it."""
        self.excitation.settings = replace(self.excitation.settings, **changes)
        if "amplitude" in changes and self.amplitude_search is not None:
            self.amplitude_search.hold(self._excited_s, float(changes["amplitude"]))

    @property
    def held(self) -> float:
        """The input the drive held over the interval the next sample ends, on average (the
        drive's unit).

        The newest command sent, or with an input delay of L periods the newest when the sample L
        periods before it came (zero, what activation left, before the first); for the share of
        the interval before that command reached the drive, the one newest at the sample before."""
        return _held_and_step(
            [*self._at_samples, (*self._found_now(), 1)],
            self.input_delay_ticks,
            1,
            self.identification.sample_period_s,
        )[0]

    def _found_now(self) -> tuple[float, float, float]:
        """What a sample taken now finds sent (see ``_at_samples``)."""
        if not self._sent_since_sample:  # it holds over the whole interval
            return self._newest_command, self._newest_command, 0.0
        return self._newest_command, self._newest_at_sample, self._newest_latency_s

    def pass_sample(self, counter: int | None = None) -> None:
        """A sample not taken (before the drive is enabled, before a replay's window): its period
        found what was sent, so an input delay pairs the first samples taken with those commands.
        ``counter``: the drive's (None: one period since the sample before)."""
        self._take_commands(1 if counter is None else self._periods_to(counter))
        if counter is not None:
            self._last_counter = counter

    def _periods_to(self, counter: int) -> int:
        """The drive's sample periods from the newest sample passed to ``counter`` (1: none)."""
        last = self._last_counter
        return 1 if last is None else max(1, counter - last)

    def _commands_by_period(self) -> list[float]:
        """The newest command each of the last periods found, oldest first (the search's)."""
        newest_first: list[float] = []
        for u, _, _, count in reversed(self._at_samples):
            newest_first += [u] * min(count, self._search_periods - len(newest_first))
            if len(newest_first) == self._search_periods:
                break
        return newest_first[::-1]

    def _take_commands(self, periods: int) -> None:
        """A sample is taken ``periods`` periods after the one before: the first found what was
        sent, the others (lost samples' and its own) the same, held throughout."""
        found = self._found_now()
        u = found[0]
        self._at_samples.append((*found, 1))
        if periods > 1:
            self._at_samples.append((u, u, 0.0, periods - 1))
        self._newest_at_sample = u
        self._sent_since_sample = False

    def _interval_input(
        self, applied: float | None, dt: float, periods: int
    ) -> tuple[float, float]:
        """The input over the interval of ``dt`` s (``periods`` sample periods) the new sample ends
        and the steps in it (the latency term's, :class:`ObserverStep`): the commands sent, or the
        drive's applied input."""
        self._take_commands(periods)
        if applied is None:
            return _held_and_step(self._at_samples, self.input_delay_ticks, periods, dt)
        before, self._applied_before = self._applied_before, applied
        if not self.applied_at_sample or before is None:
            return applied, 0.0  # held over the whole interval (or no sample before it)
        # not blended by the bus stamps' latency, as a command is: when the drive's report was
        # taken against the command's arrival is not on the bus (other hosts' logs stamp it
        # anyhow); the latency term bounds the whole of it (docs/confidence.md)
        return applied, before - applied

    def _date(self, sample_time: float, stamp: float | None) -> None:
        # every sample the pipeline uses is dated, in the order it used them: a live run and the
        # replay of its log then date alike, whichever samples the commands answered (a live run
        # takes the samples its drives sent while enabling in its first tick, where the log has
        # the enabling's zero commands between them)
        if stamp is not None:
            self._dated = (sample_time, stamp, self.sample_dating.date(sample_time, stamp))

    def command_latency(self, sent_stamp: float, sample_time: float, sample_stamp: float) -> float:
        """s from when the sample a command answers was taken to the command's frame (both bus
        stamps, s; ``sample_time``: the sample's drive time, s): the frame's own delay after the
        sample, above its least over the samples used (:mod:`pieso_hil.core.sample_dating`),
        counts in the latency."""
        dated = self._dated
        if dated is None or dated[:2] != (sample_time, sample_stamp):
            self._date(sample_time, sample_stamp)  # one not passed to take_sample with its stamp
            dated = self._dated
        assert dated is not None
        return sent_stamp - dated[2]

    def sent(self, u_wire: float, latency_s: float | None = None) -> None:
        """A command went on the wire (as the wire carries it); the drive holds it from now.

        ``latency_s``: how long after the sample it answers (both as the bus stamped them) it went
        out; None: at once. Until it arrives the drive holds the command before it, so a late
        command's first interval is observed with the average of the two."""
        self.command = u_wire
        if self._sent_since_sample and u_wire == self._newest_command:
            return  # sent again, no sample between: the drive holds it since its first sending
        late = 0.0 if latency_s is None or not math.isfinite(latency_s) else latency_s
        self._newest_command, self._newest_latency_s = u_wire, late
        self._sent_since_sample = True

    def on_sample(self, t: float, position: float, velocity: float, dt: float | None) -> float:
        """Observe, decide and (as in simulated time) send at once; returns the command."""
        self.observe(t, position, velocity, dt)
        u = self.decide(t, position, velocity)
        self.sent(u)
        return u


def _held_and_step(
    at_samples: Sequence[tuple[float, float, float, int]], lag: int, periods: int, dt: float
) -> tuple[float, float]:
    """:attr:`Pipeline.held` and the steps in the interval (each the command before less the one
    after: what the interval holds for longer the later the command reached the drive) of
    ``periods`` sample periods, ``dt`` s, that the newest of ``at_samples`` ends, ``lag`` periods
    of input delay: each period holds its entry's command, the one before for its latency (a
    period before the first entry: activation's zero)."""
    period = dt / periods
    skip, needed = lag, periods
    held = step = 0.0
    for u, before, latency_s, count in reversed(at_samples):
        if skip >= count:
            skip -= count
            continue
        taken = min(count - skip, needed)
        skip = 0
        # a run of several periods holds its command throughout (before == u, no latency)
        held += taken * u + min(max(latency_s / period, 0.0), 1.0) * (before - u)
        step += before - u
        needed -= taken
        if needed == 0:
            break
    return held / periods, step
