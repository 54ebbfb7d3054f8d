"""The fault matrix (README, "Reliability"): shared checks of what the emulated drive saw."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: A command crosses the wire as float32: the bound it is held to on the drive's side.
_FLOAT32_SLACK = float(np.spacing(np.float32(10.0)))


def assert_motor_safe(emulator_stats: dict[str, Any], max_command: float) -> None:
    """What the drive saw over the whole run: no command non-finite or beyond ``max_command``
    (V or Nm), and after the stop the last command zero and the drive disabled with nothing applied.

    ``emulator_stats`` is ``Emulator.stats_dict()``: from run.json's ``emulator`` (in-process) or
    the ``stopped`` line pieso-sim prints (out of process).
    """
    assert emulator_stats["commands_flagged"] == 0, (
        f"the drive flagged {emulator_stats['commands_flagged']} command(s)"
    )
    assert math.isfinite(emulator_stats["max_abs_command"])
    assert emulator_stats["max_abs_command"] <= max_command + _FLOAT32_SLACK, (
        f"a command of {emulator_stats['max_abs_command']} exceeded the configured {max_command}"
    )
    if emulator_stats["commands_received"]:
        assert emulator_stats["last_command"] == 0.0, (
            f"last command {emulator_stats['last_command']!r}, not zero"
        )
    assert emulator_stats["applied_input"] == 0.0
    assert emulator_stats["enabled"] is False
