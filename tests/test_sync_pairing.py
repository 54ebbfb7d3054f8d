"""drivers/sync_pairing.py: TPDO sets paired with the host's SYNCs in turn, stamps in whole us."""

from __future__ import annotations

from drivers.sync_pairing import SyncPairing, sync_counter

PERIOD = 0.01  # s


def _pairing(syncs: int, *, start: bool = True) -> SyncPairing:
    pairing = SyncPairing()
    pairing.nmt(started=start)
    for n in range(syncs):
        pairing.sync(100.0 + n * PERIOD, target=float(n))
    return pairing


def test_the_counter_byte_runs_1_to_the_overflow_value_and_none_without_one() -> None:
    assert [sync_counter(n, 240) for n in (1, 2, 240, 241, 480)] == [
        b"\x01",
        b"\x02",
        b"\xf0",
        b"\x01",
        b"\xf0",
    ]
    assert sync_counter(7, 0) == b""


def test_sets_answer_the_syncs_in_turn_however_late_they_come() -> None:
    pairing = _pairing(40)  # 40 SYNCs sent, none answered yet: a drive 0.4 s behind
    answered = [pairing.answered(100.0 + 40 * PERIOD + k * 1e-4) for k in range(40)]
    assert answered == list(range(1, 41))
    assert pairing.answered(100.5) is None  # nothing left to answer: a repeat


def test_a_set_stamped_before_the_oldest_unanswered_sync_is_a_repeat() -> None:
    pairing = _pairing(2)
    assert pairing.answered(100.0 + 1e-4) == 1
    assert pairing.answered(100.0 + 2e-4) is None  # before SYNC 2 left: SYNC 1's duplicate
    assert pairing.answered(100.0 + PERIOD + 1e-4) == 2


def test_syncs_before_the_nmt_start_are_never_answered() -> None:
    pairing = _pairing(5, start=False)
    pairing.nmt(started=True)
    pairing.sync(101.0, target=0.0)
    assert pairing.answered(101.0 + 1e-4) == 6


def test_a_set_lost_whole_is_not_seen_the_later_sets_pair_one_sync_older() -> None:
    """The limit of a TPDO without a counter (docs/cia402.md): SYNC 3's set never arrives."""
    pairing = SyncPairing()
    pairing.nmt(started=True)
    got = []
    for n in range(1, 11):
        pairing.sync(100.0 + n * PERIOD, target=0.0)
        if n != 3:
            got.append(pairing.answered(100.0 + n * PERIOD + 1e-3))
    assert got == [1, 2, 3, 4, 5, 6, 7, 8, 9]  # SYNCs 4..10's sets, paired with 3..9


def test_each_sample_is_given_the_target_applied_at_the_sync_before_its_own() -> None:
    pairing = _pairing(3)
    assert [pairing.held_target(n) for n in (2, 3)] == [0.0, 1.0]
    assert pairing.held_target(2) is None  # forgotten once asked
