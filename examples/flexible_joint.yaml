# Single-link flexible-joint robot driven by a DC motor (Spong's flexible-joint model with the
# armature circuit), a 5-state pure-feedback chain with one non-affine step:
#   x1 = q (link angle), x2 = q', x3 = motor angle (after the gear), x4 = its rate,
#   x5 = armature current, u = armature voltage, y = q, y_d = 0.5 sin t.
#   I q''   = -m g l sin q + tau_s,         tau_s = K (x3 - x1) + K3 (x3 - x1)^3
#   J x3''  = -tau_s - B x4 + Kt x5          (hardening spring: non-affine in x3 at step 2)
#   L x5'   = -R x5 - Ke x4 + u
# Lab-scale values: I = 0.02 kg m^2, m g l = 0.1 N m, K = 0.4 N m/rad, K3 = 0.4 N m/rad^3,
# J = 0.01 kg m^2, B = 0.01 N m s, Kt = Ke = 0.05, R = 1 ohm, L = 0.01 H.
# True plant: a 20 % heavier link (m g l and I), a 10 % softer spring, 10 % more resistance.
# kb: auto gives (2, 4, 3, 29.2, 55.9) (docs/control-law.md section 6; the former rule gave
# kb_5 = 1658 and a constraint fault at 2 ms). mu = 1: with the default 10 the true plant's loop
# diverges at 8.06 s (theta grows, |u| bursts); mu = 1: error on [10, 20] s 0.011.
name: flexible_joint
states: [x1, x2, x3, x4, x5]
input: u
parameters: {I: 0.02, mgl: 0.1, K: 0.4, K3: 0.4, J: 0.01, B: 0.01, Kt: 0.05, Ke: 0.05,
             R: 1.0, L: 0.01}
dynamics:
  x1: x2
  x2: (-mgl*sin(x1) + K*(x3 - x1) + K3*(x3 - x1)^3)/I
  x3: x4
  x4: (-K*(x3 - x1) - K3*(x3 - x1)^3 - B*x4 + Kt*x5)/J
  x5: (-R*x5 - Ke*x4 + u)/L
plant:
  parameters: {I: 0.024, mgl: 0.12, K: 0.36, K3: 0.36, R: 1.1}
reference: 0.5*sin(t)
initial_state: [0, 0, 0, 0, 0]
box: {x1: [-1, 1], x2: [-2, 2], x3: [-1.5, 1.5], x4: [-5, 5], x5: [-5, 5], u: [-24, 24]}
controller:
  kb: auto
  nn: {nodes: 3}
  adaptation: {mu: 1}
simulation: {t_final: 20}
