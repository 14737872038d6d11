"""The motion-capture bridge: rigid bodies from libmotioncapture -> the drones' states.

One process per fleet (``python -m drones.mocap --fleet FLEET.yaml``, started by ``station up``
when the fleet file has a ``mocap`` section). It reads the system at its frame rate with the
``motioncapture`` package (libmotioncapture's Python bindings, the library Crazyswarm2 uses:
``motioncapture.connect(type, {"hostname": ...})``, ``waitForNextFrame()``, ``rigidBodies``
mapping each name to a body with ``position`` (float32 (3,)) and ``rotation`` (w, x, y, z))
and publishes the state of every Crazyflie it serves (``pose_source: mocap``) once per
motion-capture frame: serving several drones, as one ``StateFrame`` per frame (one per
``MAX_FRAME_DRONES`` drones) on its own key ``swarm/<fleet>/@worker/<bridge>/states``; serving
one drone, as a State on ``swarm/<fleet>/<drone>/state``. Per drone:

* position: the body's, in the motion-capture frame (z up), which is the station's frame;
* velocity: the finite difference of two frames through a first-order low-pass
  (``velocity_tau_s``; 0 = the raw difference), restarted after a loss;
* yaw: from the quaternion, ``atan2(2 (w z + x y), 1 - 2 (y^2 + z^2))``.

A body absent from a frame or with a non-finite pose (how the systems report occlusion) is
not published (left out of the frame); after ``lost_after_s`` the bridge logs it lost (and
again when it is back), and the station's stale-state check holds, then lands the drone.
The radio workers subscribe to these states (both keys: the frames, and the per-drone
States of a one-drone bridge) and forward their own drones' to the Crazyflie (cflib
``extpos.send_extpos``) so the on-board estimator fuses it, and use its altitude for their
own failsafe landing. The bridge reads no setpoints: the station sends its drones' to their
radio workers (``station.topology.reads_batches``).

Layers: :class:`PoseFilter` and :class:`MocapBridge` are pure (the caller gives times and
bodies); :func:`run_bridge` is the loop (frames on a reader thread, since ``waitForNextFrame``
blocks in C); :func:`main` the command line.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from station.errors import ConfigError, StationError
from station.messages import (
    MAX_FRAME_DRONES,
    State,
    StateFrame,
    encode,
    new_sender_id,
    state_key,
    worker_alive_key,
    worker_states_key,
)
from station.topology import MOCAP_WORKER

logger = logging.getLogger(__name__)

BRIDGE_NAME = MOCAP_WORKER
"""The bridge's worker name (liveliness token, credentials user): ``station.topology``."""

Pose = tuple[tuple[float, float, float], tuple[float, float, float, float]]
"""A body's pose: position (m) and quaternion (w, x, y, z)."""


def yaw_of_quaternion(w: float, x: float, y: float, z: float) -> float:
    """Yaw (rad, about +z, ZYX Euler) of a unit quaternion (w, x, y, z)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


class PoseFilter:
    """One body's velocity: low-pass filtered finite differences (pure, times in ns).

    Parameters
    ----------
    tau_s : low-pass time constant (s); 0 passes the raw difference.
    """

    def __init__(self, tau_s: float) -> None:
        if tau_s < 0.0:
            raise ValueError(f"tau_s must be >= 0, got {tau_s}")
        self.tau_s = tau_s
        self._prev: tuple[int, tuple[float, float, float]] | None = None
        self.vel_mps = (0.0, 0.0, 0.0)

    def reset(self) -> None:
        self._prev = None
        self.vel_mps = (0.0, 0.0, 0.0)

    def update(self, t_ns: int, pos_m: tuple[float, float, float]) -> tuple[float, float, float]:
        """The velocity estimate (m/s) after a position at ``t_ns``; 0 on the first one."""
        if self._prev is not None and t_ns > self._prev[0]:
            dt = (t_ns - self._prev[0]) / 1e9
            raw = tuple((p - q) / dt for p, q in zip(pos_m, self._prev[1], strict=True))
            a = 1.0 if self.tau_s == 0.0 else -math.expm1(-dt / self.tau_s)
            v = tuple(old + a * (r - old) for old, r in zip(self.vel_mps, raw, strict=True))
            self.vel_mps = (v[0], v[1], v[2])
        self._prev = (t_ns, pos_m)
        return self.vel_mps


@dataclass(frozen=True)
class BridgeDrone:
    """One drone the bridge serves: its id and its rigid body's name."""

    id: str
    body: str


class MocapBridge:
    """Frames -> States for the served drones; tracks lost bodies (pure: no clock, no I/O).

    Parameters
    ----------
    drones : the drones served and their bodies.
    lost_after_s : a body unseen (or non-finite) for longer is reported lost.
    velocity_tau_s : PoseFilter time constant.
    sender : the sender id carried by each State.
    """

    def __init__(
        self,
        drones: Sequence[BridgeDrone],
        *,
        lost_after_s: float = 0.1,
        velocity_tau_s: float = 0.02,
        sender: str | None = None,
    ) -> None:
        if not drones:
            raise ValueError("MocapBridge needs at least one drone")
        self.drones = list(drones)
        self.lost_after_ns = int(lost_after_s * 1e9)
        self.filters = {d.id: PoseFilter(velocity_tau_s) for d in self.drones}
        self.seen_ns: dict[str, int | None] = {d.id: None for d in self.drones}
        self.lost: set[str] = {d.id for d in self.drones}  # lost until first seen
        self.frames = 0
        self._seq = 0
        self._frame_seq = 0
        self.sender = sender or new_sender_id()

    def on_frame(
        self, t_ns: int, bodies: Mapping[str, Pose], wall_ns: int | None = None
    ) -> tuple[list[State], list[str], list[str]]:
        """One frame at monotonic ``t_ns``: (States to publish, drones newly lost, drones back).

        ``bodies``: name -> (position, quaternion w x y z) of every body in the frame.
        """
        self.frames += 1
        stamp = time.time_ns() if wall_ns is None else wall_ns  # one instant per frame
        states: list[State] = []
        back: list[str] = []
        for d in self.drones:
            pose = bodies.get(d.body)
            if pose is None or not all(math.isfinite(v) for v in (*pose[0], *pose[1])):
                continue
            pos = (float(pose[0][0]), float(pose[0][1]), float(pose[0][2]))
            w, x, y, z = (float(v) for v in pose[1])
            if d.id in self.lost:
                self.lost.discard(d.id)
                self.filters[d.id].reset()  # a difference across the gap is no velocity
                back.append(d.id)
            self.seen_ns[d.id] = t_ns
            vel = self.filters[d.id].update(t_ns, pos)
            self._seq += 1
            states.append(
                State(
                    seq=self._seq,
                    sender=self.sender,
                    stamp_ns=stamp,
                    drone=d.id,
                    pos_m=pos,
                    vel_mps=vel,
                    yaw_rad=yaw_of_quaternion(w, x, y, z),
                )
            )
        newly_lost = []
        for d in self.drones:
            seen = self.seen_ns[d.id]
            if d.id in self.lost or seen is None:
                continue
            if t_ns - seen > self.lost_after_ns:
                self.lost.add(d.id)
                newly_lost.append(d.id)
        return states, newly_lost, back

    def state_frames(self, states: Sequence[State], worker: str) -> list[StateFrame]:
        """``states`` (one frame's, one instant) as StateFrames of ``worker``, at most
        ``MAX_FRAME_DRONES`` drones each, ``seq`` counting the frames sent; none for none."""
        out = []
        for k in range(0, len(states), MAX_FRAME_DRONES):
            chunk = states[k : k + MAX_FRAME_DRONES]
            rows = [(*s.pos_m, *s.vel_mps, s.yaw_rad) for s in chunk]
            self._frame_seq += 1
            out.append(StateFrame.of_rows(rows, seq=self._frame_seq, stamp_ns=chunk[0].stamp_ns,
                                          sender=self.sender, worker=worker,
                                          drones=tuple(s.drone for s in chunk)))  # fmt: skip
        return out


def bodies_of(mc: Any) -> dict[str, Pose]:
    """A libmotioncapture frame's rigid bodies as plain poses."""
    out: dict[str, Pose] = {}
    for name, body in mc.rigidBodies.items():
        p, q = body.position, body.rotation
        out[str(name)] = ((float(p[0]), float(p[1]), float(p[2])), (q.w, q.x, q.y, q.z))
    return out


def connect_config(fleet: Any) -> tuple[str, dict[str, str]]:
    """(libmotioncapture type, its configuration: strings) for a fleet's ``mocap`` section.

    For ``mock``, the rigid bodies are the served drones' bodies at their ``initial_pos_m``,
    level (the mock serves them unchanged every frame).
    """
    m = fleet.mocap
    if m is None:
        raise ConfigError(f"{fleet.source_path or fleet.name}: no mocap section")
    cfg = {**m.options, "hostname": m.host}
    if m.system == "mock":
        cfg["frequency"] = str(m.rate_hz)
        cfg["rigid_bodies"] = ";".join(
            f"{d.body_name}({d.initial_pos_m[0]!r},{d.initial_pos_m[1]!r},"
            f"{d.initial_pos_m[2]!r},1,0,0,0)"
            for d in fleet.mocap_drones
        )
    return m.system, cfg


def open_system(system: str, cfg: Mapping[str, str]) -> Any:
    """``motioncapture.connect``; raises StationError naming the system when it fails."""
    try:
        import motioncapture
    except ImportError as exc:
        raise StationError(
            f"the motioncapture package is not installed ({exc}): pip install motioncapture"
        ) from None
    try:
        return motioncapture.connect(system, dict(cfg))
    except Exception as exc:  # libmotioncapture raises RuntimeError with the SDK's text
        where = cfg.get("hostname", "")
        raise StationError(f"motion capture {system} at {where!r}: {exc}") from None


def run_bridge(
    fleet_name: str,
    bridge: MocapBridge,
    mc: Any,
    bus: Any,
    stop: threading.Event,
    *,
    worker: str = BRIDGE_NAME,
    read: Callable[[Any], dict[str, Pose]] = bodies_of,
) -> bool:
    """Publish every frame's states until ``stop`` (a StateFrame on ``worker``'s key when the
    bridge serves several drones, else the drone's State); frames are read on a daemon thread
    (``waitForNextFrame`` blocks in C and cannot be interrupted: a stuck system must not keep
    the process from stopping). Returns False when that thread is still blocked in the
    system after one more second: the process must then leave with ``os._exit`` (a Python
    exit with a thread inside libmotioncapture aborts)."""
    frames: list[tuple[int, dict[str, Pose]]] = []
    ready = threading.Condition()
    failure: list[BaseException] = []

    def reader() -> None:
        try:
            while not stop.is_set():
                mc.waitForNextFrame()
                got = (time.monotonic_ns(), read(mc))
                with ready:
                    frames[:] = [got]  # the newest frame only
                    ready.notify()
        except BaseException as exc:  # reported by the loop
            failure.append(exc)
            with ready:
                ready.notify()

    token = bus.declare_token(worker_alive_key(fleet_name, worker))
    frames_key = worker_states_key(fleet_name, worker)
    per_frame = len(bridge.drones) > 1  # several drones: frames; one: its per-drone key
    thread = threading.Thread(target=reader, name="mocap frames", daemon=True)
    thread.start()
    try:
        while not stop.is_set():
            with ready:
                ready.wait_for(lambda: frames or failure or stop.is_set(), timeout=0.1)
                batch, frames[:] = list(frames), []
            if failure:
                raise StationError(f"motion capture stopped: {failure[0]}")
            for t_ns, bodies in batch:
                states, lost, back = bridge.on_frame(t_ns, bodies)
                if per_frame:
                    for frame in bridge.state_frames(states, worker):
                        bus.publish(frames_key, encode(frame))
                else:
                    for st in states:
                        bus.publish(state_key(fleet_name, st.drone), encode(st))
                for d in lost:
                    logger.warning("%s: rigid body lost (not seen for %.2f s)", d,
                                   bridge.lost_after_ns / 1e9)  # fmt: skip
                for d in back:
                    logger.info("%s: rigid body tracked", d)
    finally:
        token.undeclare()
        stop.set()
        thread.join(1.0)  # one frame at the system's rate
    return not thread.is_alive()


def load_bridge(path: str, wanted: Sequence[str] | None) -> tuple[Any, list[BridgeDrone]]:
    """(fleet, the drones to serve) from a fleet file; ConfigError when it has no mocap."""
    from station.config import load_fleet

    fleet = load_fleet(path)
    if fleet.mocap is None:
        raise ConfigError(f"{path}: mocap: the fleet file has no mocap section")
    drones = [
        BridgeDrone(d.id, d.body_name)
        for d in fleet.mocap_drones
        if wanted is None or d.id in wanted
    ]
    missing = sorted(set(wanted or ()) - {d.id for d in drones})
    if missing:
        raise ConfigError(f"{path}: drones: no crazyflie with pose_source mocap has id {missing}")
    return fleet, drones


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drones.mocap --fleet FLEET.yaml [--drones a,b] [--worker NAME]``."""
    parser = argparse.ArgumentParser(
        prog="python -m drones.mocap",
        description="Publish the Crazyflies' states from a motion-capture system.",
    )
    parser.add_argument("--fleet", required=True, help="fleet YAML file (with a mocap section)")
    parser.add_argument("--drones", help="comma-separated drone ids (default: every mocap drone)")
    parser.add_argument("--worker", default=BRIDGE_NAME, help="liveliness / user name")
    parser.add_argument("--credentials", help="this process's credentials file (user:password)")
    parser.add_argument("--log-level", default="INFO")
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(message)s")
    try:
        fleet, drones = load_bridge(args.fleet, args.drones.split(",") if args.drones else None)
        from station.io.bus import ZenohBus
        from station.io.security import worker_session_security

        security = worker_session_security(fleet, args.worker, args.credentials)
        m = fleet.mocap
        bridge = MocapBridge(drones, lost_after_s=m.lost_after_s, velocity_tau_s=m.velocity_tau_s)
        system, cfg = connect_config(fleet)
        mc = open_system(system, cfg)
        logger.info("motion capture %s at %s: serving %s", system, m.host,
                    ", ".join(f"{d.id} (body {d.body})" for d in drones))  # fmt: skip
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        with ZenohBus(fleet.zenoh.client_of(), security) as bus:
            stopped = run_bridge(fleet.name, bridge, mc, bus, stop, worker=args.worker)
        if not stopped:
            logger.warning("the motion-capture system did not return a frame: exiting anyway")
            logging.shutdown()
            os._exit(0)
        del mc  # the system's connection closes before the interpreter does
    except StationError as exc:
        print(f"mocap bridge: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
