"""``pieso-hil query result`` / ``query control``: ask a running service over Zenoh, print it.

The query waits until a queryable is known (a query sent before the link is up would be lost);
nothing answering within ``--timeout``, an error reply or a refused command is exit code 1.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from pieso_hil.sinks.zenoh import client_base
from pieso_hil.sinks.zenoh.keys import control_key, key, matching

__all__ = ["main"]


def main(args: argparse.Namespace) -> int:
    """Ask ``args.drive``'s result or control queryable; print the first answer."""
    import yaml
    import zenoh

    client_base.check_positive(args.timeout, "--timeout")
    client_base.check_drive(args.drive)
    command_name = f"query {args.what}"
    selector = (
        key(args.drive, "result")
        if args.what == "result"
        else control_key(args.drive, args.command)
    )
    try:
        session, targets = client_base.open_client(args)
    except client_base.NoAnswer as error:
        return client_base.fail(command_name, str(error))
    deadline = time.monotonic() + args.timeout
    with client_base.Stop() as stop, session:
        querier = session.declare_querier(
            selector, target=zenoh.QueryTarget.ALL, timeout=args.timeout
        )
        # wait until a queryable is known, so that a query sent before the link is up is not lost
        while not matching(querier) and time.monotonic() < deadline and not stop.event.is_set():
            stop.event.wait(0.02)
        if stop.event.is_set():  # nothing was asked
            return client_base.interrupted(command_name, stop)
        if not matching(querier):
            return client_base.fail(
                command_name,
                f"no reply from {selector} within {args.timeout:g} s (is the service running, reachable at {', '.join(targets)} and are you allowed to ask?)",
            )
        payload = args.arguments if args.what == "control" else None
        pending = querier.get(payload=payload) if payload else querier.get()
        replies: list[Any] = []
        # polled, not iterated: iterating blocks a signal until every reply or the time-out
        while not stop.event.is_set():
            try:
                reply = pending.try_recv()
            except zenoh.ZError:  # closed: every reply is in, or the time-out passed
                break
            if reply is None:
                stop.event.wait(0.01)
            else:
                replies.append(reply)
        querier.undeclare()
        if stop.event.is_set():
            sent = (
                " after the command was sent: it may have been applied"
                if args.what == "control"
                else ""
            )
            return client_base.interrupted(command_name, stop, sent)
    documents: list[Any] = []
    for reply in replies:
        if reply.ok is None:
            return client_base.fail(
                command_name, f"{selector} answered with an error: {reply.err.payload.to_string()}"
            )
        try:
            documents.append(json.loads(reply.ok.payload.to_bytes()))
        except ValueError:
            return client_base.fail(
                command_name, f"{selector} answered with something that is not JSON"
            )
    if not documents:
        return client_base.fail(command_name, f"no reply from {selector} within {args.timeout:g} s")
    document = documents[0]
    if args.what == "result":
        print(
            json.dumps(document, indent=1)
            if args.json
            else yaml.safe_dump(document, sort_keys=False).rstrip()
        )
        return client_base.EXIT_OK
    print(json.dumps(document))
    return (
        client_base.EXIT_OK
        if isinstance(document, dict) and document.get("accepted")
        else client_base.EXIT_NO_ANSWER
    )
