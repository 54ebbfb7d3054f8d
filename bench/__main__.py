"""``python -m bench``: run every benchmark and print its figures."""

from __future__ import annotations

import platform

from . import observer_cost, paper, replay_throughput, service_tick


def main() -> None:
    print(f"machine: {platform.node()} · {platform.machine()} · {platform.python_implementation()} {platform.python_version()}")
    observer_cost.main()
    paper.main()
    service_tick.main()
    replay_throughput.main()


if __name__ == "__main__":
    main()
