# Paper, Table 4 (Fig. 9, Section 4.2): identification of a harmonic disturbance's frequency.
# Written as the generic plant (56): chi = [x1, x2, f, f', f''] (n + 3 = 5 with n = 2), b = 0,
# psi = chi_4 = f', theta = -omega_r^2 = -4. chi(0) = [0, 0, 0, 2, 0] gives f = sin(2 t), a_r = 1.
name: table4-frequency
plant:
  order: 5
  input_gain: 0.0
  input: 0
  regressor: ["x4"]
  theta: [-4]
  parameter_names: ["minus_omega_r_squared"]
  x0: [0, 0, 0, 2, 0]
observer:
  bandwidth: 50              # rad/s; m = 6 extended states
  gamma: 0.01
  theta_bound: 100
simulation:
  duration_s: 400
  rate_hz: 100
