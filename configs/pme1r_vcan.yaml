# The PME1R emulator as its own process on a kernel vcan0 (Linux with CAN support):
#   sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
#   terminal 1:  .venv/bin/pieso-sim --config configs/emulator/pme1r_vcan.yaml
#   terminal 2:  .venv/bin/pieso-hil run configs/pme1r_vcan.yaml
duration_s: 60
drive:
  name: pme1r-vcan
  protocol: pme1r
  node_id: 1
  input_limit: 10.0          # V
bus:
  interface: socketcan
  channel: vcan0
  # the kernel delivers only this drive's frames (feedback 0x181, heartbeat 0x701)
  can_filters:
    - {can_id: 0x181, can_mask: 0x7FF, extended: false}
    - {can_id: 0x701, can_mask: 0x7FF, extended: false}
observer:
  bandwidth: 10
  adaptation: normalized
  max_adaptation_rate: 2.0
excitation:
  amplitude: 0.5
  position_window: [-50, 50]
safety:
  max_command: 2.0
  position_window: [-80, 80]
  max_velocity: 100
