"""``pieso-hil``: the command line. Bad input ends in one line on stderr and a non-zero exit code."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pieso_hil.errors import ConfigError
from pieso_hil.exit_codes import ExitCode

if TYPE_CHECKING:
    from pieso_hil.registry.replayed import ReplayRecorder

__all__ = ["main"]

#: Modules that add their own subcommands (``add_commands(subparsers)``).
EXTENSIONS = (
    "pieso_hil.sinks.zenoh.clients",
    "pieso_hil.sinks.rerun.clients",
    "pieso_hil.runtime.clear_faults",
    "pieso_hil.registry.cli",
)


def _format_vector(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


def _simulate(args: argparse.Namespace) -> int:
    from pieso_hil.config import ScenarioConfig, load_config
    from pieso_hil.offline.simulate import run_continuous_reference, run_scenario, summarise

    config = load_config(args.config, ScenarioConfig)
    run = run_scenario(config)
    reference = run_continuous_reference(config) if args.continuous_reference else None
    result = summarise(run, reference)
    names = result["parameter_names"]
    if result["diverged"]:
        print(
            f"{config.name}: the observer diverged at t = {result['diverged_at']:.3f} s (see README, 'Choosing bounds')",
            file=sys.stderr,
        )
    width = max(len(name) for name in names)
    print(
        f"{config.name}: {result['samples']} samples at {result['observer_rate_hz']:g} Hz in {result['wall_s']:.2f} s"
    )
    half_widths = result.get("half_width_final") or [None] * len(names)
    level = result.get("confidence", {}).get("level", 0.0)
    rows = zip(names, result["theta_true"], result["theta_hat_final"], half_widths)
    for name, true, final, half_width in rows:
        interval = "" if half_width is None else f" ± {half_width:.3g} ({level:.0%})"
        print(f"  {name:<{width}}  true {true:>10.6g}  identified {final:>10.6g}{interval}")
    t5, t1 = result["t5"], result["t1"]
    print(
        f"  ||theta_tilde||/||theta|| = {result['relative_error_final']:.3%} at {run.t[-1]:g} s; "
        f"t5 = {'never' if t5 is None else f'{t5:.2f} s'}, t1 = {'never' if t1 is None else f'{t1:.2f} s'}"
    )
    print(
        f"  rms state error (last 10 s) {_format_vector(result['rms_state_error_last10s'])}, disturbance {result['rms_disturbance_error_last10s']:.3g}"
    )
    if any(result["hit_bounds"]):
        hit = [name for name, flag in zip(names, result["hit_bounds"]) if flag]
        print(f"  theta_hat reached its projection bounds: {', '.join(hit)}")
    if reference is not None:
        print(
            f"  continuous-time observer: {_format_vector(result['continuous_reference']['theta_hat_final'])} "
            f"(discrete differs by {result['continuous_reference']['relative_difference_final']:.2e})"
        )
    if args.out:
        from pieso_hil.runtime.results import write_json

        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(out, result)
        print(f"  result: {args.out}")
    return ExitCode.FAILURE if result["diverged"] else ExitCode.OK


def _run(args: argparse.Namespace) -> int:
    from pieso_hil.config import RunConfig, load_config
    from pieso_hil.runtime.results import ResultsError
    from pieso_hil.runtime.service import Service
    from pieso_hil.runtime.status import StatusLine

    config = load_config(args.config, RunConfig)
    if args.rerun:
        from pieso_hil.sinks.rerun.config import RerunSinkConfig

        try:
            rerun = RerunSinkConfig.from_cli(args.rerun, config.sinks.rerun)
        except ValueError as error:
            raise ConfigError(f"--rerun: {error}") from None
        config = config.model_copy(
            update={"sinks": config.sinks.model_copy(update={"rerun": rerun})}
        )
        if config.rerun_problem():
            raise ConfigError(f"--rerun: {config.rerun_problem()}")
    if args.duration is not None and not (args.duration > 0 and args.duration == args.duration):
        raise ConfigError(f"--duration: must be a number of seconds > 0, got {args.duration}")
    try:
        service = Service(
            config,
            duration_s=args.duration,
            out_dir=Path(args.out) if args.out else None,
            status=StatusLine(config.sinks.status_line),
        )
        outcome = service.run()
    except ResultsError as error:
        print(f"pieso-hil: {error}", file=sys.stderr)
        return ExitCode.RESULTS
    ticks = outcome.run["loop"]["ticks"]
    if config.drives is None:
        _print_identified(config.drive.name, outcome.reason, ticks, outcome.identified)
    else:
        print(
            f"{config.drive.name}: {outcome.reason} after {ticks} ticks, {len(config.drives)} drives"
        )
        for name, identified in outcome.identified.items():
            drive = outcome.run["drives"][name]
            reason = (
                drive["reason"] if drive["stopped"] in (None, drive["reason"]) else drive["stopped"]
            )
            _print_identified(name, reason, ticks, identified)
    if outcome.fault is not None:
        print(f"pieso-hil: fault: {outcome.fault.code}: {outcome.fault.message}", file=sys.stderr)
    for warning in outcome.warnings:
        print(f"pieso-hil: warning: {warning}", file=sys.stderr)
    if outcome.unsaved:
        # the folder could not take them (full, read-only): what would have been written, in full,
        # on stdout; the files there are the last complete ones
        import json

        from pieso_hil.runtime.results import yaml_text

        print(f"  results: not written to {outcome.run_dir}; they follow")
        for name, document in outcome.unsaved.items():
            print(f"# {name}")
            # default=str and NaN allowed: a document the writer refused must still print
            print(
                yaml_text(document).rstrip("\n")
                if name.endswith(".yaml")
                else json.dumps(document, indent=1, default=str)
            )
        return outcome.exit_code
    print(f"  results: {outcome.run_dir}")
    if outcome.registry is not None:
        print(f"  registry: {outcome.registry}")
    return outcome.exit_code


def _print_identified(drive: str, reason: str, ticks: int, identified: dict[str, Any]) -> None:
    """A drive's identified parameters, derived quantities and verdict, as the run ends."""
    from pieso_hil.runtime.model_report import summary_lines

    names = identified["parameter_names"]
    width = max(len(n) for n in [*names, *identified.get("derived", {})])
    verdict = identified.get(
        "verdict", identified["convergence"]["verdict"]
    )  # with the model check
    print(f"{drive}: {reason} after {ticks} ticks ({verdict})")
    for name in names:
        entry = identified["parameters"][name]
        true = entry.get("emulator_true")
        beside = f"   emulator true {true:>10.5g}" if true is not None else ""
        half_width = entry.get("half_width")
        interval = f" ± {half_width:<9.3g}" if half_width is not None else " " * 12
        value = f"{entry['value']:>10.5g}{interval}"
        print(f"  {name:<{width}}  identified {value} {entry['unit']:<10}{beside}")
    for name, entry in identified.get("derived", {}).items():
        value = "    (none)" if entry["value"] is None else f"{entry['value']:>10.5g}"
        half_width = entry.get("half_width")
        interval = f" ± {half_width:<9.3g}" if half_width is not None else " " * 12
        print(
            f"  {name:<{width}}  derived    {value}{interval} {entry['unit']:<10} = {entry['formula']}"
        )
    confidence = identified.get("confidence", {})
    if confidence.get("fitted"):
        print(
            f"  intervals: {confidence['level']:.0%}, {confidence['method']}; weakest direction"
            f" {confidence['weakest_direction']} ± {confidence['weakest_half_width']:.3g}"
        )
    if "relative_error_vs_emulator" in identified["convergence"]:
        print(
            f"  ||theta_tilde|| / ||theta|| = {identified['convergence']['relative_error_vs_emulator']:.2%}"
        )
    for line in summary_lines(identified):
        print(line)


def _replay(args: argparse.Namespace) -> int:
    from pieso_hil.offline.batch import NothingToReplay, find_logs, names_one_log

    # the registry first: without it nothing is replayed (a batch's results would go unrecorded)
    registry = _replay_recorder(args.registry) if args.registry else None
    try:
        sources = find_logs(args.logs)
    except NothingToReplay as error:
        print(f"pieso-hil: replay: {error}", file=sys.stderr)
        return ExitCode.USAGE
    if len(args.logs) == 1 and names_one_log(args.logs[0]):  # reported in full, as before
        code, run_dir = _replay_single(args, sources[0])
        if code == ExitCode.OK and registry is not None and run_dir is not None:
            return registry.record(run_dir)
        return code
    if args.rerun:
        raise ConfigError("--rerun: a dashboard shows one log; replay the logs one at a time")
    return _replay_batch(args, sources, registry)


def _replay_recorder(db: str) -> ReplayRecorder:
    """``--registry DB`` opened before anything replays: a database it cannot use is exit 3."""
    from pieso_hil.registry.replayed import ReplayRecorder
    from pieso_hil.registry.store import RegistryError

    try:
        return ReplayRecorder(db)
    except RegistryError as error:
        raise ConfigError(f"--registry {db}: {error}") from None


def _replay_batch(
    args: argparse.Namespace, sources: list[Path], registry: ReplayRecorder | None
) -> int:
    """Every log of a folder, a glob or a list: a line per log, a total, and the exit code: 0 when
    every log replayed (and was recorded), else the failures' code (1 when they differ)."""
    import time

    from pieso_hil.offline.batch import BatchOptions, LogOutcome, preload, replay_many

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs: must be at least 1, got {args.jobs}")
    options = BatchOptions(
        Path(args.config) if args.config else None,
        tuple(args.set or ()),
        (args.start, args.stop),
        args.on_error,
        Path(args.out) if args.out else None,
    )
    codes: list[int] = []

    def report(outcome: LogOutcome) -> None:
        code = outcome.code
        if outcome.ok:
            print(outcome.line, flush=True)
            if registry is not None and outcome.run_dir is not None:
                code = registry.record(outcome.run_dir)
        else:
            print(f"pieso-hil: {outcome.line}", file=sys.stderr, flush=True)
        codes.append(code)

    began = time.perf_counter()
    preload()
    jobs = args.jobs or os.cpu_count() or 1
    outcomes = replay_many(sources, options, jobs, report)
    wall = time.perf_counter() - began
    samples = sum(outcome.samples for outcome in outcomes)
    good = sum(1 for outcome in outcomes if outcome.ok)
    rate = samples / wall if wall > 0 else 0.0
    failed = len(outcomes) - good
    print(
        f"{good} of {len(outcomes)} logs replayed: {samples} samples in {wall:.2f} s"
        f" ({rate:,.0f} samples/s, {min(jobs, len(sources))} jobs)"
        + (f"; {failed} failed" if failed else "")
    )
    bad = {code for code in codes if code != ExitCode.OK}
    if not bad:
        return ExitCode.OK
    return bad.pop() if len(bad) == 1 else ExitCode.FAILURE


def _replay_single(args: argparse.Namespace, source: Path) -> tuple[int, Path | None]:
    """One log, reported in full; the exit code and the folder written."""
    from pieso_hil.offline.batch import is_sample_csv, load_replay_config
    from pieso_hil.offline.replay import ReplayError, replay_csv, replay_log, write_replay_results
    from pieso_hil.runtime.results import ResultsError
    from pieso_hil.sinks.rerun.viewer import RerunViewerError

    config = load_replay_config(source, Path(args.config) if args.config else None, args.set or [])
    window = (args.start, args.stop)
    out_root = Path(args.out or config.results.dir)
    try:
        dashboard, run_dir = _replay_dashboard(args.rerun, config, out_root)
    except (ResultsError, OSError) as error:
        print(f"pieso-hil: {error}", file=sys.stderr)
        return ExitCode.RESULTS, None
    on_sample = dashboard.sample if dashboard is not None else None
    try:
        if source.suffix.lower() == ".csv" and is_sample_csv(source):
            replay = replay_csv
        else:
            replay = replay_log
        result = replay(source, config, window=window, on_error=args.on_error, on_sample=on_sample)
    except ReplayError as error:
        print(f"pieso-hil: replay stopped: {error}", file=sys.stderr)
        return ExitCode.FAILURE, None
    except RerunViewerError as error:  # the dashboard's viewer did not start
        print(f"pieso-hil: replay: rerun: {error}", file=sys.stderr)
        return ExitCode.FAILURE, None
    finally:
        sinks = {"rerun": dashboard.close()} if dashboard is not None else None
    counts = result.counts
    if counts.processed == 0:
        print(
            f"pieso-hil: replay: {source} holds no sample of drive {config.drive.name} ({config.drive.protocol}, node {config.drive.node_id})",
            file=sys.stderr,
        )
        return ExitCode.FAILURE, None
    try:
        run_dir = write_replay_results(result, out_root, run_dir=run_dir, sinks=sinks)
    except (ResultsError, OSError) as error:
        print(f"pieso-hil: {error}", file=sys.stderr)
        return ExitCode.RESULTS, None
    theta = result.pipeline.identification.observer.theta_hat
    names = result.pipeline.identification.observer.settings.parameter_names
    print(
        f"{source}: {counts.processed} samples in {result.wall_s:.2f} s ({result.samples_per_s:,.0f} samples/s)"
    )
    ident = result.pipeline.identification
    fit = None if ident.confidence is None else ident.confidence.intervals
    half_widths = [None] * len(names) if fit is None else list(fit.half_width_at(theta))
    shown = (
        f"{n} {v:.6g}" + ("" if h is None else f" ± {h:.3g}")
        for n, v, h in zip(names, theta, half_widths)
    )
    level = "" if fit is None else f", {fit.level:.0%} intervals"
    print("  " + "  ".join(shown) + f"  ({ident.verdict}{level})")
    for number, segment in enumerate(result.segments[1:], start=2):
        values = "  ".join(f"{n} {v:.6g}" for n, v in zip(names, segment.theta_hat))
        span = f"{segment.start_s:.3f}..{segment.end_s:.3f} s, {segment.processed} samples"
        print(f"  segment {number} (re-entry, {span}): {values}  ({segment.verdict})")
    if counts.drive_reported_input:
        print(
            f"  {counts.drive_reported_input} samples observed with the torque the drive reported"
            " applying (Get_Torques), not the host's command"
        )
    if counts.requests:
        print(f"  {counts.requests} remote requests (RTR) counted, not decoded")
    if counts.damaged:
        print(
            f"  skipped {counts.damaged} damaged lines or frames; the first: {counts.errors[0] if counts.errors else ''}"
        )
    print(f"  results: {run_dir}")
    return ExitCode.OK, run_dir


def _replay_dashboard(
    modes: list[str] | None, config: Any, out_root: Path
) -> tuple[Any, Path | None]:
    """The replay's Rerun dashboard for ``--rerun MODE`` and the run folder its run.rrd goes in."""
    if not modes:
        return None, None
    from pieso_hil.offline.dashboard import ReplayDashboard
    from pieso_hil.runtime.results import new_run_dir
    from pieso_hil.sinks.rerun.config import RerunSinkConfig

    try:
        rerun = RerunSinkConfig.from_cli(modes, config.sinks.rerun)
    except ValueError as error:
        raise ConfigError(f"--rerun: {error}") from None
    run_dir = new_run_dir(out_root, f"{config.drive.name}-replay")
    return ReplayDashboard(rerun, config, run_dir), run_dir


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="pieso-hil", description="Identify motor-drive dynamics with the PIESO observer."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    simulate = commands.add_parser(
        "simulate", help="run a simulated scenario (the paper's tables in configs/paper/)"
    )
    simulate.add_argument("config", help="scenario YAML")
    simulate.add_argument("--out", help="write the result JSON here")
    simulate.add_argument(
        "--continuous-reference",
        action="store_true",
        help="also run the continuous-time observer and compare",
    )
    simulate.set_defaults(handler=_simulate)

    run = commands.add_parser(
        "run", help="identify a drive live over CAN (or the in-process emulator)"
    )
    run.add_argument("config", help="run YAML (configs/pme1r_demo.yaml runs against the emulator)")
    run.add_argument(
        "--duration", type=float, help="seconds to run (default: the config's duration_s)"
    )
    run.add_argument("--out", help="results root folder (default: the config's results.dir)")
    run.add_argument(
        "--rerun",
        action="append",
        metavar="MODE",
        help="Rerun dashboard: save | serve | connect=URL | spawn (repeatable; README, 'Rerun')",
    )
    run.set_defaults(handler=_run)

    replay = commands.add_parser(
        "replay", help="identify offline from a CAN log (any python-can format) or a CSV of samples"
    )
    replay.add_argument(
        "logs",
        nargs="+",
        metavar="LOG",
        help="can.log / .asc / .blf / .csv of frames, or a CSV with columns t, u, position[, velocity];"
        " several, a folder (searched recursively) or a quoted glob replay as a batch",
    )
    replay.add_argument(
        "--config", help="run YAML (default: config.yaml beside the log, as in a run folder)"
    )
    replay.add_argument("--out", help="results root folder (default: the config's results.dir)")
    replay.add_argument(
        "--from", dest="start", type=float, help="start at this many seconds after the first frame"
    )
    replay.add_argument(
        "--to", dest="stop", type=float, help="stop at this many seconds after the first frame"
    )
    replay.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a config value, e.g. observer.bandwidth=20 (repeatable)",
    )
    replay.add_argument(
        "--on-error",
        choices=("skip", "stop"),
        default="skip",
        help="damaged lines: skip and count them, or stop (default skip)",
    )
    replay.add_argument(
        "--rerun",
        action="append",
        metavar="MODE",
        help="Rerun dashboard of the replay: save | serve | connect=URL | spawn (repeatable)",
    )
    replay.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="a batch's worker processes (default: the machine's cores)",
    )
    replay.add_argument(
        "--registry",
        metavar="DB",
        help="store each replay's result in this fleet registry (pieso_hil.registry)",
    )
    replay.set_defaults(handler=_replay)
    for module in EXTENSIONS:
        importlib.import_module(module).add_commands(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # warnings of workers (sinks, results writer) as one prefixed line each, like our own messages
    logging.basicConfig(level=logging.WARNING, format="pieso-hil: %(name)s: %(message)s")
    try:
        return int(args.handler(args))
    except ConfigError as error:
        # one line whatever the config's text held (a value's newline would start a second)
        message = str(error).replace("\r", "\\r").replace("\n", "\\n")
        print(f"pieso-hil: config error: {message}", file=sys.stderr)
        return ExitCode.CONFIG
    except KeyboardInterrupt:
        print("pieso-hil: interrupted", file=sys.stderr)
        return ExitCode.SIGINT
    except BrokenPipeError:
        return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
