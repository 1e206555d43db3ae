# DC motor position loop, SI units (docs/getting-started.md, "Declare the loop"): torque -Kt i.
name: dcpos
states: [x1, x2, x3]      # shaft angle (rad), speed (rad/s), armature current (A)
input: u                  # armature voltage (V)
parameters:
  J: 2.0e-4               # kg m^2 (motor + load)
  b: 1.0e-4               # N m s/rad
  Kt: 0.03                # N m/A (= Ke, V s/rad)
  R: 2.0                  # ohm
  L: 0.01                 # H
dynamics:
  x1: x2
  x2: (-Kt*x3 - b*x2)/J   # negative control direction: torque = -Kt i
  x3: (u - R*x3 + Kt*x2)/L
plant:
  parameters: {J: 2.4e-4, b: 2.0e-4}
reference: 0.03*sin(2*t)
initial_state: [0.01, 0, 0]
box:
  x1: [-0.05, 0.05]
  x2: [-0.5, 0.5]
  x3: [-0.5, 0.5]
  u: [-12, 12]
units: {x1: rad, x2: rad/s, x3: A, u: V}
actuator:
  max: 12
  lag: 0.01               # 10 ms first-order lag (driver + filter)
sensors:
  delay: 0.001            # one sample compute delay
  resolution: [0.001534, 0.01, 0.000244]   # 12-bit encoder (2 pi / 4096), speed estimate, 12-bit current ADC over 1 A
controller:
  sample_time: 0.001
simulation:
  t_final: 10
robustness:
  cases:
    - "true"
    - {name: real-board, delay: 1, lag: 0.01, resolution: [0.001534, 0.01, 0.000244]}
