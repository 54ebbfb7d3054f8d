"""``pieso-sim --config configs/emulator/pme1r.yaml``: the PME1R drive emulator as a process.

Runs until SIGTERM/SIGINT (exit 0), then prints its stats as one JSON line on stdout. A bad config or
a bus that cannot open: one line on stderr, exit 2. The ``exit`` fault knob: immediate ``os._exit``
with the configured code, no goodbye frames (a crash). ``--drives N``: N drives of the config on the
bus from one thread (:mod:`sim.rig`); ``--config`` given more than once: one drive per config, of
any protocols and parameters, on the first config's bus; the stopped line lists each one's stats
under ``drives``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from drivers.bus import open_bus
from drivers.errors import DriveError
from pieso_hil.errors import ConfigError
from sim.config import load_emulator_config
from sim.emulator import Emulator
from sim.rig import EmulatorRig, check_rig, rig_configs


def _crash(code: int) -> None:
    sys.stdout.flush()
    os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="pieso-sim", description="PME1R drive emulator on a CAN bus"
    )
    parser.add_argument(
        "--config",
        required=True,
        action="append",
        help="emulator YAML (see configs/emulator/pme1r.yaml); repeat for a rig of mixed drives",
    )
    parser.add_argument(
        "--drives",
        type=int,
        default=1,
        metavar="N",
        help="emulate N drives on the bus (node ids node_id..node_id+N-1, seeds seed+i), one thread",
    )
    parser.add_argument(
        "--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="pieso-sim %(levelname)s %(name)s: %(message)s"
    )
    try:
        loaded = [load_emulator_config(path) for path in args.config]
        config = loaded[0]
        if len(loaded) > 1 and args.drives != 1:
            raise ValueError(
                "--drives: give one --config per drive, or --drives N with a single --config"
            )
        configs = rig_configs(config, args.drives) if args.drives != 1 else loaded
        check_rig(
            configs, [f"--config {path}" for path in args.config] if len(loaded) > 1 else None
        )
        bus = open_bus(config.bus)
    except (ConfigError, DriveError, ValueError) as error:
        print(f"pieso-sim: {error}", file=sys.stderr)
        return 2
    runner: Emulator | EmulatorRig
    if len(configs) == 1:
        runner = Emulator(config, bus, on_crash=_crash)
        started = {"node_id": config.node_id, "true_parameters": list(runner.true_parameters)}
    else:  # one thread for every drive; a drive's crash knob silences it, not the process
        runner = EmulatorRig(configs, bus)
        started = {
            "node_ids": [c.node_id for c in configs],
            "protocols": [c.protocol for c in configs],
            "true_parameters": [list(e.true_parameters) for e in runner.emulators],
        }
    done = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    runner.start()
    print(json.dumps({"event": "started", "protocol": config.protocol, **started}), flush=True)
    while not done.wait(0.2) and runner.running:
        pass
    runner.stop()
    runner.join(2.0)
    try:
        bus.shutdown()
    except Exception as error:
        logging.getLogger(__name__).warning("bus shutdown: %s", error)
    if isinstance(runner, Emulator):
        stopped, failed = runner.stats_dict(), runner.stats.crashed
    else:
        stopped, failed = {"drives": [e.stats_dict() for e in runner.emulators]}, runner.failed
    print(json.dumps({"event": "stopped", **stopped}, default=str), flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
