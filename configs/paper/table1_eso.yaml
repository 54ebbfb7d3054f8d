# Paper, Table 1 (Fig. 4): the plain ESO (Gamma = 0) on a time-dependent disturbance.
# The estimation errors stay bounded but do not vanish; delta_hat tracks delta = psi theta.
name: table1-eso
plant:
  order: 2
  input_gain: 1.0            # b
  input: "sin(t)"            # b u(t) = sin(t), held over each sample
  regressor: ["sin(t)**2", "cos(3*t)", "1"]
  theta: [2, 3, 4]
  x0: [1, 1]
observer:
  bandwidth: 50              # rad/s
  gamma: 0                   # no adaptation: the classic ESO
simulation:
  duration_s: 60
  rate_hz: 100
