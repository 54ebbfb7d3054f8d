# The emulator on a kernel vcan0 (pieso-sim --config configs/emulator/pme1r_vcan.yaml); see configs/pme1r_vcan.yaml.
# PME1R joint emulator (paper, Section 5). Defaults reproduce the identified plant (58):
# x2' = b u + d x2 + q with b = 25.3, d = -1.54, q = -0.50 (motor-side rad, rad/s; input V).
protocol: pme1r          # pme1r (voltage, drivers/pme1r.dbc) | odrive (CANSimple, torque)
node_id: 1               # PME1R 0..15
bus:                     # python-can keyword arguments, passed through
  interface: socketcan
  channel: vcan0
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
  voltage_limit: 10.0        # V, amplifier clamp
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
  frozen: false
  drive_fault: false
  seed: 1
