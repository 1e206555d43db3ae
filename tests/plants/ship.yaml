# A ship's heading autopilot (Nomoto's model with Norrbin's cubic yaw damping, a rudder servo),
# written from the docs alone: heading in rad held within 0.05 rad, rudder limited to 0.6 rad,
# the loop declared (one 10 ms sample of compute delay, a 50 ms valve lag, 12-bit compass,
# gyro and rudder sensors) and run as a battery case of the same numbers.
name: ship
states: [psi, r, delta]   # heading (rad), yaw rate (rad/s), rudder angle (rad)
input: u                  # rudder command (rad)
parameters: {K: 0.3, T: 5, n3: 2, Tr: 0.3}
dynamics:
  psi: r
  r: (K*delta - r - n3*r^3)/T
  delta: (u - delta)/Tr
plant:
  parameters: {K: 0.24, n3: 3}   # loaded: 20 % less rudder authority, more yaw damping
reference: 0.3*(1 - cos(0.2*t))
initial_state: [0, 0, 0]
box: {psi: [-0.5, 1], r: [-0.3, 0.3], delta: [-0.6, 0.6], u: [-0.6, 0.6]}
units: {psi: rad, r: rad/s, delta: rad, u: rad}
constraints: {psi: 0.05}
actuator: {max: 0.6, lag: 0.05}
sensors:
  delay: 0.01                                # one sample of compute delay (s)
  resolution: [0.001534, 0.000146, 0.000293] # 12 bits: 2 pi, 0.6 rad/s, 1.2 rad
controller:
  sample_time: 0.01
  transition_match: value   # the derivative-matching start needs 0.665 rad of rudder
  kb: [auto, 0.1, 3]        # yaw-rate band 0.1 rad/s (coupling rate 2 /s), rudder error 3 rad
simulation: {t_final: 60}
robustness:
  cases:
    - "true"
    - {name: real-board, delay: 1, lag: 0.05, resolution: [0.001534, 0.000146, 0.000293]}
