# Paper, Table 3 (Fig. 7, Fig. 8): PIESO with a state-dependent regressor psi = x^T, Gamma = 0.1 I.
# At 100 Hz, bandwidth * dt = 2.5: the discrete observer's poles sit at exp(-2.5) = 0.082.
# The ESO's peaking in the first samples (x(0) = [1,1,1], z_hat(0) = 0) would drive theta_hat to its
# bounds, and with theta_hat near +100 the observer itself turns unstable at 100 Hz: adaptation is
# held off for the first 0.5 s (the paper's own remedy, Section 4.1; 0.1 s is already enough).
name: table3-gamma0.1
plant:
  order: 3
  input_gain: 1.0
  input: "2*sin(t) + 2*sin(3*t)"
  regressor: ["x1", "x2", "x3"]
  theta: [-1, -3, -3]
  x0: [1, 1, 1]
observer:
  bandwidth: 250             # rad/s
  gamma: 0.1
  theta_bound: 100           # theta_M of the paper
  hold_off_s: 0.5
simulation:
  duration_s: 1000           # Gamma = 0.1 converges slowly: 5 % at about 480 s
  rate_hz: 100
