# TEMPLATE for an ODrive (firmware 0.6, CANSimple) on can0, torque control. Read every line first.
#   sudo ip link set can0 up type can bitrate 250000      # ODrive's default CAN bitrate
#   .venv/bin/pieso-hil run configs/odrive_can0.yaml --duration 30
# Configure the ODrive first (odrivetool or the GUI): motor and encoder calibrated, CAN node id set,
# encoder estimates cyclic at 10 ms, heartbeat on, and the axis watchdog enabled (e.g. 0.1 s). The
# service puts the axis in CLOSED_LOOP_CONTROL with torque control, feeds a torque every tick and
# returns it to IDLE on every exit. The model input is torque: b comes out in rad/s^2/Nm (1 / inertia).
duration_s: 60
drive:
  name: odrive-lab
  protocol: odrive
  node_id: 0
  input_limit: 0.5           # Nm: the torque the driver will ever accept; set it for your motor
bus:
  interface: socketcan
  channel: can0
observer:
  bandwidth: 10
  # Gamma scaled for a torque input: the adaptation of b goes with gamma_b u^2, and torque steps
  # are ~25x smaller than the PME1R's volts, so gamma_b is 15 * 25^2 ~ 1e4 (Table 5's is for V)
  gamma: [10000, 1, 0.5]
  parameter_units: ["rad/s^2/Nm", "1/s", "rad/s^2"]
  adaptation: normalized
  max_adaptation_rate: 2.0
  input_delay_ticks: 0       # feedback that reaches the host L ticks late (a known transport delay): L
excitation:
  kind: steps
  amplitude: 0.02            # Nm: start small
  dwell_s: [0.5, 2.0]
  ramp_in_s: 2.0
  position_window: [-20, 20] # rad at the motor shaft
safety:
  max_command: 0.05          # Nm: nothing the service sends can exceed it
  feedback_timeout_ticks: 3
  position_window: [-30, 30] # rad
  max_velocity: 60           # rad/s
identification:
  stop_when_converged: true
