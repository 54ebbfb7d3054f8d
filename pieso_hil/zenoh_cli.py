"""Zenoh clients of the CLI (``watch``, ``query``, ``router``): filled in by the Zenoh issue."""

from __future__ import annotations

import argparse


def add_commands(commands: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register this module's subcommands."""
