name: chiller
states: [T, Tw]       # room air temperature (K), coolant temperature (K)
input: P              # chiller power (W): more power, colder coolant
parameters:
  Ca: 5.0e4           # J/K, room air
  Cw: 2.0e4           # J/K, coolant loop
  UA: 150             # W/K, coil to air
  Ua: 50              # W/K, room to outside
  Tout: 305           # K
  eta: 3              # coefficient of performance
dynamics:
  T: (UA*(Tw - T) + Ua*(Tout - T))/Ca
  Tw: (UA*(T - Tw) - eta*P)/Cw
reference: 295 + 1*sin(0.01*t)
initial_state: [300, 295]
box:
  T: [290, 305]
  Tw: [275, 305]
  P: [0, 3000]
actuator:
  max: 3000
simulation:
  t_final: 200
controller:
  sample_time: 0.1
