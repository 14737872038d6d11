"""Simulated Crazyflie 2.1 with its own firmware in the loop (``model: firmware``).

Each simulated drone receives what a real one receives and runs what a real one runs:

1. **Packet.** A setpoint becomes the exact bytes cflib sends: ``setpoint_to_cflib`` (the radio
   worker's conversion: degrees, PWM, cflib's sign conventions) and then cflib's own
   ``Commander.send_setpoint`` packing (:func:`cflib_setpoint_packet`; ``struct '<fffH'``
   with the pitch negated by cflib, CRTP port 3 channel 0).
2. **Decoder.** :class:`RpytDecoder`, a line-by-line port of
   ``src/modules/src/crtp_commander_rpyt.c`` (``crtpCommanderRpytDecodeSetpoint``) in its
   default flight mode (no althold / poshold / posSet; roll and pitch ANGLE, yaw RATE, X mode),
   with the boot thrust lock, and the commander's setpoint timestamp (``commander.c``).
3. **Stabilizer loop at 1 kHz** (``stabilizer.c``, ``RATE_MAIN_LOOP``), in the firmware's order:
   state estimate, ``supervisorCanFly``, the setpoint (zeroed when flying is not allowed),
   ``supervisorUpdate`` at 25 Hz, ``supervisorOverrideSetpoint``, the controller, then
   ``controlMotors`` or ``motorsStop``.
   * Controller: the firmware's ``controllerPid`` (attitude and rate PIDs at 500 Hz,
     ``ATTITUDE_RATE``) through its SWIG bindings ``cffirmware``, one independent copy of the
     library per drone (the PID state is C statics: :func:`firmware_instances`).
   * ``powerDistribution`` (legacy quad-X mixing) and ``powerDistributionCap`` through the
     bindings; ``batteryCompensation`` (``stabilizer.c``: a 0.01 low pass of the battery
     voltage from 4.2 V) and ``motorsCompensateBatteryVoltage`` (``motors.c``, the inverse of
     the cubic voltage-to-thrust fit) ported in :func:`compensate_battery`.
   * Supervisor: :class:`Supervisor`, a port of ``supervisor.c`` (conditions, transition
     actions) and ``supervisor_state_machine.c`` (the transition tables, as data): watchdog
     level-out after 500 ms without a setpoint, free fall and then Locked (until reboot) after
     2 s while flying, is-flying hysteresis 2 s, tumble / crash (body z acceleration under
     0.5 g for over 1 s, upside down for 0.1 s), auto-arming on a Crazyflie 2.1 or an arming
     request when the platform requires it, preflight and landing timeouts.
   * State estimate: ideal (true attitude and rates), in the firmware's units and legacy
     frame (degrees, ``state.attitude.pitch`` negated: ``kalman_core.c`` ``pitch = -pitch``).
4. **Plant.** A rigid-body Crazyflie 2.1 (numpy, batched over the fleet): four motors at the
   firmware's geometry, per-motor thrust from the firmware's own cubic fit of motor voltage
   (``VMOTOR2THRUST0..3`` for 2.1+ propellers), a first-order motor lag, yaw reaction torque
   ``THRUST2TORQUE``, Euler's rotation equations, flat ground.

Where the numbers come from (firmware tag 2026.08, ``src/platform/interface/
platform_defaults_cf2.h`` unless said otherwise):

========================  ===================================  ===============================
quantity                  value                                source
========================  ===================================  ===============================
arm (centre to motor)     0.046 m                              ``ARM_LENGTH``
motor thrust fit          f(V) = c0 + c1 V + c2 V^2 + c3 V^3   ``VMOTOR2THRUST0..3`` (2.1+)
thrust scale, minimum     0.12 N, 0.0128 N per motor           ``THRUST_MAX``, ``THRUST_MIN``
yaw torque per thrust     0.006993 m                           ``THRUST2TORQUE``
mass (default)            0.033 kg                             the fleet default ``mass_kg``;
                                                               a Crazyflie 2.1 with 2.1+ props
                                                               hovers near PWM 44,200 at 33 g
                                                               (the firmware's own CF_MASS is
                                                               0.029 kg, bare)
inertia diag              1.657e-5, 1.657e-5, 2.926e-5 kg m^2  B. Landry, MIT MSc thesis 2015
                                                               (the values Crazyflie simulators
                                                               use); J. Foerster, ETH 2015,
                                                               gives 1.40e-5, 1.44e-5, 2.17e-5
motor time constant       0.02 s                               assumption (order of magnitude
                                                               of published identifications)
battery                   3.8 V, constant                      assumption (mid-charge LiPo)
========================  ===================================  ===============================

With battery compensation the per-motor thrust is ``pwm / 65535 * THRUST_MAX`` whatever the
battery voltage (while it can deliver it), so the collective thrust is linear in the RPYT
thrust: a drone of mass m hovers at ``m g / (4 THRUST_MAX) * 65535`` (:func:`hover_pwm`,
44,199 for 33 g). The plant's true mass is its own parameter, independent of the thrust
model the station believes (``hover_pwm`` in the fleet file).

Simplifications, on purpose: the estimator is ideal (no Kalman filter, no sensor noise, no
gyro bias), no aerodynamic drag, no ground effect, a level resting contact with the ground;
the sensor's specific force is the exact one. The motion-capture measurement (position,
velocity, yaw; noise; latency) is made exactly like :class:`drones.sim.SimFleet`'s.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from types import ModuleType
from typing import Any

import numpy as np
import numpy.typing as npt

from drones.sim import Commands, Measurement
from station.control.flat import G_MPS2

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

# --- firmware constants -----------------------------------------------------------------------

TICK_S = 1e-3
"""One stabilizer loop: RATE_MAIN_LOOP = 1000 Hz (stabilizer_types.h:371); 1 tick = 1 ms."""
SUPERVISOR_EVERY = 40
"""RATE_SUPERVISOR = 25 Hz (stabilizer_types.h:375): every 40th loop."""
LOOP_EVERY = 2
"""The model runs the stabilizer loop on every 2nd tick, the ATTITUDE_RATE = 500 Hz ticks
(stabilizer_types.h:372) where controllerPid updates its outputs: on the other ticks the
firmware recomputes the same motor commands (only the battery low pass moves, and it is
advanced by two ticks here). The supervisor's ticks (every 40th) are among them."""
STEP_S = LOOP_EVERY * TICK_S

RPYT_MIN_THRUST = 1000
"""crtp_commander_rpyt.c MIN_THRUST: a raw thrust below this is 0."""
RPYT_MAX_THRUST = 60000
"""crtp_commander_rpyt.c MAX_THRUST: the raw thrust is clipped to this."""

ARM_LENGTH_M = 0.046
THRUST_MAX_N = 0.12
THRUST_MIN_N = 0.012817578393224994
THRUST2TORQUE_M = 0.0069928948992470565
VMOTOR2THRUST = (
    -0.02476537915958403,
    0.06523793527519485,
    -0.026792504967750107,
    0.006776789303971145,
)
"""Per-motor thrust (N) = c0 + c1 V + c2 V^2 + c3 V^3 of the motor voltage V (2.1+ props)."""
UINT16_MAX = 65535

MASS_KG = 0.033
INERTIA_KG_M2 = (1.657171e-5, 1.657171e-5, 2.9261652e-5)
MOTOR_TAU_S = 0.02
BATTERY_V = 3.8

# Motor positions in the body frame (x forward, y left, z up), quad X, seen from above:
# M1 front right, M2 back right, M3 back left, M4 front left; M1 and M3 turn counter-clockwise
# (their reaction torque on the body is clockwise, -z), M2 and M4 clockwise. This is the
# geometry the firmware's mixers assume (power_distribution_quadrotor.c, ForceTorque mixer).
_A = ARM_LENGTH_M * math.sqrt(0.5)
MOTOR_XY_M = np.array([[_A, -_A], [-_A, -_A], [-_A, _A], [_A, _A]])
MOTOR_SPIN = np.array([-1.0, 1.0, -1.0, 1.0])


def hover_pwm(mass_kg: float) -> float:
    """RPYT thrust that holds a drone of this mass (kg) in hover, battery compensation on."""
    return mass_kg * G_MPS2 / (4.0 * THRUST_MAX_N) * UINT16_MAX


def motor_thrust_n(voltage_v: npt.ArrayLike) -> Array:
    """Per-motor thrust (N) of a motor voltage (V): the firmware's cubic fit, floored at 0."""
    v = np.asarray(voltage_v, dtype=float)
    c0, c1, c2, c3 = VMOTOR2THRUST
    return np.maximum(0.0, c0 + v * (c1 + v * (c2 + v * c3)))


def compensate_battery(i_thrust: npt.ArrayLike, supply_v: float) -> Array:
    """``motorsCompensateBatteryVoltage`` (motors.c:180-217): thrust command -> PWM ratio.

    Parameters
    ----------
    i_thrust : (4,) or any shape, the mixed thrust in 0..65535 units.
    supply_v : the filtered battery voltage (V).

    Returns
    -------
    Same shape, the float ratio (0 when the voltage is below 2 V or the thrust below
    THRUST_MIN), uncapped.
    """
    thrust = np.asarray(i_thrust, dtype=float) / 65535.0 * THRUST_MAX_N
    if supply_v < 2.0:
        return np.zeros_like(thrust)
    c0, c1, c2, c3 = VMOTOR2THRUST
    p = -c2 / (3.0 * c3)
    q = p**3 + (c2 * c1 - 3.0 * c3 * (c0 - thrust)) / (6.0 * c3 * c3)
    r = c1 / (3.0 * c3)
    qrp = np.sqrt(q * q + (r - p * p) ** 3)
    motor_v = np.cbrt(q + qrp) + np.cbrt(q - qrp) + p
    ratio = UINT16_MAX * (motor_v / supply_v)
    return np.where(thrust < THRUST_MIN_N, 0.0, ratio)


# --- packet ---------------------------------------------------------------------------------

CRTP_PORT_SETPOINT = 3
CRTP_PORT_SUPERVISOR = 9
SUPERVISOR_CH_COMMAND, CMD_ARM_SYSTEM = 1, 0x01  # crtp_supervisor.c (cflib supervisor.py)


class _CaptureLink:
    """Stands in for a ``cflib.crazyflie.Crazyflie``: keeps the packets cflib would send."""

    def __init__(self) -> None:
        self.packets: list[Any] = []

    def send_packet(self, pk: Any) -> None:
        self.packets.append(pk)


_commander: Any = None
_capture = _CaptureLink()


def cflib_setpoint_packet(
    roll_deg: float, pitch_deg: float, yawrate_deg_s: float, thrust: int
) -> bytes:
    """The CRTP payload cflib's ``Commander.send_setpoint`` sends (bytes), made by cflib itself.

    Raises ValueError (cflib's) for a thrust outside 0..65535.
    """
    global _commander
    if _commander is None:
        from cflib.crazyflie.commander import Commander

        _commander = Commander(_capture)
    _commander.send_setpoint(roll_deg, pitch_deg, yawrate_deg_s, thrust)
    pk = _capture.packets.pop()
    if pk.port != CRTP_PORT_SETPOINT or pk.channel != 0:
        raise ValueError(f"cflib sent port {pk.port} channel {pk.channel}, not the RPYT commander")
    return bytes(pk.data)


@dataclass
class DecodedSetpoint:
    """The fields of the firmware's ``setpoint_t`` the RPYT decoder fills (default modes).

    ``thrust`` is the raw-thrust float; angles in degrees, the yaw rate in deg/s; pitch in the
    firmware's legacy sign (the wire value, unchanged). ``timestamp`` is the tick of arrival.
    ``null`` marks the zero setpoint (every mode disabled, everything 0).
    """

    thrust: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yawrate_deg_s: float = 0.0
    timestamp: int = 0
    null: bool = True


class RpytDecoder:
    """``crtpCommanderRpytDecodeSetpoint`` (crtp_commander_rpyt.c) in its default flight mode.

    ``thrust_locked`` starts True (``static bool thrustLocked = true``); it is set again while
    the commander's active priority is still COMMANDER_PRIORITY_DISABLE (only before the first
    setpoint after boot: commander.c sets the priority of every setpoint and never back to
    DISABLE) and cleared by any packet with thrust 0.
    """

    def __init__(self) -> None:
        self.thrust_locked = True
        self.priority_disabled = True

    def decode(self, payload: bytes, tick: int) -> DecodedSetpoint:
        """One RPYT packet -> the setpoint (then stored by ``commanderSetSetpoint``)."""
        if len(payload) != 14:
            raise ValueError(f"RPYT packet must be 14 bytes, got {len(payload)}")
        roll, pitch, yaw, raw = struct.unpack("<fffH", payload)
        if self.priority_disabled:
            self.thrust_locked = True
        if raw == 0:
            self.thrust_locked = False
        thrust = 0.0 if (self.thrust_locked or raw < RPYT_MIN_THRUST) else min(raw, RPYT_MAX_THRUST)
        self.priority_disabled = False  # commanderSetSetpoint(&setpoint, COMMANDER_PRIORITY_CRTP)
        # roll, pitch: ANGLE mode, copied unchanged; yaw: RATE, "legacy rate input is inverted"
        return DecodedSetpoint(float(thrust), roll, pitch, -yaw, tick, null=False)


# --- supervisor -------------------------------------------------------------------------------


class SupState(IntEnum):
    """supervisorState_t (supervisor_state_machine.h:30-41)."""

    NOT_INITIALIZED = 0
    PRE_FL_CHECKS_NOT_PASSED = 1
    PRE_FL_CHECKS_PASSED = 2
    ARMING = 3
    READY_TO_FLY = 4
    FLYING = 5
    LANDED = 6
    RESET = 7
    WARNING_LEVEL_OUT = 8
    EXCEPT_FREE_FALL = 9
    LOCKED = 10
    CRASHED = 11


# condition bits (supervisor_state_machine.h:66-79)
CB_ARMED = 1 << 0
CB_IS_FLYING = 1 << 1
CB_IS_TUMBLED = 1 << 2
CB_WDT_WARNING = 1 << 3
CB_WDT_TIMEOUT = 1 << 4
CB_EMERGENCY_STOP = 1 << 5
CB_CRASHED = 1 << 6
CB_PREFLIGHT_TIMEOUT = 1 << 7
CB_LANDING_TIMEOUT = 1 << 8
CB_DECK_FAULT = 1 << 9
CB_RPM_AT_ARMING_VALID = 1 << 10
CB_SPINUP_TIMEOUT = 1 << 11
CB_MOTORS_NOT_RESPONDING = 1 << 12

ALL, ANY, ALWAYS, NEVER = "all", "any", "always", "never"
S = SupState
# (new state, triggers, negated triggers, combiner, blockers, negated blockers, combiner):
# the transition lists of supervisor_state_machine.c, in their order (the first match wins).
_T = tuple[SupState, int, int, str, int, int, str]
TRANSITIONS: dict[SupState, list[_T]] = {
    S.NOT_INITIALIZED: [(S.PRE_FL_CHECKS_NOT_PASSED, 0, 0, ALWAYS, 0, 0, NEVER)],
    S.PRE_FL_CHECKS_NOT_PASSED: [
        (S.EXCEPT_FREE_FALL, CB_EMERGENCY_STOP, 0, ANY, 0, 0, NEVER),
        (S.PRE_FL_CHECKS_PASSED, 0, 0, ALWAYS, CB_IS_TUMBLED | CB_DECK_FAULT, 0, ANY),
    ],
    S.PRE_FL_CHECKS_PASSED: [
        (S.EXCEPT_FREE_FALL, CB_EMERGENCY_STOP, 0, ANY, 0, 0, NEVER),
        (S.PRE_FL_CHECKS_NOT_PASSED, CB_IS_TUMBLED | CB_DECK_FAULT, 0, ANY, 0, 0, NEVER),
        (S.ARMING, CB_ARMED, 0, ALL, CB_IS_TUMBLED, 0, ANY),
    ],
    S.ARMING: [
        (S.EXCEPT_FREE_FALL, CB_EMERGENCY_STOP, 0, ANY, 0, 0, NEVER),
        (S.PRE_FL_CHECKS_NOT_PASSED, CB_IS_TUMBLED | CB_SPINUP_TIMEOUT, CB_ARMED, ANY, 0, 0, NEVER),
        (S.READY_TO_FLY, CB_RPM_AT_ARMING_VALID, 0, ALL, 0, 0, NEVER),
    ],
    S.READY_TO_FLY: [
        (S.EXCEPT_FREE_FALL, CB_EMERGENCY_STOP | CB_MOTORS_NOT_RESPONDING, 0, ANY, 0, 0, NEVER),
        (
            S.PRE_FL_CHECKS_NOT_PASSED,
            CB_IS_TUMBLED | CB_PREFLIGHT_TIMEOUT | CB_DECK_FAULT,
            CB_ARMED,
            ANY,
            0,
            0,
            NEVER,
        ),
        (S.FLYING, CB_IS_FLYING, 0, ALL, 0, 0, NEVER),
    ],
    S.FLYING: [
        (
            S.EXCEPT_FREE_FALL,
            CB_WDT_TIMEOUT | CB_EMERGENCY_STOP | CB_DECK_FAULT | CB_MOTORS_NOT_RESPONDING,
            0,
            ANY,
            0,
            0,
            NEVER,
        ),
        (S.CRASHED, CB_IS_TUMBLED, 0, ANY, 0, 0, NEVER),
        (S.RESET, 0, CB_ARMED, ALL, 0, 0, NEVER),
        (S.WARNING_LEVEL_OUT, CB_WDT_WARNING, 0, ALL, 0, 0, NEVER),
        (S.LANDED, 0, CB_IS_FLYING, ALL, 0, 0, NEVER),
    ],
    S.LANDED: [
        (S.RESET, CB_LANDING_TIMEOUT, CB_ARMED, ANY, 0, 0, NEVER),
        (S.EXCEPT_FREE_FALL, CB_MOTORS_NOT_RESPONDING, 0, ALL, 0, 0, NEVER),
        (S.FLYING, CB_IS_FLYING, 0, ALL, 0, 0, NEVER),
    ],
    S.RESET: [(S.PRE_FL_CHECKS_NOT_PASSED, 0, 0, ALWAYS, 0, 0, NEVER)],
    S.WARNING_LEVEL_OUT: [
        (
            S.EXCEPT_FREE_FALL,
            CB_WDT_TIMEOUT | CB_IS_TUMBLED | CB_EMERGENCY_STOP | CB_DECK_FAULT,
            0,
            ANY,
            0,
            0,
            NEVER,
        ),
        (S.EXCEPT_FREE_FALL, CB_MOTORS_NOT_RESPONDING, 0, ALL, 0, 0, NEVER),
        (S.FLYING, 0, CB_WDT_WARNING | CB_WDT_TIMEOUT, ALL, 0, 0, NEVER),
    ],
    S.EXCEPT_FREE_FALL: [(S.LOCKED, 0, 0, ALWAYS, 0, 0, NEVER)],
    S.LOCKED: [(S.LOCKED, 0, 0, NEVER, 0, 0, ALWAYS)],
    S.CRASHED: [
        (S.PRE_FL_CHECKS_NOT_PASSED, 0, CB_CRASHED | CB_IS_TUMBLED, ALL, 0, 0, NEVER),
        (S.LOCKED, CB_EMERGENCY_STOP, 0, ALL, 0, 0, NEVER),
    ],
}

CAN_FLY = frozenset({S.READY_TO_FLY, S.FLYING, S.WARNING_LEVEL_OUT, S.LANDED})
"""supervisorCanFly (supervisor.c)."""
MOTORS_ALLOWED = frozenset({S.ARMING, S.READY_TO_FLY, S.FLYING, S.WARNING_LEVEL_OUT, S.LANDED})
"""supervisorAreMotorsAllowedToRun (supervisor.c)."""
_KEEP_ARMED = MOTORS_ALLOWED

WDT_STABILIZE_TICKS = 500  # COMMANDER_WDT_TIMEOUT_STABILIZE
WDT_SHUTDOWN_TICKS = 2000  # COMMANDER_WDT_TIMEOUT_SHUTDOWN
IS_FLYING_HYSTERESIS_TICKS = 2000
PREFLIGHT_TIMEOUT_TICKS = 30000  # PREFLIGHT_TIMEOUT_MS (platform_defaults.h:176)
LANDING_TIMEOUT_TICKS = 3000  # LANDING_TIMEOUT_MS (platform_defaults.h:181)
SPINUP_TIMEOUT_TICKS = 2000  # ARMING_SPINUP_TIMEOUT_MS (platform_defaults.h:186)
TUMBLE_TILT_ACCZ_G = 0.5  # SUPERVISOR_TUMBLE_CHECK_ACCEPTED_TILT_ACCZ
TUMBLE_TILT_TICKS = 1000  # SUPERVISOR_TUMBLE_CHECK_ACCEPTED_TILT_TIME
TUMBLE_UPSIDE_DOWN_ACCZ_G = -0.2
TUMBLE_UPSIDE_DOWN_TICKS = 100
FREE_FALL_G = 0.1


def _met(cond: int, req: int, neg: int, combiner: str) -> bool:
    """areConditionsMet (supervisor_state_machine.c)."""
    if combiner == ALL:
        return (~cond & req) == 0 and (cond & neg) == 0
    if combiner == ANY:
        return (cond & req) != 0 or not ((~cond & neg) == 0)
    return combiner == ALWAYS


def next_state(state: SupState, conditions: int) -> SupState:
    """supervisorStateUpdate: the first transition whose triggers match and no blocker does."""
    for new, trig, ntrig, tcomb, block, nblock, bcomb in TRANSITIONS[state]:
        if _met(conditions, trig, ntrig, tcomb) and not _met(conditions, block, nblock, bcomb):
            return new
    return state


@dataclass
class Supervisor:
    """supervisor.c for one drone: ``update`` at 25 Hz, ``override``, ``can_fly``.

    ``auto_arming`` is the Crazyflie 2.1 (brushed) default; platforms built with
    CONFIG_MOTORS_REQUIRE_ARMING (2.1 Brushless, Bolt) need :meth:`request_arming`.
    """

    auto_arming: bool = True
    state: SupState = S.NOT_INITIALIZED
    armed: bool = False
    crashed: bool = False
    initial_tumble_tick: int = 0
    latest_thrust_tick: int = 0
    latest_arming_tick: int = 0
    latest_landing_tick: int = 0
    arming_spinup_start_tick: int = 0
    conditions: int = 0
    history: list[tuple[int, SupState]] = field(default_factory=list)

    @property
    def can_fly(self) -> bool:
        return self.state in CAN_FLY

    @property
    def motors_allowed(self) -> bool:
        return self.state in MOTORS_ALLOWED

    def request_arming(self, do_arm: bool) -> bool:
        """supervisorRequestArming: arming succeeds only in PreFlChecksPassed."""
        if do_arm == self.armed:
            return True
        if do_arm and self.state != S.PRE_FL_CHECKS_PASSED:
            return False
        self.armed = do_arm
        return True

    def _tumbled(self, acc_g: Sequence[float], tick: int) -> bool:
        """isTumbledCheck (crash-detection Gs 0: disabled by default, Kconfig)."""
        ax, ay, az = acc_g
        if abs(az) < FREE_FALL_G and abs(ay) < FREE_FALL_G and abs(ax) < FREE_FALL_G:
            self.initial_tumble_tick = 0  # falling is OK
        if az < TUMBLE_TILT_ACCZ_G:
            if self.initial_tumble_tick == 0:
                self.initial_tumble_tick = tick
            ticks = tick - self.initial_tumble_tick
            if az < TUMBLE_UPSIDE_DOWN_ACCZ_G and ticks > TUMBLE_UPSIDE_DOWN_TICKS:
                return True
            return ticks > TUMBLE_TILT_TICKS
        self.initial_tumble_tick = 0
        return False

    def update(
        self, acc_g: Sequence[float], motor_ratios: Sequence[int], setpoint_ts: int, tick: int
    ):
        """supervisorUpdate: conditions, then at most one transition and its actions."""
        c = CB_RPM_AT_ARMING_VALID  # no bidirectional DSHOT on a brushed Crazyflie 2.1
        if self.armed:
            c |= CB_ARMED
        if any(r > 0 for r in motor_ratios):  # over idle thrust, which is 0 with auto-arming
            self.latest_thrust_tick = tick
        if self.latest_thrust_tick and tick - self.latest_thrust_tick < IS_FLYING_HYSTERESIS_TICKS:
            c |= CB_IS_FLYING
        if self._tumbled(acc_g, tick):
            c |= CB_IS_TUMBLED
        age = tick - setpoint_ts
        if age > WDT_STABILIZE_TICKS:
            c |= CB_WDT_WARNING
        if age > WDT_SHUTDOWN_TICKS:
            c |= CB_WDT_TIMEOUT
        if self.crashed:
            c |= CB_CRASHED
        if (
            self.state == S.READY_TO_FLY
            and tick - self.latest_arming_tick > PREFLIGHT_TIMEOUT_TICKS
        ):
            c |= CB_PREFLIGHT_TIMEOUT
        if self.latest_landing_tick and tick - self.latest_landing_tick > LANDING_TIMEOUT_TICKS:
            c |= CB_LANDING_TIMEOUT
        if (
            self.state == S.ARMING
            and self.arming_spinup_start_tick
            and tick - self.arming_spinup_start_tick > SPINUP_TIMEOUT_TICKS
        ):
            c |= CB_SPINUP_TIMEOUT
        self.conditions = c
        new = next_state(self.state, c)
        if new != self.state:
            self.state = new
            self._post_transition(tick)

    def _post_transition(self, tick: int) -> None:
        """postTransitionActions (supervisor.c)."""
        new = self.state
        self.history.append((tick, new))
        self.arming_spinup_start_tick = tick if new == S.ARMING else 0
        if new == S.READY_TO_FLY:
            self.latest_arming_tick = tick
        if new == S.LANDED:
            self.latest_landing_tick = tick
        if new == S.CRASHED:
            self.crashed = True
        if new not in _KEEP_ARMED:
            self.request_arming(False)
        if self.auto_arming and new == S.PRE_FL_CHECKS_PASSED:
            self.request_arming(True)

    def override(self, sp: DecodedSetpoint) -> DecodedSetpoint | None:
        """supervisorOverrideSetpoint: the setpoint to fly, or None for the level-out one.

        Returns ``sp`` unchanged in Arming / ReadyToFly / Landed / Flying, None in
        WarningLevelOut (the caller levels roll and pitch, zeroes the yaw rate, keeps the
        thrust), and the null setpoint in every other state.
        """
        if self.state in (S.ARMING, S.READY_TO_FLY, S.LANDED, S.FLYING):
            return sp
        if self.state == S.WARNING_LEVEL_OUT:
            return None
        return DecodedSetpoint()


# --- the fleet --------------------------------------------------------------------------------


def _rodrigues(phi: Array) -> Array:
    """(n, 3) rotation vectors -> (n, 3, 3) rotation matrices (exact, Rodrigues)."""
    theta2 = np.einsum("ni,ni->n", phi, phi)
    theta = np.sqrt(theta2)
    small = theta2 < 1e-24
    # sin(t)/t and (1 - cos t)/t^2, with their limits 1 and 1/2 at t = 0
    a = np.where(small, 1.0, np.sin(theta) / np.where(small, 1.0, theta))
    b = np.where(small, 0.5, (1.0 - np.cos(theta)) / np.where(small, 1.0, theta2))
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    r = np.empty((phi.shape[0], 3, 3))
    r[:, 0, 0] = 1.0 - b * (y * y + z * z)
    r[:, 1, 1] = 1.0 - b * (x * x + z * z)
    r[:, 2, 2] = 1.0 - b * (x * x + y * y)
    bxy, bxz, byz = b * x * y, b * x * z, b * y * z
    r[:, 0, 1], r[:, 1, 0] = bxy - a * z, bxy + a * z
    r[:, 0, 2], r[:, 2, 0] = bxz + a * y, bxz - a * y
    r[:, 1, 2], r[:, 2, 1] = byz - a * x, byz + a * x
    return r


def _yaw_matrix(yaw: Array) -> Array:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros((yaw.shape[0], 3, 3))
    r[:, 0, 0], r[:, 0, 1], r[:, 1, 0], r[:, 1, 1], r[:, 2, 2] = c, -s, s, c, 1.0
    return r


def euler_zyx(r: Array) -> Array:
    """(n, 3, 3) world-from-body rotations -> (n, 3) roll, pitch, yaw (rad), spec eq. (2)."""
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.column_stack([roll, pitch, yaw])


_NULL = DecodedSetpoint()
_SUPPLY_GAIN = 1.0 - 0.99**LOOP_EVERY  # batteryCompensation's b = 0.01 per tick
_OFF = [0, 0, 0, 0]
_WRENCH = np.column_stack(
    [np.ones(4), MOTOR_XY_M[:, 1], -MOTOR_XY_M[:, 0], THRUST2TORQUE_M * MOTOR_SPIN]
)
"""(4, 4): motor thrusts -> [collective thrust, torque x, y, z] (torque = r x f, f along z)."""

SetpointConverter = Callable[[Any, Any], Any]
"""``(Setpoint, ThrustModel) -> CflibSetpoint``: drones.radio.setpoint_to_cflib or a stand-in."""


class _Onboard:
    """One drone's firmware: its own copy of the bindings and the structs it works on."""

    def __init__(self, fw: ModuleType, auto_arming: bool) -> None:
        self.fw = fw
        fw.controllerPidInit()
        fw.powerDistributionInit()
        self.control = fw.control_t()
        self.setpoint = fw.setpoint_t()
        self.state = fw.state_t()
        self.sensors = fw.sensorData_t()
        self.uncapped = fw.motors_thrust_uncapped_t()
        self.batcomp = fw.motors_thrust_uncapped_t()
        self.pwm = fw.motors_thrust_pwm_t()
        # sub-struct proxies made once: each attribute access would build a new SWIG proxy
        self.att, self.pos, self.vel = self.state.attitude, self.state.position, self.state.velocity
        self.gyro, self.acc = self.sensors.gyro, self.sensors.acc
        self.m_uncapped, self.m_batcomp, self.m_pwm = (
            self.uncapped.motors,
            self.batcomp.motors,
            self.pwm.motors,
        )
        self.decoder = RpytDecoder()
        self.commander = DecodedSetpoint()  # commanderInit queues the null setpoint
        self.supervisor = Supervisor(auto_arming=auto_arming)
        self.supply_v = 4.2  # batteryCompensation's static supplyVoltage
        self.written: tuple[Any, ...] | None = None
        self.ratios = [0, 0, 0, 0]

    def write_setpoint(self, sp: DecodedSetpoint | None, held: DecodedSetpoint) -> None:
        """Fill setpoint_t: sp (None: the level-out override of ``held``)."""
        key = (
            (None, held.thrust)
            if sp is None
            else (sp.null, sp.thrust, sp.roll_deg, sp.pitch_deg, sp.yawrate_deg_s)
        )
        if key == self.written:
            return
        self.written = key
        fw, s = self.fw, self.setpoint
        s.mode.x = s.mode.y = s.mode.z = fw.modeDisable
        s.mode.quat = fw.modeDisable
        if sp is not None and sp.null:  # nullSetpoint: every mode disabled, every value 0
            s.mode.roll = s.mode.pitch = s.mode.yaw = fw.modeDisable
            s.thrust = 0.0
            s.attitude.roll = s.attitude.pitch = s.attitude.yaw = 0.0
            s.attitudeRate.roll = s.attitudeRate.pitch = s.attitudeRate.yaw = 0.0
            return
        s.mode.roll = s.mode.pitch = fw.modeAbs
        s.mode.yaw = fw.modeVelocity
        s.attitudeRate.roll = s.attitudeRate.pitch = 0.0
        s.velocity.x = s.velocity.y = 0.0
        if sp is None:  # WarningLevelOut: level, no yaw rate, keep z (the thrust)
            s.thrust = held.thrust
            s.attitude.roll = s.attitude.pitch = 0.0
            s.attitudeRate.yaw = 0.0
        else:
            s.thrust = sp.thrust
            s.attitude.roll = sp.roll_deg
            s.attitude.pitch = sp.pitch_deg
            s.attitudeRate.yaw = sp.yawrate_deg_s

    def control_motors(self, battery_v: float) -> list[int]:
        """controlMotors (stabilizer.c): mix, compensate the battery, cap -> 4 PWM ratios."""
        fw = self.fw
        fw.powerDistribution(self.control, self.uncapped)
        m = self.m_uncapped
        self.supply_v += _SUPPLY_GAIN * (battery_v - self.supply_v)
        comp = compensate_battery([m.m1, m.m2, m.m3, m.m4], self.supply_v)
        b = self.m_batcomp
        b.m1, b.m2, b.m3, b.m4 = (int(x) for x in comp)  # float -> int32_t, truncation
        fw.powerDistributionCap(self.batcomp, self.pwm)
        p = self.m_pwm
        return [p.m1, p.m2, p.m3, p.m4]


class FirmwareFleet:
    """n simulated Crazyflie 2.1 with the firmware in the loop (see the module docstring).

    The interface is :class:`drones.sim.SimFleet`'s (``deliver``, ``step``, ``measure``,
    ``locked``, ``leveling``, ``cut``, ``t_s``), so the simulator process drives either.

    Parameters
    ----------
    initial_pos_m : (n, 3) initial positions (m); z >= 0, at rest, level.
    believed_hover_pwm : scalar or (n,) the station's thrust model (``hover_pwm`` of the
        fleet file): how SI setpoints become RPYT thrust, exactly as the radio worker does.
    initial_yaw_rad : scalar or (n,) initial yaw (rad).
    mass_kg : scalar or (n,) the plant's true mass (kg).
    inertia_kg_m2 : (3,) principal moments of inertia (kg m^2).
    motor_tau_s : motor time constant (s), >= 0.
    battery_v : battery voltage (V), constant.
    wind_mps2 : (3,) or (n, 3) constant disturbance acceleration (m/s^2).
    noise_pos_m, latency_s : scalar or (n,) measurement noise std (m) and delay (s).
    auto_arming : False for platforms that need an arming request (2.1 Brushless, Bolt).
    convert : the SI -> cflib conversion (default ``drones.radio.setpoint_to_cflib``).
    instances : the per-drone bindings (default :func:`firmware_instances`); raises
        StationError with the build command when the bindings are not built.
    seed : measurement-noise seed.
    """

    def __init__(
        self,
        initial_pos_m: npt.ArrayLike,
        *,
        believed_hover_pwm: npt.ArrayLike,
        initial_yaw_rad: npt.ArrayLike = 0.0,
        mass_kg: npt.ArrayLike = MASS_KG,
        inertia_kg_m2: Sequence[float] = INERTIA_KG_M2,
        motor_tau_s: float = MOTOR_TAU_S,
        battery_v: float = BATTERY_V,
        wind_mps2: npt.ArrayLike = 0.0,
        noise_pos_m: npt.ArrayLike = 0.0,
        latency_s: npt.ArrayLike = 0.0,
        auto_arming: bool = True,
        convert: SetpointConverter | None = None,
        instances: Sequence[ModuleType] | None = None,
        seed: int | None = None,
    ) -> None:
        from drones.firmware_bindings import firmware_instances

        pos = np.array(np.atleast_2d(np.asarray(initial_pos_m, dtype=float)))
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
            raise ValueError(f"FirmwareFleet: initial_pos_m must be (n, 3), got {pos.shape}")
        if not np.all(np.isfinite(pos)) or np.any(pos[:, 2] < 0.0):
            raise ValueError("FirmwareFleet: initial_pos_m must be finite with z >= 0")
        n = pos.shape[0]
        self.n = n
        self.tick = LOOP_EVERY  # the first attitude tick (stabilizerStep starts at 1)
        self.t_s = 0.0
        self.pos_m = pos
        self.vel_mps = np.zeros((n, 3))
        self.rot = _yaw_matrix(np.broadcast_to(np.asarray(initial_yaw_rad, float), (n,)).copy())
        self.omega = np.zeros((n, 3))
        self.motor_n = np.zeros((n, 4))
        self.ratios = np.zeros((n, 4))
        self.acc_world = np.zeros((n, 3))
        self.mass_kg = np.array(np.broadcast_to(np.asarray(mass_kg, float), (n,)))
        self.inertia = np.asarray(inertia_kg_m2, dtype=float)
        if self.inertia.shape != (3,) or np.any(self.inertia <= 0) or np.any(self.mass_kg <= 0):
            raise ValueError("FirmwareFleet: mass_kg and inertia_kg_m2 must be > 0")
        if motor_tau_s < 0.0 or battery_v <= 0.0:
            raise ValueError("FirmwareFleet: motor_tau_s must be >= 0 and battery_v > 0")
        self.motor_gain = 1.0 if motor_tau_s == 0 else -math.expm1(-STEP_S / motor_tau_s)
        self.battery_v = float(battery_v)
        self.wind_mps2 = np.array(np.broadcast_to(np.asarray(wind_mps2, float), (n, 3)))
        self.noise_pos_m = np.array(np.broadcast_to(np.asarray(noise_pos_m, float), (n,)))
        self.latency_s = np.array(np.broadcast_to(np.asarray(latency_s, float), (n,)))
        self.believed_hover_pwm = np.array(
            np.broadcast_to(np.asarray(believed_hover_pwm, float), (n,))
        )
        if convert is None:
            from drones.radio import setpoint_to_cflib

            convert = setpoint_to_cflib
        self.convert = convert
        mods = list(instances) if instances is not None else firmware_instances(n)
        if len(mods) != n:
            raise ValueError(f"FirmwareFleet: {n} drones need {n} firmware instances")
        self.onboard = [_Onboard(m, auto_arming) for m in mods]
        self._rng = np.random.default_rng(seed)
        self._hist_len = int(math.ceil(float(self.latency_s.max()) / STEP_S)) + 1
        self._hist: list[Array] = [self._snapshot()] * self._hist_len
        self.packets = 0
        self.last_payload: list[bytes | None] = [None] * n

    # -- state views -------------------------------------------------------------------------

    @property
    def locked(self) -> BoolArray:
        """(n,) True while the RPYT decoder's boot thrust lock holds (thrust 0 lifts it)."""
        return np.array([ob.decoder.thrust_locked for ob in self.onboard])

    @property
    def supervisor_states(self) -> list[str]:
        """Per drone, the supervisor state name (``FLYING``, ``LOCKED``, ...)."""
        return [ob.supervisor.state.name for ob in self.onboard]

    @property
    def leveling(self) -> BoolArray:
        """(n,) True in WarningLevelOut (no setpoint for 0.5 s while flying)."""
        return np.array([ob.supervisor.state == S.WARNING_LEVEL_OUT for ob in self.onboard])

    @property
    def cut(self) -> BoolArray:
        """(n,) True where the motors cannot run (supervisor) or thrust is still locked."""
        return np.array(
            [not ob.supervisor.motors_allowed or ob.decoder.thrust_locked for ob in self.onboard]
        )

    @property
    def att_rad(self) -> Array:
        """(n, 3) true roll, pitch, yaw (rad)."""
        return euler_zyx(self.rot)

    def request_arming(self, i: int, do_arm: bool = True) -> bool:
        """The supervisor's arming request (``cf.supervisor.send_arming_request``)."""
        return self.onboard[i].supervisor.request_arming(do_arm)

    # -- inputs ------------------------------------------------------------------------------

    def deliver_packet(self, i: int, payload: bytes) -> None:
        """One RPYT commander packet (14 bytes) arriving at drone i now."""
        ob = self.onboard[i]
        ob.commander = ob.decoder.decode(payload, self.tick)
        self.last_payload[i] = payload
        self.packets += 1

    def deliver_crtp(self, i: int, port: int, channel: int, data: bytes) -> bool:
        """One CRTP packet as cflib sent it, arriving at drone i now: an RPYT setpoint
        (port 3, channel 0) or an arming request (supervisor port 9, channel 1,
        ``CMD_ARM_SYSTEM``, cflib ``supervisor.send_arming_request``). Returns False for a
        packet this model does not handle (it is ignored, as a firmware without that
        subsystem would)."""
        if port == CRTP_PORT_SETPOINT and channel == 0:
            self.deliver_packet(i, data)
            return True
        if (
            port == CRTP_PORT_SUPERVISOR
            and channel == SUPERVISOR_CH_COMMAND
            and data[:1] == bytes([CMD_ARM_SYSTEM])
        ):
            self.request_arming(i, bool(data[1]) if len(data) > 1 else False)
            return True
        return False

    def deliver(self, c: Commands) -> None:
        """SI setpoints (SimFleet's Commands) arriving now, sent as the radio worker would.

        A fresh row with thrust exactly 0 is a motors-off setpoint (cflib thrust 0, which also
        lifts the boot thrust lock); any other row goes through ``convert`` with the believed
        thrust model, then cflib's packing, then the decoder.
        """
        from drones.thrust import ThrustModel
        from station.messages import Setpoint

        fresh = np.asarray(c.fresh, dtype=bool)
        if fresh.shape != (self.n,):
            raise ValueError(f"FirmwareFleet.deliver: commands must hold ({self.n},) arrays")
        for i in np.flatnonzero(fresh):
            thrust = float(c.thrust_mps2[i])
            vals = (thrust, float(c.roll_rad[i]), float(c.pitch_rad[i]), float(c.yawrate_rad_s[i]))
            if not all(math.isfinite(v) for v in vals):
                raise ValueError("FirmwareFleet.deliver: fresh commands must be finite")
            sp = Setpoint(
                seq=0,
                stamp_ns=0,
                drone="sim",
                thrust_mps2=thrust,
                roll_rad=vals[1],
                pitch_rad=vals[2],
                yawrate_rad_s=vals[3],
                v_mps2=(0.0, 0.0, 0.0),
                mode="stopped" if thrust == 0.0 else "tracking",
            )
            model = ThrustModel(mass_kg=1.0, hover_pwm=float(self.believed_hover_pwm[i]))
            cf = self.convert(sp, model)
            self.deliver_packet(
                int(i),
                cflib_setpoint_packet(cf.roll_deg, cf.pitch_deg, cf.yawrate_deg_s, cf.thrust_pwm),
            )

    # -- dynamics ----------------------------------------------------------------------------

    def step(self, dt_s: float, commands: Commands | None = None) -> None:
        """Advance by whole loop steps (2 ms) up to t_s + dt_s (the remainder carries over)."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"FirmwareFleet.step: dt_s must be finite and > 0, got {dt_s}")
        if commands is not None:
            self.deliver(commands)
        target = self.t_s + dt_s
        while self.t_s + STEP_S <= target + 1e-9:
            self._tick()

    def run_s(self, duration_s: float) -> None:
        """Advance by round(duration_s / 2 ms) loop steps, no setpoint arriving."""
        for _ in range(round(duration_s / STEP_S)):
            self._tick()

    def _sensors(self) -> tuple[Array, Array]:
        """(n, 3) gyro (deg/s, body) and (n, 3) accelerometer (g, body, specific force)."""
        spec = self.acc_world + np.array([0.0, 0.0, G_MPS2])
        acc_g = np.einsum("nji,nj->ni", self.rot, spec) / G_MPS2
        return np.degrees(self.omega), acc_g

    def _tick(self) -> None:
        tick = self.tick
        gyro, acc = self._sensors()
        att = np.degrees(euler_zyx(self.rot)).tolist()
        gyro_l, acc_l = gyro.tolist(), acc.tolist()
        position_tick = tick % 10 == 0  # POSITION_RATE: the only ticks that read position
        if position_tick:
            pos_l, vel_l = self.pos_m.tolist(), self.vel_mps.tolist()
        for i, ob in enumerate(self.onboard):
            a, g, s = att[i], gyro_l[i], acc_l[i]
            oa, og, oc = ob.att, ob.gyro, ob.acc
            oa.roll = a[0]
            oa.pitch = -a[1]  # legacy CF2 frame: pitch inverted
            oa.yaw = a[2]
            og.x, og.y, og.z = g
            oc.x, oc.y, oc.z = s
            if position_tick:
                ob.pos.x, ob.pos.y, ob.pos.z = pos_l[i]
                ob.vel.x, ob.vel.y, ob.vel.z = vel_l[i]
            sup = ob.supervisor
            sp = ob.commander if sup.can_fly else _NULL
            if tick % SUPERVISOR_EVERY == 0:
                sup.update(s, ob.ratios, sp.timestamp, tick)
            ob.write_setpoint(sup.override(sp), sp)
            ob.fw.controllerPid(ob.control, ob.setpoint, ob.sensors, ob.state, tick)
            ob.ratios = ob.control_motors(self.battery_v) if sup.motors_allowed else _OFF
            self.ratios[i] = ob.ratios
        self._physics()
        self.tick += LOOP_EVERY
        self.t_s = (self.tick - LOOP_EVERY) * TICK_S
        if self._hist_len > 1:
            self._hist.append(self._snapshot())
            del self._hist[0]

    def _physics(self) -> None:
        h = STEP_S
        f = self.motor_n
        f += (motor_thrust_n(self.ratios * (self.battery_v / UINT16_MAX)) - f) * self.motor_gain
        wrench = f @ _WRENCH  # (n, 4): collective thrust (N), torque about x, y, z (N m)
        w, inertia = self.omega, self.inertia
        iw = w * inertia
        gyro = np.empty_like(w)  # w x (I w), without np.cross's overhead
        gyro[:, 0] = w[:, 1] * iw[:, 2] - w[:, 2] * iw[:, 1]
        gyro[:, 1] = w[:, 2] * iw[:, 0] - w[:, 0] * iw[:, 2]
        gyro[:, 2] = w[:, 0] * iw[:, 1] - w[:, 1] * iw[:, 0]
        wdot = (wrench[:, 1:] - gyro) / inertia
        acc = self.rot[:, :, 2] * (wrench[:, 0] / self.mass_kg)[:, None]
        acc[:, 2] -= G_MPS2
        acc += self.wind_mps2
        resting = (self.pos_m[:, 2] <= 0.0) & (acc[:, 2] <= 0.0)
        any_resting = bool(resting.any())
        if any_resting:
            acc[resting] = 0.0
            wdot[resting] = 0.0
            self.vel_mps[resting] = 0.0
            w[resting] = 0.0
        self.pos_m += self.vel_mps * h + (0.5 * h * h) * acc
        self.vel_mps += acc * h
        self.rot = self.rot @ _rodrigues((w + (0.5 * h) * wdot) * h)
        w += wdot * h
        below = self.pos_m[:, 2] < 0.0
        if any_resting or bool(below.any()):  # inelastic, level contact with the floor
            landed = below | resting
            self.pos_m[below, 2] = 0.0
            self.vel_mps[below] = 0.0
            w[landed] = 0.0
            self.rot[landed] = _yaw_matrix(euler_zyx(self.rot[landed])[:, 2])
            acc[below] = 0.0
        self.acc_world = acc

    # -- measurement -------------------------------------------------------------------------

    def _snapshot(self) -> Array:
        return np.column_stack([self.pos_m, self.vel_mps, euler_zyx(self.rot)[:, 2]])

    def measure(self) -> Measurement:
        """Motion capture: true position, velocity, yaw, delayed by latency_s, position noise."""
        snap = self._snapshot()
        if self._hist_len > 1:
            lag = np.minimum(np.rint(self.latency_s / STEP_S).astype(int), self._hist_len - 1)
            hist = np.stack(self._hist)  # oldest first; the last one is now
            snap = hist[self._hist_len - 1 - lag, np.arange(self.n)]
        pos = snap[:, 0:3] + self._rng.standard_normal((self.n, 3)) * self.noise_pos_m[:, None]
        return Measurement(
            t_s=self.t_s, pos_m=pos, vel_mps=snap[:, 3:6].copy(), yaw_rad=snap[:, 6].copy()
        )


def firmware_fleet_from_config(drones: Sequence[Any], *, seed: int) -> FirmwareFleet:
    """A FirmwareFleet for fleet-file sim drones (``station.config.SimDrone``, model firmware).

    The station's belief is each drone's ``hover_pwm``; the plant's true mass is
    ``plant_mass_kg`` (default ``mass_kg``).
    """
    return FirmwareFleet(
        np.array([d.initial_pos_m for d in drones], dtype=float),
        believed_hover_pwm=np.array([d.hover_pwm for d in drones], dtype=float),
        mass_kg=np.array(
            [d.mass_kg if d.plant_mass_kg is None else d.plant_mass_kg for d in drones]
        ),
        wind_mps2=np.array([d.wind_mps2 for d in drones], dtype=float),
        noise_pos_m=np.array([d.noise_pos_m for d in drones], dtype=float),
        latency_s=np.array([d.latency_s for d in drones], dtype=float),
        seed=seed,
    )
