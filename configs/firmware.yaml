# Four simulated Crazyflie 2.1 flying one circle at 1 m, with the Crazyflie firmware in the
# loop (model: firmware): each setpoint becomes the cflib packet, decoded and flown by the
# firmware's own PID controller, power distribution and supervisor (drones/firmware.py).
# Build the firmware's Python bindings once (about 20 s; gcc, make, swig):
#
#   station firmware build --source crazyflie-firmware-2026.08-src.tar.xz   # or a checkout
#   station up --fleet configs/firmware.yaml
#
# Units are SI and in the field names: _m metres, _s seconds, _mps m/s, _rad radians.
# Positions are in the motion-capture (world) frame, z up. Unknown keys are an error:
# a misspelt key stops the station instead of being silently ignored.

name: fw4                       # fleet name: the Zenoh key namespace swarm/<name>/...

# The station's Zenoh session. It runs as a router on the loopback interface; the drone
# worker processes connect to it as clients. Scouting (multicast, gossip) is always off.
zenoh:
  mode: router
  listen: ["tcp/127.0.0.1:7447"]
  lease_ms: 1000                # a frozen worker is noticed after ~1 s

# Explicit MPC, one law per axis (values of the paper; see station/config.py).
controller:
  horizon: 30                   # Np, prediction steps
  ts_s: 0.1                     # control period: 10 Hz
  q: [50, 5]                    # Q = diag(position, velocity) weights
  r: 10                         # R, input weight
  tmax_g: 1.35                  # maximal thrust, in g: at most 60000 / hover_pwm = 1.357 g
  eps_max_rad: 0.1745           # maximal roll and pitch (10 degrees)
  p_err_max_m: [1.5, 1.5, 1.5]  # tracking-error bounds the law is computed on
  v_err_max_mps: [1.0, 1.0, 1.5]
  stale_state_s: 0.3            # no fresh state for this long: the drone holds, then lands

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
    laps: 2
    spin_s: 2.0                 # smooth spin-up from rest, and spin-down after the laps
  land: true                    # land where the trajectory ends

# The simulator process (used by the sim drones only). The firmware model runs its own
# 1 kHz stabilizer loop; these set how often states are published.
sim:
  state_rate_hz: 100            # state messages per second per drone
  physics_substeps: 10          # integration steps per state message (1 kHz)
  seed: 0                       # noise seed, for repeatable runs

drones:
  - kind: sim
    id: cf1
    model: firmware             # the firmware in the loop (default: first_order)
    initial_pos_m: [0.6, 0.0, 0.0]
    mass_kg: 0.033
    hover_pwm: 44200            # the station's thrust model: 33 g at 1,339 PWM per gram
    plant_mass_kg: 0.033        # the simulated airframe's true mass (try 0.0363: 10 % heavier
                                # than hover_pwm says; the hover estimate takes it up)
    noise_pos_m: 0.002
  - kind: sim
    id: cf2
    model: firmware
    initial_pos_m: [0.0, 0.6, 0.0]
    hover_pwm: 44200
    noise_pos_m: 0.002
  - kind: sim
    id: cf3
    model: firmware
    initial_pos_m: [-0.6, 0.0, 0.0]
    hover_pwm: 44200
    noise_pos_m: 0.002
  - kind: sim
    id: cf4
    model: firmware
    initial_pos_m: [0.0, -0.6, 0.0]
    hover_pwm: 44200
    noise_pos_m: 0.002
