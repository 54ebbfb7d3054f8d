"""The dashboard's names: entity paths, series names, units, colours, and the blueprint that lays them out.

Series names are the field names of :class:`pieso_hil.core.pipeline.Snapshot`, which the Zenoh payloads
use too; units are the run config's. Everything but :func:`blueprint` works without rerun.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import rerun.blueprint as rrb

__all__ = [
    "COLORS",
    "DRIVE_COLORS",
    "TICK",
    "TIME",
    "Layout",
    "Series",
    "blueprint",
    "interval_columns",
    "layout_for",
]

TIME = "time"  # duration timeline: tick * period, s since the loop started
TICK = "tick"  # sequence timeline: the loop's tick number

# One colour per meaning, the same in every view (matplotlib's tab10, readable on light and dark).
COLORS: dict[str, tuple[int, int, int]] = {
    "measured": (31, 119, 180),
    "estimated": (255, 127, 14),
    "interval": (255, 187, 120),  # the estimate's, lighter
    "true": (96, 96, 96),
    "disturbance": (44, 160, 44),
    "command": (148, 103, 189),
    "pe_rate": (140, 86, 75),
    "lateness": (214, 39, 40),
    "compute": (23, 190, 207),
}


#: The parameters' colours of a run's several drives, in their order (tab10 without the grey,
#: started away from the single-drive palette's orange and blue).
DRIVE_COLORS: tuple[tuple[int, int, int], ...] = (
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (23, 190, 207),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (31, 119, 180),
    (255, 127, 14),
)


def _lighter(color: tuple[int, int, int]) -> tuple[int, int, int]:
    """Halfway to white: an interval band beside its estimate."""
    r, g, b = color
    return ((r + 255) // 2, (g + 255) // 2, (b + 255) // 2)


@dataclass(frozen=True)
class Series:
    """One entity of scalars: its path, the names and colours of its series, the view it goes to."""

    path: str
    names: tuple[str, ...]
    colors: tuple[tuple[int, int, int], ...]
    view: str  # the view's title, with the unit


@dataclass(frozen=True)
class Layout:
    """Every entity the sink logs for one drive."""

    drive: str
    position: Series
    velocity: Series
    disturbance: Series
    theta: tuple[Series, ...]
    theta_true: tuple[Series, ...]  # empty unless the emulator knows the true values
    command: Series
    pe: Series
    verdict: str  # StateChange entity, logged when the verdict changes
    lateness: Series
    compute: Series
    #: the confidence interval's bounds around each estimate (theta_hat -+ half-width)
    theta_band: tuple[Series, ...] = ()

    def scalar_series(self) -> list[Series]:
        """The scalar entities, in the order the blueprint shows them."""
        return [
            self.position,
            self.velocity,
            self.disturbance,
            *self.theta,
            *self.theta_band,
            *self.theta_true,
            self.command,
            self.pe,
            self.lateness,
            self.compute,
        ]

    def entity_paths(self) -> list[str]:
        """Every entity path the blueprint refers to."""
        return [s.path for s in self.scalar_series()] + [self.verdict]


def layout_for(
    drive: str,
    parameter_names: list[str],
    parameter_units: list[str],
    input_unit: str,
    order: int,
    has_true: bool,
    drive_index: int | None = None,
) -> Layout:
    """The entities of one drive (``order`` is the observer's; ``x_hat`` has that many entries);
    ``drive_index``: its place among a run's several drives, whose dashboard shows every drive's
    parameters together: their series carry the drive's name and a colour of its own."""
    root = f"drive/{drive}"
    c = COLORS
    label = f"{drive}: " if drive_index is not None else ""
    estimated, interval = c["estimated"], c["interval"]
    if drive_index is not None:
        estimated = DRIVE_COLORS[drive_index % len(DRIVE_COLORS)]
        interval = _lighter(estimated)

    def with_unit(title: str, unit: str) -> str:
        return f"{title} [{unit}]" if unit else title

    velocity_names = ("velocity", "x_hat[1]") if order >= 2 else ("velocity",)
    theta = tuple(
        Series(
            f"{root}/theta/{name}",
            (f"{label}theta_hat.{name}",),
            (estimated,),
            with_unit(f"parameter {name}", unit),
        )
        for name, unit in zip(parameter_names, parameter_units)
    )
    theta_true = (
        tuple(
            Series(
                f"{root}/theta_true/{name}",
                (f"emulator_true.{name}",),
                (c["true"],),
                with_unit(f"parameter {name}", unit),
            )
            for name, unit in zip(parameter_names, parameter_units)
        )
        if has_true
        else ()
    )
    theta_band = tuple(
        Series(
            f"{root}/theta_band/{name}",
            (f"{label}lower.{name}", f"{label}upper.{name}"),
            (interval, interval),
            series.view,
        )
        for name, series in zip(parameter_names, theta)
    )
    return Layout(
        drive=drive,
        position=Series(
            f"{root}/position",
            ("position", "x_hat[0]"),
            (c["measured"], c["estimated"]),
            "position [rad]",
        ),
        velocity=Series(
            f"{root}/velocity",
            velocity_names,
            (c["measured"], c["estimated"])[: len(velocity_names)],
            "velocity [rad/s]",
        ),
        disturbance=Series(
            f"{root}/disturbance",
            ("total_disturbance",),
            (c["disturbance"],),
            f"total disturbance [rad/s^{order}]",
        ),
        theta=theta,
        theta_true=theta_true,
        command=Series(
            f"{root}/command", ("command",), (c["command"],), with_unit("command", input_unit)
        ),
        pe=Series(f"{root}/pe", ("pe_rate",), (c["pe_rate"],), "excitation (PE) [1/s]"),
        verdict=f"{root}/verdict",
        lateness=Series("loop/lateness", ("lateness",), (c["lateness"],), "loop lateness [us]"),
        compute=Series("loop/compute", ("compute",), (c["compute"],), "loop compute [us]"),
        theta_band=theta_band,
    )


def interval_columns(layout: Layout, snapshots: list[Any]) -> dict[str, Any]:
    """The band's columns for a batch of snapshots: (n, 2) lower and upper bounds per parameter,
    NaN (a gap in the plot) before the first confidence fit."""
    import numpy as np

    n, k = len(snapshots), len(layout.theta_band)
    bounds = np.full((n, k, 2), np.nan)
    for row, snap in enumerate(snapshots):
        if snap.intervals is not None:
            half_width = snap.intervals.half_width_at(snap.theta_hat)
            bounds[row, :, 0] = np.asarray(snap.theta_hat) - half_width
            bounds[row, :, 1] = np.asarray(snap.theta_hat) + half_width
    return {series.path: bounds[:, i, :] for i, series in enumerate(layout.theta_band)}


def blueprint(layouts: Layout | Sequence[Layout], live_window_s: float | None) -> rrb.Blueprint:
    """Time-series views of each layout (several: a tab per drive after a summary tab of every
    drive's parameters with their intervals); with ``live_window_s`` every view follows that many
    s behind the cursor."""
    import rerun.blueprint as rrb

    several = [layouts] if isinstance(layouts, Layout) else list(layouts)
    ranges: Any = None
    if live_window_s is not None:
        ranges = [
            rrb.VisibleTimeRange(
                TIME,
                start=rrb.TimeRangeBoundary.cursor_relative(seconds=-live_window_s),
                end=rrb.TimeRangeBoundary.cursor_relative(),
            ),
        ]
    mains = [_drive_container(layout, ranges) for layout in several]
    top: Any = mains[0] if len(mains) == 1 else rrb.Tabs(_summary(several, ranges), *mains)
    collapsed: Literal["collapsed"] = "collapsed"
    # The timeline is named: a viewer that meets the static data first would otherwise settle on
    # `log_time`, which our columns do not have, and show empty plots. A live dashboard follows
    # the newest data and needs no time panel to read; a saved run keeps the panel for scrubbing.
    live = live_window_s is not None
    time_panel = (
        rrb.TimePanel(state=collapsed, timeline=TIME, play_state="following")
        if live
        else rrb.TimePanel(state="expanded", timeline=TIME)
    )
    return rrb.Blueprint(
        top, rrb.BlueprintPanel(state=collapsed), rrb.SelectionPanel(state=collapsed), time_panel
    )


def _view(title: str, paths: Sequence[str], ranges: Any) -> Any:
    import rerun.blueprint as rrb

    return rrb.TimeSeriesView(
        name=title,
        origin="/",
        contents=[f"+ /{p}" for p in paths],
        time_ranges=ranges,
        plot_legend=rrb.PlotLegend(visible=True),
    )


def _leaf(series: Series) -> str:
    return series.path.rsplit("/", 1)[1]


def _summary(layouts: Sequence[Layout], ranges: Any) -> Any:
    """One view per parameter name and unit: every drive's estimate and interval band of it (b
    per V and b per Nm, of drives of other input units, are two views, never one plot)."""
    import rerun.blueprint as rrb

    titles = list(dict.fromkeys(s.view for layout in layouts for s in layout.theta))
    views = []
    for title in titles:
        paths = [
            series.path
            for layout in layouts
            for series in (*layout.theta, *layout.theta_band)
            if series.view == title
        ]
        views.append(_view(f"{title}: every drive", paths, ranges))
    verdicts = rrb.StateTimelineView(
        name="verdicts",
        origin="/",
        contents=[f"+ /{layout.verdict}" for layout in layouts],
        time_ranges=ranges,
    )
    return rrb.Vertical(*views, verdicts, name="every drive", row_shares=[3] * len(views) + [2])


def _drive_container(layout: Layout, ranges: Any) -> Any:
    """One drive's views: signals, identification evidence, loop timing."""
    import rerun.blueprint as rrb

    def view(title: str, *paths: str) -> Any:
        return _view(title, paths, ranges)

    states = rrb.StateTimelineView(
        name="verdict", origin="/", contents=[f"+ /{layout.verdict}"], time_ranges=ranges
    )
    parameters = [
        view(
            estimate.view,
            estimate.path,
            *(band.path for band in layout.theta_band if _leaf(band) == _leaf(estimate)),
            *(true.path for true in layout.theta_true if _leaf(true) == _leaf(estimate)),
        )
        for estimate in layout.theta
    ]
    signals = rrb.Vertical(
        view(layout.position.view, layout.position.path),
        view(layout.velocity.view, layout.velocity.path),
        view(layout.disturbance.view, layout.disturbance.path),
        view(layout.command.view, layout.command.path),
        name="signals",
    )
    evidence = rrb.Vertical(
        *parameters,
        view(layout.pe.view, layout.pe.path),
        states,
        name="identification",
        row_shares=[3] * len(parameters) + [3, 2],
    )
    timing = rrb.Vertical(
        view(layout.lateness.view, layout.lateness.path),
        view(layout.compute.view, layout.compute.path),
        name="loop",
    )
    return rrb.Horizontal(
        signals, evidence, timing, column_shares=[3, 3, 2], name=f"pieso-hil {layout.drive}"
    )
