# Four simulated Crazyflies flying one circle at 1 m, spread 90 degrees apart.
#
#   station up --fleet configs/fleet.yaml
#
# Units are SI and in the field names: _m metres, _s seconds, _mps m/s, _rad radians.
# Positions are in the motion-capture (world) frame, z up. Unknown keys are an error:
# a misspelt key stops the station instead of being silently ignored.
#
# Limits (station/config.py): at most 1000 drones (MAX_DRONES), 100 laps (MAX_LAPS), 600 s per
# lap period, spin or other single duration (MAX_PERIOD_S), a trajectory of at most 3600 s
# (MAX_MISSION_S), 1000 waypoints per drone, workspace coordinates within +-100 m. The file must
# be a regular file of at most 1 MiB, nested at most 32 levels deep. YAML anchors and merge keys
# (<<: *anchor) work; a key written twice in one mapping is an error.

name: sim4                      # fleet name: the Zenoh key namespace swarm/<name>/...

# The station's Zenoh session. It runs as a router on the loopback interface; the drone
# worker processes connect to it as clients. Scouting (multicast, gossip) is always off.
zenoh:
  mode: router
  listen: ["tcp/127.0.0.1:7447"]
  lease_ms: 1000                # a frozen worker is noticed after ~1 s

# Authentication and access rules (README "Security"). Without this section the station makes
# credentials for each run. Listening beyond loopback (0.0.0.0, a LAN address) is refused
# unless this section sets allow_remote: true and the endpoint is tls/ with tls set.
# security:
#   credentials_file: fleet.credentials   # user:password lines (station, each worker,
#                                         # operators, monitors); chmod 600, else refused
#   operators: [operator]                 # may send commands; read everything
#   monitors: [monitor]                   # read-only
#   allow_remote: false
#   tls: {ca_file: ca.pem, cert_file: station.pem, key_file: station.key}

# Explicit MPC, one law per axis (values of the paper; see station/config.py).
controller:
  horizon: 30                   # Np, prediction steps
  ts_s: 0.1                     # control period: 10 Hz
  q: [50, 5]                    # Q = diag(position, velocity) weights
  r: 10                         # R, input weight
  tmax_g: 1.42                  # maximal thrust, in g: at most 60000 / hover_pwm (1.428 here)
  eps_max_rad: 0.1745           # maximal roll and pitch (10 degrees)
  p_err_max_m: [1.5, 1.5, 1.5]  # tracking-error bounds the law is computed on
  v_err_max_mps: [1.0, 1.0, 1.5]
  stale_state_s: 0.3            # no fresh state for this long: the drone holds, then lands
  tmin_g: 0.6                   # minimum thrust in flight, in g (part of U): the firmware calls
                                # a flying drone under 0.5 g for over 1 s a crash; 0.6 g stays
                                # above that for a drone up to 20 % heavier than believed
  hover_estimate:               # offset-free altitude: each drone's hover-thrust error, learnt
    enabled: true               # in flight and compensated (README "Offset-free hover")
    heavier_g: 0.15             # it covers a drone up to 15 % heavier than hover_pwm says ...
    lighter_g: 0.05             # ... and 5 % lighter (in g, set aside in the tracking box:
                                # room below hover narrows the x-y box); an estimate at a
                                # bound is held there and reported
    time_constant_s: 1.0        # how fast it learns (converged ~4 time constants)
    above_ground_m: 0.1         # it learns only above this height (the floor carries the drone)

# Every reference and every drone must stay inside this box.
workspace:
  lo_m: [-2.0, -2.0, 0.0]
  hi_m: [2.0, 2.0, 2.5]

mission:
  takeoff_height_m: 1.0
  trajectory:
    shape: circle
    center_m: [0.0, 0.0]
    radius_m: 0.6               # neighbours 0.85 m apart
    altitude_m: 1.0
    period_s: 10.0              # 0.38 m/s, 0.24 m/s^2 centripetal: well inside the limits
    direction: ccw
    laps: 2                     # at most 100; laps x period_s + 2 spin_s at most 3600 s
    spin_s: 2.0                 # smooth spin-up from rest, and spin-down after the laps
  land: true                    # land where the trajectory ends

# How far apart the drones stay (station/mission/separation.py). Two drones are apart when
# each is outside the other's ellipsoid: || (p_i - p_j) / radii || >= 1 (per axis).
separation:
  radii_m: [0.12, 0.12, 0.3]    # x, y, z; tall in z for the downwash (Crazyswarm's values)
  margin_m: 0.05                # tracking error per drone the plan leaves room for (m)
  horizon_s: 1.0                # in flight, conflicts are predicted this far ahead

# The simulator process (used by the sim drones only).
sim:
  state_rate_hz: 100            # state messages per second per drone
  physics_substeps: 10          # integration steps per state message (1 kHz)
  seed: 0                       # noise seed, for repeatable runs

# What the log keeps. Every state received is recorded, per drone, in order (the frames of a
# simulator process as they came): about 100 states per drone per second. A very large
# fleet may keep one in N instead (per drone; per worker for frames). Optional.
recording:
  state_decimation: 1           # 1 = every state; N = one state in N

drones:
  - kind: sim
    id: cf1
    initial_pos_m: [0.6, 0.0, 0.0]
    model: first_order          # the plant: first_order (drones/sim.py) or firmware (configs/firmware.yaml)
    mass_kg: 0.033
    hover_pwm: 42000            # PWM that holds it in hover
    pose_source: mocap
    attitude_tau_s: 0.05        # lag of the onboard attitude loop
    noise_pos_m: 0.002          # position noise (std), like a motion-capture system
    # separation_radii_m: [0.15, 0.15, 0.4]   # this drone's own ellipsoid (default: the
    #                                           fleet's); a pair uses the larger per axis
  - kind: sim
    id: cf2
    initial_pos_m: [0.0, 0.6, 0.0]
    noise_pos_m: 0.002
  - kind: sim
    id: cf3
    initial_pos_m: [-0.6, 0.0, 0.0]
    noise_pos_m: 0.002
  - kind: sim
    id: cf4
    initial_pos_m: [0.0, -0.6, 0.0]
    noise_pos_m: 0.002
