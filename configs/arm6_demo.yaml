# Six joints of an arm on one CAN bus, identified together in one loop at 100 Hz (docs/several-drives.md):
#   .venv/bin/pieso-hil run configs/arm6_demo.yaml
# The top level is what every joint shares; each entry of `drives:` names a joint and what differs
# (its node, its own observer, excitation or safety sections if any). Here the six emulated joints
# (one in-process rig on a virtual bus) differ in motor torque, load inertia, damping and offset.
duration_s: 60
drive:
  name: arm6-demo            # names the run folder; each joint's results are in its own folder
  protocol: pme1r
  input_limit: 10.0          # V
bus:
  interface: virtual
  channel: pieso-arm6
emulator:
  config: configs/emulator/pme1r_demo.yaml
  plant: {link_stiffness: 40.0, max_step: 1.0e-3}   # harmonic-drive-like links (~8 Hz)
observer:
  bandwidth: 10
  gamma: [15, 1, 0.5]
  adaptation: normalized
  max_adaptation_rate: 2.0
  theta_bound: 1000
excitation:
  kind: steps
  amplitude: 0.5             # V; each joint its own step sequence (seed + its index)
  dwell_s: [0.5, 2.0]
  seed: 1
  position_window: [-50, 50]
  schedule: independent      # or round_robin: one joint at a time, round_robin_s each
loop:
  rate_hz: 100
safety:
  max_command: 2.0
  feedback_timeout_ticks: 10 # in-process emulators share the CPU (real drives: 3)
  position_window: [-80, 80]
  max_velocity: 100
  on_axis_fault: stop_all    # or stop_axis: a faulted joint stops, the others go on
identification:
  settle_window_s: 20
  tolerance: 0.05
results:
  dir: runs
drives:
  # b = torque_per_volt / J, d = -(motor_damping + load_damping / 100) / J, q = b * amplifier_offset,
  # J = motor_inertia + load_inertia / 100 (gear 10)
  - drive: {name: shoulder-yaw, node_id: 1}                     # b 25.3, d -1.54, q -0.50
  - drive: {name: shoulder-pitch, node_id: 2}                   # b 20.0, d -1.70, q -0.20
    emulator: {plant: {link_stiffness: 40.0, max_step: 1.0e-3, torque_per_volt: 0.02,
                       load_damping: 0.05, amplifier_offset: -0.01}}
  - drive: {name: elbow, node_id: 3}                            # b 19.5, d -1.18, q -0.39
    emulator: {plant: {link_stiffness: 40.0, max_step: 1.0e-3, load_inertia: 0.09}}
  - drive: {name: wrist-1, node_id: 4}                          # b 37.5, d -1.93, q +0.38
    emulator: {plant: {link_stiffness: 40.0, max_step: 1.0e-3, torque_per_volt: 0.03,
                       load_inertia: 0.04, amplifier_offset: 0.01}}
  - drive: {name: wrist-2, node_id: 5}                          # b 25.3, d -2.34, q 0
    emulator: {plant: {link_stiffness: 40.0, max_step: 1.0e-3, motor_damping: 2.0e-3,
                       amplifier_offset: 0.0}}
  - drive: {name: wrist-3, node_id: 6}                          # b 16.7, d -1.71, q -0.50
    emulator: {plant: {link_stiffness: 40.0, max_step: 1.0e-3, torque_per_volt: 0.015,
                       load_inertia: 0.05, amplifier_offset: -0.03}}
