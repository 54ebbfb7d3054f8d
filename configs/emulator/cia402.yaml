# CiA 402 personality of the PME1R joint emulator: a canopen LocalNode serving drivers/cia402.eds
# (SDO, PDO remapping, NMT, TPDOs on the host's SYNC, the CiA 402 state machine, EMCY on faults).
# Torque input in Nm (0x6071, per mille of the rated torque 0x6076 = 200 mNm); position in
# increments (0x608F: 16384 per motor revolution), velocity in increments/s.
# Rigid approximation in Nm: b = 1/J = 1000, d = -1.54, q = 0.
protocol: cia402         # CiA 402 personality: input torque, Nm
node_id: 5               # CANopen 1..127
bus:                     # python-can keyword arguments, passed through
  interface: virtual     # socketcan (channel: vcan0 / can0) | virtual | remote (channel: 127.0.0.1:PORT)
  channel: pieso-cia402
timing:
  sample_period: 0.01    # s, the cycle until the host writes 0x1006: this drive samples at each
                         # SYNC, and its plant advances one cycle per SYNC (the counter's steps)
  heartbeat_period: 0.1  # s, the default of 0x1017 (a host's write to 0x1017 changes it)
  watchdog_timeout: 0.3  # s without a target torque while enabled: FAULT, EMCY 0x8250 (RPDO time-out).
                         # The demo runs this emulator inside the service's process, which a loaded
                         # machine can stall for 100 ms (real drives: 0.1)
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
  amplifier_offset: -0.019762845849802372   # V (unused by the torque input)
  voltage_limit: 10.0        # V, amplifier clamp (unused by the torque input)
  torque_limit: 0.5          # Nm: a target beyond it is a fault (EMCY 0x6320); 0x6072 says 2500 per mille
  max_step: 5.0e-4           # s, RK4 substep with friction (the linear joint is solved exactly)
  encoder_lines: 4096        # before the gear, x4 quadrature: 16384 increments per revolution (0x608F)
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
  frozen: false            # position and velocity stop changing (the SYNCs go on)
  frozen_counter: false    # the last TPDOs repeat (hung firmware)
  invalid_probability: 0.0 # TPDOs a byte short of their mapping
  drive_fault: false       # FAULT with EMCY 0x2310 (over-current) until cleared and gone
  seed: 1
