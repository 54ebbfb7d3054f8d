"""What the Zenoh sink and the Zenoh CLI clients share: key expressions, the payload schema
version, JSON encoding and the loading of Zenoh JSON5 configs with the project's network rules.

Importing this module does not import zenoh; the functions that need it import it themselves, so
configs load (and are checked) where zenoh is not installed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pieso_hil.errors import PiesoError
from pieso_hil.jsonsafe import plain
from pieso_hil.paths import RELATIVE_PATHS, project_path

__all__ = [
    "CONTROL_COMMANDS",
    "DEFAULT_CONFIG",
    "REGISTRY_PREFIX",
    "RESERVED_DRIVE_NAMES",
    "RESULTS",
    "SCHEMA",
    "ZenohConfigError",
    "check_config_file",
    "check_endpoint",
    "client_config",
    "control_key",
    "drop_query",
    "key",
    "listen_endpoints",
    "load_config",
    "matching",
    "query_parameters",
    "registry_key",
    "resolve_config_path",
    "to_json",
]

#: Version of every JSON payload on the wire (``schema`` field); raised on incompatible changes.
SCHEMA = 1
#: The queryables under ``pieso/<drive>/control/``.
CONTROL_COMMANDS = ("start", "stop", "freeze", "resume", "excitation")
#: The fleet registry's key space (``pieso-hil registry serve``, docs/registry.md).
REGISTRY_PREFIX = "pieso/registry"
#: Drive names that would land in another key space than a drive's.
RESERVED_DRIVE_NAMES = ("registry",)
#: Every drive's result: puts of final run records, and the queryable (``?record``: as a record).
RESULTS = "pieso/*/result"
#: Where the default Zenoh config lives, relative to the working directory or the project root.
DEFAULT_CONFIG = "configs/zenoh/loopback.json5"
_ENDPOINT = re.compile(r"^(tcp|tls|quic|unixsock-stream)/(?P<address>[^#?]+)")
_ZENOH_DEFAULT_LISTEN = {"router": ["tcp/[::]:7447"], "peer": ["tcp/[::]:0"]}
_WILDCARD_HOSTS = ("0.0.0.0", "[::]", "::", "*")
#: Relative file paths inside a Zenoh config, resolved against the config file's own folder.
_PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


class ZenohConfigError(PiesoError, ValueError):
    """A Zenoh config that cannot be used; ``str()`` is one line naming the file or endpoint."""


def key(drive: str, leaf: str) -> str:
    """``pieso/<drive>/<leaf>``: the key expression of one of a drive's topics."""
    return f"pieso/{drive}/{leaf}"


def registry_key(leaf: str) -> str:
    """``pieso/registry/<leaf>``: one of the registry's queryables (store, list, show/RUN, ...)."""
    return f"{REGISTRY_PREFIX}/{leaf}"


def query_parameters(query: Any) -> dict[str, str]:
    """A query's selector parameters (``a=1;b``) as a dict (``b`` maps to "")."""
    text = str(query.parameters or "")
    pairs = (item.split("=", 1) for item in text.split(";") if item)
    return {pair[0]: (pair[1] if len(pair) > 1 else "") for pair in pairs}


def drop_query(query: Any) -> None:
    """Finalise ``query`` now that it is answered: one Python keeps alive (a traceback a log record
    holds) would leave its querier waiting for the time-out, then with a "Timeout" error reply."""
    try:
        query.drop()
    except Exception:  # dropped already
        pass


def control_key(drive: str, command: str) -> str:
    """``pieso/<drive>/control/<command>``."""
    return f"pieso/{drive}/control/{command}"


def to_json(document: dict[str, Any]) -> str:
    """Compact, standard JSON (no NaN: non-finite numbers become null)."""
    return json.dumps(plain(document), separators=(",", ":"), allow_nan=False)


def check_endpoint(endpoint: str, listen: bool) -> str:
    """Return ``endpoint`` if it is usable here; listening on every interface is refused."""
    match = _ENDPOINT.match(endpoint) if isinstance(endpoint, str) else None
    if match is None:
        raise ZenohConfigError(
            f"endpoint {endpoint!r}: expected PROTOCOL/HOST:PORT with protocol tcp, tls, quic or unixsock-stream (e.g. tcp/127.0.0.1:7447)"
        )
    address = match.group("address")
    host = address.rsplit(":", 1)[0] if ":" in address else address
    if listen and host in _WILDCARD_HOSTS:
        raise ZenohConfigError(
            f"endpoint {endpoint!r}: listening on every interface is not allowed; name the address (e.g. tcp/127.0.0.1:7447)"
        )
    return endpoint


def resolve_config_path(path: str | Path) -> Path:
    """A Zenoh config path as given, else (relative paths) under the project root; may not exist."""
    return project_path(path)


def check_config_file(path: str | Path) -> Path:
    """The resolved path of a readable Zenoh JSON5 config; parsed by zenoh where it is installed."""
    resolved = resolve_config_path(path)
    try:
        resolved.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ZenohConfigError(f"{path}: no such file ({RELATIVE_PATHS})") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ZenohConfigError(f"{path}: cannot read ({error})") from None
    try:
        import zenoh  # noqa: F401  (only to parse; configs load without zenoh)
    except ImportError:
        return resolved
    load_config(resolved)
    return resolved


def _get(config: Any, name: str) -> Any:
    text = config.get_json(name)
    return json.loads(text) if isinstance(text, str) else text


def _insert(config: Any, name: str, value: Any) -> None:
    config.insert_json5(name, json.dumps(value))


def load_config(
    path: str | Path,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
) -> Any:
    """A ``zenoh.Config`` from a JSON5 file with the overrides given, under this project's rules.

    Multicast scouting is always off, a peer or router never falls back to zenoh's default of
    listening on every interface (no endpoint given means no listener), a file turned into a
    client by ``mode="client"`` does not keep the file's listeners (a client reaches the others
    through its router, whose port the file's peer listener often is; ``listen`` gives it one),
    and relative file paths in the config (user dictionary, TLS material) are read from the
    config file's folder.
    """
    import zenoh

    path = resolve_config_path(path)
    try:
        config = zenoh.Config.from_file(str(path))
    except zenoh.ZError as error:
        raise ZenohConfigError(f"{path}: not a usable Zenoh config ({_one_line(error)})") from None
    except OSError as error:
        raise ZenohConfigError(f"{path}: cannot read ({error})") from None
    try:
        if mode is not None:
            _insert(config, "mode", mode)
        if listen is not None:
            _insert(config, "listen/endpoints", list(listen))
        elif mode == "client":
            _insert(config, "listen/endpoints", [])
        if connect is not None:
            _insert(config, "connect/endpoints", list(connect))
        _insert(config, "scouting/multicast/enabled", False)
        endpoints = _get(config, "listen/endpoints")
        if isinstance(endpoints, dict):  # per mode; zenoh's own defaults listen on every interface
            chosen = endpoints.get(_get(config, "mode") or "peer")
            endpoints = (
                [] if endpoints == _ZENOH_DEFAULT_LISTEN or not isinstance(chosen, list) else chosen
            )
            _insert(config, "listen/endpoints", endpoints)
        for endpoint in endpoints:
            check_endpoint(endpoint, listen=True)
        for endpoint in _get(config, "connect/endpoints") or []:
            check_endpoint(endpoint, listen=False)
        for name in _PATH_KEYS:
            value = _get(config, name)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                _insert(config, name, str((path.parent / value).resolve()))
    except zenoh.ZError as error:
        raise ZenohConfigError(f"{path}: {_one_line(error)}") from None
    except ZenohConfigError as error:
        raise ZenohConfigError(f"{path}: {error}") from None
    return config


def listen_endpoints(config: Any) -> list[str]:
    """The listen endpoints of a loaded config (a list, after :func:`load_config`)."""
    endpoints = _get(config, "listen/endpoints")
    return list(endpoints) if isinstance(endpoints, list) else []


def client_config(
    path: str | Path, connect: Sequence[str] | None = None, mode: str = "peer"
) -> tuple[Any, list[str]]:
    """A config for a CLI client (watch, query): no listener, connects to ``connect`` or, if none
    is given, to the endpoints the file listens or connects on; retries quickly until it is up.

    Peer mode (the default) opens even when nothing listens yet and connects once the service
    or router appears; client mode needs the router to be up when it opens.
    Returns the config and the endpoints it connects to.
    """
    import zenoh

    base = load_config(path)
    targets = (
        list(connect)
        if connect
        else listen_endpoints(base) or list(_get(base, "connect/endpoints") or [])
    )
    if not targets:
        raise ZenohConfigError(f"{path}: no endpoint to connect to; give --connect tcp/HOST:PORT")
    config = load_config(path, mode=mode, listen=[], connect=targets)
    try:
        _insert(config, "connect/exit_on_failure", mode == "client")
        # retry briefly so that a client started before its service misses little of it
        _insert(
            config,
            "connect/retry",
            {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2},
        )
    except zenoh.ZError as error:
        raise ZenohConfigError(f"{path}: {_one_line(error)}") from None
    return config, targets


def matching(entity: Any) -> bool:
    """Whether a publisher or querier has a match. The 1.x stubs say ``bool``, but the property is
    a ``MatchingStatus`` object (always truthy); its ``matching`` field is the answer."""
    status = entity.matching_status
    return bool(getattr(status, "matching", status))


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return re.sub(r" at /\S+\.rs:\d+\.?", "", text)
