"""The cflib radio worker: one process per Crazyradio, serving the drones on that radio.

Layers (the core is testable without a radio)::

    setpoint_to_cflib()   pure unit conversion, Setpoint (SI) -> cflib send_setpoint arguments
    DroneLink             per-drone logic against any object with a cflib-like ``.commander``:
                          unlock, forward, keep-alive, land on station silence
                          (drones.failsafe); never reads the clock itself
    CrazyflieConnection   one real cflib link: open with a timeout, log battery / estimate
    RadioWorker           the process loop: bus <-> DroneLinks on absolute deadlines
    main(argv)            ``python -m drones.radio --fleet FLEET.yaml [--drones a,b]``

Units and signs at the cflib call (cflib ``Commander.send_setpoint(roll, pitch, yawrate,
thrust)``, checked against cflib 0.1.34 and crazyflie-firmware's RPYT decoder and PID
controller):

* roll: degrees, passed as ``degrees(roll_rad)``. Firmware roll and ours agree (right-handed
  about body x, positive rolls the right side down and accelerates towards -y at yaw 0).
* pitch: degrees, passed as ``degrees(pitch_rad)`` *without* a sign change. Our pitch is the
  right-handed one of spec eq. (2) (positive tilts the thrust towards +x). cflib packs
  ``-pitch`` on the wire because the firmware's attitude setpoint and estimate use the
  "legacy CF2 body coordinate system, where pitch is inverted" (its stabilizer stores
  ``pitch = -asin(...)``, and ``crtp_commander_rpyt.c`` copies the wire pitch unchanged).
  cflib's negation is exactly the legacy conversion, so cflib's argument is the right-handed
  pitch: negating here as well would fly the drone backwards.
* yaw rate: degrees per second, passed as ``-degrees(yawrate_rad_s)``. The firmware's RPYT
  decoder negates the wire yaw rate ("legacy rate input is inverted") before its
  right-handed controller integrates it, and cflib does not negate it: a positive cflib yaw
  rate turns the drone clockwise seen from above, ours counter-clockwise (about +z).
* thrust: PWM integer from :class:`drones.thrust.ThrustModel`, clipped to 10001..60000 while
  flying, exactly 0 in the modes where the motors must be off (waiting, landed, stopped).

Watchdog handling (firmware tag 2026.08, supervisor.c, supervisor_state_machine.c,
crtp_commander_rpyt.c): while flying, 500 ms without a setpoint levels the drone and keeps its
thrust; 2 s cuts the motors (free fall) and the drone stays Locked until it is rebooted: no
setpoint, thrust 0 included, recovers it. Thrust is locked at boot, before the first packet,
and one setpoint with thrust 0 unlocks it; nothing locks it again. A flying drone that
measures under 0.5 g for over 1 s is marked crashed (motors off). So a link unlocks on
connection and resends its last setpoint whenever ``keepalive_s`` (0.1 s) passes without a
send, and on station silence follows :class:`drones.failsafe.SilencePolicy` (shared with the
simulator process):

* silent over 0.15 s: the last thrust, levelled (roll = pitch = 0, yaw rate 0); a station
  back within 0.5 s just takes over again (a short pause changes nothing visible);
* silent over ``station_timeout_s`` (0.5 s, ``RIDE_THROUGH_S``): the link lands
  the drone. ``pose_source: onboard`` (a position estimate on board) and a cflib
  ``high_level_commander``: ``commander.send_notify_setpoint_stop(0)`` (the streamed
  setpoints give up their priority), ``high_level_commander.land(0.0, z / 0.3 m/s,
  yaw=None)`` (``crtp_commander_high_level.c`` plans the land from the current estimate),
  nothing streamed while it lands (the high-level commander feeds the watchdog), and after
  the duration + 1 s ``high_level_commander.stop()`` and thrust-0 keep-alives. Otherwise
  (mocap: the worker has no altitude) an open-loop levelled descent under the hover thrust
  of the thrust model, motors off after the time a descent from the last known altitude
  needs (see drones/failsafe.py); with an altitude passed to :meth:`DroneLink.tick`, the
  closed-loop descent;
* while it lands, station setpoints are ignored; once down, airborne ones stay ignored until
  the station sends a motors-off one (its ``stopped`` after the pause, or a new session's
  ``waiting``). Never a stop setpoint in the air; thrust-0 keep-alives on the floor keep the
  watchdog fed, so the drone is never Locked.

``shutdown`` (the worker itself stopping) still sends ``send_stop_setpoint()``.

Radio link loss (cflib's ``connection_lost``): the link sends nothing until it is reopened;
the time down counts from the last packet heard (``CrazyflieConnection.last_rx_ns``), and on
reconnect :meth:`DroneLink.reconnected` resumes, lands the drone or keeps it motors-off by
what the firmware's watchdog did meanwhile (see DroneLink). Arming (``requires_arming``,
2.1 Brushless and Bolt): ``supervisor.send_arming_request(True)`` before the first airborne
setpoint after motors off, ``False`` with the first motors-off one after it. Motion capture
(a fleet ``mocap`` section, ``drones.mocap``): the worker subscribes to the bridge's states
of its drones (the bridge's frames on ``swarm/<fleet>/@worker/<bridge>/states``, which carry
every drone of the bridge: the worker keeps its own; and the per-drone States of a one-drone
bridge), forwards each to the Crazyflie as ``extpos.send_extpos`` and lands on their
altitude (closed loop) after a station pause.

Keys. One drone: setpoints on ``swarm/<fleet>/<drone>/setpoint``, onboard states on
``swarm/<fleet>/<drone>/state``, as ever. Several drones: the onboard states of one loop
period as one ``StateFrame`` on ``swarm/<fleet>/@worker/<worker>/states``, and the station
sends the setpoints as one ``SetpointBatch`` per tick on ``.../@worker/<worker>/setpoints``
(``station.topology.reads_batches``). The worker reads both setpoint keys whatever it
serves (a worker started on fewer drones than the fleet file puts on its radio still gets
them); a batch setpoint goes through exactly the per-drone path (station follower, the
link's seq guard, the newest per loop period), so watchdog, keep-alive, failsafe and link
loss do not depend on the key it came on.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drones.cflib_link import CrazyflieConnection, LinkError
from drones.failsafe import RIDE_THROUGH_S, Send, SilencePolicy
from drones.thrust import ThrustModel
from station.errors import ConfigError, MessageError, StationError
from station.identity import SeqGuard, StationFollower
from station.io.clock import Deadlines
from station.messages import (
    MAX_FRAME_DRONES,
    MOTORS_OFF_MODES,
    Setpoint,
    SetpointBatch,
    State,
    StateFrame,
    Status,
    decode,
    drone_of_key,
    encode,
    new_sender_id,
    setpoint_key,
    state_key,
    station_alive_key,
    status_key,
    worker_alive_key,
    worker_setpoints_key,
    worker_states_key,
)
from station.topology import MOCAP_WORKER, radio_index, radio_worker_name

logger = logging.getLogger(__name__)

KEEPALIVE_S = 0.1
STATION_TIMEOUT_S = RIDE_THROUGH_S
FIRMWARE_CUT_S = 2.0
"""The firmware's watchdog cuts a flying drone's motors (and locks it) after this silence."""
ARM_RESEND_S = 1.0
"""While a drone that needs arming flies, its arming request is repeated this often (a lost
request would leave it unable to spin; one that arrives twice is harmless)."""
POSE_FRESH_S = 0.2
"""A motion-capture state older than this is not forwarded nor used to land the drone."""
MAX_QUEUED_FRAMES = 64
"""Setpoint batches, and bridge frames, queued between two loop periods at most (the oldest
are dropped): a few per period arrive (one per tick; one per mocap frame and chunk)."""


# --- conversion -------------------------------------------------------------------------------


@dataclass(frozen=True)
class CflibSetpoint:
    """The four arguments of cflib ``Commander.send_setpoint``, in cflib's units."""

    roll_deg: float
    pitch_deg: float
    yawrate_deg_s: float
    thrust_pwm: int


UNLOCK = CflibSetpoint(0.0, 0.0, 0.0, 0)
"""Motors off, level: the firmware's thrust unlock, also the idle keep-alive."""


def setpoint_to_cflib(sp: Setpoint, thrust: ThrustModel) -> CflibSetpoint:
    """Convert one station Setpoint to cflib's send_setpoint arguments (see module doc).

    Parameters
    ----------
    sp : the setpoint, SI units (thrust m/s^2, angles rad, yaw rate rad/s).
    thrust : the drone's thrust model (scalar mass and hover PWM).
    """
    if sp.mode in MOTORS_OFF_MODES:
        return UNLOCK
    return CflibSetpoint(
        roll_deg=math.degrees(sp.roll_rad),
        pitch_deg=math.degrees(sp.pitch_rad),  # cflib negates on the wire (legacy frame)
        yawrate_deg_s=-math.degrees(sp.yawrate_rad_s),  # legacy RPYT yaw rate is inverted
        thrust_pwm=int(thrust.pwm_from_thrust(sp.thrust_mps2)),
    )


# --- per-drone core ---------------------------------------------------------------------------


class CommanderLike(Protocol):
    """The part of ``cflib.crazyflie.commander.Commander`` a DroneLink uses."""

    def send_setpoint(self, roll: float, pitch: float, yawrate: float, thrust: int) -> None: ...

    def send_stop_setpoint(self) -> None: ...

    def send_notify_setpoint_stop(self, remain_valid_milliseconds: int = 0) -> None: ...


class CrazyflieLike(Protocol):
    """Anything with a cflib-like ``commander`` (a ``cflib.crazyflie.Crazyflie`` or a fake);
    a ``high_level_commander`` (cflib ``HighLevelCommander``: ``land``, ``stop``) is optional."""

    @property
    def commander(self) -> CommanderLike: ...


def failsafe_to_cflib(send: Send, thrust: ThrustModel) -> CflibSetpoint:
    """A silence-policy setpoint (SI, thrust 0 = motors off) in cflib's units."""
    if send.thrust_mps2 == 0.0:
        return UNLOCK
    return CflibSetpoint(
        roll_deg=math.degrees(send.roll_rad),
        pitch_deg=math.degrees(send.pitch_rad),
        yawrate_deg_s=-math.degrees(send.yawrate_rad_s),
        thrust_pwm=int(thrust.pwm_from_thrust(send.thrust_mps2)),
    )


class DroneLink:
    """Setpoint forwarding for one drone; the caller supplies the time (monotonic ns).

    The worker's policy on station silence is :class:`drones.failsafe.SilencePolicy` (see the
    module docstrings); ``phase`` is its phase: ``idle`` (no station setpoint yet: thrust-0
    keep-alives), ``station`` (forwarding, resending the last setpoint), ``riding`` (silent
    over 0.15 s: the last thrust, levelled), ``landing`` (silent over ``station_timeout_s``:
    the link lands the drone and ignores the station), ``landed`` (thrust-0 keep-alives until
    the station sends motors off). Every call returns quickly; nothing here blocks or sleeps.

    Parameters
    ----------
    drone : drone id (the setpoint's ``drone`` field must match).
    cf : object with ``.commander`` (cflib Crazyflie, or a test fake).
    thrust : the drone's thrust model.
    keepalive_s : longest interval between two sends (s); < 0.5 s, the firmware's levelling.
    station_timeout_s : station silence after which the link lands the drone (s).
    high_level : land with the firmware's high-level commander (``cf.high_level_commander``;
        needs an on-board position estimate, ``pose_source: onboard``); else an open-loop
        descent (or closed loop on an altitude passed to :meth:`tick`).
    requires_arming : the platform needs an arming request (2.1 Brushless, Bolt): the link
        sends ``cf.supervisor.send_arming_request(True)`` with the first airborne setpoint
        after motors off (and again every ``ARM_RESEND_S`` while airborne), and ``False`` with
        the first motors-off one after that (station landed/stopped, the worker's touchdown,
        shutdown).

    Link loss (:meth:`link_lost`, :meth:`reconnected`): while the link is down nothing is
    sent and the silence policy is frozen (station setpoints still update it). On reconnect,
    by what the firmware did meanwhile (its watchdog: the last setpoint for 0.5 s, levelled up
    to 2 s, then motors cut and Locked):

    * motors off when the link went (on the ground): the thrust unlock, then as before;
    * airborne, down for at most ``station_timeout_s``: as before (the station, or the
      silence policy if the station is silent too, flies it);
    * airborne, down for longer but under ``FIRMWARE_CUT_S``: the worker lands it at once
      (its silence-policy landing) and ignores the station until it says motors off;
    * airborne, down for ``FIRMWARE_CUT_S`` or more: the firmware has cut the motors and
      Locked the drone: thrust-0 keep-alives only, station setpoints ignored until motors
      off; ``locked`` is set (it flies again only after a reboot).
    """

    def __init__(
        self,
        drone: str,
        cf: CrazyflieLike,
        thrust: ThrustModel,
        *,
        keepalive_s: float = KEEPALIVE_S,
        station_timeout_s: float = STATION_TIMEOUT_S,
        high_level: bool = False,
        requires_arming: bool = False,
    ) -> None:
        if not 0.0 < keepalive_s < 0.5:
            raise ValueError(f"keepalive_s must be in (0, 0.5) s, got {keepalive_s}")
        if station_timeout_s <= 0.0:
            raise ValueError(f"station_timeout_s must be > 0, got {station_timeout_s}")
        self.drone = drone
        self.cf = cf
        self.thrust = thrust
        self.keepalive_ns = int(keepalive_s * 1e9)
        self.policy = SilencePolicy(
            high_level=high_level and hasattr(cf, "high_level_commander"),
            ride_through_s=station_timeout_s,
        )
        self.last: CflibSetpoint = UNLOCK
        self.last_setpoint: Setpoint | None = None
        self._last_send_ns: int | None = None
        self._seq = SeqGuard()
        self.sent = 0  # send_setpoint calls (resends included)
        self.resent = 0  # of which keep-alive resends
        self.dropped = 0  # payloads rejected: malformed, other drone, stale
        self.ignored = 0  # station setpoints ignored while the link lands the drone
        self.stops = 0  # landings after station silence (or after a link loss)
        self.requires_arming = requires_arming
        self.armed = False  # an arming request was sent (and no disarm since)
        self._armed_ns = 0
        self.link_up = True
        self._lost_ns: int | None = None
        self.losses = 0
        self.locked = False  # a link loss long enough for the firmware to lock the drone
        self.reconnect_rule = ""
        self.poses = 0  # external poses forwarded

    @property
    def phase(self) -> str:
        """The silence policy's phase (idle, station, riding, landing, landed)."""
        return self.policy.phase

    def unlock(self, now_ns: int) -> None:
        """Send the thrust unlock (one setpoint with thrust 0); call after (re)connecting."""
        self._send(UNLOCK, now_ns)

    def handle_payload(self, payload: bytes, now_ns: int) -> Setpoint | None:
        """Decode a setpoint payload and forward it; a malformed one is dropped and counted."""
        try:
            sp = decode(Setpoint, payload)
        except MessageError as exc:
            self.drop(f"malformed setpoint: {exc}")
            return None
        return sp if self.on_setpoint(sp, now_ns) else None

    def on_setpoint(self, sp: Setpoint, now_ns: int) -> bool:
        """Forward a decoded setpoint at once. Returns False if it was dropped or ignored."""
        if sp.drone != self.drone:
            self.drop(f"setpoint for {sp.drone!r} reached the link of {self.drone!r}")
            return False
        why = self._seq.check(self.drone, sp.sender, sp.seq)  # seq counts per station session
        if why:
            self.drop(f"stale setpoint: {why}")
            return False
        c = setpoint_to_cflib(sp, self.thrust)
        thrust = 0.0 if c.thrust_pwm == 0 else sp.thrust_mps2
        if not self.policy.on_station(thrust, sp.roll_rad, sp.pitch_rad, sp.yawrate_rad_s, now_ns):
            self.ignored += 1  # the link lands this drone: the station waits
            return False
        self.last_setpoint = sp
        self._send(c, now_ns)
        return True

    def link_lost(self, now_ns: int) -> None:
        """cflib reported the link lost: send nothing until :meth:`reconnected`."""
        if self.link_up:
            self.link_up = False
            self._lost_ns = now_ns
            self.losses += 1
            logger.warning("%s: link lost (phase %s)", self.drone, self.phase)

    def reconnected(
        self, cf: CrazyflieLike, now_ns: int, z_m: float | None = None,
        vz_mps: float | None = None,
    ) -> str:  # fmt: skip
        """The link is up again on ``cf`` (see the class docstring); returns the rule applied."""
        self.cf = cf
        down_s = 0.0 if self._lost_ns is None else (now_ns - self._lost_ns) / 1e9
        self.link_up, self._lost_ns = True, None
        self.armed = False  # the request may have been lost with the link: asked again
        airborne = self.last.thrust_pwm > 0
        if not airborne:
            rule = "on the ground: unlock and resume"
            self.unlock(now_ns)
        elif down_s <= self.policy.ride_through_ns / 1e9:
            rule = f"down {down_s:.2f} s in flight: resume"
            self._send(self.last, now_ns)
        elif down_s < FIRMWARE_CUT_S:
            rule = f"down {down_s:.2f} s in flight (levelled by the firmware): the worker lands it"
            # as if the station had been silent for the whole ride-through: the policy lands
            self.policy.last_rx_ns = now_ns - self.policy.ride_through_ns - 1
            self.tick(now_ns, z_m, vz_mps)
        else:
            rule = (
                f"down {down_s:.2f} s in flight: the firmware has cut the motors and locked "
                "the drone (reboot it)"
            )
            self.locked = True
            self.policy.grounded()
            self._send(UNLOCK, now_ns)
        self.reconnect_rule = rule
        logger.warning("%s: link up again: %s", self.drone, rule)
        return rule

    def send_pose(self, pos_m: Sequence[float], quat_xyzw: Sequence[float] | None = None) -> None:
        """Forward a motion-capture pose to the on-board estimator: ``cf.extpos.send_extpose``
        with a full attitude quaternion (x, y, z, w), else ``send_extpos`` (position only)."""
        if not self.link_up:
            return
        x, y, z = (float(v) for v in pos_m)
        ext: Any = self.cf.extpos  # type: ignore[attr-defined]
        if quat_xyzw is None:
            ext.send_extpos(x, y, z)
        else:
            qx, qy, qz, qw = (float(v) for v in quat_xyzw)
            ext.send_extpose(x, y, z, qx, qy, qz, qw)
        self.poses += 1

    def tick(self, now_ns: int, z_m: float | None = None, vz_mps: float | None = None) -> None:
        """Call often (>= 20 Hz): the silence policy, and a resend when a send is due.

        ``z_m``, ``vz_mps``: the drone's altitude and vertical speed if known and fresh.
        Nothing happens while the link is down.
        """
        if not self.link_up:
            return
        was_landing = self.policy.in_control
        send = self.policy.tick(now_ns, z_m, vz_mps)
        if send.kind == "hl_land":
            self.stops += 1
            # hand the commander over: the streamed setpoints keep their priority otherwise
            self.cf.commander.send_notify_setpoint_stop(0)
            hl: Any = self.cf.high_level_commander  # type: ignore[attr-defined]
            hl.land(0.0, send.duration_s, yaw=None)
            self._last_send_ns = now_ns
            logger.warning("%s: station silent: high-level land (%.1f s)", self.drone,
                           send.duration_s)  # fmt: skip
            return
        if send.kind == "hl_wait":
            return  # the high-level commander flies (and feeds the watchdog)
        if send.kind == "hl_stop":
            self.cf.high_level_commander.stop()  # type: ignore[attr-defined]
            self._send(UNLOCK, now_ns)  # then thrust-0 keep-alives (never Locked)
            logger.warning("%s: landed by the worker, motors off", self.drone)
            return
        if self.policy.in_control and not was_landing:
            self.stops += 1
            logger.warning("%s: station silent: the worker lands it", self.drone)
        c = failsafe_to_cflib(send, self.thrust)
        if was_landing or self.policy.in_control or c != self.last:
            self._send(c, now_ns)
        elif self._last_send_ns is None or now_ns - self._last_send_ns >= self.keepalive_ns:
            self.resent += 1
            self._send(self.last, now_ns)

    def shutdown(self) -> None:
        """Motors off before the link closes (the firmware watchdog would cut them later)."""
        if not self.link_up:
            return
        self.cf.commander.send_stop_setpoint()
        self.last = UNLOCK
        self._arm(False, 0)

    def _arm(self, do_arm: bool, now_ns: int) -> None:
        if not self.requires_arming:
            return
        if do_arm and (not self.armed or now_ns - self._armed_ns >= ARM_RESEND_S * 1e9):
            self.cf.supervisor.send_arming_request(True)  # type: ignore[attr-defined]
            if not self.armed:
                logger.info("%s: arming", self.drone)
            self.armed, self._armed_ns = True, now_ns
        elif not do_arm and self.armed:
            self.cf.supervisor.send_arming_request(False)  # type: ignore[attr-defined]
            self.armed = False
            logger.info("%s: disarmed", self.drone)

    def _send(self, c: CflibSetpoint, now_ns: int) -> None:
        if not self.link_up:
            return  # ``last`` stays what the drone last received: the reconnect rule needs it
        if c.thrust_pwm > 0:
            self._arm(True, now_ns)  # before the setpoint: the supervisor must be armed
        self.cf.commander.send_setpoint(c.roll_deg, c.pitch_deg, c.yawrate_deg_s, c.thrust_pwm)
        if c.thrust_pwm == 0:
            self._arm(False, now_ns)
        self.last = c
        self._last_send_ns = now_ns
        self.sent += 1

    def drop(self, why: str) -> None:
        """Count (and now and then log) a payload this link refused."""
        self.dropped += 1
        if self.dropped & (self.dropped - 1) == 0:  # 1, 2, 4, ...: visible, never a flood
            logger.warning("%s: dropped (%d so far): %s", self.drone, self.dropped, why)


# --- the worker process -----------------------------------------------------------------------


@dataclass(frozen=True)
class RadioDrone:
    """What the worker needs to know about one drone (taken from the fleet file)."""

    id: str
    radio_uri: str
    mass_kg: float
    hover_pwm: float
    pose_source: str = "mocap"
    requires_arming: bool = False
    mocap_bridge: bool = False  # its States come from drones.mocap: forward them as extpos


class RadioWorker:
    """Serve the drones of one Crazyradio: bus setpoints -> cflib, cflib -> Status/State.

    Parameters
    ----------
    fleet : fleet name (key namespace).
    worker : worker name for the liveliness token (``worker_alive_key``).
    drones : the drones on this radio.
    bus : an open bus (``station.io.bus.ZenohBus`` or ``MemoryBus``).
    loop_hz : rate of the forwarding loop; setpoints wait at most one period.
    status_hz : rate of Status messages per drone.
    connect_timeout_s : bound on one connection attempt; failed drones are retried every
        ``retry_s`` while the others fly.
    connection_factory : builds a CrazyflieConnection-like object per drone (tests).
    bridge : the motion-capture bridge's worker name (whose frames carry the bridged drones).

    Serving several drones, the onboard states go out as StateFrames (see the module doc).
    """

    def __init__(
        self,
        fleet: str,
        worker: str,
        drones: Sequence[RadioDrone],
        bus: Any,
        *,
        loop_hz: float = 100.0,
        status_hz: float = 2.0,
        connect_timeout_s: float = 10.0,
        retry_s: float = 2.0,
        connection_factory: Callable[[RadioDrone], Any] | None = None,
        bridge: str = MOCAP_WORKER,
    ) -> None:
        if not drones:
            raise ValueError("RadioWorker needs at least one drone")
        self.fleet = fleet
        self.worker = worker
        self.drones = list(drones)
        self.bus = bus
        self.period_ns = int(1e9 / loop_hz)
        self.status_period_ns = int(1e9 / status_hz)
        self.connect_timeout_s = connect_timeout_s
        self.retry_s = retry_s
        factory = connection_factory or (
            lambda d: CrazyflieConnection(d.radio_uri, log_estimate=d.pose_source == "onboard")
        )
        self.connections = {d.id: factory(d) for d in self.drones}
        self.links: dict[str, DroneLink] = {}
        self.poses: dict[str, tuple[State, int]] = {}  # the bridge's newest State, rx time
        self._pose_new: set[str] = set()  # drones with a State not yet given to their link
        self._pending_unlock: set[str] = set()
        self._lock = threading.Lock()
        self._seq = 0
        self.sender = new_sender_id()
        self.follower = StationFollower()
        self.overruns = 0
        self.bridge = bridge
        self.frames = len(self.drones) > 1  # onboard states as StateFrames
        self.frame_key = worker_states_key(fleet, worker)
        self.batch_key = worker_setpoints_key(fleet, worker)
        self._frame_seq = 0
        self._batches: deque[bytes] = deque(maxlen=MAX_QUEUED_FRAMES)
        self._bridge_frames: deque[bytes] = deque(maxlen=MAX_QUEUED_FRAMES)
        self._ids = {d.id for d in self.drones}
        self._bridged = {d.id for d in self.drones if d.mocap_bridge}
        self.batch_drops = 0  # batches refused whole (malformed, another worker's)
        self.foreign = 0  # setpoints in a batch for drones this worker does not serve

    def _connect_loop(self, drone: RadioDrone, stop: threading.Event) -> None:
        """Background: (re)connect one drone until stop; a lost link is retried."""
        conn = self.connections[drone.id]
        while not stop.is_set():
            link, _, _ = conn.snapshot()
            if link != "up":
                try:
                    conn.open(self.connect_timeout_s)
                except LinkError as exc:
                    logger.warning("%s: %s (retrying in %g s)", drone.id, exc, self.retry_s)
                    stop.wait(self.retry_s)
                    continue
                with self._lock:
                    self._pending_unlock.add(drone.id)
            stop.wait(0.1)

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set; then stop motors, close links, drop the token."""
        token = self.bus.declare_token(worker_alive_key(self.fleet, self.worker))
        stations = self.bus.watch_liveliness(station_alive_key(self.fleet), self.follower.on_token)
        subs = {
            d.id: self.bus.subscribe_latest(setpoint_key(self.fleet, d.id)) for d in self.drones
        }
        pose_subs = {
            d.id: self.bus.subscribe_latest(state_key(self.fleet, d.id))
            for d in self.drones
            if d.mocap_bridge
        }
        frames, batches = self._bridge_frames, self._batches
        handles = [self.bus.subscribe(self.batch_key, lambda _k, p: batches.append(p))]
        if self._bridged:
            bridge_key = worker_states_key(self.fleet, self.bridge)
            handles.append(self.bus.subscribe(bridge_key, lambda _k, p: frames.append(p)))
        connectors = [
            threading.Thread(
                target=self._connect_loop, args=(d, stop), name=f"connect {d.id}", daemon=True
            )
            for d in self.drones
        ]
        for t in connectors:
            t.start()
        deadlines = Deadlines(self.period_ns)
        next_status_ns = deadlines.start_ns
        try:
            while not stop.is_set():
                now = time.monotonic_ns()
                self._take_poses(pose_subs, now)
                self._serve(subs, now)
                if now >= next_status_ns:
                    self._publish_status()
                    next_status_ns += self.status_period_ns
                if deadlines.advance():
                    self.overruns += 1
                deadlines.sleep(stop)
        finally:
            for link in self.links.values():
                link.shutdown()
            for sub in [*subs.values(), *pose_subs.values(), *handles]:
                sub.undeclare()
            for conn in self.connections.values():
                conn.close()
            self._publish_status()
            stations.undeclare()
            token.undeclare()

    def _take_poses(self, pose_subs: dict[str, Any], now: int) -> None:
        """The bridge's newest states (frames first, then per-drone States): forwarded at
        once to each drone's estimator."""
        newest: dict[str, State] = {}
        while self._bridge_frames:
            try:
                frame = decode(StateFrame, self._bridge_frames.popleft())
            except MessageError:
                continue
            if frame.worker != self.bridge:
                continue
            mine = [k for k, d in enumerate(frame.drones) if d in self._bridged]
            if not mine:
                continue  # the other radios' drones: the ACL cannot keep them from us
            rows = frame.rows()
            for k in mine:
                r = rows[k].tolist()
                newest[frame.drones[k]] = State(
                    seq=frame.seq, stamp_ns=frame.stamp_ns, sender=frame.sender,
                    drone=frame.drones[k], pos_m=(r[0], r[1], r[2]), vel_mps=(r[3], r[4], r[5]),
                    yaw_rad=r[6],
                )  # fmt: skip
        for drone_id, sub in pose_subs.items():
            for key, payload in sub.take().items():
                try:
                    st = decode(State, payload)
                except MessageError:
                    continue
                if st.drone != drone_id or drone_of_key(key) != drone_id:
                    continue
                newest[drone_id] = st
        for drone_id, st in newest.items():
            self.poses[drone_id] = (st, now)
            self._pose_new.add(drone_id)
            link = self.links.get(drone_id)
            if link is not None:
                link.send_pose(st.pos_m)  # State carries yaw only: position, not extpose

    def _take_batches(self) -> dict[str, Setpoint]:
        """The newest setpoint per drone of the batches queued (as the per-drone keys keep the
        newest); a malformed batch, or another worker's, is dropped and counted."""
        out: dict[str, Setpoint] = {}
        while self._batches:
            try:
                batch = decode(SetpointBatch, self._batches.popleft())
            except MessageError as exc:
                self._drop_batch(f"malformed setpoint batch: {exc}")
                continue
            if batch.worker != self.worker:
                self._drop_batch(f"setpoint batch for worker {batch.worker!r} on {self.batch_key}")
                continue
            for sp in batch.setpoints():
                if sp.drone in self._ids:
                    out[sp.drone] = sp
                else:
                    self.foreign += 1  # the fleet file's drone of this radio, not served here
                    if self.foreign & (self.foreign - 1) == 0:
                        logger.info("setpoints for %s not served by this worker (%d so far)",
                                    sp.drone, self.foreign)  # fmt: skip
        return out

    def _drop_batch(self, why: str) -> None:
        self.batch_drops += 1
        if self.batch_drops & (self.batch_drops - 1) == 0:
            logger.warning("dropped %d setpoint batch(es) so far: %s", self.batch_drops, why)

    def _fresh_pose(self, drone_id: str, now: int) -> tuple[float | None, float | None]:
        """(z, vz) of a bridge State younger than POSE_FRESH_S, else (None, None)."""
        got = self.poses.get(drone_id)
        if got is None or now - got[1] > POSE_FRESH_S * 1e9:
            return None, None
        return got[0].pos_m[2], got[0].vel_mps[2]

    def _serve(self, subs: dict[str, Any], now: int) -> None:
        with self._lock:
            unlock, self._pending_unlock = self._pending_unlock, set()
        batched = self._take_batches()
        rows: list[tuple[str, tuple[float, ...]]] = []  # onboard states, for the frame
        for drone in self.drones:
            conn = self.connections[drone.id]
            link = self.links.get(drone.id)
            if link is not None and link.link_up and conn.snapshot()[0] != "up":
                # counted from the last packet heard: cflib reports a loss only after
                # many lost packets, and the firmware's watchdog counts from the last one
                last_rx = getattr(conn, "last_rx_ns", None)
                link.link_lost(min(now, last_rx) if last_rx is not None else now)
            if drone.id in unlock:
                if link is None:
                    link = DroneLink(
                        drone.id,
                        conn.cf,
                        ThrustModel(drone.mass_kg, drone.hover_pwm),
                        high_level=drone.pose_source == "onboard",
                        requires_arming=drone.requires_arming,
                    )
                    self.links[drone.id] = link
                    link.unlock(now)
                else:
                    link.reconnected(conn.cf, now, *self._fresh_pose(drone.id, now))
            payloads = subs[drone.id].take()
            from_batch = batched.get(drone.id)
            if link is None:
                continue  # not connected yet: the setpoints would have nowhere to go
            for key, payload in payloads.items():
                try:
                    target = drone_of_key(key)
                except MessageError:
                    target = None
                if target != drone.id:
                    link.drop(f"payload on unexpected key {key!r}")
                    continue
                try:
                    sp = decode(Setpoint, payload)
                except MessageError as exc:
                    link.drop(f"malformed setpoint: {exc}")
                    continue
                self._forward(link, sp, now)
            if from_batch is not None:
                self._forward(link, from_batch, now)
            estimate = conn.take_estimate() if drone.pose_source == "onboard" else None
            if estimate is None:
                # a bridge altitude once per State (the landing's loop integrates per update)
                new = drone.id in self._pose_new
                self._pose_new.discard(drone.id)
                link.tick(now, *(self._fresh_pose(drone.id, now) if new else (None, None)))
            else:
                pos, vel, yaw = estimate
                link.tick(now, pos[2], vel[2])  # the altitude sizes a worker landing
                if self.frames:
                    rows.append((drone.id, (*pos, *vel, yaw)))
                    continue
                self._seq += 1
                msg = State(
                    seq=self._seq,
                    sender=self.sender,
                    stamp_ns=time.time_ns(),
                    drone=drone.id,
                    pos_m=pos,
                    vel_mps=vel,
                    yaw_rad=yaw,
                )
                self.bus.publish(state_key(self.fleet, drone.id), encode(msg))
        if rows:
            self._publish_frames(rows)

    def _forward(self, link: DroneLink, sp: Setpoint, now: int) -> None:
        """One station setpoint (from its key or a batch) to its link, if from our station."""
        why = self.follower.accept(sp)
        if why:
            link.drop(why)
            return
        link.on_setpoint(sp, now)

    def _publish_frames(self, rows: list[tuple[str, tuple[float, ...]]]) -> None:
        """This period's onboard states as StateFrames (``MAX_FRAME_DRONES`` drones each)."""
        stamp = time.time_ns()
        for k in range(0, len(rows), MAX_FRAME_DRONES):
            chunk = rows[k : k + MAX_FRAME_DRONES]
            self._frame_seq += 1
            frame = StateFrame.of_rows([r for _, r in chunk], seq=self._frame_seq,
                                       stamp_ns=stamp, sender=self.sender, worker=self.worker,
                                       drones=tuple(d for d, _ in chunk))  # fmt: skip
            self.bus.publish(self.frame_key, encode(frame))

    def _publish_status(self) -> None:
        for drone in self.drones:
            link_state, battery, detail = self.connections[drone.id].snapshot()
            link = self.links.get(drone.id)
            if link is not None:
                counters = (
                    f"phase={link.phase} dropped={link.dropped} ignored={link.ignored} "
                    f"landings={link.stops}"
                )
                if drone.requires_arming:
                    counters += f" armed={int(link.armed)}"
                if drone.mocap_bridge:
                    fresh = self._fresh_pose(drone.id, time.monotonic_ns())[0] is not None
                    counters += f" mocap={'ok' if fresh else 'none'} poses={link.poses}"
                if link.losses:
                    counters += f" losses={link.losses}; {link.reconnect_rule}"
                detail = f"{detail}; {counters}" if detail else counters
            if battery is not None and not np.isfinite(battery):
                battery = None
            self._seq += 1
            msg = Status(
                seq=self._seq,
                sender=self.sender,
                stamp_ns=time.time_ns(),
                drone=drone.id,
                link=link_state,
                battery_v=battery,
                detail=detail[:200],
            )
            self.bus.publish(status_key(self.fleet, drone.id), encode(msg))


# --- CLI --------------------------------------------------------------------------------------


def load_radio_drones(path: str, wanted: Sequence[str] | None) -> tuple[str, Any, list[RadioDrone]]:
    """(fleet name, worker ZenohSettings, Crazyflie drones) from a fleet file.

    Raises ``ConfigError`` (a StationError) for a bad file or an unknown/non-crazyflie id.
    """
    from station.config import CrazyflieDrone, load_fleet

    fleet = load_fleet(path)
    bridged = {d.id for d in fleet.mocap_drones}
    drones = []
    for d in fleet.drones:
        if not isinstance(d, CrazyflieDrone):
            continue
        if wanted is None or d.id in wanted:
            drones.append(
                RadioDrone(
                    id=d.id,
                    radio_uri=d.radio_uri,
                    mass_kg=d.mass_kg,
                    hover_pwm=d.hover_pwm,
                    pose_source=d.pose_source,
                    requires_arming=d.requires_arming,
                    mocap_bridge=d.id in bridged,
                )
            )
    missing = sorted(set(wanted or ()) - {d.id for d in drones})
    if missing:
        raise ConfigError(f"{path}: drones: no crazyflie drone with id {missing}")
    if not drones:
        raise ConfigError(f"{path}: drones: no crazyflie drone to serve")
    return fleet.name, fleet.zenoh.client_of(), drones


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drones.radio --fleet FLEET.yaml [--drones a,b] [--worker NAME]``."""
    parser = argparse.ArgumentParser(
        prog="python -m drones.radio",
        description="Serve the Crazyflies of one Crazyradio (one process per radio).",
    )
    parser.add_argument("--fleet", required=True, help="fleet YAML file")
    parser.add_argument("--drones", help="comma-separated drone ids (default: all crazyflies)")
    parser.add_argument("--worker", help="worker name (default: radio<index>)")
    parser.add_argument("--credentials", help="this worker's credentials file (user:password)")
    parser.add_argument("--connect-timeout", type=float, default=10.0, help="seconds")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    try:
        wanted = args.drones.split(",") if args.drones else None
        fleet_name, zenoh_settings, drones = load_radio_drones(args.fleet, wanted)
        radios = {radio_index(d.radio_uri) for d in drones}
        if len(radios) > 1:
            raise ConfigError(
                f"drones {[d.id for d in drones]} use several radios: one process per "
                "Crazyradio, select the drones of one radio with --drones"
            )
        index = radios.pop()
        worker = args.worker or radio_worker_name(index)
        from station.config import load_fleet
        from station.io.bus import ZenohBus
        from station.io.security import worker_session_security

        security = worker_session_security(load_fleet(args.fleet), worker, args.credentials)
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        with ZenohBus(zenoh_settings, security) as bus:
            RadioWorker(
                fleet_name, worker, drones, bus, connect_timeout_s=args.connect_timeout
            ).run(stop)
    except StationError as exc:
        print(f"radio worker: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
