"""Rerun clients of the CLI (``view``): filled in by the Rerun issue."""

from __future__ import annotations

import argparse


def add_commands(commands: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register this module's subcommands."""
