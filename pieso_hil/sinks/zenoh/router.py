"""``pieso-hil router``: eclipse-zenoh's own router, where services and watchers meet.

It listens where ``--listen`` or the config says (nowhere is a config error) until a signal.
"""

from __future__ import annotations

import argparse

from pieso_hil.errors import ConfigError
from pieso_hil.sinks.zenoh import client_base
from pieso_hil.sinks.zenoh.keys import ZenohConfigError, check_endpoint

__all__ = ["main"]


def main(args: argparse.Namespace) -> int:
    """Listen until Ctrl-C or SIGTERM; exit code 1 when the endpoints cannot be listened on."""
    import zenoh

    from pieso_hil.sinks.zenoh.keys import listen_endpoints, load_config

    try:
        for endpoint in args.listen or []:
            check_endpoint(endpoint, listen=True)
        for endpoint in args.connect or []:
            check_endpoint(endpoint, listen=False)
        config = load_config(
            args.zenoh_config, mode="router", listen=args.listen, connect=args.connect
        )
    except ZenohConfigError as error:
        raise ConfigError(str(error)) from None
    endpoints = listen_endpoints(config)
    if not endpoints:
        raise ConfigError(
            f"router: {args.zenoh_config} listens nowhere; give --listen tcp/127.0.0.1:7447"
        )
    with client_base.Stop() as stop:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as error:
            return client_base.fail(
                "router",
                f"cannot listen on {', '.join(endpoints)}: {client_base.zenoh_message(error)}",
            )
        with session:
            print(
                f"pieso-hil router {session.zid()} listening on {', '.join(endpoints)} (Ctrl-C to stop)",
                flush=True,
            )
            stop.event.wait()
        print(f"pieso-hil router: stopped ({stop.signal})", flush=True)
    return client_base.EXIT_OK
