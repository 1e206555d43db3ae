# The paper's eq. 69 example (Entropy 2022, 24(5), 737): a third-order pure-feedback plant,
# non-affine in x3 at step 2 (x3 + x3^3/7, solved by Newton), tracking y_d = sin t from
# x(0) = (1, 0, 0) as in the paper.
# The paper's kb = 1 is infeasible here since z_1(0) = x1(0) - y_d(0) = 1 = kb, so
# kb = [1.5, 5, 50] as in the contract's trials. The other gains are the paper's.
# The true plant scales the three equations by 0.8, 1.2 and 0.9 (s1, s2, s3) to show robustness
# to model error.
name: paper_example_a
states: [x1, x2, x3]
input: u
parameters: {s1: 1.0, s2: 1.0, s3: 1.0}
dynamics:
  x1: s1*(x2*sin(x1) + (3 + x1^2)*(x2 + x2^3))
  x2: s2*(2*x1*x2*(sin(x1) + x2^2) + x3 + x3^3/7)
  x3: s3*(x1 + x1*x2 + x3 + u)
plant:
  parameters: {s1: 0.8, s2: 1.2, s3: 0.9}
reference: sin(t)
initial_state: [1, 0, 0]
box: {x1: [-2, 2], x2: [-2, 2], x3: [-6, 6]}
controller:
  p: 0.6
  q: 1.6666666666666667
  k: 1
  kp: 1
  kq: 1
  kb: [1.5, 5, 50]
  coupling: exact
  compensation: model
  robust: tanh
  nonsingular: {eps: 0.05}
  nn: {nodes: 5, width: 1.0}
  # mu 30, leakage 3e-4 (defaults 10, 0.003): under -50 % model error theta_1 must reach ~1.4;
  # at rho 0.003 it balances the leakage at 0.85 and the error after 10 s is 0.0157, here
  # 0.0075 (docs/robustness.md "Paper example: params-50 and h20"). The noise rows declare
  # sensors.noise, which raises the leakage to 0.005 (fxtgen/noise.py).
  adaptation: {mu: 30, rho_p: 0.0003, rho_q: 0.0003, eps: 0.01, ramp: 2, theta0: 0}
  input: auto
  sample_time: 0.001
simulation: {t_final: 20}
# The default battery, with the saturation rows at the deployment targets' level: the C rebuilt with
# actuator.max = 50 / 15 declared (and the applied u clipped there). The other rows have no limit.
robustness:
  cases: [nominal, "true", noise1e-3, noise1e-2, h5, h10, h20,
          {name: sat-hi, saturation: 50}, {name: sat-lo, saturation: 15},
          params+50, params-50, disturbance, x0-sweep]
