# A real drive (configs/pme1r_realistic.yaml, docs/real-drives.md): the demo's PME1R joint with
# Coulomb friction and a Stribeck breakaway, a 2-tick feedback transport delay and mild cogging.
# The rigid part is still (58): b = 25.3, d = -1.54, q = -0.50; friction adds -1.5 sign(x2) rad/s^2.
# PME1R joint emulator (paper, Section 5). Defaults reproduce the identified plant (58):
# x2' = b u + d x2 + q with b = 25.3, d = -1.54, q = -0.50 (motor-side rad, rad/s; input V).
protocol: pme1r          # pme1r (voltage, drivers/pme1r.dbc) | odrive (CANSimple, torque)
node_id: 1               # PME1R 0..15
bus:                     # python-can keyword arguments, passed through
  interface: virtual     # socketcan (channel: vcan0 / can0) | virtual | remote (channel: 127.0.0.1:PORT)
  channel: pieso-realistic
timing:
  sample_period: 0.01    # s, feedback frames (100 Hz)
  heartbeat_period: 0.1  # s
  watchdog_timeout: 0.5  # s without a command while enabled. The emulator runs inside the
                         # service's process, which a loaded machine can stall for 100 ms (real drives: 0.1)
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
nonideal:                # sim/nonideal.py; every knob off by default (the exact plant)
  coulomb_nm: 1.5e-3         # Nm at the motor: 1.5 rad/s^2 with J = 1e-3 kg m^2 (12 % of 0.5 V)
  coulomb_negative_nm: null  # null: symmetric
  breakaway_nm: 1.7e-3       # Nm: Stribeck peak near rest
  stribeck_velocity: 0.3     # rad/s
  coulomb_velocity: 0.02     # rad/s: the sign's regularisation
  backlash_rad: 0.0          # rad at the load side
  cogging_nm: 2.0e-4         # Nm: 0.2 rad/s^2 ripple
  cogging_periods: 12        # per motor revolution
  delay_ticks: 2             # feedback reaches the host 2 samples (20 ms) late
  voltage_saturation: null   # V: the amplifier output clips here
  torque_saturation: null    # Nm: current limit
