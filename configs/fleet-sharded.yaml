# The default fleet (configs/fleet.yaml) flown by two station processes: shard a owns cf1 and
# cf2, shard b owns cf3 and cf4. Both plan the whole mission and fly their own drones of it.
#
#   station up --fleet configs/fleet-sharded.yaml              # both shards here, one log each
#   station up --fleet configs/fleet-sharded.yaml --shard b    # one shard (e.g. another machine)
#
# See the README, "Shards and several machines".

name: sim4

zenoh:                          # shard a's router; shard b's is derived: port 7448, connects
  mode: router                  # to 7447 (a shard may give its own `zenoh:` instead)
  listen: ["tcp/127.0.0.1:7447"]
  lease_ms: 1000

mission:
  takeoff_height_m: 1.0
  trajectory:
    shape: circle
    center_m: [0.0, 0.0]
    radius_m: 0.6
    altitude_m: 1.0
    period_s: 10.0
    direction: ccw
    laps: 2
    spin_s: 2.0
  land: true

sim:
  state_rate_hz: 100
  physics_substeps: 10
  seed: 0

drones:
  - {kind: sim, id: cf1, initial_pos_m: [0.6, 0.0, 0.0], noise_pos_m: 0.002}
  - {kind: sim, id: cf2, initial_pos_m: [0.0, 0.6, 0.0], noise_pos_m: 0.002}
  - {kind: sim, id: cf3, initial_pos_m: [-0.6, 0.0, 0.0], noise_pos_m: 0.002}
  - {kind: sim, id: cf4, initial_pos_m: [0.0, -0.6, 0.0], noise_pos_m: 0.002}

shards:
  a:
    drones: [cf1, cf2]          # a list of drone ids, or `match: "cf*"`: a glob on the ids
  b:
    drones: [cf3, cf4]          # every drone in exactly one shard
