# Paper Test 1: one drone flies from its take-off point to the set-point (0.6, 0.6, 0.8) m
# and holds it.
#
#   station up --fleet configs/setpoint.yaml

name: setpoint1

controller:
  horizon: 30                   # the paper compares Np = 5, 30, 80, 100 here

mission:
  takeoff_height_m: 1.0
  trajectory:
    shape: setpoint
    target_m: [0.6, 0.6, 0.8]   # one drone; for several, use targets_m: {cf1: [...], ...}
    hold_s: 15.0                # hold the set-point this long, then land
  land: true

drones:
  - kind: sim
    id: cf1
    initial_pos_m: [0.0, 0.0, 0.0]
    noise_pos_m: 0.002
