name: tanks
states: [h2, h1]      # lower tank level (m, the output), upper tank level (m)
input: q              # pump flow (m^3/s)
parameters:
  A1: 0.0154          # m^2
  A2: 0.0154
  a1: 5.0e-5          # outlet area, m^2
  a2: 5.0e-5
  g: 9.81
dynamics:
  h2: (a1*sqrt(2*g*h1) - a2*sqrt(2*g*h2))/A2
  h1: (q - a1*sqrt(2*g*h1))/A1
reference: 0.30 + 0.02*sin(0.2*t)
initial_state: [0.28, 0.30]
box:
  h2: [0.05, 0.60]
  h1: [0.05, 0.60]
  q: [0, 2.0e-4]
actuator:
  max: 2.0e-4
simulation:
  t_final: 60
