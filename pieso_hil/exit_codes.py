"""The exit codes of ``pieso-hil`` and ``pieso-sim``, stated once (docs/safety.md, "Exit codes")."""

from __future__ import annotations

import enum

__all__ = ["RUN_EXIT", "ExitCode"]


class ExitCode(enum.IntEnum):
    OK = 0
    FAILURE = 1  # the job ran and failed: a fault, a diverged observer, an unusable log
    USAGE = 2  # a bad command line (argparse's own code)
    CONFIG = 3  # a bad config file: nothing was opened, nothing sent to the motor
    RESULTS = 4  # the results could not be written (the identified values go to stdout)
    SIGINT = 130  # 128 + the signal's number, as shells report it
    SIGTERM = 143


#: how each way a run ends exits
RUN_EXIT: dict[str, ExitCode] = {
    "completed": ExitCode.OK,
    "converged": ExitCode.OK,
    "remote stop": ExitCode.OK,
    "fault": ExitCode.FAILURE,
    "config": ExitCode.CONFIG,  # the drive refused its setup at configure (nothing was enabled)
    "SIGINT": ExitCode.SIGINT,
    "SIGTERM": ExitCode.SIGTERM,
}
