"""The figures of docs/odrive.md: ``python -m tests.odrive_figures`` (seeded, simulated time).

1. A replay of the same run logged by three hosts (this driver; a host with ODrive's DBC and its
   frame mix and RTR requests, in python-can's and in candump -l's format; ODrive's 4-byte example), 2. the torque-mode limiter and what
   Get_Torques does to the estimates, 3. what a 0.5 heartbeat decodes to.
"""

from __future__ import annotations

import math
import struct
import tempfile
from pathlib import Path

import can
import yaml

from drivers.odrive_cansimple import ODriveAxisError05, ODriveCodec, name_errors
from pieso_hil.config import RunConfig
from pieso_hil.offline.replay import replay_log
from tests.odrive_reference import reference_decode
from tests.odrive_sim import (
    NODE_ID,
    first_fault_heartbeat,
    overspeed_run,
    simulated_run,
    write_candump_log,
    write_log,
)
from tests.test_odrive_replay import _as_4_byte_host, _as_odrive_dbc_host

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TWO_PI = 2.0 * math.pi


def _config() -> RunConfig:
    document = yaml.safe_load((CONFIGS / "odrive_can0.yaml").read_text())
    document["drive"]["node_id"] = NODE_ID
    return RunConfig.model_validate(document)


def replays(folder: Path) -> None:
    run = simulated_run(15.0, amplitude=0.02)
    config = _config()
    print("## 1. the same run logged by three hosts, in four logs (15 s, steps up to 0.02 Nm)")
    print("| log | frames | commands | RTR requests | foreign | damaged | b | d | q |")
    print("|---|---|---|---|---|---|---|---|---|")
    reference = None
    other = _as_odrive_dbc_host(run.frames)
    for name, path in (
        ("this driver", write_log(run.frames, folder / "ours.log")),
        ("ODrive's DBC + mix + RTR", write_log(other, folder / "odrive_dbc.log")),
        ("the same, as candump -l records it", write_candump_log(other, folder / "candump.log")),
        ("ODrive's 4-byte example", write_log(_as_4_byte_host(run.frames), folder / "four.log")),
    ):
        result = replay_log(path, config)
        theta = result.pipeline.identification.observer.theta_hat
        c = result.counts
        print(
            f"| {name} | {c.frames} | {c.command_frames} | {c.requests} | {c.foreign_frames} | {c.damaged} | "
            f"{theta[0]:.12g} | {theta[1]:.12g} | {theta[2]:.12g} |"
        )
        if reference is None:
            reference = theta
        else:
            print(
                f"|   max abs difference to the first | | | | | | {max(abs(a - b) for a, b in zip(theta, reference)):.3g} | | |"
            )
    print(
        f"true (rigid approximation): b {run.true_parameters[0]:g}, d {run.true_parameters[1]:g}, q {run.true_parameters[2]:g}"
    )


def limiter(folder: Path) -> None:
    print("\n## 2. the torque-mode velocity limiter (vel_limit 2 turn/s, vel_gain 1/6 Nm/(turn/s))")
    run = simulated_run(3.0, constant=True, amplitude=0.05, plant={"velocity_noise": 0.0})
    codec = ODriveCodec(NODE_ID)
    velocity, pairs = None, []
    for frame in run.frames:
        name = codec.name_of(frame)
        if name == "Get_Encoder_Estimates":
            velocity = codec.decode(frame)[1]["Vel_Estimate"]
        elif name == "Get_Torques" and velocity is not None:
            pairs.append((velocity * TWO_PI, codec.decode(frame)[1]["Torque_Target"]))
    clipped = [v for v, t in pairs if 0 < t < 0.05 - 1e-6]
    worst = max(abs(t - min(0.05, (2.0 - v / TWO_PI) / 6.0)) for v, t in pairs if t)
    print(
        f"0.05 Nm held 3 s: clipped from {min(clipped):.3f} rad/s (predicted (2 - 0.05*6) turn/s = "
        f"{1.7 * TWO_PI:.3f} rad/s); top speed {max(v for v, _ in pairs):.3f} rad/s (vel_limit {2 * TWO_PI:.3f}); "
        f"reported torque vs min(0.05, (2 - v)/6): max |error| {worst:.2e} Nm; torque at top speed "
        f"{max((p for p in pairs if p[1]), key=lambda p: p[0])[1]:.4f} Nm"
    )
    run = simulated_run(30.0, amplitude=0.05)
    b, d, _ = run.true_parameters
    config = _config()
    with_torques = replay_log(write_log(run.frames, folder / "with.log"), config)
    without = replay_log(
        write_log([f for f in run.frames if codec.name_of(f) != "Get_Torques"], folder / "no.log"),
        config,
    )
    unclipped = simulated_run(
        30.0, amplitude=0.05, enable_torque_mode_vel_limit=False, vel_limit=20.0
    )
    free = replay_log(write_log(unclipped.frames, folder / "free.log"), config)
    print("| 30 s, steps up to 0.05 Nm | b | d | q | b error | d error |")
    print("|---|---|---|---|---|---|")
    for name, result in (
        ("limiter on, observer input = Get_Torques", with_torques),
        ("limiter on, observer input = host command", without),
        ("limiter off (vel_limit 20 turn/s)", free),
    ):
        tb, td, tq = result.pipeline.identification.observer.theta_hat
        print(
            f"| {name} | {tb:.1f} | {td:.3f} | {tq:.3f} | {(tb - b) / b:+.1%} | {(td - d) / abs(d):+.1%} |"
        )
    print(f"true: b {b:g}, d {d:g}")
    over = overspeed_run("0.5")
    codec5 = ODriveCodec(NODE_ID, "0.5")
    speeds = [
        codec5.decode(f)[1]["Vel_Estimate"] * TWO_PI
        for f in over.frames
        if codec5.name_of(f) == "Get_Encoder_Estimates"
    ]
    sent = first_fault_heartbeat(over, "0.5")
    print(
        f"0.5, limiter off: overspeed at {max(speeds):.3f} rad/s (1.2 x vel_limit = {1.2 * 2 * TWO_PI:.3f}); "
        f"heartbeat {bytes(sent.data).hex()}: {codec5.decode(sent)[1]}"
    )
    print(f"  the same frame by ODrive's 0.5.6 DBC: {reference_decode('0.5', sent)[1]}")


def heartbeat_05() -> None:
    print("\n## 3. a 0.5 heartbeat")
    data = struct.pack("<IBBBB", int(ODriveAxisError05.CONTROLLER_FAILED), 1, 0, 0, 0x01 | 0x80)
    frame = can.Message(arbitration_id=NODE_ID << 5 | 1, is_extended_id=False, data=data)
    print(f"data {data.hex()}:")
    print(f"  0.5 layout: {ODriveCodec(NODE_ID, '0.5').decode(frame)[1]}")
    print(f"  0.6 layout: {ODriveCodec(NODE_ID, '0.6').decode(frame)[1]}")
    bits = int(ODriveAxisError05.CONTROLLER_FAILED)
    print(
        f"  the driver names it {name_errors(bits, '0.5')} (0.6's names: {name_errors(bits, '0.6')})"
    )


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        replays(Path(tmp))
        limiter(Path(tmp))
    heartbeat_05()
