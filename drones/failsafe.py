"""The workers' policy on station silence: ride a short pause through, land after a long one.

One pure, clock-free class (:class:`SilencePolicy`, one per drone) shared by the radio worker
(``drones.radio.DroneLink``) and the simulator process (``drones.simproc.SimWorker``). Times are
monotonic ns supplied by the caller; thrust is the station's normalized thrust (m/s^2, the
believed thrust model: ``G_MPS2`` is the believed hover).

Why: the firmware's own watchdog (firmware tag 2026.08, supervisor.c) levels a flying drone
after 0.5 s without a setpoint and after 2 s cuts the motors and stays Locked until reboot, a
free fall from height. A worker outlives its station, so the worker owns the failsafe:

``station``   the station's setpoints flow: forward them (the caller resends the last one as a
              keep-alive). A motors-off setpoint (waiting / landed / stopped) is never
              "silence": the drone is on the ground and stays there.
``riding``    the last setpoint was airborne and the station has been silent for more than
              ``LEVEL_AFTER_S`` (0.15 s, 1.5 station ticks): resend it *levelled* (roll =
              pitch = 0, yaw rate 0, the last thrust), so the firmware watchdog never fires.
              A station back within ``RIDE_THROUGH_S`` (0.5 s) just takes over again.
``landing``   silent for more than ``RIDE_THROUGH_S``: the worker lands the drone itself and
              ignores the station until touchdown (the station, for its part, marks the drone
              ``stopped`` after such a pause and never re-lifts it: ``MOTORS_CUT_AFTER_S``).
              Three ways, best first:

              * ``high_level`` (a Crazyflie with an on-board position estimate): the
                firmware's high-level commander ``land(0, duration)``; see drones/radio.py.
              * altitude known (the simulator's own state, a Crazyflie's logged estimate):
                closed-loop vertical speed control, levelled, ``-DESCENT_MPS`` (0.3 m/s,
                slowing to 0.1 m/s under 7 cm) with a PI loop around the believed hover thrust,
                its integral starting at the station's last thrust minus that hover (so a
                mass error is integrated out), thrust clipped to [0.6 g, 1.4 g] (never
                under the 0.5 g tumble check). Ground contact: altitude under ``TOUCHDOWN_M``
                (5 mm), or resting under 5 cm for 0.2 s; then motors off. At the latest
                ``LANDING_TIMEOUT_MARGIN_S`` after the nominal descent time, motors off.
              * altitude unknown (open loop, from the last known altitude or
                ``ASSUMED_ALTITUDE_M``): levelled, ``OPEN_LOOP_START_MPS2`` under the believed
                hover for ``OPEN_LOOP_START_S`` (to ~0.3 m/s down), then
                ``OPEN_LOOP_COAST_MPS2`` under hover until the nominal descent has covered
                the altitude plus ``OPEN_LOOP_MARGIN_S``; ground contact is judged by that
                time only, then motors off. A wrong thrust model (mass, battery) makes this
                land harder or later: it is the last resort.
``landed``    motors off (thrust-0 keep-alives feed the watchdog: never Locked). Airborne
              station setpoints stay ignored until the station has sent a motors-off one
              (its ``stopped`` after the pause, or ``waiting`` of a new session): a station
              that did not notice the pause can never re-lift a drone the worker landed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from station.control.flat import G_MPS2

LEVEL_AFTER_S = 0.15
"""Silence after which the last airborne setpoint is resent levelled."""
RIDE_THROUGH_S = 0.5
"""Silence after which the worker lands the drone itself (the station's MOTORS_CUT_AFTER_S,
0.6 s, is 0.1 s later on purpose: station.topology)."""
DESCENT_MPS = 0.3
"""Nominal descent speed of a worker landing (m/s)."""
FINAL_DESCENT_MPS = 0.1
"""Closed loop: the descent slows to this near the ground (1.5 /s times the altitude)."""
TOUCHDOWN_M = 0.005
"""Closed loop: an altitude under this is ground contact (motors off) ..."""
SETTLED_M, SETTLED_MPS, SETTLED_S = 0.05, 0.02, 0.2
"""... and so is resting under 5 cm (|vz| < 2 cm/s for 0.2 s): an estimate with an offset."""
DESCENT_KP_PER_S = 4.0
DESCENT_KI_PER_S2 = 4.0
DESCENT_I_MAX_MPS2 = 3.0
DESCENT_THRUST_MIN_MPS2 = 0.6 * G_MPS2
DESCENT_THRUST_MAX_MPS2 = 1.4 * G_MPS2
LANDING_TIMEOUT_MARGIN_S = 3.0
"""Closed loop: motors off at the latest this long after the nominal descent time."""
ALTITUDE_FRESH_S = 0.2
"""A landing is closed loop when an altitude came at most this long ago (the motion-capture
samples and the worker's loop are not in step: a landing may start between two samples)."""
ASSUMED_ALTITUDE_M = 2.0
"""Open loop without any known altitude: descend as if from this height."""
OPEN_LOOP_START_S = 0.5
OPEN_LOOP_START_MPS2 = DESCENT_MPS / OPEN_LOOP_START_S
OPEN_LOOP_COAST_MPS2 = 0.1
OPEN_LOOP_MARGIN_S = 0.5

Phase = Literal["idle", "station", "riding", "landing", "landed"]


@dataclass(frozen=True)
class Send:
    """What the worker sends now.

    ``kind``: ``setpoint`` (an RPYT setpoint; thrust 0 = motors off), ``hl_land`` (the
    high-level commander's land, ``duration_s``), ``hl_wait`` (nothing: the high-level
    commander flies and feeds the watchdog), ``hl_stop`` (the high-level stop, then thrust 0).
    """

    kind: Literal["setpoint", "hl_land", "hl_wait", "hl_stop"]
    thrust_mps2: float = 0.0
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yawrate_rad_s: float = 0.0
    duration_s: float = 0.0

    @property
    def motors_off(self) -> bool:
        return self.kind == "setpoint" and self.thrust_mps2 == 0.0


MOTORS_OFF = Send("setpoint")


def open_loop_descent_s(z0_m: float) -> float:
    """Time the open-loop profile needs to cover z0_m (s), without the margin."""
    a1, a2, t1 = OPEN_LOOP_START_MPS2, OPEN_LOOP_COAST_MPS2, OPEN_LOOP_START_S
    d1 = 0.5 * a1 * t1 * t1
    if z0_m <= d1:
        return math.sqrt(2.0 * max(z0_m, 0.0) / a1)
    v1, rest = a1 * t1, z0_m - d1  # rest = v1 t + a2 t^2 / 2
    return t1 + (-v1 + math.sqrt(v1 * v1 + 2.0 * a2 * rest)) / a2


class SilencePolicy:
    """One drone's silence policy (see the module docstring); pure, the caller gives the time.

    Parameters
    ----------
    high_level : land with the firmware's high-level commander (needs an on-board estimate).
    ride_through_s : silence after which the worker lands the drone (s).
    """

    def __init__(self, *, high_level: bool = False, ride_through_s: float = RIDE_THROUGH_S):
        if not ride_through_s > LEVEL_AFTER_S:
            raise ValueError(f"ride_through_s must be > {LEVEL_AFTER_S} s, got {ride_through_s}")
        self.high_level = high_level
        self.ride_through_ns = int(ride_through_s * 1e9)
        self.phase: Phase = "idle"
        self.last: Send = MOTORS_OFF
        self.last_rx_ns: int | None = None
        self.last_z_m: float | None = None
        self._altitude_ns: int | None = None  # when the last altitude and vertical speed came
        self.landings = 0
        self._land_start_ns = 0
        self._land_z0_m = ASSUMED_ALTITUDE_M
        self._land_end_ns = 0
        self._closed_loop = False
        self._integral = 0.0
        self._prev_ns = 0
        self._await_motors_off = False
        self._settled_ns = 0
        self._descent = Send("setpoint", G_MPS2)

    @property
    def in_control(self) -> bool:
        """True while the worker flies the drone itself (landing): station setpoints ignored."""
        return self.phase == "landing"

    def on_station(
        self, thrust_mps2: float, roll_rad: float, pitch_rad: float, yawrate_rad_s: float,
        now_ns: int,
    ) -> bool:  # fmt: skip
        """A station setpoint (thrust 0: motors off). Returns True to forward it, False while
        the worker lands the drone (it is ignored then)."""
        if self.phase == "landing":
            return False
        if self._await_motors_off:
            if thrust_mps2 != 0.0:
                return False
            self._await_motors_off = False
        self.last = Send("setpoint", thrust_mps2, roll_rad, pitch_rad, yawrate_rad_s)
        self.last_rx_ns = now_ns
        self.phase = "station"
        return True

    def tick(self, now_ns: int, z_m: float | None = None, vz_mps: float | None = None) -> Send:
        """What to send now (the caller sends it, or resends at its keep-alive period).

        ``z_m``, ``vz_mps``: the drone's altitude and vertical speed if known now (fresh),
        else None.
        """
        if z_m is not None:
            self.last_z_m = z_m
            if vz_mps is not None:
                self._altitude_ns = now_ns
        if self.phase in ("idle", "landed") or self.last_rx_ns is None:
            return MOTORS_OFF
        if self.phase == "landing":
            return self._landing(now_ns, z_m, vz_mps)
        silent_ns = now_ns - self.last_rx_ns
        if self.last.motors_off:  # on the ground: silence is harmless
            return self.last
        if silent_ns > self.ride_through_ns:
            self._start_landing(now_ns, z_m, vz_mps)
            return self._landing(now_ns, z_m, vz_mps, first=True)
        if silent_ns > LEVEL_AFTER_S * 1e9:
            self.phase = "riding"
            return Send("setpoint", self.last.thrust_mps2)
        return self.last

    def _start_landing(self, now_ns: int, z_m: float | None, vz_mps: float | None) -> None:
        self.phase = "landing"
        self.landings += 1
        self._land_start_ns = self._prev_ns = now_ns
        self._land_z0_m = self.last_z_m if self.last_z_m is not None else ASSUMED_ALTITUDE_M
        self._closed_loop = (
            self._altitude_ns is not None and now_ns - self._altitude_ns <= ALTITUDE_FRESH_S * 1e9
        )
        # the station's last thrust is its best hover estimate: start the integral there
        bias = self.last.thrust_mps2 - G_MPS2
        self._integral = min(DESCENT_I_MAX_MPS2, max(-DESCENT_I_MAX_MPS2, bias))
        self._settled_ns = 0
        self._descent = Send("setpoint", G_MPS2)
        if self.high_level:
            duration = self.high_level_duration_s(self._land_z0_m)
            self._land_end_ns = now_ns + int((duration + 1.0) * 1e9)
        elif self._closed_loop:
            nominal = max(self._land_z0_m, 0.0) / DESCENT_MPS
            self._land_end_ns = now_ns + int((nominal + LANDING_TIMEOUT_MARGIN_S) * 1e9)
        else:
            total = open_loop_descent_s(self._land_z0_m) + OPEN_LOOP_MARGIN_S
            self._land_end_ns = now_ns + int(total * 1e9)

    def grounded(self) -> None:
        """The drone is down with its motors off whatever the phase (the firmware cut them, e.g.
        after a radio link loss): motors off, and airborne station setpoints ignored until
        the station sends a motors-off one, as after a worker landing."""
        self._touchdown()

    @staticmethod
    def high_level_duration_s(z0_m: float) -> float:
        """Duration of the high-level land from z0_m at the nominal speed (>= 1 s)."""
        return max(1.0, z0_m / DESCENT_MPS)

    def _touchdown(self) -> Send:
        self.phase = "landed"
        self._await_motors_off = True
        self.last = MOTORS_OFF
        return MOTORS_OFF

    def _landing(
        self, now_ns: int, z_m: float | None, vz_mps: float | None, first: bool = False
    ) -> Send:
        if self.high_level:
            if first:
                return Send("hl_land", duration_s=self.high_level_duration_s(self._land_z0_m))
            if now_ns >= self._land_end_ns:
                self._touchdown()
                return Send("hl_stop")
            return Send("hl_wait")
        if now_ns >= self._land_end_ns:
            return self._touchdown()
        if self._closed_loop and (z_m is None or vz_mps is None):
            return self._descent  # between two altitude updates: hold the last thrust
        if self._closed_loop and z_m is not None and vz_mps is not None:
            dt = (now_ns - self._prev_ns) / 1e9
            self._prev_ns = now_ns
            resting = z_m < SETTLED_M and abs(vz_mps) < SETTLED_MPS
            self._settled_ns = self._settled_ns + int(dt * 1e9) if resting else 0
            if z_m <= TOUCHDOWN_M or self._settled_ns >= SETTLED_S * 1e9:
                return self._touchdown()
            err = -min(DESCENT_MPS, max(FINAL_DESCENT_MPS, 1.5 * z_m)) - vz_mps
            self._integral = min(
                DESCENT_I_MAX_MPS2,
                max(-DESCENT_I_MAX_MPS2, self._integral + DESCENT_KI_PER_S2 * err * dt),
            )
            thrust = G_MPS2 + DESCENT_KP_PER_S * err + self._integral
            thrust = min(DESCENT_THRUST_MAX_MPS2, max(DESCENT_THRUST_MIN_MPS2, thrust))
            self._descent = Send("setpoint", thrust)
            return self._descent
        t = (now_ns - self._land_start_ns) / 1e9
        under = OPEN_LOOP_START_MPS2 if t < OPEN_LOOP_START_S else OPEN_LOOP_COAST_MPS2
        return Send("setpoint", G_MPS2 - under)
