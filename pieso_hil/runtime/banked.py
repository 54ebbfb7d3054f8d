"""Axes whose observers one :class:`~pieso_hil.core.bank.ObserverBank` steps (``loop.observer_bank``).

Drives whose observers have one shape (order, regressor formulas, adaptation law) and nothing the
bank does not do (an automatic input-delay search, a friction adaptation gate) are grouped; each
group's observers become rows of one bank (:class:`~pieso_hil.core.bank.BankMember` keeps each
pipeline's view of its own). A tick reads a group in rounds: every axis of it takes its next new
sample up to the observer's step, the bank steps all of them in one call (or, where fewer than
:data:`~pieso_hil.core.bank.BANK_MIN_AXES` have one, each its own row alone: the second samples of
a late tick), then each finishes its sample; again while some axis has samples left. Each axis's
arithmetic is its single observer's (docs/observer-bank.md); only the cost of a tick changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from pieso_hil.core.bank import BANK_MIN_AXES, BankDiverged, BankMember, ObserverBank
from pieso_hil.core.formula import compile_array_vector
from pieso_hil.core.observer import PIESO, ObserverDiverged
from pieso_hil.core.pipeline import ObserverStep
from pieso_hil.runtime.safety import Fault

if TYPE_CHECKING:
    from drivers.base import Feedback
    from pieso_hil.runtime.axis import Axis

__all__ = ["BankedAxes", "bank_axes"]

BankMode = Literal["auto", "on", "off"]


@dataclass
class _Reading:
    """One axis's part of a banked read: its new samples, how far it is, what it found."""

    axis: Axis
    row: int
    fault: Fault | None
    samples: tuple[Feedback, ...]
    now: float
    next: int = 0
    newest: Feedback | None = None


class BankedAxes:
    """A group of axes whose observers are the rows of one bank."""

    def __init__(
        self,
        bank: ObserverBank,
        axes: Sequence[Axis],
        members: Sequence[BankMember],
        least: int = BANK_MIN_AXES,
    ) -> None:
        self.bank = bank
        self.least = least  # axes with a sample in a round for the bank to step them all
        self.axes = tuple(axes)
        self.members = tuple(members)
        self.rounds = 0  # of a read: every axis with a sample left takes its next
        self.bank_steps = 0  # rounds the bank stepped for all (the others: each axis alone)
        count = bank.count
        self._y, self._u, self._dt = np.zeros(count), np.zeros(count), np.zeros(count)
        self._where = np.zeros(count, dtype=bool)

    def read(
        self, t: float, running: Sequence[Axis]
    ) -> list[tuple[Axis, Fault | None, Feedback | None]]:
        """As :meth:`Axis.read` for every axis of the group still running, in rounds of one bank
        step; each axis's fault (None) and the newest sample its pipeline used."""
        taking = set(running)
        readings = [
            _Reading(axis, row, *axis.drain(t))
            for row, axis in enumerate(self.axes)
            if axis in taking
        ]
        pending: list[tuple[_Reading, ObserverStep]] = []
        while True:
            pending.clear()
            for reading in readings:
                step = self._next_step(t, reading)
                if step is not None:
                    pending.append((reading, step))
            if not pending:
                break
            self.rounds += 1
            diverged = self._step(pending)
            for reading, step in pending:
                axis = reading.axis
                if reading.row in diverged:
                    reading.fault = axis.diverged(t, diverged[reading.row])
                    reading.newest = None
                    continue
                sample = reading.samples[reading.next - 1]
                if axis.used(sample, axis.pipeline.end_sample(step)):
                    reading.newest = sample
        return [(r.axis, r.fault or r.axis.check_feedback(t, r.now), r.newest) for r in readings]

    def _next_step(self, t: float, reading: _Reading) -> ObserverStep | None:
        """Take the axis's samples in order up to the next that needs the observer's step."""
        axis = reading.axis
        while reading.fault is None and reading.next < len(reading.samples):
            sample = reading.samples[reading.next]
            reading.next += 1
            taken = axis.begin(t, sample)
            if isinstance(taken, Fault):
                reading.fault = taken
            elif isinstance(taken, ObserverStep):
                return taken
            elif axis.used(sample, taken):
                reading.newest = sample
        return None

    def _step(self, pending: list[tuple[_Reading, ObserverStep]]) -> dict[int, ObserverDiverged]:
        """The pending axes' observer steps: one bank step for all where that costs less than
        theirs, else each axis's own; the rows that diverged (they kept their state)."""
        if len(pending) < self.least:  # e.g. the second samples of a late tick
            diverged: dict[int, ObserverDiverged] = {}
            for reading, step in pending:
                try:
                    self.members[reading.row].step(step.position, step.u_held, step.dt)
                except ObserverDiverged as error:
                    diverged[reading.row] = error
            return diverged
        where = self._where
        where[:] = False
        for reading, step in pending:
            row = reading.row
            self._y[row], self._u[row], self._dt[row] = step.position, step.u_held, step.dt
            where[row] = True
        self.bank_steps += 1
        try:
            self.bank.step(self._y, self._u, self._dt, where)
        except BankDiverged as error:
            # each axis's fault as its single observer words it (the bank's names rows)
            return {
                row: ObserverDiverged(
                    "observer state is no longer finite at "
                    f"t = {self.members[row].t + self._dt[row]:.6g} s"
                )
                for row in error.axes
            }
        return {}


def _shape(axis: Axis) -> tuple[tuple[object, ...], int, str] | None:
    """What a bank needs equal across its axes, or None if this axis's observer cannot be banked."""
    pipeline = axis.pipeline
    observer = pipeline.identification.observer
    if type(observer) is not PIESO or observer.adaptation_gate is not None:
        return None
    if pipeline.delay_search is not None:  # its candidates' observers are swapped in mid-run
        return None
    settings = observer.settings
    return (tuple(axis.config.observer.model_regressor()), settings.order, settings.law)


def bank_axes(axes: Sequence[Axis], mode: BankMode) -> list[BankedAxes]:
    """Group the axes whose observers can share a bank; their pipelines then use its rows.

    ``auto``: groups of :data:`BANK_MIN_AXES` or more; ``on``: of two or more; ``off``: none. The
    bank steps a round where that many axes have a sample, or the whole group if it is smaller.
    Call before the first sample (each bank starts from its observers' initial states)."""
    if mode == "off":
        return []
    groups: dict[tuple[tuple[object, ...], int, str], list[Axis]] = {}
    for axis in axes:
        shape = _shape(axis)
        if shape is not None:
            groups.setdefault(shape, []).append(axis)
    least = BANK_MIN_AXES if mode == "auto" else 2
    banked = []
    for (formulas, order, _law), members in groups.items():
        if len(members) < least:
            continue
        observers = [axis.pipeline.identification.observer for axis in members]
        bank = ObserverBank(
            [observer.settings for observer in observers],
            compile_array_vector(list(formulas), order, "observer.regressor"),
            np.array([observer._z for observer in observers]),
            np.array([observer._theta for observer in observers]),
            [observer.t for observer in observers],
        )
        rows = []
        for row, (axis, observer) in enumerate(zip(members, observers)):
            if observer.frozen:
                bank.freeze(row)
            rows.append(BankMember(bank, row, observer.regressor))
            axis.pipeline.identification.observer = rows[-1]
        banked.append(BankedAxes(bank, members, rows, min(BANK_MIN_AXES, len(members))))
    return banked
