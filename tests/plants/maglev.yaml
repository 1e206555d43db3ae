name: maglev
states: [x1, x2, x3]     # gap below the magnet (m), ball velocity (m/s), coil current (A)
input: u                 # coil voltage (V)
parameters:
  m: 0.05        # kg
  g: 9.81
  kf: 7.06e-5    # N m^2 / A^2 : force = kf i^2 / y^2
  R: 10          # ohm
  L: 0.1         # H
dynamics:
  x1: x2
  x2: g - kf/m * x3^2 / x1^2
  x3: (u - R*x3)/L
reference: 0.012 + 0.002*sin(t)
initial_state: [0.014, 0, 1.0]
box:
  x1: [0.004, 0.020]
  x2: [-0.5, 0.5]
  x3: [0.05, 2]
  u: [-24, 24]
actuator:
  max: 24
controller:
  sample_time: 0.001
