"""The emulator's ODrive personality in simulated time, with a scripted host: what goes on the wire,
stamped with the emulator's clock, and written as a can.log (the recorder's format).

The host enables the drive as the driver does, then holds seeded random torque steps (one frame per
sample period, 2 ms after the sample, as a 100 Hz loop), then zero and IDLE; the emulator keeps
sending after that (a sniffer's log that outlasts the run). ``reentry`` enables it again afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.odrive_cansimple import AxisState, ControlMode, InputMode, ODriveCodec
from sim.config import EmulatorConfig, load_emulator_config
from sim.emulator import Emulator

EMULATOR_YAML = Path(__file__).resolve().parents[1] / "configs" / "emulator" / "odrive.yaml"
NODE_ID = 3
PERIOD = 0.01
HOST_LATENCY = 0.002  # s from a sample to the host's command


class RecordingBus:
    """Stands in for the emulator's bus: keeps what it sends, stamped with the emulator's time."""

    channel_info = "simulated"

    def __init__(self) -> None:
        self.emulator: Emulator | None = None
        self.sent: list[can.Message] = []

    def send(self, frame: can.Message, timeout: float | None = None) -> None:
        assert self.emulator is not None
        self.sent.append(_stamped(frame, self.emulator._now, is_rx=True))

    def recv(self, timeout: float | None = None) -> None:
        return None

    def shutdown(self) -> None:
        pass


def _stamped(frame: can.Message, t: float, is_rx: bool) -> can.Message:
    return can.Message(
        timestamp=t,
        arbitration_id=frame.arbitration_id,
        is_extended_id=frame.is_extended_id,
        is_remote_frame=frame.is_remote_frame,
        dlc=frame.dlc,
        data=bytes(frame.data),
        channel="can0",
        is_rx=is_rx,
    )


@dataclass
class SimulatedRun:
    frames: list[can.Message]  # host and drive, in time order
    true_parameters: tuple[float, float, float]
    emulator: Emulator
    commands: list[float] = field(default_factory=list)


def odrive_emulator(
    firmware: str = "0.6", plant: dict[str, Any] | None = None, **odrive: Any
) -> tuple[Emulator, RecordingBus]:
    """configs/emulator/odrive.yaml's drive (``plant`` and ``odrive`` settings changed), clock at 0."""
    base = load_emulator_config(EMULATOR_YAML)
    settings = base.odrive.model_copy(update={"firmware": firmware, **odrive})
    plant_params = base.plant.model_copy(update=plant or {})
    config: EmulatorConfig = base.model_copy(
        update={"odrive": settings, "plant": plant_params, "node_id": NODE_ID}
    )
    bus = RecordingBus()
    emulator = Emulator(config, bus)  # type: ignore[arg-type]
    bus.emulator = emulator
    emulator.start_clock(0.0)
    return emulator, bus


def simulated_run(
    seconds: float = 20.0,
    *,
    firmware: str = "0.6",
    amplitude: float = 0.05,
    seed: int = 1,
    tail_s: float = 1.0,
    reentry_s: float = 0.0,
    constant: bool = False,
    plant: dict[str, Any] | None = None,
    **odrive: Any,
) -> SimulatedRun:
    """``seconds`` of torque steps (|u| = amplitude Nm x 0.3..1, dwell 0.5-2 s; ``constant``: +amplitude
    throughout) on the emulated ODrive."""
    emulator, bus = odrive_emulator(firmware, plant, **odrive)
    codec = ODriveCodec(NODE_ID, firmware)
    rng = np.random.default_rng(seed)
    host: list[can.Message] = []
    commands: list[float] = []
    t = 0.0

    def send(frame: can.Message, at: float) -> None:
        host.append(_stamped(frame, at, is_rx=False))
        pending.append((at, frame))

    def enable(at: float) -> None:
        send(codec.set_controller_mode(ControlMode.TORQUE_CONTROL, InputMode.PASSTHROUGH), at)
        send(codec.set_input_torque(0.0), at)
        send(codec.set_axis_state(AxisState.CLOSED_LOOP_CONTROL), at)

    def drive(start: float, stop: float) -> None:
        nonlocal t
        level, until = 0.0, start + 0.5
        k = round(start / PERIOD)
        while (k + 1) * PERIOD <= stop + 1e-9:
            t_sample = (k + 1) * PERIOD
            if constant:
                level = amplitude
            elif t_sample >= until:
                level = float(rng.choice([-1.0, 1.0])) * amplitude * float(rng.uniform(0.3, 1.0))
                until = t_sample + float(rng.uniform(0.5, 2.0))
            step_to(t_sample)
            commands.append(level)
            send(codec.set_input_torque(level), t_sample + HOST_LATENCY)
            k += 1

    def disable(at: float) -> None:
        send(codec.set_input_torque(0.0), at)
        send(codec.set_axis_state(AxisState.IDLE), at)

    def step_to(t_next: float) -> None:
        nonlocal t
        emulator.step(t_next, list(pending))
        pending.clear()
        t = t_next

    pending: list[tuple[float, can.Message]] = []
    enable(0.05)
    step_to(0.1)  # the heartbeat at 0.1 s reports closed loop; commands from the next sample on
    drive(0.1, 0.1 + seconds)
    disable(t + HOST_LATENCY)
    step_to(t + tail_s)
    if reentry_s > 0:
        enable(t + 0.001)
        drive(t, t + reentry_s)
        disable(t + HOST_LATENCY)
        step_to(t + tail_s)
    frames = sorted(host + bus.sent, key=lambda frame: frame.timestamp)
    return SimulatedRun(frames, emulator.true_parameters, emulator, commands)


def overspeed_run(firmware: str) -> SimulatedRun:
    """3 s of +0.05 Nm with the limiter off and ODrive's overspeed error on: the drive errors beyond
    1.2 x vel_limit (2 turn/s), noise-free."""
    return simulated_run(
        3.0,
        firmware=firmware,
        constant=True,
        amplitude=0.05,
        enable_torque_mode_vel_limit=False,
        plant={"velocity_noise": 0.0},
    )


def first_fault_heartbeat(run: SimulatedRun, firmware: str) -> can.Message:
    """The first heartbeat of ``run`` that reports an Axis_Error."""
    codec = ODriveCodec(NODE_ID, firmware)
    return next(
        f
        for f in run.frames
        if codec.name_of(f) == "Heartbeat" and codec.decode(f)[1]["Axis_Error"]
    )


def write_log(frames: list[can.Message], path: Path) -> Path:
    """``frames`` as a candump-style can.log, as the recorder writes it."""
    with can.CanutilsLogWriter(str(path)) as writer:
        for frame in frames:
            writer.on_message_received(frame)
    return path


#: s, the wall-clock epoch a recorder's stamps start near (candump -l writes absolute time)
CANDUMP_EPOCH = 1_766_000_000.0


def write_candump_log(frames: list[can.Message], path: Path) -> Path:
    """``frames`` as ``candump -l`` writes them (can-utils' log format), the recorder a host with
    ODrive's DBC runs beside it: absolute stamps to the microsecond, no direction mark (every
    frame reads back as received), RTR as ``R`` with its DLC, the host's frames with their own
    DLC."""
    lines = []
    for frame in frames:
        ident = (
            f"{frame.arbitration_id:08X}" if frame.is_extended_id else f"{frame.arbitration_id:03X}"
        )
        if frame.is_remote_frame:
            payload = "R" + (str(frame.dlc) if frame.dlc else "")
        else:
            payload = bytes(frame.data).hex().upper()
        lines.append(f"({CANDUMP_EPOCH + frame.timestamp:.6f}) can0 {ident}#{payload}\n")
    path.write_text("".join(lines))
    return path
