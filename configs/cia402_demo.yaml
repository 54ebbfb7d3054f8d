# The CiA 402 demo: the PME1R joint as a CANopen servo drive (configs/emulator/cia402.yaml),
# emulated in-process on a python-can virtual bus and identified live in cyclic synchronous torque.
#   .venv/bin/pieso-hil run configs/cia402_demo.yaml
# Both ends are python-canopen: the driver's RemoteNode (drivers/cia402.py), the emulator's
# LocalNode (sim/personalities/cia402.py). docs/cia402.md shows a run's frames and its result.
duration_s: 60
drive:
  name: cia402-demo
  protocol: cia402
  node_id: 5
  input_limit: 0.5           # Nm, the emulated motor's torque limit
  cia402:
    mode: cst                # cyclic synchronous torque (mode 10); tq: profile torque (mode 4)
    heartbeat_timeout_s: 1.0 # the emulator shares this process's CPU, which a loaded machine can
                             # stall for 300 ms; a real drive: the default, 2.5 x 0x1017
bus:
  interface: virtual
  channel: pieso-cia402-demo
emulator:                    # start the emulator in this process, on the same virtual bus
  config: configs/emulator/cia402.yaml
observer:
  bandwidth: 10
  # Gamma scaled for a torque input (configs/odrive_can0.yaml): gamma_b 15 * 25^2 ~ 1e4
  gamma: [10000, 1, 0.5]
  parameter_units: ["rad/s^2/Nm", "1/s", "rad/s^2"]
  adaptation: normalized
  max_adaptation_rate: 2.0
  input_delay_ticks: 0       # each sample carries the target the drive held over its cycle (the
                             # driver pairs targets with SYNCs), whatever tick the host reads it in
excitation:
  kind: steps
  amplitude: 0.02            # Nm: 100 per mille of the rated 0.2 Nm
  dwell_s: [0.5, 2.0]
  seed: 1
  ramp_in_s: 2.0
  position_window: [-50, 50] # rad at the motor shaft
loop:
  rate_hz: 100               # the SYNC rate: one SYNC per tick
safety:
  max_command: 0.05          # Nm
  feedback_timeout_ticks: 10 # 95 ms: the emulator shares this process's CPU (real drives: 3)
  position_window: [-80, 80] # rad
  max_velocity: 100          # rad/s
identification:
  settle_window_s: 20
  tolerance: 0.05
  stop_when_converged: false
results:
  dir: runs
