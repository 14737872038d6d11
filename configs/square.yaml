# Four simulated Crazyflies in a square formation at 1 m (paper Test 2b). The formation
# keeps its orientation while its centre goes round a circle.
#
#   station up --fleet configs/square.yaml

name: square4

mission:
  takeoff_height_m: 1.0
  trajectory:
    shape: square
    center_m: [0.0, 0.0]
    side_m: 0.8                 # formation: drones at the corners of a 0.8 m square
    path_radius_m: 0.4          # the formation centre follows a circle of this radius
    altitude_m: 1.0
    period_s: 12.0              # one turn of the formation centre
    direction: ccw
    laps: 1
    spin_s: 2.0
  land: true

# zenoh, controller, workspace and sim take their defaults (see configs/fleet.yaml).

drones:                         # start under the formation's initial corners
  - {kind: sim, id: cf1, initial_pos_m: [0.0, -0.4, 0.0]}
  - {kind: sim, id: cf2, initial_pos_m: [0.8, -0.4, 0.0]}
  - {kind: sim, id: cf3, initial_pos_m: [0.8, 0.4, 0.0]}
  - {kind: sim, id: cf4, initial_pos_m: [0.0, 0.4, 0.0]}
