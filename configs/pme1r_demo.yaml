# The demo: the PME1R joint emulated in-process on a python-can virtual bus, identified live.
# `make demo` runs it for 60 s; no hardware, no display.
duration_s: 60
drive:
  name: pme1r-demo
  model: PME1R
  protocol: pme1r
  node_id: 1
  input_limit: 10.0          # V, the amplifier's range
bus:                         # python-can arguments, passed through
  interface: virtual
  channel: pieso-demo
emulator:                    # start the emulator in this process, on the same virtual bus
  config: configs/emulator/pme1r_demo.yaml
observer:                    # x2' = b u + d x2 + q, psi = [u, x2, 1] (paper, Table 5)
  bandwidth: 10              # rad/s. Table 5's 5 identifies 0.1 V steps to only 3-30 % in 120 s at
                             # 100 Hz; 10 keeps the 4 Hz link resonance out of the estimates (README)
  gamma: [15, 1, 0.5]        # Table 5
  adaptation: normalized     # robust to the signals' size; `gradient` is the paper's law
  max_adaptation_rate: 2.0   # 1/s
  theta_bound: 1000          # Table 5
excitation:
  kind: steps
  amplitude: 0.5             # V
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
  settle_window_s: 20        # s: the window the intervals are fitted over (docs/confidence.md)
  tolerance: 0.05            # converged: ||half-widths|| <= 5 % of ||theta_hat||
  stop_when_converged: false
  derived:                   # named quantities of the parameters, each with its interval
    time_constant: {formula: -1/d, unit: s}        # mechanical time constant
    speed_per_volt: {formula: -b/d, unit: rad/s/V} # steady speed per volt
results:
  dir: runs
