# One-link robot manipulator, the paper's second example (eq. 75):
#   M q'' + (1/2) m g l sin(q) = u,  x1 = q, x2 = q',  y_d = 0.1 sin t.
# The paper does not print numeric values for M, m, l, g; M = 0.5, m = 1, l = 1, g = 9.8 are the
# values commonly used with this model in the NN-backstepping literature (an assumption, not
# the paper's). x(0) = (0, 0) so that y(0) = y_d(0); kb = (0.1, 0.2), as in the contract's
# first trials (what the first `kb: auto` rule, max(0.1, 2 |z_i(0)|), picked). Today's
# `kb: auto` (at least one box width, docs/control-law.md section 6) gives (1, 2): the same
# nominal tracking (2.8e-7 after 10 s), but the looser bounds give the NN term less gain under
# model error (true plant, error on [10, 20] s 2.5e-4 vs 8.7e-6 with (0.1, 0.2)).
# True plant: a 20 % heavier link (m = 1.2) and a 10 % larger inertia (M = 0.55).
# blf: {k: 10} are the gains of the baseline law when this spec is run with law blf
# (`fxtgen robustness --law both`, examples/robot_link_blf.yaml); law fxt ignores them.
name: robot_link
states: [x1, x2]
input: u
parameters: {M: 0.5, m: 1.0, l: 1.0, g: 9.8}
dynamics:
  x1: x2
  x2: u/M - 0.5*m*g*l*sin(x1)/M
plant:
  parameters: {M: 0.55, m: 1.2}
reference: 0.1*sin(t)
initial_state: [0, 0]
box: {x1: [-0.5, 0.5], x2: [-1, 1], u: [-5, 5]}
controller:
  p: 0.6
  q: 1.6666666666666667
  k: 1
  kp: 2   # 1 gave nominal 1.34e-6 after the derivative-matching start (docs/robustness.md)
  kq: 1
  kb: [0.1, 0.2]
  coupling: exact
  compensation: model
  robust: tanh
  nonsingular: {eps: 0.05}
  nn: {nodes: 5, width: 0.5}
  adaptation: {mu: 10, rho_p: 0.003, rho_q: 0.003, eps: 0.01, ramp: 2, theta0: 0}
  sample_time: 0.001
  blf: {k: 10}
actuator: {max: 2}   # |u| <= 2 in the C, anti-windup while limited
simulation: {t_final: 20}
