"""Script the fleet from Python, against ``station up --interactive``.

    from station.client import Fleet

    with Fleet.connect("configs/fleet.yaml", credentials="/tmp/creds") as fleet:
        fleet.takeoff(height_m=0.8, duration_s=3.0)
        fleet.wait()
        fleet["cf1"].go_to((0.5, 0.0, 0.8), duration_s=3.0)
        fleet.go_to({"cf2": (0.0, 0.5, 0.8), "cf3": (-0.5, 0.0, 0.8)}, duration_s=3.0)
        fleet.wait()
        fleet.follow("examples/figure8.csv")      # or a trajectories.Reference
        fleet.wait()
        fleet.land(duration_s=3.0)
        fleet.wait()

Also ``hold()`` (brake to rest and stay) and ``stop()`` (motors off at once). Every motion
call blocks until the station accepted or refused it and returns the :class:`Answer`
(planned ``duration_s``, the ``time_scale`` the station applied when the request was too fast
for the certified controller); a refusal raises :class:`Refused` with the
station's reason (it names the drone, the bound and by how much). ``wait()`` blocks until the
accepted motions are over (and, after ``land``, until the drones are down), raising
:class:`FleetFault` when a drone holds or stops meanwhile. ``states()`` gives every drone's
newest state and mode; ``on_event(callback)`` and ``next_event(timeout_s)`` give mode changes and
faults as they happen (``station.messages.Event``, with the station's reason).

Connection. The script joins the fleet's Zenoh router as the *operator* role of its security
(``station.io.security``): ``credentials`` is the operator's credentials file, or the
directory ``station up --credentials-dir DIR`` wrote (``DIR/operator.credentials``); with a
``security`` section in the fleet file, its credentials file. One operator at a time: while one
script is connected a second one is refused. When the script ends or loses its link the fleet
holds, then lands (``station up --operator-timeout``, 5 s by default): land before leaving.

Layer: the client uses the base, ``station.io`` and ``trajectories`` only.
"""

from __future__ import annotations

import csv
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np
from scipy.interpolate import make_interp_spline

from station.config import Fleet as FleetFile
from station.config import load_fleet
from station.errors import ConfigError, MessageError, StationError
from station.io.bus import ZenohBus
from station.io.security import client_security
from station.messages import (
    MAX_PAYLOAD_BYTES,
    Answer,
    Event,
    Request,
    Setpoint,
    SetpointBatch,
    SplineWire,
    State,
    StateFrame,
    decode,
    encode,
    event_key,
    new_sender_id,
    operator_alive_key,
    request_key,
    setpoint_key,
    state_key,
    worker_setpoints_key,
    worker_states_key,
)
from trajectories import Reference

ANSWER_TIMEOUT_S = 5.0
"""How long a request waits for the station's answer (s); the station answers within a tick."""


CONNECT_RETRY_S = 2.0
"""How long ``connect`` retries while the station has not yet seen the script's token (s)."""


class ClientError(StationError):
    """The script could not talk to the station (no answer, not an operator, bad input)."""


class Refused(ClientError):
    """The station refused a request; the message is the station's reason."""

    def __init__(self, reason: str, answer: Answer | None = None) -> None:
        super().__init__(reason)
        self.answer = answer


class FleetFault(ClientError):
    """A drone held, stopped or landed by itself while the script waited."""


@dataclass(frozen=True)
class DroneState:
    """The newest state and mode of one drone (``pos_m``, ``vel_mps`` in m and m/s)."""

    drone: str
    pos_m: tuple[float, float, float] | None
    vel_mps: tuple[float, float, float] | None
    mode: str
    stamp_ns: int


def _credentials_file(fleet: FleetFile, credentials: str | os.PathLike[str] | None,
                      user: str) -> Path:  # fmt: skip
    if credentials is None:
        if fleet.security is not None:
            return Path(fleet.security.credentials_file)
        env = os.environ.get("STATION_CREDENTIALS")
        if not env:
            raise ConfigError(
                "Fleet.connect: no credentials: pass credentials= (the directory given to "
                "station up --credentials-dir, or the operator's credentials file) or set "
                "STATION_CREDENTIALS"
            )
        credentials = env
    path = Path(credentials)
    return path / f"{user}.credentials" if path.is_dir() else path


def read_csv_trajectory(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """A CSV of ``t, x, y, z`` rows (header ``t,x,y,z``, or ``drone,t,x,y,z`` for several drones)
    as ``{drone: (k, 4) array}``; a file without a drone column gives ``{"": rows}``."""
    rows: dict[str, list[list[float]]] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        fields = [c.strip() for c in (reader.fieldnames or [])]
        need = {"t", "x", "y", "z"}
        if not need <= set(fields):
            raise ConfigError(f"{path}: header needs t, x, y, z (optionally drone), got {fields}")
        for line, rec in enumerate(reader, start=2):
            rec = {k.strip(): v for k, v in rec.items() if k is not None}
            try:
                vals = [float(rec[c]) for c in ("t", "x", "y", "z")]
            except (TypeError, ValueError):
                raise ConfigError(f"{path}:{line}: t, x, y, z must be numbers") from None
            rows.setdefault((rec.get("drone") or "").strip(), []).append(vals)
    if not rows:
        raise ConfigError(f"{path}: no rows")
    return {d: np.array(r) for d, r in rows.items()}


def spline_of_points(points: np.ndarray, source: str = "trajectory") -> Reference:
    """A quintic B-spline through ``points`` ((k, 4): t, x, y, z; t from 0, increasing), at
    rest at both ends (velocity and acceleration 0), as a Reference of one drone."""
    from trajectories import Segment

    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 4 or p.shape[0] < 2:
        raise ConfigError(f"{source}: needs rows of t, x, y, z (at least 2), got {p.shape}")
    t = p[:, 0] - p[0, 0]
    if np.any(np.diff(t) <= 0.0):
        raise ConfigError(f"{source}: t must increase from row to row")
    rest = [(1, np.zeros(3)), (2, np.zeros(3))]
    spl = make_interp_spline(t, p[:, 1:], k=5, bc_type=(rest, rest))
    from scipy.interpolate import BSpline

    c = np.asarray(spl.c)[:, None, :]  # (n_coef, 1, 3)
    return Reference((Segment("follow", BSpline(spl.t, c, 5, extrapolate=False)),))


def _wire(ref: Reference, drones: Sequence[str]) -> tuple[SplineWire, ...]:
    """A Reference (one segment, or several flattened into one) as one spline per drone."""
    if len(ref.segments) != 1:
        raise ClientError(
            "follow: send a trajectory of one B-spline segment (concatenate the pieces into "
            "one spline first, e.g. sample it and use spline_of_points)"
        )
    if ref.n_drones != len(drones):
        raise ClientError(f"follow: the trajectory has {ref.n_drones} drones for {len(drones)}")
    spl = ref.segments[0].spline
    t = tuple(float(x) for x in spl.t)
    out = []
    for j in range(ref.n_drones):
        c = tuple((float(a), float(b), float(z)) for a, b, z in np.asarray(spl.c)[:, j, :])
        out.append(SplineWire(degree=int(spl.k), knots_s=t, coefs_m=c))
    return tuple(out)


class DroneHandle:
    """``fleet["cf1"]``: requests for one drone."""

    def __init__(self, fleet: Fleet, drone: str) -> None:
        self.fleet = fleet
        self.drone = drone

    def go_to(self, pos_m: Sequence[float], duration_s: float) -> Answer:
        """Fly to ``pos_m`` (x, y, z in m), at rest there, in ``duration_s`` (s)."""
        return self.fleet.go_to({self.drone: pos_m}, duration_s)

    def takeoff(self, height_m: float, duration_s: float) -> Answer:
        return self.fleet.takeoff(height_m, duration_s, drones=[self.drone])

    def land(self, duration_s: float = 3.0) -> Answer:
        return self.fleet.land(duration_s, drones=[self.drone])

    def follow(self, trajectory: Reference | str | os.PathLike[str]) -> Answer:
        return self.fleet.follow(trajectory, drones=[self.drone])

    def stop(self) -> Answer:
        return self.fleet.stop(drones=[self.drone])

    def state(self) -> DroneState:
        return self.fleet.states()[self.drone]


class Fleet:
    """An operator script's connection to ``station up --interactive`` (module docstring)."""

    def __init__(self, fleet: FleetFile, bus: ZenohBus, answer_timeout_s: float) -> None:
        self.file = fleet
        self.name = fleet.name
        self.drone_ids = tuple(fleet.drone_ids)
        self.bus = bus
        self.answer_timeout_s = answer_timeout_s
        self.sender = new_sender_id()
        self._seq = 0
        self._cond = threading.Condition()
        self._states: dict[str, State] = {}
        self._modes: dict[str, str] = {}
        self._events: queue.Queue[Event] = queue.Queue()
        self._callbacks: list[Callable[[Event], None]] = []
        self._faults: list[Event] = []
        self._done_ns = 0
        self._landing: set[str] = set()
        self._token: Any = None
        self._closed = False

    # -- connection ----------------------------------------------------------------------------

    @classmethod
    def connect(
        cls,
        fleet_file: str | os.PathLike[str],
        credentials: str | os.PathLike[str] | None = None,
        *,
        user: str = "operator",
        answer_timeout_s: float = ANSWER_TIMEOUT_S,
    ) -> Fleet:
        """Join the fleet's router as operator ``user`` and become the station's operator.

        Raises ConfigError (bad fleet file or credentials), BusError (no router, refused
        credentials), ClientError (no interactive station answers) or Refused (another
        operator is connected).
        """
        fleet = load_fleet(fleet_file)
        path = _credentials_file(fleet, credentials, user)
        tls = fleet.security.tls if fleet.security is not None else None
        bus = ZenohBus(fleet.zenoh.client_of(), client_security(path, user, tls))
        self = cls(fleet, bus, answer_timeout_s)
        try:
            self._open()
        except BaseException:
            bus.close()
            raise
        return self

    def _open(self) -> None:
        self.bus.subscribe(state_key(self.name, "*"), self._on_state)
        self.bus.subscribe(setpoint_key(self.name, "*"), self._on_setpoint)
        # a worker serving several drones (the simulator) sends frames and gets batches
        self.bus.subscribe(worker_states_key(self.name, "*"), self._on_frame)
        self.bus.subscribe(worker_setpoints_key(self.name, "*"), self._on_batch)
        self.bus.subscribe(event_key(self.name), self._on_event)
        self._token = self.bus.declare_token(operator_alive_key(self.name, self.sender))
        deadline = time.monotonic() + CONNECT_RETRY_S
        while True:  # the station may not have seen the token yet (a few ms)
            try:
                self._request("connect")
                return
            except Refused as exc:
                if "no liveliness token" not in str(exc) or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def close(self) -> None:
        """Leave: the station holds the fleet, then lands it (land before leaving)."""
        if self._closed:
            return
        self._closed = True
        self.bus.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- incoming (Zenoh threads) ----------------------------------------------------------------

    def _on_state(self, key: str, payload: bytes) -> None:
        try:
            s = decode(State, payload)
        except MessageError:
            return
        with self._cond:
            self._states[s.drone] = s
            self._cond.notify_all()

    def _on_frame(self, key: str, payload: bytes) -> None:
        try:
            states = decode(StateFrame, payload).states()
        except MessageError:
            return
        with self._cond:
            for s in states:
                self._states[s.drone] = s
            self._cond.notify_all()

    def _on_setpoint(self, key: str, payload: bytes) -> None:
        try:
            sp = decode(Setpoint, payload)
        except MessageError:
            return
        self._new_modes([sp])

    def _on_batch(self, key: str, payload: bytes) -> None:
        try:
            setpoints = decode(SetpointBatch, payload).setpoints()
        except MessageError:
            return
        self._new_modes(setpoints)

    def _new_modes(self, setpoints: Sequence[Setpoint]) -> None:
        with self._cond:
            changed = False
            for sp in setpoints:
                if self._modes.get(sp.drone) != sp.mode:
                    self._modes[sp.drone] = sp.mode
                    changed = True
            if changed:
                self._cond.notify_all()

    def _on_event(self, key: str, payload: bytes) -> None:
        try:
            ev = decode(Event, payload)
        except MessageError:
            return
        with self._cond:
            self._modes[ev.drone] = ev.new
            if ev.new in ("hold", "stopped") or (
                ev.new == "landing" and ev.drone not in self._landing
            ):
                self._faults.append(ev)
            self._cond.notify_all()
        self._events.put(ev)
        for cb in list(self._callbacks):
            cb(ev)

    # -- requests ------------------------------------------------------------------------------

    def _request(self, kind: str, **fields: Any) -> Answer:
        if self._closed:
            raise ClientError("the connection is closed")
        self._seq += 1
        req = Request(seq=self._seq, stamp_ns=time.time_ns(), sender=self.sender,
                      request=kind, **fields)  # type: ignore[arg-type]  # fmt: skip
        payload = encode(req)
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise ClientError(
                f"{kind}: request of {len(payload)} bytes is over {MAX_PAYLOAD_BYTES}: send "
                "fewer trajectory points (or fewer drones per request)"
            )
        replies = self.bus.query(request_key(self.name), payload, self.answer_timeout_s)
        if not replies:
            raise ClientError(
                f"{kind}: no answer from the station of fleet {self.name} within "
                f"{self.answer_timeout_s:g} s: is it running with --interactive, and are you "
                "connected as an operator?"
            )
        try:
            answer = decode(Answer, replies[0])
        except MessageError as exc:
            raise ClientError(f"{kind}: bad answer: {exc}") from None
        if not answer.accepted:
            raise Refused(answer.reason, answer)
        with self._cond:
            self._done_ns = max(self._done_ns, answer.done_ns)
            self._faults.clear()
        return answer

    def _names(self, drones: Iterable[str] | None) -> tuple[str, ...]:
        if drones is None:
            return ()
        out = tuple(drones)
        for d in out:
            if d not in self.drone_ids:
                raise ClientError(f"unknown drone {d!r}: one of {', '.join(self.drone_ids)}")
        return out

    def __getitem__(self, drone: str) -> DroneHandle:
        self._names([drone])
        return DroneHandle(self, drone)

    def takeoff(
        self, height_m: float, duration_s: float, drones: Iterable[str] | None = None
    ) -> Answer:
        """Climb straight up to ``height_m`` (absolute z, m) in ``duration_s`` (s)."""
        names = self._names(drones)
        with self._cond:
            self._landing -= set(names or self.drone_ids)
        return self._request("takeoff", height_m=float(height_m), duration_s=float(duration_s),
                             drones=names)  # fmt: skip

    def go_to(self, targets_m: Mapping[str, Sequence[float]], duration_s: float) -> Answer:
        """Fly several drones to their targets (``{drone: (x, y, z)}``, m), arriving together
        at rest after ``duration_s`` (s). The station staggers the moves in waves when they
        would come too close, or refuses."""
        names = self._names(targets_m)
        pts = tuple(tuple(float(v) for v in targets_m[d]) for d in names)
        if any(len(p) != 3 for p in pts):
            raise ClientError("go_to: every target is (x, y, z) in m")
        return self._request("go_to", drones=names, targets_m=pts, duration_s=float(duration_s))

    def follow(
        self,
        trajectory: Reference | str | os.PathLike[str] | Mapping[str, Any],
        drones: Iterable[str] | None = None,
        *,
        relative: bool = False,
    ) -> Answer:
        """Fly a trajectory: a ``trajectories.Reference`` of one B-spline segment (one row per
        drone of ``drones``, default every drone), a CSV file (``t,x,y,z``: every drone flies
        it; ``drone,t,x,y,z``: one path per drone named), or ``{drone: (k, 4) points}``. The
        station flies a transfer to its start first and time-scales it when too fast.

        ``relative``: the points (CSV or mapping) are offsets from where each drone is now
        (its newest state): a whole formation flies one shape, keeping its spacing.
        """
        names = self._names(drones) or self.drone_ids
        if relative and isinstance(trajectory, Reference):
            raise ClientError("follow: relative applies to points (a CSV or a mapping)")
        if isinstance(trajectory, Reference):
            ref = trajectory
        else:
            if isinstance(trajectory, Mapping):
                points = {str(k): np.asarray(v, dtype=float) for k, v in trajectory.items()}
                source = "follow"
            else:
                points = read_csv_trajectory(trajectory)
                source = str(trajectory)
            if set(points) == {""}:
                points = {d: points[""] for d in names}
            else:
                names = self._names(points)
            if relative:
                now = self.states()
                for d in names:
                    here = now[d].pos_m
                    if here is None:
                        raise ClientError(f"follow: no state from {d} yet (relative)")
                    points[d] = points[d] + np.array([0.0, *here])
            refs = [spline_of_points(points[d], f"{source}: drone {d}") for d in names]
            ref = _stack(refs, names)
        return self._request("follow", drones=tuple(names), trajectory=_wire(ref, names))

    def land(self, duration_s: float = 3.0, drones: Iterable[str] | None = None) -> Answer:
        """Descend to the floor in ``duration_s`` (s), then the station's landing."""
        names = self._names(drones)
        answer = self._request("land", duration_s=float(duration_s), drones=names)
        with self._cond:
            self._landing |= set(answer.drones)
        return answer

    def hold(self, drones: Iterable[str] | None = None) -> Answer:
        """Brake to rest where each drone is, and stay there (cancels the current motion)."""
        return self._request("hold", drones=self._names(drones))

    def stop(self, drones: Iterable[str] | None = None) -> Answer:
        """Motors off at once (an emergency stop: a flying drone falls)."""
        return self._request("stop", drones=self._names(drones))

    # -- waiting and watching ------------------------------------------------------------------

    def wait(self, timeout_s: float = 60.0) -> None:
        """Until the accepted motions are over and the drones asked to land are down.

        Raises TimeoutError after ``timeout_s`` and FleetFault when a drone holds, stops or
        lands on a fault meanwhile (the station's reason in the message).
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if self._faults:
                    ev = self._faults[0]
                    raise FleetFault(f"{ev.drone}: {ev.old} -> {ev.new} ({ev.reason})")
                motion_over = time.time_ns() >= self._done_ns
                down = all(self._modes.get(d) in ("landed", "stopped") for d in self._landing)
                if motion_over and down:
                    return
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"wait: motion not over after {timeout_s:g} s")
                until = (self._done_ns - time.time_ns()) / 1e9 if not motion_over else left
                self._cond.wait(min(left, max(until, 0.01), 0.2))

    def sleep(self, duration_s: float) -> None:
        """Wait ``duration_s`` seconds (raises FleetFault on a fault, as ``wait``)."""
        end = time.monotonic() + duration_s
        with self._cond:
            while (left := end - time.monotonic()) > 0:
                if self._faults:
                    ev = self._faults[0]
                    raise FleetFault(f"{ev.drone}: {ev.old} -> {ev.new} ({ev.reason})")
                self._cond.wait(min(left, 0.2))

    def states(self) -> dict[str, DroneState]:
        """The newest state and mode of every drone (None before its first state)."""
        with self._cond:
            out = {}
            for d in self.drone_ids:
                s = self._states.get(d)
                out[d] = DroneState(
                    d, s.pos_m if s else None, s.vel_mps if s else None,
                    self._modes.get(d, "unknown"), s.stamp_ns if s else 0,
                )  # fmt: skip
            return out

    def wait_for_states(self, timeout_s: float = 10.0) -> dict[str, DroneState]:
        """Until every drone has a state and a mode; raises TimeoutError."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not all(d in self._states and d in self._modes for d in self.drone_ids):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [d for d in self.drone_ids if d not in self._states]
                    raise TimeoutError(f"no state from {', '.join(missing) or 'the station'}")
                self._cond.wait(min(left, 0.2))
        return self.states()

    def on_event(self, callback: Callable[[Event], None]) -> None:
        """Call ``callback(event)`` on every mode change (on a Zenoh thread: must not block)."""
        self._callbacks.append(callback)

    def next_event(self, timeout_s: float | None = None) -> Event | None:
        """The next mode change (``Event``: drone, old, new, reason), None after the timeout."""
        try:
            return self._events.get(timeout=timeout_s)
        except queue.Empty:
            return None


def _stack(refs: Sequence[Reference], names: Sequence[str]) -> Reference:
    """One-drone single-segment references as one Reference of all (they must share knots:
    the same CSV times give the same knots)."""
    from scipy.interpolate import BSpline

    from trajectories import Segment

    t0 = refs[0].segments[0].spline.t
    for r, d in zip(refs, names, strict=True):
        if r.segments[0].spline.t.shape != t0.shape or not np.allclose(r.segments[0].spline.t, t0):
            raise ClientError(f"follow: drone {d}'s times differ from the first drone's")
    c = np.concatenate([r.segments[0].spline.c for r in refs], axis=1)
    return Reference((Segment("follow", BSpline(t0, c, 5, extrapolate=False)),), tuple(names))


__all__ = [
    "ClientError",
    "DroneHandle",
    "DroneState",
    "Fleet",
    "FleetFault",
    "Refused",
    "read_csv_trajectory",
    "spline_of_points",
]
