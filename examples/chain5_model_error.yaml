# A 5-state strict-feedback chain (a stand-in for a motor, gear, spring and load cascade, each
# link a first-order lag with a mild nonlinearity), written so that every step carries a model
# error: the true plant's coefficients are 10-25 % off on every step (a1..a5 the gains, d1..d5
# the damping and nonlinear terms). Used by tests/sim/test_long_chains.py: the fixed-time law
# must complete 20 s where the classical barrier-Lyapunov law does.
name: chain5_model_error
states: [x1, x2, x3, x4, x5]
input: u
parameters: {a1: 1.0, a2: 1.0, a3: 1.0, a4: 1.0, a5: 1.0,
             d1: 0.2, d2: 0.5, d3: 0.3, d4: 1.0, d5: 2.0}
dynamics:
  x1: a1*x2 + d1*sin(x1)
  x2: a2*x3 - d2*x2
  x3: a3*x4 + d3*sin(x2)
  x4: a4*x5 - d4*x4
  x5: a5*u - d5*x5
plant:
  parameters: {a1: 0.85, a2: 1.2, a3: 0.9, a4: 1.15, a5: 0.8,
               d1: 0.25, d2: 0.4, d3: 0.36, d4: 0.85, d5: 2.5}
reference: 0.5*sin(t)
initial_state: [0, 0, 0, 0, 0]
box: {x1: [-1, 1], x2: [-2, 2], x3: [-4, 4], x4: [-8, 8], x5: [-40, 40], u: [-250, 250]}
controller:
  kb: auto
  nn: {nodes: 3}
  adaptation: {mu: 1}
simulation: {t_final: 20}
