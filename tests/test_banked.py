"""A banked read (pieso_hil/runtime/banked.py) against stand-in axes: rounds in each axis's order,
the bank for full rounds and each row alone for the rest, a diverged row faulted in its own words
while the others go on."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pieso_hil.core.bank import BankMember, ObserverBank
from pieso_hil.core.formula import compile_array_vector, compile_vector
from pieso_hil.core.observer import PIESO, ObserverDiverged, ObserverSettings
from pieso_hil.core.pipeline import ObserverStep
from pieso_hil.runtime.banked import BankedAxes
from pieso_hil.runtime.safety import Fault

TERMS = ["u", "x2", "1"]
PERIOD = 0.01  # s


@dataclass
class _Sample:
    position: float
    u: float


@dataclass
class _Pipeline:
    finished: list[ObserverStep] = field(default_factory=list)

    def end_sample(self, step: ObserverStep) -> str:
        self.finished.append(step)
        return "observed"


@dataclass(eq=False)  # hashed by identity, as an Axis is
class _Axis:
    """What a banked read uses of an :class:`~pieso_hil.runtime.axis.Axis`."""

    name: str
    samples: list[_Sample]
    pipeline: _Pipeline = field(default_factory=_Pipeline)

    def drain(self, t: float) -> tuple[Fault | None, tuple[_Sample, ...], float]:
        taken, self.samples = tuple(self.samples), []
        return None, taken, 0.0

    def begin(self, t: float, sample: _Sample) -> ObserverStep:
        return ObserverStep(t, sample.position, 0.0, PERIOD, sample.u, 0, 0)

    def used(self, sample: _Sample, use: str) -> bool:
        return use == "observed"

    def diverged(self, t: float, error: ObserverDiverged) -> Fault:
        return Fault("observer_diverged", str(error), t)

    def check_feedback(self, t: float, now: float) -> Fault | None:
        return None


def _settings(bandwidth: float) -> ObserverSettings:
    return ObserverSettings(
        order=2,
        input_gain=10.0,
        bandwidth=bandwidth,
        gamma=(1.0, 0.5, 0.5),
        lower=(-100.0,) * 3,
        upper=(100.0,) * 3,
        law="normalized",
        max_rate=2.0,
    )


def _group(count: int, least: int) -> tuple[BankedAxes, list[_Axis], list[PIESO]]:
    settings = [_settings(10.0 + i) for i in range(count)]
    bank = ObserverBank(settings, compile_array_vector(TERMS, 2, "psi"))
    scalar = compile_vector(TERMS, 2, "psi")
    members = [BankMember(bank, i, scalar) for i in range(count)]
    axes = [_Axis(f"j{i}", []) for i in range(count)]
    singles = [PIESO(s, scalar) for s in settings]
    return BankedAxes(bank, axes, members, least), axes, singles  # type: ignore[arg-type]


def test_rounds_take_every_sample_in_order_and_equal_the_single_observers() -> None:
    rng = np.random.default_rng(3)
    group, axes, singles = _group(4, least=3)
    for tick in range(300):
        # mostly one sample an axis; some ticks none for one axis, two or three for another
        for i, axis in enumerate(axes):
            count = int(rng.choice([0, 1, 1, 1, 2, 3]))
            axis.samples = [
                _Sample(float(np.sin(0.05 * tick + i + k)), float(rng.uniform(-1, 1)))
                for k in range(count)
            ]
        expected = {axis.name: list(axis.samples) for axis in axes}
        results = group.read(tick * PERIOD, axes)  # type: ignore[arg-type]
        for (axis, fault, newest), single in zip(results, singles):
            assert fault is None
            for sample in expected[axis.name]:
                single.step(sample.position, sample.u, PERIOD)
            assert newest is (expected[axis.name][-1] if expected[axis.name] else None)
    for i, single in enumerate(singles):
        np.testing.assert_allclose(group.members[i].z_hat, single.z_hat, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(
            group.members[i].theta_hat, single.theta_hat, rtol=1e-12, atol=1e-12
        )
        assert group.members[i].steps == single.steps == len(axes[i].pipeline.finished)
    # both ways were taken: full rounds by the bank, the others row by row
    assert 0 < group.bank_steps < group.rounds


def test_a_diverged_row_faults_its_axis_in_the_single_observer_s_words() -> None:
    group, axes, _ = _group(3, least=2)
    for axis in axes:
        axis.samples = [_Sample(0.1, 0.0)]
    group.read(0.0, axes)  # type: ignore[arg-type]
    before = group.members[1].z_hat
    axes[0].samples = [_Sample(0.2, 0.0)]
    axes[1].samples = [_Sample(1e308, 0.0)]  # its correction overflows
    axes[2].samples = [_Sample(0.2, 0.0)]
    with np.errstate(all="ignore"):  # the overflow is the subject
        results = group.read(PERIOD, axes)  # type: ignore[arg-type]
    faults = {axis.name: (fault, newest) for axis, fault, newest in results}
    fault, newest = faults["j1"]
    assert fault is not None and fault.code == "observer_diverged" and newest is None
    assert fault.message == "observer state is no longer finite at t = 0.02 s"
    assert np.array_equal(group.members[1].z_hat, before)  # its state as it was
    assert faults["j0"][0] is None and faults["j2"][0] is None
    assert group.members[0].steps == group.members[2].steps == 2 and group.members[1].steps == 1
