"""Vectorized simulator core for a fleet of Crazyflie-like quadcopters.

Pure numpy: no I/O, no clock, no threads. One :class:`SimFleet` holds n drones as arrays and
advances them all in one :meth:`SimFleet.step` call (no Python loop over drones).

Model, per drone (z up, yaw about +z, angles in rad):

* Attitude loop (on board): first-order response of roll and pitch to their commands with
  time constant ``attitude_tau_s``; yaw integrates the commanded yaw rate.
* Thrust: first-order response of the normalized thrust T (m/s^2) to its command, time
  constant ``thrust_tau_s``; the command is clipped to [0, ``thrust_max_mps2``].
* Translation, spec eq. (2): ``acc = h(u, yaw) + wind - drag * vel`` with u = [T, roll, pitch]
  and h = :func:`station.control.flat.input_map`.
* Ground: the plane z = 0. A drone on it whose net vertical acceleration is <= 0 rests
  (acceleration and velocity zero: no sliding, no falling through); a drone that reaches it
  from above stops there (inelastic touchdown, velocity zeroed).
* Firmware failsafes, as the Crazyflie firmware (tag 2026.08) has them:
  - Thrust lock (crtp_commander_rpyt.c): a fresh fleet starts locked and ignores thrust until
    a setpoint with thrust exactly 0 arrives. The lock applies only before that first
    unlock after boot; nothing locks it again.
  - Watchdog (supervisor.c, supervisor_state_machine.c), only while flying (motors ran within
    the last 2 s): a setpoint older than 0.5 s is replaced by a levelling one (roll = pitch
    = 0, yaw rate 0, thrust kept) until a new one arrives; older than 2 s, the supervisor
    goes to free fall, cuts the motors and stays Locked until reboot (a new SimFleet): no
    setpoint, thrust 0 included, recovers it. On the ground silence is harmless.
  - Crash (the tumble check): flying with a measured body-z acceleration under 0.5 g (the
    thrust T, or 1 g resting on the ground; free fall under 0.1 g resets the check) for more
    than 1 s cuts the motors for good as well.
  The supervisor's 25 Hz sampling, arming and its timeouts are not modelled here; the
  firmware model (drones/firmware.py) has them.

Integration: ``step(dt_s)`` splits dt_s into equal substeps no longer than
``max_substep_s`` (default 1 ms, i.e. 1 kHz). In a substep the commands are held (zero-order
hold); the first-order lags are advanced with their exact exponential solution (stable for
any substep), then the acceleration is evaluated once with the new attitude and thrust and
position and velocity advance with the exact solution for constant acceleration
(``p += v h + a h^2 / 2``, ``v += a h``). With 1 ms substeps against 50 ms lags the splitting
error is far below any measurement noise; a constant setpoint reproduces eq. (2) exactly
once the lags have settled. A step in which no drone's failsafe state or ground contact can
change (most steps of a flight) advances its substeps together: the lags in closed form, the
accelerations for all substeps in one pass, the same result to rounding at half the cost at
1,000 drones (``SimFleet._steady_step``).

Measurements (:meth:`SimFleet.measure`) are what a motion-capture system would report: the
true position, velocity and yaw delayed by ``latency_s`` (resolution ``record_dt_s``, from a
ring buffer of past states) plus Gaussian position noise of std ``noise_pos_m``. The noise
never touches the true state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from station.control.flat import G_MPS2, input_map_columns

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

LEVEL_AFTER_S = 0.5
"""Firmware watchdog: flying with a setpoint older than this, the drone levels out."""
CUT_AFTER_S = 2.0
"""Firmware watchdog: flying with a setpoint older than this, motors cut, Locked for good."""
FLYING_HYSTERESIS_S = 2.0
"""The supervisor counts a drone as flying until its motors have been off this long."""
CRASH_ACC_G = 0.5
"""Tumble check: flying with a body-z acceleration under this (g) ..."""
CRASH_AFTER_S = 1.0
"""... for longer than this is a crash: motors cut for good."""
FREE_FALL_G = 0.1
STEADY_GROUP = 10
"""Most substeps ``SimFleet._steady_step`` advances at once (a 100 Hz period at 1 kHz): its
arrays are (k, n), and a step of seconds (a stalled process catching up) stays in groups."""


def _per_drone(value: npt.ArrayLike, n: int, name: str, width: int | None = None) -> Array:
    """Broadcast a scalar or per-drone value to (n,) or (n, width), as a float copy."""
    shape = (n,) if width is None else (n, width)
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=float), shape))
    except ValueError as exc:
        raise ValueError(f"SimFleet: {name} must broadcast to {shape}, got {value!r}") from exc
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"SimFleet: {name} must be finite, got {value!r}")
    return arr


@dataclass
class Commands:
    """Setpoints delivered to the fleet at the start of a step.

    Attributes
    ----------
    fresh : (n,) bool, True for drones that received a setpoint this step; the other rows
        are ignored (those drones keep their previous setpoint, which keeps ageing).
    thrust_mps2 : (n,) commanded normalized thrust (m/s^2). Exactly 0 lifts the boot thrust
        lock (and nothing else).
    roll_rad, pitch_rad : (n,) commanded attitude (rad).
    yawrate_rad_s : (n,) commanded yaw rate (rad/s), positive counter-clockwise seen from +z.
    """

    fresh: BoolArray
    thrust_mps2: Array
    roll_rad: Array
    pitch_rad: Array
    yawrate_rad_s: Array

    @classmethod
    def none(cls, n: int) -> Commands:
        """No drone receives a setpoint."""
        z = np.zeros(n)
        return cls(np.zeros(n, dtype=bool), z, z.copy(), z.copy(), z.copy())

    @classmethod
    def every(
        cls,
        n: int,
        thrust_mps2: npt.ArrayLike,
        roll_rad: npt.ArrayLike = 0.0,
        pitch_rad: npt.ArrayLike = 0.0,
        yawrate_rad_s: npt.ArrayLike = 0.0,
    ) -> Commands:
        """Every drone receives the given setpoint (scalars broadcast to (n,))."""
        b = [
            np.array(np.broadcast_to(np.asarray(x, dtype=float), (n,)))
            for x in (thrust_mps2, roll_rad, pitch_rad, yawrate_rad_s)
        ]
        return cls(np.ones(n, dtype=bool), b[0], b[1], b[2], b[3])


@dataclass(frozen=True)
class Measurement:
    """What the fleet reports at time ``t_s`` (delayed by latency, position noisy).

    Attributes
    ----------
    t_s : simulation time of the report (s).
    pos_m : (n, 3) measured position (m).
    vel_mps : (n, 3) measured velocity (m/s), delayed, no noise.
    yaw_rad : (n,) measured yaw (rad) in [-pi, pi), delayed, no noise.
    """

    t_s: float
    pos_m: Array
    vel_mps: Array
    yaw_rad: Array


class SimFleet:
    """n simulated quadcopters advanced as one batch.

    Parameters
    ----------
    initial_pos_m : (n, 3) initial positions (m); z >= 0.
    initial_yaw_rad : scalar or (n,) initial yaw (rad).
    initial_thrust_mps2 : scalar or (n,) initial actual thrust (m/s^2); lets a test start a
        drone already hovering. The drone still starts locked unless a setpoint follows.
    thrust_max_mps2 : scalar or (n,) physical thrust limit (m/s^2), e.g.
        ``ThrustModel.tmax_mps2``.
    attitude_tau_s : scalar or (n,) time constant of the roll/pitch response (s), >= 0
        (0: the attitude follows its command at once).
    thrust_tau_s : scalar or (n,) time constant of the thrust response (s), >= 0.
    wind_mps2 : (3,) or (n, 3) constant disturbance acceleration (m/s^2).
    drag_per_s : scalar or (n,) linear drag coefficient (1/s), >= 0; 0 disables drag.
    noise_pos_m : scalar or (n,) std of the position measurement noise (m), >= 0.
    latency_s : scalar or (n,) measurement delay (s), >= 0.
    max_substep_s : longest integration substep (s).
    record_dt_s : period of the state history used for latency (s); the latency resolution.
    seed : seed of the measurement-noise generator.
    batch_substeps : advance the substeps of a steady step together (see
        :meth:`_steady_step`); False: always one substep at a time, the reference the batched
        step is tested against.
    """

    def __init__(
        self,
        initial_pos_m: npt.ArrayLike,
        *,
        initial_yaw_rad: npt.ArrayLike = 0.0,
        initial_thrust_mps2: npt.ArrayLike = 0.0,
        thrust_max_mps2: npt.ArrayLike = 1.45 * G_MPS2,
        attitude_tau_s: npt.ArrayLike = 0.05,
        thrust_tau_s: npt.ArrayLike = 0.02,
        wind_mps2: npt.ArrayLike = 0.0,
        drag_per_s: npt.ArrayLike = 0.0,
        noise_pos_m: npt.ArrayLike = 0.0,
        latency_s: npt.ArrayLike = 0.0,
        max_substep_s: float = 1e-3,
        record_dt_s: float = 1e-3,
        seed: int | None = None,
        batch_substeps: bool = True,
    ) -> None:
        pos = np.array(np.atleast_2d(np.asarray(initial_pos_m, dtype=float)))
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
            raise ValueError(f"SimFleet: initial_pos_m must be (n, 3), got shape {pos.shape}")
        if not np.all(np.isfinite(pos)) or np.any(pos[:, 2] < 0.0):
            raise ValueError("SimFleet: initial_pos_m must be finite with z >= 0")
        n = pos.shape[0]
        self.n = n
        self.t_s = 0.0
        self.pos_m = pos
        self.vel_mps = np.zeros((n, 3))
        self.att_rad = np.zeros((n, 3))  # roll, pitch, yaw
        self.att_rad[:, 2] = _wrap(_per_drone(initial_yaw_rad, n, "initial_yaw_rad"))
        self.thrust_max_mps2 = _per_drone(thrust_max_mps2, n, "thrust_max_mps2")
        self.thrust_mps2 = np.clip(
            _per_drone(initial_thrust_mps2, n, "initial_thrust_mps2"), 0.0, self.thrust_max_mps2
        )
        self.attitude_tau_s = _per_drone(attitude_tau_s, n, "attitude_tau_s")
        self.thrust_tau_s = _per_drone(thrust_tau_s, n, "thrust_tau_s")
        self.wind_mps2 = _per_drone(wind_mps2, n, "wind_mps2", width=3)
        self.drag_per_s = _per_drone(drag_per_s, n, "drag_per_s")
        self.noise_pos_m = _per_drone(noise_pos_m, n, "noise_pos_m")
        self.latency_s = _per_drone(latency_s, n, "latency_s")
        for name, arr, strict in (
            ("attitude_tau_s", self.attitude_tau_s, False),
            ("thrust_tau_s", self.thrust_tau_s, False),
            ("thrust_max_mps2", self.thrust_max_mps2, True),
            ("drag_per_s", self.drag_per_s, False),
            ("noise_pos_m", self.noise_pos_m, False),
            ("latency_s", self.latency_s, False),
        ):
            if np.any(arr <= 0.0) if strict else np.any(arr < 0.0):
                raise ValueError(f"SimFleet: {name} must be {'>' if strict else '>='} 0")
        if not (max_substep_s > 0.0 and record_dt_s > 0.0):
            raise ValueError("SimFleet: max_substep_s and record_dt_s must be > 0")
        self.max_substep_s = float(max_substep_s)
        self.batch_substeps = bool(batch_substeps)
        self.steady_steps = 0  # groups of substeps advanced by _steady_step

        # Held setpoint [thrust, roll, pitch, yawrate] and its age; a new fleet has none.
        self.cmd = np.zeros((n, 4))
        self.setpoint_age_s = np.full(n, np.inf)
        self.locked = np.ones(n, dtype=bool)  # the boot thrust lock of the RPYT decoder
        self.supervisor_locked = np.zeros(n, dtype=bool)  # free fall or crash: until reboot
        self.crashed = np.zeros(n, dtype=bool)
        self.level_out = np.zeros(n, dtype=bool)
        self.motors_off_s = np.full(n, np.inf)  # time since the thrust command was > 0
        self.low_acc_s = np.zeros(n)  # time the tumble check has seen body z under 0.5 g

        self._rng = np.random.default_rng(seed)
        self._record_dt_s = float(record_dt_s)
        self._hist: Array | None = None
        if np.any(self.latency_s > 0.0):
            cap = math.ceil(float(self.latency_s.max()) / self._record_dt_s) + 3
            self._hist = np.repeat(self._snapshot()[None], cap, axis=0)  # (cap, n, 7)
            self._hist_t = np.full(cap, -np.inf)
            self._hist_t[0] = self.t_s
            self._hist_head = 1 % cap
            self._next_record_t = self.t_s + self._record_dt_s

    # -- state views ---------------------------------------------------------------------

    @property
    def flying(self) -> BoolArray:
        """(n,) True where the supervisor counts the drone as flying (motors ran < 2 s ago)."""
        return self.motors_off_s < FLYING_HYSTERESIS_S

    @property
    def leveling(self) -> BoolArray:
        """(n,) True where the watchdog has replaced the attitude setpoint by level flight."""
        return self.level_out & ~self.supervisor_locked

    @property
    def cut(self) -> BoolArray:
        """(n,) True where the motors are off: Locked by the supervisor, or the boot lock."""
        return self.supervisor_locked | self.locked

    # -- dynamics ------------------------------------------------------------------------

    def step(self, dt_s: float, commands: Commands | None = None) -> None:
        """Advance every drone by dt_s seconds.

        Parameters
        ----------
        dt_s : duration (s), > 0.
        commands : setpoints arriving at the start of the step (rows with ``fresh`` False
            are ignored); None means no drone receives one.
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"SimFleet.step: dt_s must be finite and > 0, got {dt_s}")
        if commands is not None:
            self.deliver(commands)
        nsub = max(1, math.ceil(dt_s / self.max_substep_s - 1e-9))
        h = dt_s / nsub
        a_att = _lag_gain(h, self.attitude_tau_s)
        a_thr = _lag_gain(h, self.thrust_tau_s)
        done = 0
        while done < nsub:  # in groups: a long step's arrays stay small (k * n each)
            k = min(STEADY_GROUP, nsub - done)
            if not (self.batch_substeps and self._steady_step(k, h, a_att, a_thr)):
                for _ in range(k):
                    self._substep(h, a_att, a_thr)
            done += k

    def deliver(self, c: Commands) -> None:
        """Setpoints arriving now, without advancing time (several packets in a row).

        Raises ValueError when the arrays are not (n,) or a fresh row is not finite.
        """
        fresh = np.asarray(c.fresh, dtype=bool)
        new = np.column_stack(
            [
                np.asarray(c.thrust_mps2, dtype=float),
                np.asarray(c.roll_rad, dtype=float),
                np.asarray(c.pitch_rad, dtype=float),
                np.asarray(c.yawrate_rad_s, dtype=float),
            ]
        )
        if fresh.shape != (self.n,) or new.shape != (self.n, 4):
            raise ValueError(f"SimFleet.step: commands must hold (n,) = ({self.n},) arrays")
        if not np.all(np.isfinite(new[fresh])):
            raise ValueError("SimFleet.step: fresh commands must be finite")
        self.cmd[fresh] = new[fresh]
        self.setpoint_age_s[fresh] = 0.0
        self.level_out[fresh] = False  # WarningLevelOut -> Flying once setpoints come back
        self.locked[fresh & (new[:, 0] == 0.0)] = False

    def _substep(self, h: float, a_att: Array, a_thr: Array) -> None:
        # the whole fleet per numpy call, as few calls as the model allows: at 1,000 drones a
        # call costs about as much as its arithmetic, and a period runs 10 of these
        age = self.setpoint_age_s
        age += h
        flying = self.motors_off_s < FLYING_HYSTERESIS_S
        watched = flying | self.level_out  # Flying and WarningLevelOut
        self.level_out |= flying & (age > LEVEL_AFTER_S)
        # tumble check on the accelerometer's body z: the thrust in the air, 1 g at rest (never
        # low, as CRASH_ACC_G < 1); under FREE_FALL_G it is a free fall, not a tumble
        pos, vel = self.pos_m, self.vel_mps
        z = pos[:, 2]  # a view: follows pos
        on_ground = (z <= 0.0) & (vel[:, 2] == 0.0)
        acc_z_g = np.where(on_ground, 1.0, self.thrust_mps2 / G_MPS2)
        tumbling = (acc_z_g < CRASH_ACC_G) & (acc_z_g >= FREE_FALL_G)
        self.low_acc_s = np.where(tumbling, self.low_acc_s + h, 0.0)
        self.crashed |= watched & (self.low_acc_s > CRASH_AFTER_S)
        self.supervisor_locked |= self.crashed | (watched & (age > CUT_AFTER_S))

        # roll, pitch, yaw rate commanded; level flight while levelled out
        rpy_c = np.where(self.level_out[:, None], 0.0, self.cmd[:, 1:4])
        off = self.locked | self.supervisor_locked
        clipped = np.minimum(np.maximum(self.cmd[:, 0], 0.0), self.thrust_max_mps2)
        thrust_c = np.where(off, 0.0, clipped)
        self.motors_off_s = np.where(thrust_c > 0.0, 0.0, self.motors_off_s + h)

        att = self.att_rad
        att[:, :2] += (rpy_c[:, :2] - att[:, :2]) * a_att[:, None]
        att[:, 2] = _wrap(att[:, 2] + rpy_c[:, 2] * h)
        self.thrust_mps2 += (thrust_c - self.thrust_mps2) * a_thr

        acc = input_map_columns(self.thrust_mps2, att[:, 0], att[:, 1], att[:, 2])
        acc += self.wind_mps2
        acc -= self.drag_per_s[:, None] * vel

        resting = (z <= 0.0) & (acc[:, 2] <= 0.0)
        if resting.any():
            acc[resting] = 0.0
            vel[resting] = 0.0

        pos += vel * h + 0.5 * h * h * acc
        vel += acc * h
        below = z < 0.0
        if below.any():
            pos[below, 2] = 0.0
            vel[below] = 0.0

        self.t_s += h
        if self._hist is not None and self.t_s >= self._next_record_t - 1e-12:
            self._record(self._snapshot())

    def _steady_step(self, k: int, h: float, a_att: Array, a_thr: Array) -> bool:
        """Advance ``k`` substeps of ``h`` at once, as :meth:`_substep` would one at a time,
        when no discrete state can change in them for any drone; False, having changed
        nothing, when one could.

        Held commands and unchanged failsafe states (level-out, Locked, crashed; checked
        before, conservatively) make the commanded attitude and thrust constant, so the lags'
        k values follow in closed form and the accelerations in one call over (k, n); position
        and velocity then advance substep by substep, as in :meth:`_substep`. Ground contact
        is checked on that trajectory: a drone at rest that stays at rest, one that lifts off
        from the first substep, or one that stays above the ground is steady; one that touches
        down, or whose push on the ground changes sign in the step, is not.
        The result equals the substep loop's to rounding (tests/drones/test_sim.py).
        """
        age_end = self.setpoint_age_s + k * h
        off = self.locked | self.supervisor_locked
        thrust_c = np.where(
            off, 0.0, np.minimum(np.maximum(self.cmd[:, 0], 0.0), self.thrust_max_mps2)
        )
        thr0 = self.thrust_mps2
        # no drone flies in any substep: motors off, and off for longer than the hysteresis
        grounded = (thrust_c == 0.0) & (self.motors_off_s >= FLYING_HYSTERESIS_S)
        unwatched = grounded & ~self.level_out
        margin = 1e-9  # the loop sums h k times: never decide on a rounding-close age
        level_fixed = self.level_out | grounded | (age_end + margin < LEVEL_AFTER_S)
        cut_fixed = self.supervisor_locked | unwatched | (age_end + margin < CUT_AFTER_S)
        # the thrust the tumble check sees moves from thr0 to thrust_c: never in [0.1, 0.5) g
        lo_g = np.minimum(thr0, thrust_c) / G_MPS2
        hi_g = np.maximum(thr0, thrust_c) / G_MPS2
        no_tumble = (lo_g >= CRASH_ACC_G) | (hi_g < FREE_FALL_G)
        if not (level_fixed & cut_fixed & no_tumble).all():
            return False

        # the k substeps' attitude and thrust, (k, n) each: a lag leaves (1 - a)^j of its gap
        n = self.n
        rpy_c = np.where(self.level_out[:, None], 0.0, self.cmd[:, 1:4])
        att0 = self.att_rad
        roll = _lag_path(k, att0[:, 0], rpy_c[:, 0], 1.0 - a_att)
        pitch = _lag_path(k, att0[:, 1], rpy_c[:, 1], 1.0 - a_att)
        thrust = _lag_path(k, thr0, thrust_c, 1.0 - a_thr)
        # spec eq. (2)'s h(u, yaw), as input_map_columns, with fewer sines (a sine costs ~10 ns
        # here, most of the step): the yaw turns by a constant angle per substep, a rotation
        # repeated; a tilt within +-pi/2 (it lies between its start and its command) has a
        # cosine >= 0
        turn = h * rpy_c[:, 2]
        c_turn, s_turn = np.cos(turn), np.sin(turn)
        c_psi, s_psi = np.empty((k, n)), np.empty((k, n))
        c, s = np.cos(att0[:, 2]), np.sin(att0[:, 2])
        for j in range(k):
            c, s = c * c_turn - s * s_turn, s * c_turn + c * s_turn
            c_psi[j], s_psi[j] = c, s
        s_phi, s_theta = np.sin(roll), np.sin(pitch)
        if max(np.abs(att0[:, :2]).max(), np.abs(rpy_c[:, :2]).max()) < 0.5 * np.pi:
            c_phi, c_theta = np.sqrt(1.0 - s_phi * s_phi), np.sqrt(1.0 - s_theta * s_theta)
        else:
            c_phi, c_theta = np.cos(roll), np.cos(pitch)
        c_phi *= thrust  # from here on: the thrust times cos(roll)
        tc_s_theta, t_s_phi = c_phi * s_theta, thrust * s_phi
        force = np.stack(
            [
                tc_s_theta * c_psi + t_s_phi * s_psi,
                tc_s_theta * s_psi - t_s_phi * c_psi,
                c_phi * c_theta - G_MPS2,
            ],
            axis=-1,
        )
        force += self.wind_mps2[None]

        pos, vel = self.pos_m.copy(), self.vel_mps.copy()
        # on the ground (at rest: the loop zeroes velocity there): a drone never pushed up in
        # the step rests in every substep; the others move, and must stay above the ground
        down = pos[:, 2] <= 0.0
        if down.any():
            if np.any(vel[down] != 0.0):
                return False
            resting = np.flatnonzero(down)[~(force[:, down, 2] > 0.0).any(axis=0)]
            force[:, resting] = 0.0
        else:
            resting = None
        drag = self.drag_per_s[:, None] if np.any(self.drag_per_s > 0.0) else None
        lowest = np.full(self.n, np.inf)
        half_h2 = 0.5 * h * h
        t_s, next_record_t = self.t_s, self._next_record_t if self._hist is not None else np.inf
        records = []  # (t, snapshot) for the latency history, kept once the step is steady
        for j in range(k):
            acc = force[j] if drag is None else force[j] - drag * vel
            pos += vel * h + half_h2 * acc
            vel += acc * h
            np.minimum(lowest, pos[:, 2], out=lowest)
            t_s += h
            if t_s >= next_record_t - 1e-12:
                yaw = _wrap(att0[:, 2] + turn * (j + 1))
                records.append((t_s, np.column_stack([pos, vel, yaw])))
                next_record_t = self._next_record_after(next_record_t, t_s)
        if resting is not None:
            lowest[resting] = np.inf
        if not (lowest > 0.0).all():  # touched the ground in the step: the loop decides
            return False

        self.pos_m[:], self.vel_mps[:] = pos, vel
        self.att_rad[:, 0], self.att_rad[:, 1] = roll[-1], pitch[-1]
        self.att_rad[:, 2] = _wrap(att0[:, 2] + turn * k)
        self.thrust_mps2[:] = thrust[-1]
        motors_off = self.motors_off_s
        for _ in range(k):  # the loop's sums, not k * h: the same thresholds in later steps
            self.setpoint_age_s += h
            motors_off = motors_off + h
        self.motors_off_s = np.where(thrust_c > 0.0, 0.0, motors_off)
        self.low_acc_s[:] = 0.0  # no substep saw a tumble
        self.t_s = t_s
        for t_rec, snap in records:
            self._record(snap, t_rec)
        self.steady_steps += 1
        return True

    # -- measurement ---------------------------------------------------------------------

    def _snapshot(self) -> Array:
        """(n, 7) true [pos (3), vel (3), yaw] now."""
        return np.column_stack([self.pos_m, self.vel_mps, self.att_rad[:, 2]])

    def _record(self, snapshot: Array, t_s: float | None = None) -> None:
        """Keep ``snapshot`` (n, 7), the true state at ``t_s`` (default now), in the history."""
        if self._hist is None:
            return
        t_s = self.t_s if t_s is None else t_s
        self._hist[self._hist_head] = snapshot
        self._hist_t[self._hist_head] = t_s
        self._hist_head = (self._hist_head + 1) % self._hist.shape[0]
        self._next_record_t = self._next_record_after(self._next_record_t, t_s)

    def _next_record_after(self, due_t_s: float, t_s: float) -> float:
        """The history's next due time after one recorded at ``t_s`` for ``due_t_s``."""
        due_t_s += self._record_dt_s
        if due_t_s <= t_s:  # one step spanned several record periods
            due_t_s = t_s + self._record_dt_s
        return due_t_s

    def measure(self) -> Measurement:
        """The fleet's measurement now: delayed by latency_s, position noise added.

        Returns
        -------
        Measurement with arrays (n, 3), (n, 3), (n,). Each call draws fresh noise.
        """
        snap = self._snapshot()
        if self._hist is not None:
            order = np.argsort(self._hist_t, kind="stable")
            times = self._hist_t[order]
            target = self.t_s - self.latency_s + 1e-12
            k = np.clip(np.searchsorted(times, target, side="right") - 1, 0, times.size - 1)
            delayed = self._hist[order[k], np.arange(self.n)]
            snap = np.where((self.latency_s > 0.0)[:, None], delayed, snap)
        pos = snap[:, 0:3] + self._rng.standard_normal((self.n, 3)) * self.noise_pos_m[:, None]
        return Measurement(
            t_s=self.t_s, pos_m=pos, vel_mps=snap[:, 3:6].copy(), yaw_rad=snap[:, 6].copy()
        )


def _lag_path(k: int, start: Array, target: Array, keep: Array) -> Array:
    """(k, n) values of first-order lags from ``start`` to ``target`` after 1..k substeps,
    each keeping the fraction ``keep`` (1 - ``_lag_gain``) of its gap per substep."""
    gap = np.empty((k, start.shape[0]))
    np.multiply(start - target, keep, out=gap[0])
    for j in range(1, k):
        np.multiply(gap[j - 1], keep, out=gap[j])
    gap += target
    return gap


def _lag_gain(h_s: float, tau_s: Array) -> Array:
    """Fraction of the gap a first-order lag closes in h_s: 1 - exp(-h/tau); 1 for tau = 0."""
    with np.errstate(divide="ignore"):
        return np.where(tau_s > 0.0, -np.expm1(-h_s / np.where(tau_s > 0.0, tau_s, 1.0)), 1.0)


def _wrap(angle_rad: Array) -> Array:
    """Wrap angles to [-pi, pi)."""
    return (angle_rad + np.pi) % (2.0 * np.pi) - np.pi
