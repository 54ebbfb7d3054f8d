"""Bringing drives up (``pieso_hil.runtime.startup``) on the emulator's virtual bus: a fault the
drive reports before its enable is the enable's refusal of that drive, whenever its frame arrives."""

from __future__ import annotations

from types import SimpleNamespace

from drivers.pme1r import PME1RDrive, PME1RRequest
from pieso_hil.runtime.axis import SampleCounts
from pieso_hil.runtime.safety import SafetyMonitor, SafetySettings
from pieso_hil.runtime.startup import activate, wait_first_feedback
from tests.emulator_helpers import drain, emulator_on, sniffer, unique_channel, wait_until

#: s, every wait that is not the subject of its test: a loaded machine stalls for seconds
WAIT = 30.0


def _axis(name: str, drive: PME1RDrive) -> SimpleNamespace:
    """What the start-up reads of an axis: its name, drive, counts and safety monitor."""
    counts = SampleCounts()

    def count(result: object) -> None:
        counts.new += result.new_samples  # type: ignore[attr-defined]

    safety = SafetyMonitor(
        SafetySettings(max_command=1.0, feedback_timeout_ticks=10, loop_period_s=0.01)
    )
    return SimpleNamespace(name=name, drive=drive, counts=counts, count=count, safety=safety)


def test_a_fault_seen_before_the_first_feedback_is_the_enable_s_refusal_of_that_drive() -> None:
    """Before, a fault frame that came before the drive's first feedback ended the whole run as
    ``drive_fault`` (even with ``stop_axis``); one that came after was the enable's refusal of
    that drive. Which frame a loaded machine delivers first must not decide."""
    healthy_channel, faulted_channel = unique_channel(), unique_channel()
    with (
        emulator_on(healthy_channel) as healthy,
        emulator_on(faulted_channel) as faulted,
        sniffer(faulted_channel) as faulted_bus,
    ):
        faulted.set_fault("drive_fault", 1.0)
        drives = [
            PME1RDrive(
                {"interface": "virtual", "channel": channel}, node_id=1, activate_timeout=WAIT
            )
            for channel in (healthy_channel, faulted_channel)
        ]
        try:
            for drive in drives:
                drive.configure()
            # the faulted drive's heartbeat has been read before the wait begins
            wait_until(lambda: drives[1].read().drive_fault, WAIT, what="the fault's heartbeat")
            axes = [_axis("j1", drives[0]), _axis("j2", drives[1])]
            firsts = wait_first_feedback(axes, WAIT, 0.0025, lambda: False)
            assert firsts is not None and len(firsts) == 2
            assert all(axis.safety.fault is None for axis in axes)

            refused = activate(axes, keep_going=True)
            assert [refusal.axis for refusal in refused] == ["j2"]
            assert str(refused[0]).startswith("j2: activate: drive did not enable: drive reports")
            assert "0x4" in str(refused[0]) and "clear-faults" in str(refused[0])
            assert healthy.stats.enabled and not faulted.stats.enabled
            enable = drives[1].codec.request(PME1RRequest.ENABLE)
            sent = [(frame.arbitration_id, bytes(frame.data)) for frame in drain(faulted_bus)]
            assert (enable.arbitration_id, bytes(enable.data)) not in sent  # refused before asking
        finally:
            for drive in drives:
                drive.close()
