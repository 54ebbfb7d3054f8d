"""``pieso-hil``: the command line. Bad input ends in one line on stderr and a non-zero exit code."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from .errors import ConfigError

__all__ = ["main", "EXIT_OK", "EXIT_USAGE", "EXIT_CONFIG"]

EXIT_OK = 0
EXIT_FAILURE = 1  # the job ran and failed (diverged, faulted)
EXIT_USAGE = 2  # bad command line (argparse's own code)
EXIT_CONFIG = 3  # bad config file
EXIT_INTERRUPTED = 130

#: Modules that add their own subcommands (``add_commands(subparsers)``).
EXTENSIONS = ("pieso_hil.zenoh_cli", "pieso_hil.rerun_cli")


def _format_vector(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


def _simulate(args: argparse.Namespace) -> int:
    from .config import ScenarioConfig, load_config
    from .simulate import run_continuous_reference, run_scenario, summarise

    config = load_config(args.config, ScenarioConfig)
    run = run_scenario(config)
    reference = run_continuous_reference(config) if args.continuous_reference else None
    result = summarise(run, reference)
    names = result["parameter_names"]
    if result["diverged"]:
        print(f"{config.name}: the observer diverged at t = {result['diverged_at']:.3f} s (see README, 'Choosing bounds')", file=sys.stderr)
    width = max(len(name) for name in names)
    print(f"{config.name}: {result['samples']} samples at {result['observer_rate_hz']:g} Hz in {result['wall_s']:.2f} s")
    for name, true, final in zip(names, result["theta_true"], result["theta_hat_final"]):
        print(f"  {name:<{width}}  true {true:>10.6g}  identified {final:>10.6g}")
    t5, t1 = result["t5"], result["t1"]
    print(
        f"  ||theta_tilde||/||theta|| = {result['relative_error_final']:.3%} at {run.t[-1]:g} s; "
        f"t5 = {'never' if t5 is None else f'{t5:.2f} s'}, t1 = {'never' if t1 is None else f'{t1:.2f} s'}"
    )
    print(f"  rms state error (last 10 s) {_format_vector(result['rms_state_error_last10s'])}, disturbance {result['rms_disturbance_error_last10s']:.3g}")
    if any(result["hit_bounds"]):
        hit = [name for name, flag in zip(names, result["hit_bounds"]) if flag]
        print(f"  theta_hat reached its projection bounds: {', '.join(hit)}")
    if reference is not None:
        print(f"  continuous-time observer: {_format_vector(result['continuous_reference']['theta_hat_final'])} "
              f"(discrete differs by {result['continuous_reference']['relative_difference_final']:.2e})")
    if args.out:
        from .results import write_json

        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json(out, result)
        print(f"  result: {args.out}")
    return EXIT_FAILURE if result["diverged"] else EXIT_OK


def _run(args: argparse.Namespace) -> int:
    from .config import RunConfig, load_config
    from .results import ResultsError
    from .service import Service
    from .status import StatusLine

    config = load_config(args.config, RunConfig)
    if args.rerun:
        from .sinks.rerun_config import RerunSinkConfig

        try:
            rerun = RerunSinkConfig.from_cli(args.rerun, config.sinks.rerun)
        except ValueError as error:
            raise ConfigError(f"--rerun: {error}") from None
        config = config.model_copy(update={"sinks": config.sinks.model_copy(update={"rerun": rerun})})
    if args.duration is not None and not (args.duration > 0 and args.duration == args.duration):
        raise ConfigError(f"--duration: must be a number of seconds > 0, got {args.duration}")
    try:
        service = Service(config, duration_s=args.duration, out_dir=Path(args.out) if args.out else None, status=StatusLine(config.sinks.status_line))
        outcome = service.run()
    except ResultsError as error:
        print(f"pieso-hil: {error}", file=sys.stderr)
        return 4
    identified = outcome.identified
    names = identified["parameter_names"]
    width = max(len(n) for n in names)
    verdict = identified["convergence"]["verdict"]
    print(f"{config.drive.name}: {outcome.reason} after {outcome.run['loop']['ticks']} ticks ({verdict})")
    for name in names:
        entry = identified["parameters"][name]
        true = entry.get("emulator_true")
        beside = f"   emulator true {true:>10.5g}" if true is not None else ""
        print(f"  {name:<{width}}  identified {entry['value']:>10.5g} {entry['unit']:<10}{beside}")
    if "relative_error_vs_emulator" in identified["convergence"]:
        print(f"  ||theta_tilde|| / ||theta|| = {identified['convergence']['relative_error_vs_emulator']:.2%}")
    if outcome.fault is not None:
        print(f"pieso-hil: fault: {outcome.fault.code}: {outcome.fault.message}", file=sys.stderr)
    for warning in outcome.warnings:
        print(f"pieso-hil: warning: {warning}", file=sys.stderr)
    print(f"  results: {outcome.run_dir}")
    return outcome.exit_code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="pieso-hil", description="Identify motor-drive dynamics with the PIESO observer.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    simulate = commands.add_parser("simulate", help="run a simulated scenario (the paper's tables in configs/paper/)")
    simulate.add_argument("config", help="scenario YAML")
    simulate.add_argument("--out", help="write the result JSON here")
    simulate.add_argument("--continuous-reference", action="store_true", help="also run the continuous-time observer and compare")
    simulate.set_defaults(handler=_simulate)

    run = commands.add_parser("run", help="identify a drive live over CAN (or the in-process emulator)")
    run.add_argument("config", help="run YAML (configs/pme1r_demo.yaml runs against the emulator)")
    run.add_argument("--duration", type=float, help="seconds to run (default: the config's duration_s)")
    run.add_argument("--out", help="results root folder (default: the config's results.dir)")
    run.add_argument(
        "--rerun",
        action="append",
        metavar="MODE",
        help="Rerun dashboard: save | serve | connect=URL | spawn (repeatable; README, 'Rerun')",
    )
    run.set_defaults(handler=_run)
    for module in EXTENSIONS:
        importlib.import_module(module).add_commands(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args))
    except ConfigError as error:
        print(f"pieso-hil: config error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except KeyboardInterrupt:
        print("pieso-hil: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
