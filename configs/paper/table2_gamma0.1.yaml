# Paper, Table 2 (Fig. 5, Fig. 6): PIESO with a time-dependent regressor, Gamma = 0.1 I.
# The regressor does not depend on the state, so no projection bound is needed (the paper gives none).
name: table2-gamma0.1
plant:
  order: 2
  input_gain: 1.0            # b
  input: "sin(t)"            # b u(t) = sin(t), held over each sample
  regressor: ["sin(t)**2", "cos(3*t)", "1"]
  theta: [2, 3, 4]
  x0: [1, 1]
observer:
  bandwidth: 50              # rad/s
  gamma: 0.1
simulation:
  duration_s: 300
  rate_hz: 100
