# The robot link of robot_link.yaml (the paper's eq. 75, same model, plant, reference, box and
# start) under the classical baseline law: asymptotic log-barrier Lyapunov backstepping
# (law: blf; docs/control-law.md section 8). Same kb = (0.1, 0.2). No NN, no
# adaptation; gains k = (10, 10): the model error (m, M 20 % / 10 % off) leaves a tracking
# error of about 1.7e-3 that only larger gains shrink.
name: robot_link_blf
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
  law: blf
  blf: {k: 10}
  kb: [0.1, 0.2]
  compensation: model
  sample_time: 0.001
simulation: {t_final: 20}
