# A classic non-affine pure-feedback benchmark of this literature:
#   x1' = x1 + x2 + x2^3/5,   x2' = x1 x2 + u + u^3/7,   y = x1,  y_d = sin t.
# Both the middle step (x2 enters through x2 + x2^3/5) and the input are non-affine: the tool
# solves alpha_1 by Newton, extends the input (u becomes a controller state, v = u' is the new
# control, N = 3) and solves the second virtual control by Newton as well.
# x(0) = (0.5, 0), u(0) = 0. kb = (1, 1.5, 6): `kb: auto` gives (1, 1.31, 3.41), which tracks the
# nominal model but lets z_3 = u - alpha_2 reach kb_3 at t = 15.2 s under the model error below
# (theta_3 grows to 30 and with it the input rate); kb_3 = 6 keeps |z_3|/kb_3 below 1 over 120 s.
# True plant: coefficients perturbed (x1 term 1.1, x1 x2 term 0.9, u^3 term 1/6 instead of 1/7).
name: nonaffine_benchmark
states: [x1, x2]
input: u
parameters: {a1: 1.0, a2: 1.0, c3: 0.14285714285714285}
dynamics:
  x1: a1*x1 + x2 + x2^3/5
  x2: a2*x1*x2 + u + c3*u^3
plant:
  parameters: {a1: 1.1, a2: 0.9, c3: 0.16666666666666666}
reference: sin(t)
initial_state: [0.5, 0]
box: {x1: [-2, 2], x2: [-3, 3], u: [-10, 10]}
controller:
  kb: [1.0, 1.5, 6]
  input: auto
  nn: {nodes: 5, width: 1.0}
  adaptation: {mu: 10, rho_p: 0.003, rho_q: 0.003, eps: 0.01, ramp: 2, theta0: 0}
  sample_time: 0.001
actuator: {max: 10}  # |u| <= 10 in the C (the box's u range), anti-windup while limited
simulation: {t_final: 20}
