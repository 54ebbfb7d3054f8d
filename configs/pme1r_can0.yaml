# TEMPLATE for a real PME1R-protocol drive on can0. Read every line before the first run.
#   sudo ip link set can0 up type can bitrate 1000000
#   .venv/bin/pieso-hil run configs/pme1r_can0.yaml --duration 30
# Start with the joint free to move through the whole position window, the arm clear of people,
# and the amplifier's own hardware enable within reach. The service zeroes the command and disables
# the drive on every exit (end, fault, Ctrl-C, SIGTERM); the drive's own watchdog zeroes the voltage
# 100 ms after the last command if the host dies.
duration_s: 60
drive:
  name: pme1r-lab
  protocol: pme1r
  node_id: 1                 # the drive's node (ids 0x181 feedback, 0x201 command)
  input_limit: 10.0          # V: the amplifier's range; lower it if your amplifier's is smaller
bus:
  interface: socketcan
  channel: can0
  can_filters:
    - {can_id: 0x181, can_mask: 0x7FF, extended: false}
    - {can_id: 0x701, can_mask: 0x7FF, extended: false}
observer:
  bandwidth: 10              # rad/s; stay well below the first resonance of the joint
  adaptation: normalized
  max_adaptation_rate: 2.0
  input_delay_ticks: 0       # feedback that reaches the host L ticks late (a known transport delay): L
excitation:
  kind: steps
  amplitude: 0.3             # V: start small; 0.3 V moves the paper's joint at ~5 rad/s
  dwell_s: [0.5, 2.0]
  ramp_in_s: 2.0
  position_window: [-20, 20] # rad at the motor shaft: the guard turns the steps back before it
safety:
  max_command: 1.0           # V: nothing the service sends can exceed it
  feedback_timeout_ticks: 3  # 30 ms without a new sample: zero, disable, fault
  position_window: [-30, 30] # rad at the motor shaft: leaving it stops the run
  max_velocity: 40           # rad/s at the motor shaft
identification:
  stop_when_converged: true
results:
  dir: runs
