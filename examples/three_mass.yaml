# Three carts coupled by springs, force on the first, position of the last one measured (the
# non-collocated rectilinear rig of lab courses, e.g. ECP model 210): a 6-state pure-feedback
# chain with one non-affine step (a hardening spring between carts 1 and 2):
#   x1, x2 = position and velocity of cart 3 (y = x1, y_d = 0.5 sin t),
#   x3, x4 = cart 2, x5, x6 = cart 1 (driven), u = the motor's force.
#   m3 x1'' = k2 (x3 - x1) - c x2
#   m2 x3'' = F1 - k2 (x3 - x1) - c x4,      F1 = k1 (x5 - x3) + k1c (x5 - x3)^3 (non-affine in x5)
#   m1 x5'' = u - F1 - c x6
# Scaled values: m1 = m2 = m3 = 1 kg, k1 = k2 = 10 N/m, k1c = 10 N/m^3, c = 0.2 N s/m.
# True plant: cart 3 20 % heavier, the springs 10 % stiffer, twice the damping.
# kb: auto (docs/control-law.md section 6; the former rule gave kb_6 = 3.1e4 and a fault at
# 1 ms). mu = 1: with the default 10 the true plant's loop diverges at 3.72 s; mu = 1: error on
# [10, 20] s 0.0051. k = 10 on steps 4-6 (cart 2's velocity and cart 1, the inner loops that
# carry the spring k1 whose error is the model's largest: g_4 = k1/m2 off by 65 % under
# params+-50): with k = 1 there the fxt loop diverges at params+50 (7.96 s) and params-50
# (3.72 s), where blf (k = 10 from step 2) holds (docs/robustness.md, "Three-mass params+-50").
name: three_mass
states: [x1, x2, x3, x4, x5, x6]
input: u
parameters: {m1: 1.0, m2: 1.0, m3: 1.0, k1: 10.0, k2: 10.0, k1c: 10.0, c: 0.2}
dynamics:
  x1: x2
  x2: (k2*(x3 - x1) - c*x2)/m3
  x3: x4
  x4: (k1*(x5 - x3) + k1c*(x5 - x3)^3 - k2*(x3 - x1) - c*x4)/m2
  x5: x6
  x6: (u - k1*(x5 - x3) - k1c*(x5 - x3)^3 - c*x6)/m1
plant:
  parameters: {m3: 1.2, k1: 11.0, k2: 11.0, k1c: 11.0, c: 0.4}
reference: 0.5*sin(t)
initial_state: [0, 0, 0, 0, 0, 0]
box: {x1: [-1, 1], x2: [-2, 2], x3: [-1.5, 1.5], x4: [-3, 3], x5: [-2, 2], x6: [-4, 4], u: [-50, 50]}
controller:
  kb: auto
  k: [1, 1, 1, 10, 10, 10]
  nn: {nodes: 3}
  adaptation: {mu: 1}
simulation: {t_final: 20}
