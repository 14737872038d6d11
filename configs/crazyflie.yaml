# Four real Crazyflies (2.1) on one Crazyradio, positions from a motion-capture system:
# the circle of configs/fleet.yaml, flown for real.
#
#   station up --fleet configs/crazyflie.yaml
#
# Before flying: one Crazyradio PA plugged in, each drone flashed with its own address
# (cfclient: Connect > Configure 2.x), batteries charged, the workspace below clear and
# matching your motion-capture volume, and every drone placed at its initial_pos_m.

name: lab4

zenoh:
  mode: router
  listen: ["tcp/127.0.0.1:7447"]
  lease_ms: 1000

controller:
  horizon: 30
  ts_s: 0.1
  stale_state_s: 0.3            # motion-capture dropouts longer than this: hold, then land
  tmin_g: 0.6                   # never command under 0.6 g in flight (firmware crash check: 0.5 g)
  hover_estimate: {enabled: true, heavier_g: 0.15, lighter_g: 0.05}   # learns each drone's
                                # hover thrust in flight, from 15 % heavier to 5 % lighter

workspace:                      # keep a margin to the nets/walls of your flight area
  lo_m: [-1.5, -1.5, 0.0]
  hi_m: [1.5, 1.5, 2.0]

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

# The motion-capture bridge (python -m drones.mocap, started by station up): uncomment and
# set your system; without it, your own program must publish each drone's State.
# mocap:
#   system: vicon               # or optitrack, qualisys, vrpn, nokov, ..., mock (no hardware)
#   host: 192.168.1.10
#   rate_hz: 100

drones:
  # requires_arming: true for a Crazyflie 2.1 Brushless or a Bolt (they spin only when armed)
  # mocap_body: the rigid body's name in the motion-capture system (default: the drone id)
  # radio_uri: radio://<radio index>/<channel 0-125>/<rate 250K|1M|2M>/<address, 10 hex digits>
  # All four share channel 80 at 2M on radio 0 and differ by address.
  - kind: crazyflie
    id: cf1
    radio_uri: radio://0/80/2M/E7E7E7E701
    initial_pos_m: [0.6, 0.0, 0.0]
    mass_kg: 0.033              # with the motion-capture markers
    hover_pwm: 42000            # the thrust model (~1,339 PWM per gram); no tuning needed: the
                                # hover estimate corrects up to 15 % in flight (README)
    pose_source: mocap
  - kind: crazyflie
    id: cf2
    radio_uri: radio://0/80/2M/E7E7E7E702
    initial_pos_m: [0.0, 0.6, 0.0]
  - kind: crazyflie
    id: cf3
    radio_uri: radio://0/80/2M/E7E7E7E703
    initial_pos_m: [-0.6, 0.0, 0.0]
  - kind: crazyflie
    id: cf4
    radio_uri: radio://0/80/2M/E7E7E7E704
    initial_pos_m: [0.0, -0.6, 0.0]
