# ODrive CANSimple personality of the PME1R joint emulator: torque input (Nm), rev at the wire.
# Rigid approximation in Nm: b = 1/J = 1000, d = -1.54, q = 0.
protocol: odrive         # ODrive CANSimple personality: input torque, Nm
node_id: 3               # ODrive 0..63
bus:                     # python-can keyword arguments, passed through
  interface: virtual     # socketcan (channel: vcan0 / can0) | virtual | remote (channel: 127.0.0.1:PORT)
  channel: pieso-odrive
timing:
  sample_period: 0.01    # s, feedback frames (100 Hz)
  heartbeat_period: 0.1  # s
  watchdog_timeout: 0.1  # s without a command while enabled: input zeroed, fault WATCHDOG_EXPIRED
plant:
  motor_inertia: 4.0e-4      # kg m^2
  load_inertia: 0.06         # kg m^2
  gear_ratio: 10.0
  link_stiffness: 15.0       # Nm/rad (load side): resonance ~4 Hz
  link_damping: 0.06         # Nm s/rad: damping ratio ~0.05
  torque_per_volt: 0.0253    # Nm/V = b * J, J = 1e-3 kg m^2
  motor_damping: 1.2e-3      # Nm s/rad, viscous + back-EMF
  load_damping: 0.034        # Nm s/rad; (1.2e-3 + 0.034/100) / 1e-3 = 1.54 = -d
  motor_coulomb: 0.0         # Nm (0 keeps (58) exact)
  load_coulomb: 0.0          # Nm
  amplifier_offset: -0.019762845849802372   # V = q / b = -0.50 / 25.3
  voltage_limit: 10.0        # V, amplifier clamp (unused by the torque input)
  torque_limit: 0.5          # Nm, ODrive current limit as torque
  max_step: 5.0e-4           # s, RK4 substep with friction (the linear joint is solved exactly)
  encoder_lines: 4096        # before the gear, x4 quadrature: 3.83e-4 rad per count
  encoder_quadrature: 4
  velocity_noise: 0.5        # rad/s, standard deviation
seed: 1                  # measurement noise
faults:                  # all off; changeable at run time (SimControl frame, sim/emulator_control.dbc)
  loss_probability: 0.0
  loss_burst: 1
  delay: 0.0
  duplicate_probability: 0.0
  reorder_probability: 0.0
  corrupt_probability: 0.0
  frozen: false            # position and velocity stop changing (the counter goes on)
  frozen_counter: false    # the last feedback frame repeats, counter included (hung firmware)
  invalid_probability: 0.0 # samples with values outside the protocol's ranges
  drive_fault: false
  # silence_start: 3.0     # s after start: all output stops for silence_duration s,
  # silence_duration: 0.2  #   again every silence_period s if set
  # onset: 3.0             # s after start: frozen, frozen_counter and drive_fault act from then
  seed: 1
