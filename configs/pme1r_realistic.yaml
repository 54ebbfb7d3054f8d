# A real drive: the PME1R joint with Coulomb friction, a 2-tick transport delay and cogging
# (configs/emulator/pme1r_realistic.yaml), identified with the friction model (docs/real-drives.md).
duration_s: 60
drive:
  name: pme1r-realistic
  protocol: pme1r
  node_id: 1
  input_limit: 10.0          # V, the amplifier's range
bus:                         # python-can arguments, passed through
  interface: virtual
  channel: pieso-realistic
emulator:                    # start the emulator in this process, on the same virtual bus
  config: configs/emulator/pme1r_realistic.yaml
observer:                    # x2' = b u + d x2 + q, psi = [u, x2, 1] (paper, Table 5)
  bandwidth: 10              # rad/s. Table 5's 5 identifies 0.1 V steps to only 3-30 % in 120 s at
                             # 100 Hz; 10 keeps the 4 Hz link resonance out of the estimates (README)
  gamma: [15, 1, 0.5]        # Table 5
  adaptation: normalized     # robust to the signals' size; `gradient` is the paper's law
  max_adaptation_rate: 2.0   # 1/s
  theta_bound: 1000          # Table 5
  input_delay_ticks: 2       # the drive's feedback is 2 ticks late (measured: docs/real-drives.md)
  friction:                  # x2' = b u + d x2 + q - f_c tanh(x2/width)
    kind: coulomb            # one level; coulomb_per_direction: f_pos, f_neg
    width: 0.05              # rad/s
    deadband: 0.1            # rad/s: friction adaptation held while |x_hat2| is below it
    gamma: 5.0               # adaptation gain of f_c (the normalized law: a relative weight)
excitation:
  kind: steps
  amplitude: 0.5             # V: friction (1.5 rad/s^2) is 12 % of the 12.65 rad/s^2 it drives
  dwell_s: [0.5, 2.0]
  seed: 1
  position_window: [-50, 50] # rad at the motor shaft: the guard turns the steps back before it
loop:
  rate_hz: 100
safety:
  max_command: 2.0           # V: no excitation can exceed it
  feedback_timeout_ticks: 10 # 95 ms. The emulator runs in this process and shares its CPU: on a
                             # loaded machine its frames leave up to ~100 ms late. Real drives: 3
  position_window: [-80, 80] # rad: leaving it is a fault
  max_velocity: 100          # rad/s
identification:
  estimate: low_band_fit     # the compliant link's rigid model holds only well below the observer's
                             # band: the identified parameters are the window's low-band fit
                             # (theta_hat stays the live estimate; docs/real-drives.md)
  settle_window_s: 30        # the fit's window; converged: every interval within 5 % over it, and
  tolerance: 0.05            # the excitation spans at least 2 time constants of its slowest direction
  stop_when_converged: false
results:
  dir: runs
