"""Queries over records (pure: no SQLite, no I/O): a fleet's outliers and a drive's history.

:func:`compare` takes the records of drives of one model and scores, per parameter, each drive's
identified value against the fleet (docs/registry.md, "Compare"):

* ``robust_z``: the modified z-score of Iglewicz and Hoaglin,
  ``z_i = 0.6745 (x_i - median) / MAD`` with ``MAD = median |x_j - median|`` (0.6745 makes it
  the usual z for a normal fleet: ``1.4826 MAD`` estimates sigma). With ``MAD = 0`` (more than
  half of the fleet has exactly the median) the scale is the mean absolute deviation instead,
  ``z_i = (x_i - median) / (1.253314 MeanAD)`` (1.253314 = sqrt(pi/2) makes it estimate sigma
  too); with that 0 as well every value is the median and every z is 0.
* ``weighted``: each run's interval counts. Take drive i's true value
  ``theta_i ~ N(mu, sigma_fleet^2)`` (the fleet's own spread) and its estimate
  ``x_i = theta_i + e_i``, ``e_i ~ N(0, sigma_i^2)`` with ``sigma_i = half_width_i / z_(1+L)/2``
  (the half-width of its level-L interval, 1.96 at 95 %). Then
  ``x_i - mu ~ N(0, sigma_i^2 + sigma_fleet^2)`` and
  ``z_i = (x_i - median) / sqrt(sigma_i^2 + sigma_fleet^2)``: mu is estimated by the median
  (robust to the outlier sought), ``sigma_fleet^2 = max(0, (1.4826 MAD)^2 - median_j sigma_j^2)``
  (the spread of the values less what the intervals explain). A far value with a wide interval
  is not flagged; a near one with a tight interval can be.

With fewer than :data:`MIN_FLEET` drives holding a value no score is given (None): two drives
cannot say which one is odd. A drive is an outlier in a parameter when ``|z| > threshold``.

A pass band per parameter is either given (``{model: {param: [low, high]}}``, checked by
:func:`pass_band_from_mapping`) or derived from the fleet: ``median ± threshold · 1.4826 MAD``
(so that for robust_z, inside the band is exactly ``|z| <= threshold`` while MAD > 0).

A drive's run compared is its newest that identified something, ended normally and has intervals,
else its best other one, with a note. A replay of a run that is among the records is left out:
it re-identifies that run's recording, not a new sample of the drive.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from pieso_hil.errors import ConfigError
from pieso_hil.registry.schema import RUNNING

__all__ = [
    "METHODS",
    "MIN_FLEET",
    "Comparison",
    "compare",
    "drive_label",
    "history",
    "history_columns",
    "one_drive",
    "pass_band_from_mapping",
]

METHODS = ("robust_z", "weighted")
MIN_FLEET = 3  # drives with a value: fewer cannot tell an outlier from the rest
_MAD_TO_SIGMA = 1.4826  # 1 / 0.6745: sigma of a normal from its MAD
_MEAN_AD_TO_SIGMA = 1.253314  # sqrt(pi / 2): sigma of a normal from its mean absolute deviation

PassBands = dict[str, dict[str, tuple[float, float]]]


@dataclass(frozen=True)
class Cell:
    """One drive's one parameter: its value and half-width, score, and whether it is flagged."""

    value: float | None
    half_width: float | None
    z: float | None
    outlier: bool
    in_band: bool | None  # None: no band or no value


@dataclass(frozen=True)
class Fleet:
    """One parameter over the fleet: how many values, centre, scale and pass band."""

    n: int
    median: float | None
    mad: float | None
    scale: float | None  # the sigma estimate z divides by (robust_z) or sigma_fleet (weighted)
    scale_kind: str  # "MAD", "mean absolute deviation (MAD = 0)", "none (all equal)", ...
    band: tuple[float, float] | None
    band_source: str | None  # "config" or "fleet"
    unit: str | None


@dataclass(frozen=True)
class Row:
    """One drive: the run compared and its parameters' cells."""

    drive: str
    run_id: str
    started_utc: str | None
    reason: str | None  # how the run ended ("running": a snapshot of a run not ended)
    cells: dict[str, Cell]
    outliers: list[str]
    out_of_band: list[str]


@dataclass(frozen=True)
class Comparison:
    """The result of :func:`compare`."""

    model: str | None
    method: str
    threshold: float
    parameters: list[str]
    fleet: dict[str, Fleet]
    rows: list[Row]
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """Plain data for JSON."""
        return asdict(self)


def drive_label(record: Mapping[str, Any]) -> str:
    """The drive a record is of: its serial where known, else its name (at its host)."""
    drive = record["drive"]
    if drive.get("serial"):
        return str(drive["serial"])
    host = record.get("host")
    return drive["name"] if not host else f"{drive['name']}@{host}"


def _time_key(record: Mapping[str, Any]) -> tuple[str, str]:
    registry = record.get("registry") or {}
    return (record.get("started_utc") or registry.get("received_utc") or "", record["run_id"])


def _sigma_factor(level: float | None) -> float:
    """z of the two-sided interval at ``level`` (1.96 at 0.95): half_width / this = sigma."""
    return statistics.NormalDist().inv_cdf((1.0 + (level or 0.95)) / 2.0)


def pass_band_from_mapping(document: Any, source: str) -> PassBands:
    """``{model: {param: [low, high]}}`` checked: finite numbers, ``low < high``.

    Raises :class:`ConfigError` naming ``source`` and the field.
    """
    if document is None:
        raise ConfigError(
            f"{source}: empty: a pass band file holds {{model: {{param: [low, high]}}}}"
            " (e.g. PME1R: {b: [15.0, 30.0]})"
        )
    if not isinstance(document, dict):
        raise ConfigError(
            f"{source}: a mapping {{model: {{param: [low, high]}}}} expected,"
            f" got {type(document).__name__}"
        )
    bands: PassBands = {}
    for model, params in document.items():
        if not isinstance(params, dict) or not params:
            raise ConfigError(f"{source}: {model}: a mapping {{param: [low, high]}} expected")
        bands[str(model)] = {}
        for name, band in params.items():
            where = f"{source}: {model}.{name}"
            if (
                not isinstance(band, list)
                or len(band) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in band)
            ):
                raise ConfigError(f"{where}: [low, high] (two numbers) expected, got {band!r}")
            low, high = float(band[0]), float(band[1])
            if not (math.isfinite(low) and math.isfinite(high)):
                raise ConfigError(f"{where}: low and high must be finite, got {band!r}")
            if not low < high:
                raise ConfigError(f"{where}: low < high expected, got [{low:g}, {high:g}]")
            bands[str(model)][str(name)] = (low, high)
    return bands


def _any_parameter_has(record: Mapping[str, Any], key: str) -> bool:
    """Whether some parameter of the run has ``key`` (not None)."""
    return any(
        isinstance(entry, Mapping) and entry.get(key) is not None
        for entry in record["parameters"].values()
    )


def _identified(record: Mapping[str, Any]) -> bool:
    """Whether the run identified something (a value of some parameter)."""
    return _any_parameter_has(record, "value")


def _ended_normally(record: Mapping[str, Any]) -> bool:
    """Whether the run ended without a fault (and ended: not a running snapshot)."""
    return record.get("reason") not in (RUNNING, "fault", "config") and not record.get("fault")


def _has_intervals(record: Mapping[str, Any]) -> bool:
    """Whether some parameter of the run has an interval."""
    return _any_parameter_has(record, "half_width")


def _newest_per_drive(
    records: Iterable[Mapping[str, Any]],
) -> tuple[list[Mapping[str, Any]], list[str]]:
    """Each drive's newest run, preferring one that identified something, then one that ended
    normally, then one with intervals; and a note for each drive whose run compared lacks one of
    these (it had no better run)."""
    newest: dict[str, Mapping[str, Any]] = {}

    def key(record: Mapping[str, Any]) -> tuple[bool, bool, bool, Any]:
        return (
            _identified(record),
            _ended_normally(record),
            _has_intervals(record),
            _time_key(record),
        )

    for record in records:
        label = drive_label(record)
        if label not in newest or key(record) > key(newest[label]):
            newest[label] = record
    notes = []
    for label in sorted(newest):
        record = newest[label]
        lacking = [
            what
            for what, has in (
                ("identified nothing", _identified(record)),
                (
                    "running, unfinished"
                    if record.get("reason") == RUNNING
                    else f"ended {record.get('reason') or 'how, unknown'}",
                    _ended_normally(record),
                ),
                ("no intervals", _has_intervals(record)),
            )
            if not has
        ]
        if lacking:
            notes.append(
                f"{label}: no run that ended normally with intervals; compared its newest,"
                f" {record['run_id']} ({', '.join(lacking)})"
            )
    return [newest[label] for label in sorted(newest)], notes


def _without_replays_of_present_runs(
    records: Iterable[Mapping[str, Any]],
) -> tuple[list[Mapping[str, Any]], int]:
    """``records`` less each replay whose replayed run is among them, and less all but the newest
    received replay of a run that is not: a replay re-identifies a run's recording, no new sample
    of the drive. With how many were left out."""
    records = list(records)
    present = {r["run_id"] for r in records}
    replays: dict[str, Mapping[str, Any]] = {}
    kept: list[Mapping[str, Any]] = []
    for record in records:
        of = record.get("replay_of_run_id")
        if of is None:
            kept.append(record)
        elif of not in present:
            received = (record.get("registry") or {}).get("received_utc") or ""
            if of not in replays or (received, record["run_id"]) > (
                (replays[of].get("registry") or {}).get("received_utc") or "",
                replays[of]["run_id"],
            ):
                replays[of] = record
    kept += replays.values()
    return kept, len(records) - len(kept)


def _robust(values: list[float]) -> tuple[float, float, float | None, str]:
    """Median, MAD, the sigma estimate robust_z divides by (None: all equal) and its kind."""
    median = statistics.median(values)
    deviations = [abs(v - median) for v in values]
    mad = statistics.median(deviations)
    if mad > 0:
        return median, mad, _MAD_TO_SIGMA * mad, "MAD"
    mean_ad = statistics.fmean(deviations)
    if mean_ad > 0:
        return median, mad, _MEAN_AD_TO_SIGMA * mean_ad, "mean absolute deviation (MAD = 0)"
    return median, mad, None, "none (all values equal)"


def compare(
    records: Iterable[Mapping[str, Any]],
    method: str = "robust_z",
    threshold: float = 3.5,
    pass_band: PassBands | None = None,
    newest_only: bool = True,
) -> Comparison:
    """Each drive's parameters scored against the fleet's (the module's docstring has the
    formulas); one row per drive, its newest run (``newest_only``) or one row per run.

    Raises :class:`ConfigError` for a ``pass_band`` of the model's that names a parameter no run has.
    """
    if method not in METHODS:
        raise ValueError(f"method: {method!r} is not one of {', '.join(METHODS)}")
    if not (threshold > 0 and math.isfinite(threshold)):
        raise ValueError(f"threshold: a finite number > 0 expected, got {threshold}")
    samples, left_out = _without_replays_of_present_runs(records)
    notes: list[str] = []
    if left_out:
        notes.append(
            f"{left_out} replay(s) left out: a replay re-identifies a recorded run, which counts"
            " once (as its live run, else as its newest replay)"
        )
    if newest_only:
        chosen, fallbacks = _newest_per_drive(samples)
        notes += fallbacks
    else:
        chosen = sorted(samples, key=lambda r: (drive_label(r), _time_key(r)))
    models = sorted({str(r["drive"].get("model")) for r in chosen})
    model = chosen[0]["drive"].get("model") if len(models) == 1 else None
    if len(models) > 1:
        notes.append(f"records of several models ({', '.join(models)}): compare one at a time")
    names: list[str] = []
    for record in chosen:
        names += [n for n in record["parameters"] if n not in names]
    given = (pass_band or {}).get(str(model), {})
    unknown = [name for name in given if name not in names]
    if unknown:
        # a band for a name no run has is a typo or the wrong model's file: never ignored
        raise ConfigError(
            f"pass band {model}.{unknown[0]}: no such parameter in the runs of model {model}"
            f" (they have: {', '.join(names) or 'none'})"
        )
    if pass_band and model is not None and str(model) not in pass_band:
        notes.append(
            f"pass band: none given for model {model} (the file has: {', '.join(pass_band)}):"
            " every band derived from the fleet"
        )
    fleet: dict[str, Fleet] = {}
    scores: dict[str, list[float | None]] = {}
    for name in names:
        entries = [r["parameters"].get(name) or {} for r in chosen]
        values = [e.get("value") for e in entries]
        present = [v for v in values if v is not None]
        unit = next((e.get("unit") for e in entries if e.get("unit")), None)
        units = sorted({str(e.get("unit")) for e in entries if e.get("value") is not None})
        if len(present) < MIN_FLEET or len(units) > 1:
            if len(units) > 1:  # another config's input unit: the values are no one fleet
                notes.append(
                    f"{name}: values in {len(units)} units ({', '.join(units)}): no scores"
                )
                kind, unit = "none (values in several units)", None
            else:
                notes.append(
                    f"{name}: {len(present)} drive(s) with a value, fewer than {MIN_FLEET}:"
                    " no scores"
                )
                kind = "none (too few drives)"
            band = given.get(name)
            fleet[name] = Fleet(
                len(present),
                statistics.median(present) if present and len(units) == 1 else None,
                None,
                None,
                kind,
                band,
                "config" if band else None,
                unit,
            )
            scores[name] = [None] * len(chosen)
            continue
        median, mad, sigma, kind = _robust(present)
        if method == "robust_z":
            z = [
                None if v is None else (0.0 if sigma is None else (v - median) / sigma)
                for v in values
            ]
            scale = sigma
        else:
            sigmas = [
                None
                if e.get("half_width") is None
                else e["half_width"] / _sigma_factor(r.get("confidence_level"))
                for e, r in zip(entries, chosen)
            ]
            known = [s for s, v in zip(sigmas, values) if s is not None and v is not None]
            if len(known) < len(present):
                notes.append(
                    f"{name}: {len(present) - len(known)} run(s) without an interval: no score"
                )
            typical = statistics.median([s * s for s in known]) if known else 0.0
            # a product, not ** 2: values near the float range (a diverging run's) overflow to
            # inf rather than raise OverflowError
            spread = (_MAD_TO_SIGMA * mad) * (_MAD_TO_SIGMA * mad)
            sigma_fleet = math.sqrt(max(0.0, spread - typical))
            z = []
            for v, s in zip(values, sigmas):
                if v is None or s is None:
                    z.append(None)
                    continue
                denominator = math.sqrt(s * s + sigma_fleet * sigma_fleet)
                z.append(
                    (v - median) / denominator
                    if denominator > 0
                    else (0.0 if v == median else None)
                )
            scale, kind = sigma_fleet, "sigma_fleet (MAD less the intervals' median variance)"
        # inf / inf (values apart by more than the float range): no score rather than NaN
        scores[name] = [None if score is not None and math.isnan(score) else score for score in z]
        if name in given:
            band, source = given[name], "config"
        elif mad > 0:
            half = threshold * _MAD_TO_SIGMA * mad
            band, source = (median - half, median + half), "fleet"
        else:
            band, source = None, None  # MAD = 0: a band of zero width would pass only the median
        fleet[name] = Fleet(len(present), median, mad, scale, kind, band, source, unit)
    rows = []
    for index, record in enumerate(chosen):
        cells: dict[str, Cell] = {}
        for name in names:
            entry = record["parameters"].get(name) or {}
            value, score = entry.get("value"), scores[name][index]
            band = fleet[name].band
            cells[name] = Cell(
                value=value,
                half_width=entry.get("half_width"),
                z=score,
                outlier=score is not None and abs(score) > threshold,
                in_band=None if band is None or value is None else band[0] <= value <= band[1],
            )
        rows.append(
            Row(
                drive=drive_label(record),
                run_id=record["run_id"],
                started_utc=record.get("started_utc"),
                reason=record.get("reason"),
                cells=cells,
                outliers=[n for n, c in cells.items() if c.outlier],
                out_of_band=[n for n, c in cells.items() if c.in_band is False],
            )
        )
    return Comparison(model, method, threshold, names, fleet, rows, notes)


def one_drive(records: Iterable[Mapping[str, Any]], asked: str) -> list[Mapping[str, Any]]:
    """``records`` (those a name, serial or ``NAME@HOST`` matched) if they are of one drive, as
    :func:`drive_label` and the model tell drives apart (``compare``'s rows, within a model).

    Raises :class:`ValueError` naming the drives when they are of several: a name that several
    drives share (on other hosts, with other serials), or a serial that drives of several models
    share (serials are unique per maker, not per fleet), would mix their parameters in one history.
    """
    records = list(records)
    drives = sorted({(drive_label(r), str(r["drive"].get("model"))) for r in records})
    if len(drives) > 1:
        labels = [label for label, _ in drives]
        shown = [
            f"{label} of model {model}" if labels.count(label) > 1 else label
            for label, model in drives
        ]
        pick = "a serial, or NAME@HOST for a drive without one"
        if len(set(labels)) < len(labels):  # one label, several models: only --model tells them
            pick += "; and --model M (over Zenoh ?model=M) for a serial several models share"
        raise ValueError(
            f"{asked!r} names {len(drives)} drives ({', '.join(shown)}): give one of these ({pick})"
        )
    return records


def history_columns(rows: Iterable[Mapping[str, Any]]) -> list[tuple[str, str | None]]:
    """The (parameter, unit) pairs of :func:`history`'s rows, in order of appearance: a parameter
    whose unit changed between runs (another config) is one column per unit, never one mixed."""
    columns: list[tuple[str, str | None]] = []
    for row in rows:
        for name, entry in row["parameters"].items():
            if (name, entry.get("unit")) not in columns:
                columns.append((name, entry.get("unit")))
    return columns


def history(records: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """A drive's runs in time order (start, else arrival): run id, times, how the run ended,
    verdict, and each parameter's value, unit and half-width."""
    return [
        {
            "run_id": r["run_id"],
            "started_utc": r.get("started_utc"),
            "host": r.get("host"),
            "reason": r.get("reason"),
            "verdict": r.get("verdict"),
            "confidence_level": r.get("confidence_level"),
            "parameters": {
                n: {k: p.get(k) for k in ("value", "unit", "half_width")}
                for n, p in r["parameters"].items()
            },
        }
        for r in sorted(records, key=_time_key)
    ]
