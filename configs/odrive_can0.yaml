# TEMPLATE for an ODrive (CANSimple, firmware 0.6 or 0.5) on can0, torque control. Read every line first.
#   sudo ip link set can0 up type can bitrate 250000      # ODrive's default CAN bitrate
#   .venv/bin/pieso-hil run configs/odrive_can0.yaml --duration 30
# Configure the ODrive first (odrivetool or the GUI): motor and encoder calibrated, CAN node id set,
# encoder estimates cyclic at 10 ms, heartbeat on, and the axis watchdog enabled (e.g. 0.1 s). The
# service puts the axis in CLOSED_LOOP_CONTROL with torque control, feeds a torque every tick and
# returns it to IDLE on every exit. The model input is torque: b comes out in rad/s^2/Nm (1 / inertia).
#
# What bounds the torque the motor gets (docs/odrive.md):
# - Torque constant: ODrive turns Nm into current with motor.config.torque_constant (8.27 / KV);
#   drive.torque_constant below must be the same number. At configure the driver sets the current
#   limit to drive.input_limit / torque_constant (Set_Limits) and the run refuses to start without it.
# - vel_limit and the torque-mode limiter: ODrive ships torque mode with enable_torque_mode_vel_limit
#   on: torque is clamped to (+-vel_limit - vel) * vel_gain (turn/s, Nm/(turn/s); defaults 2 turn/s
#   and 1/6), so with the defaults a 0.05 Nm command is clipped above 10.7 rad/s, and 0.5 errors
#   (overspeed) at vel_limit_tolerance (1.2) x vel_limit. The driver sets vel_limit to
#   safety.max_velocity + 2 pi safety.max_command / vel_gain (rad/s; here 61.9, Set_Limits): no
#   command is clipped below max_velocity, where the service stops first. drive.vel_gain must be
#   the drive's vel_gain.
#   On 0.6 enable Get_Torques (torques_msg_rate_ms = 10): the observer then takes the torque the
#   drive reports it commanded after limiting, so a clipped command does not bias b.
# - Watchdog: axis.config.enable_watchdog = True, watchdog_timeout 0.1 s: if the host stops (crash,
#   cable), the drive stops within 0.1 s. The service feeds it every tick (10 ms).
# Latched errors (watchdog, overspeed) stay until cleared: pieso-hil clear-faults configs/odrive_can0.yaml
duration_s: 60
drive:
  name: odrive-lab
  protocol: odrive
  node_id: 0
  input_limit: 0.5           # Nm: the torque the driver will ever accept; set it for your motor
  firmware: auto             # auto (asked at configure: 0.6 answers Get_Version) | "0.6" | "0.5"
  torque_constant: 0.05      # Nm/A: your motor's 8.27 / KV, as in motor.config.torque_constant
  vel_gain: 0.1666667        # Nm/(turn/s): controller.config.vel_gain (ODrive's default 1/6)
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
  derived:                   # x2' = b u + d x2 + q with u in Nm: the mechanics, each with its interval
    J: {formula: 1/b, unit: kg m^2}          # rotor + load inertia at the motor
    B: {formula: -d/b, unit: Nm s/rad}       # viscous friction
    tau_load: {formula: q/b, unit: Nm}       # a constant load torque (gravity, an offset)
