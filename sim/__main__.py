"""``pieso-sim --config configs/emulator/pme1r.yaml``: the PME1R drive emulator as a process.

Runs until SIGTERM/SIGINT (exit 0), then prints its stats as one JSON line on stdout. A bad config or
a bus that cannot open: one line on stderr, exit 2. The ``exit`` fault knob: immediate ``os._exit``
with the configured code, no goodbye frames (a crash).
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

from drivers.base import DriveError
from drivers.bus import open_bus
from pieso_hil.errors import ConfigError
from sim.config import load_emulator_config
from sim.emulator import Emulator


def _crash(code: int) -> None:
    sys.stdout.flush()
    os._exit(code)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pieso-sim", description="PME1R drive emulator on a CAN bus")
    parser.add_argument("--config", required=True, help="emulator YAML (see configs/emulator/pme1r.yaml)")
    parser.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="pieso-sim %(levelname)s %(name)s: %(message)s")
    try:
        config = load_emulator_config(args.config)
        bus = open_bus(config.bus)
    except (ConfigError, DriveError) as error:
        print(f"pieso-sim: {error}", file=sys.stderr)
        return 2
    emulator = Emulator(config, bus, on_crash=_crash)
    done = threading.Event()

    def _on_signal(signum: int, frame: Any) -> None:
        done.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    emulator.start()
    print(
        json.dumps({"event": "started", "protocol": config.protocol, "node_id": config.node_id,
                    "true_parameters": list(emulator.true_parameters)}),
        flush=True,
    )
    while not done.wait(0.2):
        if not emulator.running:
            break
    emulator.stop()
    emulator.join(2.0)
    try:
        bus.shutdown()
    except Exception as error:  # noqa: BLE001 - a gone remote server must not hide the stats
        logging.getLogger(__name__).warning("bus shutdown: %s", error)
    print(json.dumps({"event": "stopped", **emulator.stats_dict()}, default=str), flush=True)
    return 1 if emulator.stats.crashed else 0


if __name__ == "__main__":
    sys.exit(main())
