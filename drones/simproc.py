"""The simulated-drone process: one process simulates many drones of a fleet file.

    python -m drones.simproc --fleet FLEET.yaml [--drones id1,id2] [--worker NAME]

It connects to the station's Zenoh router as a client (``fleet.zenoh.client_of()``), declares
the liveliness token ``swarm/<fleet>/@alive/<worker>``, subscribes to its setpoint batches
``swarm/<fleet>/@worker/<worker>/setpoints`` (``SetpointBatch``: the station's setpoints of
all its drones, one message per tick) and to ``swarm/<fleet>/*/setpoint`` (per-drone
setpoints, keeping its own drones' newest), and on absolute deadlines (``time.monotonic_ns``,
period 1 / ``sim.state_rate_hz``; a period that ends late is followed at once by the next,
so its frame comes late rather than not at all; late twice in a row, the simulator skips to
the next deadline ahead, counted in ``skipped``):

1. delivers the setpoints that arrived (after the drone's ``latency_s``: the fleet file's
   latency delays setpoints as well as states) to the :class:`drones.sim.SimFleet`;
2. advances the physics to the wall clock, ``sim.physics_substeps`` substeps per period;
3. publishes the states of all its drones as one ``StateFrame`` on
   ``swarm/<fleet>/@worker/<worker>/states`` (one frame per ``MAX_FRAME_DRONES`` drones;
   position noise and ``latency_s`` applied by the SimFleet; ``frames=False``: one ``State``
   per drone on its own key instead) and a ``Status`` per drone when its watchdog or failsafe
   phase changes (not at its first setpoint: ``status_changes``) and as a heartbeat every
   0.5 s (slower above 100 drones:
   ``status_heartbeat_s``), a few drones per period, never all at once (link ``up``;
   ``detail`` names the watchdog state).

What a simulated drone receives is what the radio worker would send: the thrust goes through
the drone's PWM model (clipped to 10001..60000, so floored at ~0.24 g and capped at
``60000 / hover_pwm`` g), and the modes waiting / landed / stopped mean motors off. Like the
radio worker, a setpoint for a drone still under its boot thrust lock is preceded by the unlock
(a thrust-0 setpoint). On station silence the simulator process follows the radio worker's
policy, :class:`drones.failsafe.SilencePolicy` (one per drone, fed at delivery time, after
``latency_s``): after 0.15 s it resends the last thrust levelled, after 0.5 s it lands the
drone on the simulator's own altitude (true z and vertical speed: a PI vertical-speed loop,
0.3 m/s, 0.1 m/s near the floor, motors off at contact) and ignores the station until the
drone is down and the station sends motors off; thrust-0 keep-alives every 0.1 s keep the
plant's firmware watchdog fed (it levels after 0.5 s and after 2 s cuts the motors and stays
Locked until reboot, here: until the process restarts). Status ``detail`` names the policy's
phase (``failsafe=station|riding|landing|landed``). Only drones silent for 0.15 s go through
the per-drone Python loop, so normal flight costs nothing extra.
Each sim drone's ``model`` picks the plant (:func:`plant_from_config`): ``first_order``
(:class:`drones.sim.SimFleet`) or ``firmware`` (:class:`drones.firmware.FirmwareFleet`).

Message rate: one frame per period whatever the number of drones (``state_rate_hz``
frames per second); with per-drone States (``frames=False``) encoding and publishing costs
Python some 10-20 us per message, so 1000 drones at 100 Hz (100k msg/s) do not keep up.
Overruns are counted and shown in the Status detail; the physics always catches up with the
wall clock.

Malformed setpoints are dropped and counted (Status detail), never fatal. SIGINT and SIGTERM
close the session cleanly (token withdrawn, final Status ``closed``).
"""

from __future__ import annotations

import argparse
import heapq
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from drones.failsafe import LEVEL_AFTER_S, SilencePolicy
from drones.sim import Commands, SimFleet
from drones.thrust import ThrustModel
from station.errors import ConfigError, MessageError, StationError, names
from station.identity import SeqGuard, StationFollower
from station.io.heap import settle_heap
from station.messages import (
    MAX_FRAME_DRONES,
    MODES,
    MOTORS_OFF_MODES,
    FrameEncoder,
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
from station.topology import sim_worker_name

logger = logging.getLogger(__name__)

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]

STATUS_PERIOD_S = 0.5
"""A drone's Status heartbeat (s), in a process of up to ``STATUS_HEARTBEATS_PER_S / 2``
drones; on a change of its watchdog or failsafe phase it goes out at once, except the first
setpoint's (``status_changes``)."""
STATUS_HEARTBEATS_PER_S = 200
"""Heartbeat Status messages per second a simulator process sends at most: above 100 drones
each drone's heartbeat slows (1,000 drones: every 5 s; 10,000 drones at 2 Hz each were 20,000
messages per second for the stations and routers to decode)."""


STATUS_CHANGES_PER_PERIOD = 50
"""Status messages of changed drones sent per loop period at most (a fleet that lands, or is
levelled by a pause, changes every drone at once: they go out over a few periods)."""


def status_heartbeat_s(n: int) -> float:
    """The heartbeat period (s) of each of ``n`` drones' Status in one simulator process."""
    return max(STATUS_PERIOD_S, n / STATUS_HEARTBEATS_PER_S)


KEEPALIVE_S = 0.1
"""Longest interval between two setpoints to a drone the worker flies itself (as the radio's)."""


def sim_fleet_from_config(drones: Sequence[Any], *, max_substep_s: float, seed: int) -> SimFleet:
    """A SimFleet for fleet-file sim drones (``station.config.SimDrone``).

    Parameters
    ----------
    drones : n SimDrone models (id, initial_pos_m, mass_kg, hover_pwm, attitude_tau_s,
        noise_pos_m, wind_mps2, latency_s).
    max_substep_s : integration substep (s).
    seed : measurement-noise seed.
    """
    thrust = ThrustModel(
        mass_kg=np.array([d.mass_kg for d in drones], dtype=float),
        hover_pwm=np.array([d.hover_pwm for d in drones], dtype=float),
    )
    return SimFleet(
        np.array([d.initial_pos_m for d in drones], dtype=float),
        thrust_max_mps2=thrust.tmax_mps2,
        attitude_tau_s=np.array([d.attitude_tau_s for d in drones], dtype=float),
        wind_mps2=np.array([d.wind_mps2 for d in drones], dtype=float),
        noise_pos_m=np.array([d.noise_pos_m for d in drones], dtype=float),
        latency_s=np.array([d.latency_s for d in drones], dtype=float),
        max_substep_s=max_substep_s,
        seed=seed,
    )


def plant_from_config(drones: Sequence[Any], *, max_substep_s: float, seed: int) -> Any:
    """The plant of one simulator process: SimFleet (``model: first_order``) or
    ``drones.firmware.FirmwareFleet`` (``model: firmware``); one model per process."""
    models = {getattr(d, "model", "first_order") for d in drones}
    if models == {"firmware"}:
        from drones.firmware import firmware_fleet_from_config

        return firmware_fleet_from_config(drones, seed=seed)
    if len(models) > 1:
        raise ConfigError(
            f"drones {[d.id for d in drones]}: one simulator process runs one model, got "
            f"{sorted(models)}; give the firmware drones their own process (--drones)"
        )
    return sim_fleet_from_config(drones, max_substep_s=max_substep_s, seed=seed)


WATCHDOG_STATES = ("ok", "level", "cut")
"""A simulated drone's watchdog as its Status names it: ``ok``, ``level`` (no setpoint for
0.5 s: the attitude is levelled) or ``cut`` (motors off)."""


class StatusShown:
    """What the Status of each of n drones shows that can change: its watchdog state (index in
    ``WATCHDOG_STATES``, (n,) int8) and its silence policy's phase (idle, station, riding,
    landing, landed). Compared every period, so kept as an array and a list."""

    __slots__ = ("watchdog", "phases")

    def __init__(self, watchdog: npt.NDArray[np.int8], phases: list[str]) -> None:
        self.watchdog, self.phases = watchdog, phases

    def __getitem__(self, i: int) -> tuple[str, str]:
        """Drone ``i``'s (watchdog state, failsafe phase)."""
        return WATCHDOG_STATES[self.watchdog[i]], self.phases[i]

    def changed(self, now: StatusShown) -> list[int]:
        """The drones whose shown state is another in ``now``, in index order."""
        out: list[int] = np.flatnonzero(self.watchdog != now.watchdog).tolist()
        if self.phases != now.phases:  # rare: the phases list compares in C
            moved = [i for i, (a, b) in enumerate(zip(self.phases, now.phases, strict=True))
                     if a != b]  # fmt: skip
            out = sorted(set(out).union(moved))
        return out

    def update(self, now: StatusShown, drones: Sequence[int]) -> None:
        """Take the state of ``drones`` from ``now`` (their Status went out)."""
        for i in drones:
            self.watchdog[i], self.phases[i] = now.watchdog[i], now.phases[i]


class SimWorker:
    """Serve simulated drones over a bus in real time (see the module docstring).

    Parameters
    ----------
    fleet : fleet name (key namespace).
    worker : worker name of the liveliness token.
    drones : the fleet file's SimDrone models to simulate (n >= 1).
    bus : an open ``station.io.bus`` Bus.
    state_rate_hz : States per second per drone; also the loop rate.
    physics_substeps : integration substeps per loop period.
    seed : measurement-noise seed.
    frames : publish the states as ``StateFrame`` messages on the worker's key (default), or
        one ``State`` per drone on its own key.
    """

    def __init__(
        self,
        fleet: str,
        worker: str,
        drones: Sequence[Any],
        bus: Any,
        *,
        state_rate_hz: float = 100.0,
        physics_substeps: int = 10,
        seed: int = 0,
        stations_key: str | None = None,
        frames: bool = True,
    ) -> None:
        if not drones:
            raise ValueError("SimWorker needs at least one drone")
        self.fleet = fleet
        self.worker = worker
        self.ids = [d.id for d in drones]
        self.index = {drone_id: i for i, drone_id in enumerate(self.ids)}
        self.bus = bus
        self.period_ns = round(1e9 / state_rate_hz)
        self.sim = plant_from_config(
            drones, max_substep_s=1.0 / (state_rate_hz * physics_substeps), seed=seed
        )
        self.thrust = ThrustModel(
            mass_kg=np.array([d.mass_kg for d in drones], dtype=float),
            hover_pwm=np.array([d.hover_pwm for d in drones], dtype=float),
        )
        self.latency_ns = np.array([round(d.latency_s * 1e9) for d in drones], dtype=np.int64)
        # setpoints received, not yet due, one entry per setpoint or batch: a heap of
        # (first due ns, arrival number, due ns (m,), drone index (m,), commands (m, 4)):
        # only the entries due are touched (a per-drone fleet queues 1,000 a tick)
        self._pending: list[tuple[int, int, IntArray, IntArray, FloatArray]] = []
        self._arrivals = 0
        self._keys = [state_key(fleet, i) for i in self.ids]
        self.frames = frames
        self.frame_key = worker_states_key(fleet, worker)
        self.batch_key = worker_setpoints_key(fleet, worker)
        self._chunks = [
            (start, tuple(self.ids[start : start + MAX_FRAME_DRONES]))
            for start in range(0, len(self.ids), MAX_FRAME_DRONES)
        ]
        self._frame_seq = 0
        self._batches: deque[bytes] = deque(maxlen=4 * len(self._chunks) + 4)
        self._off_modes = np.array([m in MOTORS_OFF_MODES for m in MODES])
        self._status_keys = [status_key(fleet, i) for i in self.ids]
        self._seq = 0
        self.sender = new_sender_id()
        self._frames = [  # (first row, end row, its encoder) per chunk of drones
            (start, start + len(ids),
             FrameEncoder(StateFrame, sender=self.sender, worker=self.worker, drones=ids))
            for start, ids in self._chunks
        ]  # fmt: skip
        self.follower = StationFollower()
        self.stations_key = stations_key or station_alive_key(fleet)
        """The tokens of the stations this worker may follow: the fleet's, or its shard's."""
        self._seqs = SeqGuard()
        self.dropped = 0
        self.overruns = 0  # periods that ended after the next deadline
        self.skipped = 0  # deadlines that got no frame (late twice in a row, or overslept)
        self.ticks = 0
        n = len(self.ids)
        self.policies = [SilencePolicy() for _ in range(n)]
        self.ignored = 0  # station setpoints ignored while the worker lands a drone
        never = np.iinfo(np.int64).min // 2
        self._last_rx_ns = np.full(n, never, dtype=np.int64)  # station setpoint delivered
        self._last_sent_ns = np.full(n, never, dtype=np.int64)  # any setpoint delivered
        self._due_vals = np.zeros((n, 4))  # _take_due's work arrays
        self._due_has = np.zeros(n, dtype=bool)

    # -- inputs --------------------------------------------------------------------------

    def accept(self, key: str, payload: bytes, now_ns: int) -> bool:
        """Queue one received setpoint payload; a malformed or foreign one is dropped."""
        try:
            drone = drone_of_key(key)
        except MessageError:
            return self._drop(f"setpoint on unexpected key {key!r}")
        i = self.index.get(drone)
        if i is None:
            return False  # another worker's drone: not ours to count
        try:
            sp = decode(Setpoint, payload)
        except MessageError as exc:
            return self._drop(f"malformed setpoint on {key}: {exc}")
        if sp.drone != drone:
            return self._drop(f"setpoint for {sp.drone!r} on the key of {drone!r}")
        why = self.follower.accept(sp) or self._seqs.check(drone, sp.sender, sp.seq)
        if why:
            return self._drop(f"{drone}: {why}")
        if sp.mode in MOTORS_OFF_MODES:
            cmd = (0.0, 0.0, 0.0, 0.0)
        else:
            # what the radio worker would send: the PWM model's floor, ceiling and step
            thrust = float(
                self.thrust.thrust_from_pwm(self.thrust.pwm_from_thrust(sp.thrust_mps2))[i]
            )
            cmd = (thrust, sp.roll_rad, sp.pitch_rad, sp.yawrate_rad_s)
        self._queue(np.array([now_ns + self.latency_ns[i]]), np.array([i]),
                    np.array([cmd], dtype=float))  # fmt: skip
        return True

    def accept_batch(self, payload: bytes, now_ns: int) -> bool:
        """Queue the setpoints of one ``SetpointBatch`` payload; a malformed one, one for
        another worker, from a station not followed or replayed is dropped (counted)."""
        try:
            b = decode(SetpointBatch, payload)
        except MessageError as exc:
            return self._drop(f"malformed setpoint batch: {exc}")
        if b.worker != self.worker:
            return self._drop(f"setpoint batch for worker {b.worker!r} on {self.batch_key}")
        # one count per chunk: chunks of one tick share its seq
        why = self.follower.accept(b) or self._seqs.check(f"@{b.drones[0]}", b.sender, b.seq)
        if why:
            return self._drop(f"batch {b.drones[0]}..: {why}")
        idx = [self.index.get(d, -1) for d in b.drones]
        if min(idx) < 0:
            foreign = [d for d, i in zip(b.drones, idx, strict=True) if i < 0]
            return self._drop(f"setpoint batch for drones not simulated here: {foreign[:5]}")
        rows = b.rows()
        modes = np.frombuffer(b.modes.encode("ascii"), dtype=np.uint8) - ord("0")
        off = self._off_modes[modes]
        full = np.zeros(self.sim.n)
        full[idx] = rows[:, 0]
        thrust = self.thrust.thrust_from_pwm(self.thrust.pwm_from_thrust(full))[idx]
        thrust[off] = 0.0
        cmds = np.column_stack([thrust, rows[:, 1], rows[:, 2], rows[:, 3]])
        cmds[off] = 0.0
        ix = np.asarray(idx, dtype=np.int64)
        self._queue(now_ns + self.latency_ns[ix], ix, cmds)
        return True

    def _queue(self, due: IntArray, idx: IntArray, cmds: FloatArray) -> None:
        self._arrivals += 1
        heapq.heappush(self._pending, (int(due.min()), self._arrivals, due, idx, cmds))

    def pending(self) -> list[tuple[int, int, tuple[float, ...]]]:
        """The setpoints received and not yet delivered, in arrival order: (due monotonic ns,
        drone index, (thrust, roll, pitch, yaw rate))."""
        out: list[tuple[int, int, tuple[float, ...]]] = []
        for _, _, due, idx, cmds in sorted(self._pending, key=lambda e: e[1]):
            out += zip(due.tolist(), idx.tolist(), map(tuple, cmds.tolist()), strict=True)
        return out

    def _drop(self, why: str) -> bool:
        self.dropped += 1
        if self.dropped & (self.dropped - 1) == 0:  # 1, 2, 4, ...: visible, never a flood
            logger.warning("dropped %d setpoint(s) so far; latest: %s", self.dropped, why)
        return False

    def due_commands(self, now_ns: int) -> list[Commands]:
        """Deliveries due by now: unlocks first, then the station's setpoints (those the
        silence policy forwards), then the policy's own setpoints (keep-alive, landing)."""
        n = self.sim.n
        out = []
        idx = self._take_due(now_ns)
        if idx.size:
            vals = self._due_vals[idx]
            forward = [self.policies[i].on_station(*c, now_ns)
                       for i, c in zip(idx.tolist(), vals.tolist(), strict=True)]  # fmt: skip
            if not all(forward):  # the worker is landing these drones: the station waits
                self.ignored += forward.count(False)
                idx, vals = idx[forward], vals[forward]
        if idx.size:
            self._last_rx_ns[idx] = now_ns
            self._last_sent_ns[idx] = now_ns
            relock = idx[self.sim.locked[idx]]
            if relock.size:
                unlock = Commands.none(n)
                unlock.fresh[relock] = True
                out.append(unlock)
            c = Commands.none(n)
            c.fresh[idx] = True
            c.thrust_mps2[idx], c.roll_rad[idx], c.pitch_rad[idx], c.yawrate_rad_s[idx] = vals.T
            out.append(c)
        own = self.failsafe_commands(now_ns)
        if own is not None:
            out.append(own)
        return out

    def _take_due(self, now_ns: int) -> IntArray:
        """Drones with a setpoint due by now (their newest in ``_due_vals``: several due at
        once, the newest wins, as on a real link), removed from the pending ones."""
        heap = self._pending
        taken = []
        while heap and heap[0][0] <= now_ns:
            _, n, due, idx, cmds = heapq.heappop(heap)
            ready = due <= now_ns
            if not ready.all():  # the rest of a batch whose drones' latencies differ
                rest = ~ready
                heapq.heappush(heap, (int(due[rest].min()), n, due[rest], idx[rest], cmds[rest]))
                idx, cmds = idx[ready], cmds[ready]
            taken.append((n, idx, cmds))
        has = self._due_has
        has[:] = False
        # in arrival order, a later one overwriting: a drone's latency is fixed, so its later
        # setpoint is due later, and it is due now only if its earlier ones are too
        for _, idx, cmds in sorted(taken, key=lambda t: t[0]):
            self._due_vals[idx] = cmds
            has[idx] = True
        return np.flatnonzero(has)

    def failsafe_commands(self, now_ns: int) -> Commands | None:
        """The silence policy's setpoints for the drones the station has not fed for
        ``LEVEL_AFTER_S``: levelled keep-alives, then a landing on the simulator's own altitude
        (true z and vertical speed), then thrust-0 keep-alives (see drones/failsafe.py)."""
        quiet = np.flatnonzero(now_ns - self._last_rx_ns > int(LEVEL_AFTER_S * 1e9))
        if quiet.size == 0:
            return None
        c: Commands | None = None
        keepalive_ns = int(KEEPALIVE_S * 1e9)
        z, vz = self.sim.pos_m[:, 2], self.sim.vel_mps[:, 2]
        for i in quiet.tolist():
            policy = self.policies[i]
            if policy.phase == "idle":
                continue  # never flown by a station: nothing to keep alive
            was_landing = policy.in_control
            send = policy.tick(now_ns, float(z[i]), float(vz[i]))
            due = now_ns - self._last_sent_ns[i] >= keepalive_ns
            if not (was_landing or policy.in_control or due):  # touchdown: motors off at once
                continue
            if c is None:
                c = Commands.none(self.sim.n)
            c.fresh[i] = True
            c.thrust_mps2[i], c.roll_rad[i] = send.thrust_mps2, send.roll_rad
            c.pitch_rad[i], c.yawrate_rad_s[i] = send.pitch_rad, send.yawrate_rad_s
            self._last_sent_ns[i] = now_ns
        return c

    # -- outputs -------------------------------------------------------------------------

    def publish_states(self) -> None:
        """The SimFleet's measurement: frames on the worker's key, or one State per drone."""
        m = self.sim.measure()
        stamp = time.time_ns()
        if self.frames:
            rows = np.column_stack([m.pos_m, m.vel_mps, m.yaw_rad])
            for start, end, frame in self._frames:
                self._frame_seq += 1
                payload = frame.encode(rows[start:end], seq=self._frame_seq, stamp_ns=stamp)
                self.bus.publish(self.frame_key, payload)
            return
        pos, vel, yaw = m.pos_m.tolist(), m.vel_mps.tolist(), m.yaw_rad.tolist()
        for i, drone in enumerate(self.ids):
            self._seq += 1
            msg = State(
                seq=self._seq,
                sender=self.sender,
                stamp_ns=stamp,
                drone=drone,
                pos_m=tuple(pos[i]),
                vel_mps=tuple(vel[i]),
                yaw_rad=yaw[i],
            )
            self.bus.publish(self._keys[i], encode(msg))

    def status_shown(self) -> StatusShown:
        """What each drone's Status shows that can change, now."""
        cut, level = self.sim.cut, self.sim.leveling
        return StatusShown(np.where(cut, 2, np.where(level, 1, 0)).astype(np.int8),
                           [p.phase for p in self.policies])  # fmt: skip

    def publish_status(
        self, link: Literal["up", "closed"] = "up", drones: Sequence[int] | None = None,
        shown: StatusShown | None = None,
    ) -> None:  # fmt: skip
        """One Status per drone (of ``drones``, indices; default all); detail: watchdog state
        and failsafe phase (``shown``: ``status_shown()`` of this period, taken if None),
        dropped setpoints, overruns."""
        stamp = time.time_ns()
        shown = self.status_shown() if shown is None else shown
        for i in range(self.sim.n) if drones is None else drones:
            wd, phase = shown[i]
            self._seq += 1
            msg = Status(
                seq=self._seq,
                sender=self.sender,
                stamp_ns=stamp,
                drone=self.ids[i],
                link=link,
                battery_v=None,
                detail=f"sim watchdog={wd} failsafe={phase} "
                f"dropped={self.dropped} overruns={self.overruns} skipped={self.skipped}",
            )
            self.bus.publish(self._status_keys[i], encode(msg))

    # -- loop ----------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set; always withdraws the token and reports ``closed``."""
        # every key this worker will publish on, declared before it says it is up: in flight,
        # a first Status of each of 1,000 drones would declare 1,000 publishers at take-off
        self.bus.prepare([*self._status_keys, *([self.frame_key] if self.frames else self._keys)])
        token = self.bus.declare_token(worker_alive_key(self.fleet, self.worker))
        latest = self.bus.subscribe_latest(setpoint_key(self.fleet, "*"))
        batches = self.bus.subscribe(self.batch_key, lambda _k, p: self._batches.append(p))
        stations = self.bus.watch_liveliness(self.stations_key, self.follower.on_token)
        period = self.period_ns
        t0 = due_ns = time.monotonic_ns()  # due_ns: the deadline this period is for
        catching_up = False  # this period started at once, after a late one
        # a drone's Status goes out when its watchdog or failsafe phase changes, and as a
        # heartbeat: drone i's at t0 + (i / n + k) * heartbeat, a few per period, never all at
        # once (1,000 in a burst stalled this loop); the heartbeat slows with the fleet so that
        # a process sends at most ~STATUS_HEARTBEATS_PER_S of them
        n = self.sim.n
        status_ns = round(status_heartbeat_s(n) * 1e9)
        sent_status, status_round = 0, 0  # drones whose Status went out in this round
        shown = self.status_shown()
        try:
            while not stop.is_set():
                now = time.monotonic_ns()
                for key, payload in latest.take().items():
                    self.accept(key, payload, now)
                while self._batches:
                    self.accept_batch(self._batches.popleft(), now)
                for c in self.due_commands(now):
                    self.sim.deliver(c)
                # simulated time follows the wall clock: the physics steps to the deadline
                # slept to (to the latest one passed if the sleep overran: the ones between
                # get no frame, counted), or, in a period started at once after a late one,
                # to now (its frame is late, and its stamp says so)
                passed = now - (now - t0) % period
                if passed > due_ns:
                    self.skipped += (passed - due_ns) // period
                    due_ns = passed
                dt_s = ((now if catching_up else due_ns) - t0) / 1e9 - self.sim.t_s
                if dt_s > 0.0:
                    self.sim.step(dt_s)
                self.publish_states()
                now_shown = self.status_shown()
                changed = status_changes(shown, now_shown, STATUS_CHANGES_PER_PERIOD)
                if changed:
                    self.publish_status(drones=changed, shown=now_shown)
                    shown.update(now_shown, changed)
                due, sent_status, status_round = status_due(
                    now - t0, n, status_ns, sent_status, status_round
                )
                for drones in due:
                    self.publish_status(drones=drones, shown=now_shown)
                self.ticks += 1
                due_ns = passed + period  # the first deadline after this period's start
                wait_ns = due_ns - time.monotonic_ns()
                catching_up = wait_ns < 0 and not catching_up
                if wait_ns < 0:
                    self.overruns += 1
                if not catching_up:  # on time, or late twice in a row: sleep to a deadline
                    if wait_ns < 0:  # an overloaded simulator skips, it never runs flat out
                        missed = -wait_ns // period + 1
                        self.skipped += missed
                        due_ns += missed * period
                        wait_ns += missed * period
                    stop.wait(wait_ns / 1e9)
        finally:
            latest.undeclare()
            batches.undeclare()
            stations.undeclare()
            try:
                self.publish_status("closed")
            except StationError:
                logger.warning("could not publish the final status", exc_info=True)
            token.undeclare()


def status_changes(shown: StatusShown, now: StatusShown, cap: int) -> list[int]:
    """The drones whose Status goes out now for a change of what it shows (at most ``cap``
    in index order, the rest in the next periods); ``shown`` is what was last sent.

    A drone's first setpoint, which takes it from the boot state (failsafe ``idle``) into the
    normal one (watchdog ``ok``, failsafe ``station``), sends nothing: it is taken into
    ``shown`` here and the drone's heartbeat shows it. A fleet of 1,000 drones sent 1,000
    Status messages in the 0.2 s of its take-off, and the station decoded them while it took
    off. Every other change (levelled, cut, riding, landing, landed, and the way back from
    them) goes out at once.
    """
    send: list[int] = []
    first: list[int] = []  # first setpoints: taken as shown, the heartbeat shows them
    for i in shown.changed(now):
        fed = shown.phases[i] == "idle" and now.watchdog[i] == 0 and now.phases[i] == "station"
        (first if fed else send).append(i)
    shown.update(now, first)
    return send[:cap]


def status_due(
    elapsed_ns: int, n: int, period_ns: int, sent: int, round_: int
) -> tuple[list[range], int, int]:
    """Which of ``n`` drones' Status are due ``elapsed_ns`` into the loop: drone ``i``'s at
    ``(i / n + k) * period_ns``. ``sent``: drones already sent in round ``round_``.

    Returns (index ranges to send now, sent, round) for the next call.
    """
    rnd, into = divmod(elapsed_ns, period_ns)
    out = []
    if rnd != round_:  # a new round: the rest of the last one first
        if sent < n:
            out.append(range(sent, n))
        sent, round_ = 0, rnd
    due = into * n // period_ns + 1  # due so far in this round, 1..n
    if due > sent:
        out.append(range(sent, due))
        sent = due
    return out, sent, round_


def select_sim_drones(fleet: Any, wanted: Sequence[str] | None) -> list[Any]:
    """The fleet's sim drones, all or those named (ConfigError for an unknown/non-sim id)."""
    from station.config import SimDrone

    sims = [d for d in fleet.drones if isinstance(d, SimDrone)]
    if wanted is None:
        if not sims:
            raise ConfigError(f"{fleet.source_path}: drones: no sim drone to simulate")
        return sims
    by_id = {d.id: d for d in sims}
    missing = [w for w in wanted if w not in by_id]
    if missing:
        raise ConfigError(f"{fleet.source_path}: drones: no sim drone with id {missing}")
    return [by_id[w] for w in wanted]


def run(
    fleet: Any,
    drone_ids: Sequence[str] | None,
    stop_event: threading.Event,
    *,
    worker: str | None = None,
    credentials: str | None = None,
    router: str | None = None,
) -> None:
    """Simulate ``drone_ids`` (None: every sim drone) of a loaded ``station.config.Fleet``.

    ``credentials``: this worker's credentials file (what ``station up`` hands it).
    In a sharded fleet the drones must belong to one shard: the worker connects to that
    shard's router (the other shards' loopback routers as fallbacks: a worker whose shard
    died still lands in the fleet's sight), or to ``router``, a name of the fleet file's
    ``routers`` (this machine's router), and follows only a station holding its shard's token.
    """
    from station.identity import shard_alive_key, shard_client, worker_shard
    from station.io.bus import ZenohBus
    from station.io.security import worker_session_security

    drones = select_sim_drones(fleet, drone_ids)
    ids = [d.id for d in drones]
    shard = worker_shard(fleet, ids)
    name = worker or sim_worker_name(ids, single=drone_ids is None and shard is None)
    security = worker_session_security(fleet, name, credentials)
    if router is not None:
        if router not in fleet.routers:
            raise ConfigError(f"{fleet.source_path}: routers: no router {router!r} "
                              f"(the file has {', '.join(fleet.routers) or 'none'})")  # fmt: skip
        session = fleet.routers[router].client_of()
    elif shard is not None:
        session = shard_client(fleet, shard)
    else:
        session = fleet.zenoh.client_of()
    stations = shard_alive_key(fleet.name, shard) if shard else None
    with ZenohBus(session, security) as bus:
        sim = SimWorker(
            fleet.name,
            name,
            drones,
            bus,
            state_rate_hz=fleet.sim.state_rate_hz,
            physics_substeps=fleet.sim.physics_substeps,
            seed=fleet.sim.seed,
            stations_key=stations,
        )
        settle_heap()  # the set-up is done: no full collection re-scans it mid-flight
        sim.run(stop_event)


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry: parse, load the fleet file, run until SIGINT/SIGTERM. Exit 0, or 2 on error."""
    from station.config import load_fleet

    parser = argparse.ArgumentParser(
        prog="python -m drones.simproc", description="Simulate drones of a fleet file."
    )
    parser.add_argument("--fleet", required=True, help="fleet YAML file")
    parser.add_argument("--drones", help="comma-separated sim drone ids (default: all)")
    parser.add_argument("--worker", help="worker name (default: sim, or sim-<first id>)")
    parser.add_argument("--credentials", help="this worker's credentials file (user:password)")
    parser.add_argument(
        "--router",
        help="connect to this router of the fleet file's routers "
        "(this machine's); default: the station's, or the drones' shard's",
    )
    parser.add_argument(
        "--nice", type=int, default=0, metavar="N",
        help="run N nicer than it was started (os.nice; station up passes 5: its ticks first)",
    )  # fmt: skip
    parser.add_argument("--log-level", default="WARNING")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    if args.nice > 0:  # before any thread starts: on Linux a thread's niceness is its own
        try:
            os.nice(args.nice)
        except OSError:
            logger.warning("could not lower this process's priority", exc_info=True)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        fleet = load_fleet(args.fleet)
        ids = args.drones.split(",") if args.drones else None
        print(f"simproc: fleet {fleet.name}, drones {names(ids) if ids else 'all sim'}",
              flush=True)  # fmt: skip
        run(fleet, ids, stop, worker=args.worker, credentials=args.credentials, router=args.router)
    except StationError as exc:
        print(f"simproc: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. an invalid --worker name
        print(f"simproc: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
