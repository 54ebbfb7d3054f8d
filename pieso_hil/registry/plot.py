"""A drive's history as a PNG: each parameter over time, its interval as error bars."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from pieso_hil.registry.queries import history, history_columns

__all__ = ["history_png"]


def _when(text: str | None) -> dt.datetime | None:
    if not text:
        return None
    try:
        return dt.datetime.strptime(text[:19], "%Y-%m-%dT%H:%M:%S")
    except ValueError:
        return None


def history_png(records: Iterable[Mapping[str, Any]], path: Path | str, title: str = "") -> Path:
    """Write ``path``: one subplot per parameter (per parameter and unit, where the unit changed
    between runs), value against the run's start time (UTC), the half-width of its interval as
    error bars (none drawn before the first interval fit)."""
    import matplotlib

    matplotlib.use("Agg")  # no display: files only
    import matplotlib.pyplot as plt

    rows = history(records)
    if not rows:
        raise ValueError("history_png: no runs to plot")
    columns = history_columns(rows)
    times = [_when(row["started_utc"]) for row in rows]
    # runs without a start time (old folders) are placed by their order instead
    use_time = all(t is not None for t in times)
    figure, axes = plt.subplots(
        len(columns), 1, sharex=True, figsize=(8, 1.0 + 2.0 * len(columns)), squeeze=False
    )
    try:
        for axis, (name, unit) in zip(axes[:, 0], columns):
            xs, ys, errors = [], [], []
            for number, (row, when) in enumerate(zip(rows, times)):
                entry = row["parameters"].get(name)
                if entry is None or entry["value"] is None or entry["unit"] != unit:
                    continue
                xs.append(when if use_time else number + 1)
                ys.append(entry["value"])
                errors.append(entry["half_width"] or 0.0)
            axis.errorbar(xs, ys, yerr=errors, fmt="o-", capsize=3, markersize=4)
            axis.set_ylabel(f"{name} [{unit}]" if unit else name)
            axis.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel("run start (UTC)" if use_time else "run number")
        if use_time:
            figure.autofmt_xdate()
        level = rows[-1]["confidence_level"]
        shown = f"; error bars: {level:.0%} intervals" if level else ""
        figure.suptitle((title or "history") + f" ({len(rows)} runs{shown})")
        figure.tight_layout()
        path = Path(path)
        figure.savefig(path, dpi=100)
    finally:
        plt.close(figure)
    return path
