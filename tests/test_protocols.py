"""The table of protocols: each driver class states its facts once, and the config reads them."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from drivers.cia402 import Cia402Drive
from drivers.errors import DriveError
from drivers.odrive import ODriveDrive
from drivers.pme1r import PME1RDrive
from drivers.protocols import PROTOCOLS, check_node_id, protocol
from pieso_hil.config import RunConfig
from sim.config import EmulatorConfig

from .conftest import CONFIGS, run_cli


def test_the_table_lists_each_driver_class_by_its_config_name() -> None:
    assert {"pme1r": PME1RDrive, "odrive": ODriveDrive, "cia402": Cia402Drive} == PROTOCOLS
    assert (PME1RDrive.INPUT_UNIT, PME1RDrive.INPUT_RANGE, PME1RDrive.HIGHEST_NODE_ID) == (
        "V",
        10.0,
        15,
    )
    assert (ODriveDrive.INPUT_UNIT, ODriveDrive.INPUT_RANGE, ODriveDrive.HIGHEST_NODE_ID) == (
        "Nm",
        100.0,
        63,
    )
    assert (Cia402Drive.INPUT_UNIT, Cia402Drive.INPUT_RANGE, Cia402Drive.HIGHEST_NODE_ID) == (
        "Nm",
        100.0,
        127,
    )
    for cls in PROTOCOLS.values():
        assert cls.DBC_PATH.is_file()
    with pytest.raises(
        DriveError, match=r"unknown protocol 'canopen' \(known: pme1r, odrive, cia402\)"
    ):
        protocol("canopen")


@pytest.mark.parametrize(
    ("name", "lowest", "highest"), [("pme1r", 0, 15), ("odrive", 0, 63), ("cia402", 1, 127)]
)
def test_node_ids_are_checked_against_the_protocols_own_limit(
    name: str, lowest: int, highest: int
) -> None:
    """The range is the protocol's (CANopen's node 0 is NMT's every node: until 2026-12-25 the
    configs took it, and pieso-sim's canopen node failed with a traceback)."""
    check_node_id(name, lowest)
    check_node_id(name, highest)
    for outside in (lowest - 1, highest + 1):
        with pytest.raises(
            ValueError, match=rf"^node_id: {name} node ids are {lowest}..{highest}, got {outside}$"
        ):
            check_node_id(name, outside)
    # (below 0, the configs' own field rule answers first: "greater than or equal to 0")
    for outside in {max(lowest - 1, 0), highest + 1} - {lowest}:
        with pytest.raises(ValidationError, match=rf"{name} node ids are {lowest}..{highest}"):
            EmulatorConfig.model_validate({"protocol": name, "node_id": outside})
        document = _run_config(protocol=name, node_id=outside, input_limit=0.5)
        document["safety"]["max_command"] = 0.05
        with pytest.raises(
            ValidationError, match=rf"drive.node_id: {name} node ids are {lowest}..{highest}"
        ):
            RunConfig.model_validate(document)


def _run_config(**drive: object) -> dict:
    document = yaml.safe_load((CONFIGS / "pme1r_demo.yaml").read_text())
    document["drive"].update(drive)
    document.pop("emulator", None)
    return document


def test_the_run_config_reads_the_unit_and_the_range_from_the_table() -> None:
    assert RunConfig.model_validate(_run_config()).input_unit == "V"
    with pytest.raises(ValidationError, match=r"drive.node_id: pme1r node ids are 0..15, got 20"):
        RunConfig.model_validate(_run_config(node_id=20))
    with pytest.raises(
        ValidationError, match=r"unknown protocol 'cia401' \(known: pme1r, odrive, cia402\)"
    ):
        RunConfig.model_validate(_run_config(protocol="cia401"))
    with pytest.raises(
        ValidationError, match=r"drive.input_limit: 12 V exceeds the pme1r drive's range of 10 V"
    ):
        RunConfig.model_validate(_run_config(input_limit=12.0))


def test_a_node_id_beyond_the_protocol_is_a_config_error_exit_3_in_one_line(tmp_path: Path) -> None:
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(_run_config(node_id=20)))
    done = run_cli(
        "run", str(path), "--duration", "1", "--out", str(tmp_path / "runs"), timeout=120
    )
    assert done.returncode == 3, done.stderr
    assert done.stderr.strip().count("\n") == 0
    assert "drive.node_id: pme1r node ids are 0..15, got 20" in done.stderr
    assert not (tmp_path / "runs").exists()  # refused before any run folder or bus


def test_the_ids_a_host_receives_are_the_drive_s_frames_not_the_host_s() -> None:
    """What a bus's acceptance filters must pass for a node (a config with ``can_filters`` on a
    shared bus is checked against it): its feedback, never the host's commands."""
    pme1r, odrive, cia402 = (protocol(name).received_ids for name in ("pme1r", "odrive", "cia402"))
    assert {(0x181, False), (0x701, False)} <= pme1r(1) and (0x201, False) not in pme1r(1)
    assert (3 << 5 | 0x09, False) in odrive(3) and (3 << 5 | 0x0C, False) not in odrive(3)
    assert {(0x185, False), (0x585, False), (0x705, False), (0x085, False)} <= cia402(5)
    assert not {(0x205, False), (0x605, False), (0x080, False), (0x000, False)} & cia402(5)
