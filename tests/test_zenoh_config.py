"""The Zenoh sink's config and the Zenoh JSON5 files: one-line errors, loopback only, no multicast."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from pieso_hil.config import RunConfig, load_config
from pieso_hil.errors import ConfigError
from pieso_hil.sinks.zenoh.config import ZenohSinkConfig
from pieso_hil.sinks.zenoh.keys import ZenohConfigError, client_config, listen_endpoints
from pieso_hil.sinks.zenoh.keys import load_config as load_zenoh_config
from tests.test_zenoh_helpers import REPO, free_port, loopback_json5, run_config

SHIPPED = sorted((REPO / "configs" / "zenoh").glob("*.json5"))


def _config_error(tmp_path: Path, zenoh_section: dict) -> str:
    path = run_config(tmp_path, zenoh_section)
    with pytest.raises(ConfigError) as caught:
        load_config(path, RunConfig)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_defaults_load_the_shipped_loopback_config(tmp_path: Path) -> None:
    config = load_config(run_config(tmp_path, {}), RunConfig).sinks.zenoh
    assert config == ZenohSinkConfig()
    assert (config.config, config.params_hz, config.status_hz, config.state_decimation) == (
        "configs/zenoh/loopback.json5",
        10.0,
        1.0,
        1,
    )


def test_missing_zenoh_config_is_one_line_naming_the_field(tmp_path: Path) -> None:
    message = _config_error(tmp_path, {"config": str(tmp_path / "absent.json5")})
    assert "sinks.zenoh.config" in message and "no such file" in message


def test_unparsable_zenoh_config_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', listen: ")
    message = _config_error(tmp_path, {"config": str(bad)})
    assert "sinks.zenoh.config" in message and "not a usable Zenoh config" in message


@pytest.mark.parametrize(
    ("section", "expected"),
    [
        (
            {"listen": ["tcp/0.0.0.0:7447"]},
            "sinks.zenoh.listen: endpoint 'tcp/0.0.0.0:7447': listening on every interface is not allowed",
        ),
        (
            {"connect": ["127.0.0.1:7447"]},
            "sinks.zenoh.connect: endpoint '127.0.0.1:7447': expected PROTOCOL/HOST:PORT",
        ),
        ({"params_hz": 0}, "sinks.zenoh.params_hz"),
        ({"queue_capacity": 0}, "sinks.zenoh.queue_capacity"),
        ({"mode": "router"}, "sinks.zenoh.mode"),
        ({"rate": 5}, "sinks.zenoh.rate: unknown key"),
    ],
)
def test_bad_fields_name_themselves(tmp_path: Path, section: dict, expected: str) -> None:
    assert expected in _config_error(tmp_path, section)


def test_a_file_listening_everywhere_is_refused(tmp_path: Path) -> None:
    wide = tmp_path / "wide.json5"
    wide.write_text(json.dumps({"mode": "peer", "listen": {"endpoints": ["tcp/[::]:7447"]}}))
    with pytest.raises(ZenohConfigError, match="listening on every interface is not allowed"):
        load_zenoh_config(wide)


def test_no_listen_endpoint_means_no_listener_not_zenohs_default(tmp_path: Path) -> None:
    bare = tmp_path / "bare.json5"
    bare.write_text('{ mode: "peer" }')
    config = load_zenoh_config(bare)
    assert listen_endpoints(config) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_configs_disable_multicast_themselves_and_name_loopback(path: Path) -> None:
    raw = zenoh.Config.from_file(str(path))  # the file as written, before the loader's rules
    assert json.loads(raw.get_json("scouting/multicast/enabled")) is False
    assert json.loads(raw.get_json("scouting/gossip/enabled")) is False
    config = load_zenoh_config(path)
    expected = "tls/127.0.0.1:7447" if path.name.startswith("tls_") else "tcp/127.0.0.1:7447"
    for endpoint in listen_endpoints(config) + json.loads(config.get_json("connect/endpoints")):
        assert endpoint == expected


def test_client_config_connects_where_the_service_listens(tmp_path: Path) -> None:
    config, targets = client_config(loopback_json5(tmp_path / "z.json5", 7999))
    assert targets == ["tcp/127.0.0.1:7999"]
    assert listen_endpoints(config) == []
    assert json.loads(config.get_json("mode")) == "peer"


def test_acl_router_reads_its_dictionary_beside_itself() -> None:
    config = load_zenoh_config(REPO / "configs" / "zenoh" / "acl_router.json5")
    dictionary = Path(json.loads(config.get_json("transport/auth/usrpwd/dictionary_file")))
    assert dictionary == REPO / "configs" / "zenoh" / "acl_users.txt" and dictionary.exists()


def test_a_client_keeps_no_listener_of_the_file_so_it_joins_the_router_on_that_port(
    tmp_path: Path,
) -> None:
    """``mode: client`` over the shipped kind of file (a peer listening on 7447, where the router of
    docs/registry.md listens): the client connects there and listens nowhere, unless told to."""
    port, other = free_port(), free_port()
    path = loopback_json5(tmp_path / "z.json5", port)
    router = zenoh.open(load_zenoh_config(path))  # listening on the file's port
    try:
        config = load_zenoh_config(path, mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        assert listen_endpoints(config) == []
        zenoh.open(config).close()  # before: "Can not create a new TCP listener ... in use"
    finally:
        router.close()
    told = load_zenoh_config(path, mode="client", listen=[f"tcp/127.0.0.1:{other}"])
    assert listen_endpoints(told) == [f"tcp/127.0.0.1:{other}"]
