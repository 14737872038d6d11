"""``station up --interactive``: the station flies what one operator script asks.

    server = RequestServer(bus, fleet, runner)       # a TickHook of the runner
    runner.hooks.append(server)

Mechanism (Zenoh's own, see ``station.messages``):

- requests: a queryable on ``swarm/<fleet>/@request``; a client ``get`` carries a ``Request``
  (validated, versioned), the reply is the ``Answer``. Queries are taken once per tick on the
  loop's thread (at most one planned per tick), planned against that tick's modes and references
  (``station.mission.requests``), answered, and the new plan flies from the same tick. The
  router's rules (``station.io.security.acl_rules``) let only operators query it.
- one operator at a time: a script declares a liveliness token
  ``swarm/<fleet>/@operator/<session id>``, then sends ``connect`` (refused until the station
  has seen that token: a script whose loss could not be noticed never becomes the operator).
  The first becomes the operator; while its token lives any other session is refused (its
  ``connect`` and every request), naming who is connected.
- a lost script (its token gone: the process ended, crashed, or its link froze for the lease,
  1 s by default): documented behaviour, every drone in the air holds where it is at once
  (brakes to rest), then lands ``operator_timeout_s`` later (5 s by default) unless an
  operator connects meanwhile; drones on the ground stay there, drones already descending
  on the script's ``land`` go on landing. A script that leaves its
  ``with`` block is a lost script too: land before leaving.
- events: every mode change, with its reason, as an ``Event`` on ``swarm/<fleet>/@station/event``.

Recorded: every request with its answer on ``/station/request`` (schema ``Answer``, the request
inside it), and what the station did by itself (operator lost, hold, landing) as answers to
an internal request with an empty ``operator``.
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from station.errors import ConfigError, InfeasibleError, MessageError
from station.io.bus import BusError, ZenohBus
from station.io.console import Console
from station.io.recorder import REQUEST_TOPIC
from station.messages import (
    MODES,
    Answer,
    Event,
    Request,
    decode,
    encode,
    event_key,
    new_sender_id,
    operator_alive_key,
    request_key,
)
from station.mission.modes import ModeCommand, airborne
from station.mission.requests import (
    Now,
    Planned,
    RequestLimits,
    RequestRefused,
    plan_follow,
    plan_go_to,
    plan_hold,
    plan_land,
    plan_stop,
    plan_takeoff,
)
from station.mission.step import StateBatch, StepResult, references
from trajectories import Reference, Segment

logger = logging.getLogger(__name__)

MAX_QUERIES_PER_TICK = 8
"""Queries taken per tick; of those at most one is planned (a plan costs 1-60 ms, see
bench/bench_requests.py), so a script sending requests in a loop cannot stretch a tick: the
others wait in Zenoh's queue for the next ticks (a script has one request in flight anyway)."""

OPERATOR_TIMEOUT_S = 5.0
"""After the operator is lost, how long the fleet holds before it lands (s)."""


def spline_reference(req: Request, ids: Sequence[str]) -> Reference:
    """The ``follow`` request's trajectory as a Reference of ``len(ids)`` drones (one segment,
    the splines on common knots: every drone's spline must share the first one's knots)."""
    from scipy.interpolate import BSpline

    if len(req.trajectory) != len(ids):
        raise RequestRefused(f"follow refused: {len(req.trajectory)} splines for {len(ids)} drones")
    first = req.trajectory[0]
    for d, s in zip(ids, req.trajectory, strict=True):
        if s.degree != first.degree or s.knots_s != first.knots_s:
            raise RequestRefused(f"follow refused: drone {d}: every spline needs the same knots")
        if len(s.knots_s) != len(s.coefs_m) + s.degree + 1:
            raise RequestRefused(
                f"follow refused: drone {d}: {len(s.knots_s)} knots for {len(s.coefs_m)} "
                f"coefficients of degree {s.degree} (needs coefficients + degree + 1)"
            )
    t = np.asarray(first.knots_s, dtype=float)
    c = np.stack([np.asarray(s.coefs_m, dtype=float) for s in req.trajectory], axis=1)
    if np.any(np.diff(t) < 0.0):
        raise RequestRefused("follow refused: knots must not decrease")
    try:
        seg = Segment("follow", BSpline(t, c, first.degree, extrapolate=False))
        return Reference((seg,), tuple(ids))
    except (ConfigError, InfeasibleError, ValueError) as exc:
        raise RequestRefused(f"follow refused: {exc}") from None


class RequestServer:
    """The runner's hook that serves one operator (see the module docstring)."""

    def __init__(
        self,
        bus: ZenohBus,
        fleet_name: str,
        drone_ids: Sequence[str],
        limits: RequestLimits,
        console: Console,
        operator_timeout_s: float = OPERATOR_TIMEOUT_S,
    ) -> None:
        self.bus = bus
        self.fleet = fleet_name
        self.ids = tuple(drone_ids)
        self.index = {d: i for i, d in enumerate(self.ids)}
        self.limits = limits
        self.console = console
        self.operator_timeout_s = operator_timeout_s
        self.sender = new_sender_id()
        self.operator: str | None = None
        self.lost_at_s: float | None = None
        self._lock = threading.Lock()
        self._tokens: collections.deque[tuple[str, bool]] = collections.deque()
        self._alive: set[str] = set()
        self._land_at: dict[int, float] = {}
        self._seq = 0
        self._planning = False
        self.answers: list[Answer] = []
        """Every answer given (for tests and the summary)."""
        self.inbox = bus.declare_queryable(request_key(fleet_name))
        self._watch = bus.watch_liveliness(operator_alive_key(fleet_name), self._on_token)

    # -- Zenoh threads -----------------------------------------------------------------------

    def _on_token(self, key: str, alive: bool) -> None:
        with self._lock:
            self._tokens.append((key.rsplit("/", 1)[-1], alive))

    # -- the loop's thread -------------------------------------------------------------------

    def before_step(
        self, runner: Any, t_s: float, states: StateBatch, wall_ns: int
    ) -> list[ModeCommand]:
        """Tokens, due landings, then the requests that arrived; returns the mode commands."""
        commands: list[ModeCommand] = []
        cache: list[Now] = []  # the loop's present, computed only when a request needs it

        def now() -> Now:
            if not cache:
                cache.append(self._now(runner, t_s, states))
            return cache[0]

        with self._lock:
            tokens = list(self._tokens)
            self._tokens.clear()
        for sender, alive in tokens:
            if alive:
                self._alive.add(sender)
            else:
                self._alive.discard(sender)
                if sender == self.operator:
                    commands.extend(self._operator_lost(runner, now(), wall_ns))
                    cache.clear()
        if self.operator is None and self.lost_at_s is not None:
            if t_s >= self.lost_at_s + self.operator_timeout_s:
                self.lost_at_s = None
                fly = np.flatnonzero(airborne(runner.loop.modes.mode)).tolist()
                if fly:
                    self.console.line(f"no operator for {self.operator_timeout_s:g} s: landing")
                    self._record_internal(runner, "land", "no operator: landing", fly, wall_ns)
                commands.extend(ModeCommand("land", i, "no operator") for i in fly)
        for i, at in list(self._land_at.items()):
            if t_s >= at:
                del self._land_at[i]
                commands.append(ModeCommand("land", i, "operator land"))
        self._planning = False
        for _ in range(MAX_QUERIES_PER_TICK):
            try:
                taken = self.inbox.take(1)
            except Exception:  # the queryable failing must not fail the tick: no new requests
                logger.exception("taking requests failed")
                break
            if not taken:
                break
            ((payload, reply),) = taken
            answer, planned = self._handle(payload, runner, now, wall_ns)
            if planned is not None:
                runner.plan = planned.plan
                commands.extend(planned.commands)
                for i, at in zip(planned.lands, planned.land_at_s, strict=True):
                    self._land_at[i] = at
                for i in planned.drones:  # a new motion replaces a pending landing
                    if i not in planned.lands:
                        self._land_at.pop(i, None)
                cache.clear()
            full = encode(answer)
            if runner.records is not None:
                runner.records.add(REQUEST_TOPIC, full, wall_ns, "Answer", answer.stamp_ns)
            reply(encode(answer.model_copy(update={"request": _light(answer.request)})))
            self.answers.append(answer)
            if self._planning:  # one planned request per tick: the next waits for the next
                break
        return commands

    def after_step(self, runner: Any, r: StepResult, wall_ns: int) -> None:
        """Publish the step's mode changes as events."""
        for e in r.events:
            self._seq += 1
            ev = Event(seq=self._seq, stamp_ns=wall_ns, sender=self.sender,
                       drone=self.ids[e.drone], old=e.old_name, new=e.new_name,
                       reason=e.reason[:1000])  # fmt: skip
            try:
                self.bus.publish(event_key(self.fleet), encode(ev))
            except BusError as exc:  # an event lost never fails the tick (the log has the mode)
                logger.warning("event not published: %s", exc)

    def close(self) -> None:
        self.inbox.undeclare()
        self._watch.undeclare()

    # -- requests ----------------------------------------------------------------------------

    def _now(self, runner: Any, t_s: float, states: StateBatch) -> Now:
        loop = runner.loop
        seen = np.all(np.isfinite(states.pos_m), axis=1)
        pos = np.where(seen[:, None], states.pos_m, loop.pos_m)
        p, v, a = references(loop.modes, t_s, runner.plan, pos)
        return Now(t_s, loop.modes, p, v, a, pos)

    def _handle(
        self, payload: bytes, runner: Any, now: Callable[[], Now], wall_ns: int
    ) -> tuple[Answer, Planned | None]:
        self._seq += 1
        try:
            req = decode(Request, payload)
        except MessageError as exc:
            bad = Request(seq=0, stamp_ns=0, request="connect")
            return self._answer(bad, False, f"malformed request: {exc}", wall_ns), None
        who = req.sender
        if req.request == "connect":
            return self._connect(req, wall_ns), None
        if who != self.operator:
            current = self.operator or "nobody"
            return self._answer(req, False, f"not the connected operator ({current} is): "
                                "connect first", wall_ns), None  # fmt: skip
        self._planning = True
        try:
            drones = self._drones(req)
            planned = self._plan(req, drones, runner, now())
        except RequestRefused as exc:
            self.console.line(f"request {req.request} refused: {exc}")
            return self._answer(req, False, str(exc), wall_ns), None
        except Exception as exc:  # a planning bug refuses the request, never fails the tick
            logger.exception("request %s could not be planned", req.request)
            text = f"{req.request} refused: could not be planned ({type(exc).__name__}: {exc})"
            self.console.line(f"request {text}")
            return self._answer(req, False, text, wall_ns), None
        note = f"; {planned.note}" if planned.note else ""
        self.console.line(
            f"request {req.request} {', '.join(self.ids[i] for i in drones)}: accepted, "
            f"{planned.duration_s:.1f} s{note}"
        )
        done = wall_ns + round(planned.duration_s * 1e9)
        return (
            self._answer(
                req,
                True,
                planned.note,
                wall_ns,
                drones,
                planned.duration_s,
                planned.time_scale,
                done,
            ),  # fmt: skip
            planned,
        )

    def _drones(self, req: Request) -> list[int]:
        if not req.drones:
            return list(range(len(self.ids)))
        out = []
        for d in req.drones:
            if d not in self.index:
                raise RequestRefused(f"unknown drone {d!r}: one of {', '.join(self.ids)}")
            if self.index[d] in out:
                raise RequestRefused(f"drone {d} named twice")
            out.append(self.index[d])
        return out

    def _plan(self, req: Request, drones: list[int], runner: Any, now: Now) -> Planned:
        plan, lim = runner.plan, self.limits
        if req.request == "stop":
            return plan_stop(plan, drones)
        if req.request == "takeoff":
            if req.height_m is None or req.duration_s is None:
                raise RequestRefused("takeoff needs height_m and duration_s")
            return plan_takeoff(plan, now, drones, req.height_m, req.duration_s, lim)
        if req.request == "go_to":
            if req.duration_s is None or len(req.targets_m) != len(drones):
                raise RequestRefused(
                    f"go_to needs duration_s and one target per drone ({len(drones)}), got "
                    f"{len(req.targets_m)}"
                )
            return plan_go_to(plan, now, drones, np.array(req.targets_m), req.duration_s, lim)
        if req.request == "land":
            return plan_land(plan, now, drones, req.duration_s or 2.0, lim)
        if req.request == "hold":
            return plan_hold(plan, now, drones)
        if req.request == "follow":
            traj = spline_reference(req, [self.ids[i] for i in drones])
            return plan_follow(plan, now, drones, traj, lim)
        raise RequestRefused(f"unknown request {req.request!r}")

    def _connect(self, req: Request, wall_ns: int) -> Answer:
        who = req.sender
        if not who:
            return self._answer(req, False, "connect needs a sender id", wall_ns)
        if self.operator is not None and self.operator != who:
            return self._answer(
                req, False,
                f"operator {self.operator} is connected: one operator at a time", wall_ns,
            )  # fmt: skip
        if who not in self._alive:  # without a token its loss could never be noticed
            return self._answer(
                req, False,
                f"no liveliness token {operator_alive_key(self.fleet, who)} seen yet: declare "
                "it before connecting", wall_ns,
            )  # fmt: skip
        self.operator = who
        self.lost_at_s = None  # a new operator takes over a holding fleet
        self.console.line(f"operator {who} connected")
        return self._answer(req, True, "", wall_ns)

    def _operator_lost(self, runner: Any, now: Now, wall_ns: int) -> list[ModeCommand]:
        lost = self.operator
        self.operator = None
        self.lost_at_s = now.t_s
        # drones already descending to land keep landing; the others hold
        keep = [i for i in range(len(self.ids)) if i not in self._land_at]
        planned = plan_hold(runner.plan, now, keep)
        runner.plan = planned.plan
        held = list(planned.drones)
        text = (
            f"operator {lost} lost: {len(held)} drone(s) hold, then land after "
            f"{self.operator_timeout_s:g} s unless an operator connects"
        )
        if self._land_at:
            text += f"; {len(self._land_at)} landing as asked"
        self.console.line(text)
        self._record_internal(runner, "hold", text, held, wall_ns)
        return []

    def _record_internal(
        self, runner: Any, kind: str, text: str, drones: list[int], wall_ns: int
    ) -> None:
        req = Request(seq=0, stamp_ns=wall_ns, request=kind, sender=self.sender)  # type: ignore[arg-type]
        answer = self._answer(req, True, text, wall_ns, drones)
        if runner.records is not None:
            runner.records.add(REQUEST_TOPIC, encode(answer), wall_ns, "Answer", wall_ns)
        self.answers.append(answer)

    def _answer(
        self, req: Request, ok: bool, reason: str, wall_ns: int, drones: Sequence[int] = (),
        duration_s: float = 0.0, scale: float = 1.0, done_ns: int = 0,
    ) -> Answer:  # fmt: skip
        return Answer(
            seq=self._seq, stamp_ns=wall_ns, sender=self.sender, request=req, accepted=ok,
            reason=reason[:1000], operator=self.operator or "",
            drones=tuple(self.ids[i] for i in drones), duration_s=float(duration_s),
            time_scale=float(scale), done_ns=int(done_ns),
        )  # fmt: skip


def _light(req: Request) -> Request:
    """The request as echoed in the reply: without its trajectory (it may be large)."""
    return req.model_copy(update={"trajectory": ()}) if req.trajectory else req


__all__ = ["MODES", "OPERATOR_TIMEOUT_S", "REQUEST_TOPIC", "RequestServer", "spline_reference"]
