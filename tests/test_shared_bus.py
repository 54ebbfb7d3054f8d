"""Several drives on one bus: SharedBus routing by id, and the emulator rig serving several drives."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import pytest
import yaml

from drivers.odrive import ODriveDrive
from drivers.odrive_cansimple import ODriveCodec
from drivers.pme1r import PME1RCodec, PME1RDrive
from drivers.shared_bus import SharedBus
from sim.config import EmulatorConfig
from sim.rig import EmulatorRig, rig_configs

from .conftest import CONFIGS, REPO
from .emulator_helpers import stop_process, unique_channel, wait_until
from .test_remote import remote_server


def _pieso_sim(*arguments: str) -> subprocess.Popen[str]:
    """``pieso-sim ARGUMENTS`` in the background, its output piped (its first line: started)."""
    return subprocess.Popen(
        [sys.executable, "-m", "sim", *arguments],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_frames_go_to_the_port_that_owns_their_id_and_the_rest_are_counted() -> None:
    channel = unique_channel("shared")
    with (
        can.Bus(interface="virtual", channel=channel) as sender,
        can.Bus(interface="virtual", channel=channel) as real,
    ):
        shared = SharedBus(real)
        one, two = shared.port(PME1RCodec(1).owns, "one"), shared.port(PME1RCodec(2).owns, "two")
        feedback_1 = PME1RCodec(1).encode(
            "PME1R_Feedback", {"Position": 0.5, "Velocity": 1.0, "Counter": 7, "Status": 1}
        )
        feedback_2 = PME1RCodec(2).encode(
            "PME1R_Feedback", {"Position": -0.5, "Velocity": 2.0, "Counter": 9, "Status": 1}
        )
        stranger = can.Message(arbitration_id=0x7FF, data=b"\x00")
        for frame in (feedback_2, stranger, feedback_1, feedback_2):
            sender.send(frame)
        assert shared.pump(0.0) == 3  # the virtual bus delivers on send: all four are queued
        assert one.recv(0.0).data == feedback_1.data
        assert [two.recv(0.0).data for _ in range(2)] == [feedback_2.data] * 2
        assert one.recv(0.0) is None and two.recv(0.0) is None
        assert shared.unrouted == 1 and shared.received == 4
        two.send(PME1RCodec(2).command(1.0, 0))  # sends go straight to the real bus
        assert sender.recv(1.0).arbitration_id == PME1RCodec(2).frame_id("PME1R_Command")
        shared.shutdown()
        with pytest.raises(can.CanOperationError, match="shut down"):
            one.recv(0.0)


def _feedback(node: int, counter: int) -> can.Message:
    return PME1RCodec(node).encode(
        "PME1R_Feedback", {"Position": 0.0, "Velocity": 0.0, "Counter": counter, "Status": 1}
    )


def test_in_the_loop_s_read_one_pump_that_empties_the_bus_serves_every_port(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    channel = unique_channel("shared-tick")
    with (
        can.Bus(interface="virtual", channel=channel) as sender,
        can.Bus(interface="virtual", channel=channel) as real,
    ):
        shared = SharedBus(real)
        ports = [shared.port(PME1RCodec(node).owns, f"j{node}") for node in (1, 2, 3)]
        polls = 0
        receive = real.recv

        def counted(timeout: float | None = None) -> can.Message | None:
            nonlocal polls
            polls += 1
            return receive(timeout)

        monkeypatch.setattr(real, "recv", counted)
        counters = lambda port: [m.data[6] for m in iter(lambda: port.recv(0.0), None)]  # noqa: E731

        shared.begin_read()
        for node in (1, 2, 3):
            sender.send(_feedback(node, 10 + node))
        assert counters(ports[0]) == [11]  # its pump emptied the bus: 3 frames and the empty poll
        assert polls == 4
        sender.send(_feedback(2, 22))  # arrives after this read's pump
        assert counters(ports[1]) == [12] and counters(ports[2]) == [13]
        assert polls == 4  # the other ports did not pump again: one drain a read
        assert ports[1].recv(0.05).data[6] == 22  # a wait for a frame always pumps
        sender.send(_feedback(2, 24))
        shared.end_read()  # after the read (a stopping drive polls for its heartbeat): reads pump
        assert counters(ports[1]) == [24]

        shared.begin_read()
        sender.send(_feedback(3, 23))
        assert counters(ports[1]) == [] and counters(ports[2]) == [23]  # the next read's pump

        # a pump stopped by its bound leaves frames: the next empty port pumps again
        monkeypatch.setattr("drivers.shared_bus.MAX_FRAMES_PER_PUMP", 2)
        shared.end_read()
        shared.begin_read()
        for frame in (_feedback(1, 31), _feedback(1, 32), _feedback(3, 33)):
            sender.send(frame)
        assert counters(ports[0]) == [31, 32]  # it pumps again once its queue is empty
        assert counters(ports[2]) == [33]

        shared.shutdown()


def test_three_drives_on_one_bus_each_see_only_their_own_samples() -> None:
    channel = unique_channel("rig")
    config = EmulatorConfig.model_validate(
        {
            "protocol": "pme1r",
            "node_id": 1,
            "bus": {"interface": "virtual", "channel": channel},
            "timing": {"watchdog_timeout": 1.0},
        }
    )
    with (
        can.Bus(interface="virtual", channel=channel) as rig_bus,
        can.Bus(interface="virtual", channel=channel) as loop_bus,
    ):
        rig = EmulatorRig(rig_configs(config, 3), rig_bus)
        rig.start()
        shared = SharedBus(loop_bus)
        drives = [PME1RDrive(bus=shared.port(PME1RCodec(n).owns), node_id=n) for n in (1, 2, 3)]
        try:
            for drive in drives:
                drive.configure()
            for drive in drives:
                drive.activate()
            for level, drive in zip((1.0, -1.0, 0.0), drives):
                drive.command(level)
            totals = [0, 0, 0]
            newest: list[float] = [0.0, 0.0, 0.0]

            def moved_each_its_own_way() -> bool:
                # samples queued from before the command count too, however many a loaded
                # machine piles up: wait for the motion itself, not for a number of samples
                for i, drive in enumerate(drives):
                    result = drive.read()
                    totals[i] += result.new_samples
                    if result.feedback is not None:
                        newest[i] = result.feedback.velocity
                    drive.command(drive.last_command or 0.0)
                return min(totals) >= 30 and newest[0] > 1.0 and newest[1] < -1.0

            wait_until(
                moved_each_its_own_way,
                30.0,
                poll=0.01,
                what="drives 1 and 2 moving at > 1 rad/s, in opposite directions",
            )
        finally:
            for drive in drives:
                drive.close()
            shared.shutdown()
            rig.stop()
            rig.join(2.0)
        stats = [emulator.stats for emulator in rig.emulators]
        assert [s.last_command for s in stats] == [0.0, 0.0, 0.0] and not any(
            s.enabled for s in stats
        )
        assert all(s.commands_flagged == 0 and s.watchdog_trips == 0 for s in stats)
        assert not rig.failed


def test_rig_configs_refuse_more_drives_than_node_ids() -> None:
    config = EmulatorConfig(protocol="pme1r", node_id=1)
    assert [c.node_id for c in rig_configs(config, 15)] == list(range(1, 16))
    with pytest.raises(
        ValueError, match=r"drives: pme1r node ids run 1\.\.15 on one bus: 1\.\.15 drives, got 16"
    ):
        rig_configs(config, 16)


@pytest.mark.slow
def test_pieso_sim_serves_several_odrive_axes_over_python_can_remote(tmp_path: Path) -> None:
    with remote_server(tmp_path) as address:
        emulator = yaml.safe_load((CONFIGS / "emulator" / "odrive.yaml").read_text())
        emulator |= {"node_id": 0, "bus": {"interface": "remote", "channel": address}}
        path = tmp_path / "rig.yaml"
        path.write_text(yaml.safe_dump(emulator))
        process = _pieso_sim("--config", str(path), "--drives", "4")
        try:
            started = json.loads(process.stdout.readline())
            assert started["node_ids"] == [0, 1, 2, 3] and len(started["true_parameters"]) == 4
            with can.Bus(interface="remote", channel=address) as bus:
                shared = SharedBus(bus)
                ports = [shared.port(ODriveCodec(n).owns) for n in range(4)]
                drives = [
                    ODriveDrive(bus=port, node_id=n, input_limit=0.5)
                    for n, port in enumerate(ports)
                ]
                seen = [0] * 4

                def every_axis_reports() -> bool:
                    for n, drive in enumerate(drives):
                        if drive.state.name == "UNCONFIGURED":
                            drive.configure()
                        seen[n] += drive.read().new_samples
                    return min(seen) >= 20

                wait_until(every_axis_reports, 15.0, poll=0.01, what="20 estimates from every axis")
                for drive in drives:
                    drive.close()
                shared.shutdown()
        finally:
            assert stop_process(process) == 0
        stopped = json.loads(process.stdout.read().strip().splitlines()[-1])
        assert len(stopped["drives"]) == 4 and all(d["samples"] > 20 for d in stopped["drives"])


def test_pieso_sim_refuses_two_drives_that_would_share_a_frame_id(tmp_path: Path) -> None:
    paths = []
    for i, node in enumerate((1, 1)):
        emulator = yaml.safe_load((CONFIGS / "emulator" / "pme1r.yaml").read_text())
        emulator |= {"node_id": node}
        paths += ["--config", str(tmp_path / f"e{i}.yaml")]
        (tmp_path / f"e{i}.yaml").write_text(yaml.safe_dump(emulator))
    done = subprocess.run(
        [sys.executable, "-m", "sim", *paths], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [
        f"pieso-sim: --config {tmp_path / 'e1.yaml'} (pme1r node 1): frame id 0x"
        + done.stderr.split("frame id 0x")[1].split(" ")[0]
        + f" is also --config {tmp_path / 'e0.yaml'}'s (pme1r node 1)"
    ]


@pytest.mark.slow
def test_one_run_identifies_a_pme1r_and_an_odrive_served_by_one_pieso_sim(tmp_path: Path) -> None:
    """Drives of two protocols on one bus (python-can-remote), emulated by one ``pieso-sim`` with
    a ``--config`` each, served by one ``pieso-hil run`` with ``drives:``: both complete, each
    drive's samples are its own, both motors are left at zero and disabled."""
    from .conftest import run_cli

    with remote_server(tmp_path) as address:
        bus = {"interface": "remote", "channel": address}
        arguments = []
        for name, node in (("pme1r", 1), ("odrive", 5)):
            emulator = yaml.safe_load((CONFIGS / "emulator" / f"{name}.yaml").read_text())
            emulator |= {"node_id": node, "bus": bus}
            emulator["timing"]["watchdog_timeout"] = 2.0  # not this test's subject
            (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(emulator))
            arguments += ["--config", str(tmp_path / f"{name}.yaml")]
        process = _pieso_sim(*arguments)
        try:
            started = json.loads(process.stdout.readline())
            assert started["protocols"] == ["pme1r", "odrive"] and started["node_ids"] == [1, 5]
            pme1r = yaml.safe_load((CONFIGS / "pme1r_demo.yaml").read_text())
            odrive = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
            document = {key: value for key, value in pme1r.items() if key != "emulator"}
            document["bus"] = bus
            document["safety"]["feedback_timeout_ticks"] = 200  # three processes on 2 cores
            odrive["safety"]["feedback_timeout_ticks"] = 200
            del odrive["identification"]["stop_when_converged"]  # the run's, at the top level
            # V to Nm: the entry gives every value in the input's unit (theta_bound: odrive's default)
            odrive["observer"]["theta_bound"] = 1000
            document["drives"] = [
                {"drive": {"name": "arm", "protocol": "pme1r", "node_id": 1}},
                {
                    "drive": odrive["drive"] | {"name": "wheel", "node_id": 5},
                    **{
                        k: odrive[k] for k in ("observer", "excitation", "safety", "identification")
                    },
                },
            ]
            document["sinks"] = {"status_line": "off"}
            config = tmp_path / "mixed.yaml"
            config.write_text(yaml.safe_dump(document))
            done = run_cli(
                "run", str(config), "--duration", "8", "--out", str(tmp_path / "runs"), timeout=240
            )
            assert done.returncode == 0, done.stderr
        finally:
            assert stop_process(process) == 0
        stopped = json.loads(process.stdout.read().strip().splitlines()[-1])
    (run_dir,) = (tmp_path / "runs").iterdir()
    run = json.loads((run_dir / "run.json").read_text())
    assert run["reason"] == "completed" and set(run["drives"]) == {"arm", "wheel"}
    assert {d["protocol"] for d in run["drives"].values()} == {"pme1r", "odrive"}
    for name in ("arm", "wheel"):
        assert run["drives"][name]["samples_processed"] > 400, run["drives"][name]
    for emulator in stopped["drives"]:
        assert emulator["last_command"] == 0.0 and not emulator["enabled"]
        assert emulator["commands_flagged"] == 0 and emulator["samples"] > 400
