"""The pub/sub seam: a small ``Bus`` protocol, a Zenoh adapter and an in-process one.

Payloads are opaque bytes here (``station.messages`` encodes and decodes them); the bus never
decodes, so a malformed payload can only fail in the consumer, and a consumer's exception never
reaches Zenoh's threads (it is logged and counted in ``callback_errors``).

    Bus (protocol)
    ├── ZenohBus    one Zenoh session; a context manager that always closes it
    └── MemoryBus   synchronous, in-process, same key-expression semantics (for unit tests)

Topology used by the station: the station's session is a Zenoh *router* listening on
``tcp/127.0.0.1:<port>``; each drone worker process connects to it as a *client*. Plain peers
do not forward for each other, so the router is what lets two workers hear each other.
Multicast and gossip scouting are always off: nothing leaves the configured endpoints.

Congestion control: every publisher uses ``CongestionControl.BLOCK``. ``DROP`` (Zenoh's default)
silently discards messages when a transmission queue is full, and a silently lost setpoint or
command is worse than a late one. Blocking is bounded: at our rates (a few hundred bytes at
10-100 Hz per key) the queue only fills if a peer stops reading, and such a peer is dropped
when its lease expires (``lease_ms``, 1 s by default) or after Zenoh's ``wait_before_close``
(5 s), whichever comes first.

Sizes: a received payload over ``station.messages.MAX_PAYLOAD_BYTES`` never reaches a callback
or a ``Latest``: it is dropped and counted per key (``oversized``); the transport itself drops
any message over ``MAX_MESSAGE_BYTES`` before reassembling it (Zenoh's
``transport/link/rx/max_message_size``), so no peer can make a session buffer megabytes.

Logging: Zenoh's own log output goes to stdout, but only once
``zenoh.init_log_from_env_or(level)`` has been called; this module never calls it.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Iterable
from typing import Any, Protocol, Self

import zenoh

from station.config import ZenohSettings
from station.errors import StationError
from station.io.security import SessionSecurity, zenoh_config_dict
from station.messages import MAX_PAYLOAD_BYTES

logger = logging.getLogger(__name__)

SampleCallback = Callable[[str, bytes], None]
LivelinessCallback = Callable[[str, bool], None]


class BusError(StationError):
    """A bus operation failed: session could not open, bad key expression, bus closed."""


MAX_COUNTED_KEYS = 1000
"""Distinct keys counted one by one in ``oversized``; further ones are summed under '*'."""


# --- settings (the model lives in station.config: a fleet file loads without zenoh) -----------


def zenoh_config(settings: ZenohSettings, security: SessionSecurity | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings`` (multicast and gossip scouting off)."""
    return zenoh.Config.from_json5(json.dumps(zenoh_config_dict(settings, security)))


# --- handles ----------------------------------------------------------------------------------


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Latest:
    """Newest payload per concrete key since the last ``take()``; filled by a subscription.

    The subscription callback only stores bytes in a dict under a lock, never blocks.
    ``take()`` never blocks either (beyond that lock).

    With ``accept``, a payload it refuses never replaces the newest accepted one of its key:
    it is kept apart for ``take_rejected()`` (so that it can be counted). Without that, junk
    published on a key faster than the valid messages would hide them, and the drone behind
    the key would look stale. ``accept`` runs on the subscriber's thread: keep it cheap.
    """

    def __init__(self, accept: Callable[[str, bytes], bool] | None = None) -> None:
        self._lock = threading.Lock()
        self._latest: dict[str, bytes] = {}
        self._rejected: dict[str, bytes] = {}
        self._accept = accept
        self._undeclare: Callable[[], None] | None = None
        self.received = 0  # payloads stored since creation (superseded ones included)

    def _put(self, key: str, payload: bytes) -> None:
        ok = self._accept is None or self._accept(key, payload)
        with self._lock:
            if ok:
                self._latest[key] = payload
            else:
                self._rejected[key] = payload
            self.received += 1

    def take_rejected(self) -> dict[str, bytes]:
        """Return ``{key: newest refused payload}`` since the last call, and forget them."""
        with self._lock:
            rejected, self._rejected = self._rejected, {}
        return rejected

    def take(self) -> dict[str, bytes]:
        """Return ``{key: newest payload}`` received since the last call, and forget them."""
        with self._lock:
            latest, self._latest = self._latest, {}
        return latest

    def undeclare(self) -> None:
        if self._undeclare is not None:
            self._undeclare()
            self._undeclare = None


class _CallbackHandle:
    def __init__(self, undeclare: Callable[[], None]) -> None:
        self._undeclare: Callable[[], None] | None = undeclare

    def undeclare(self) -> None:
        if self._undeclare is not None:
            self._undeclare()
            self._undeclare = None


class Bus(Protocol):
    """Publish bytes on a key; receive them by key expression; liveliness tokens."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def prepare(self, keys: Iterable[str]) -> None:
        """Make ready to publish on ``keys`` now (a worker does at start-up, not in flight)."""
        ...

    def has_subscribers(self, key: str) -> bool:
        """Whether a subscription anywhere matches ``key`` now (work for nobody is skipped)."""
        ...

    def subscribe_latest(
        self, key_expr: str, accept: Callable[[str, bytes], bool] | None = None
    ) -> Latest: ...

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle: ...

    def declare_token(self, key: str) -> Handle: ...

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle: ...

    def alive_tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens alive now that match ``key_expr`` (a query)."""
        ...

    def close(self) -> None: ...


class _Guard:
    """Runs user callbacks so that an exception is logged and counted, never propagated."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.errors = 0

    def call(self, what: str, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:
            with self._lock:
                self.errors += 1
                n = self.errors
            if n & (n - 1) == 0:  # 1, 2, 4, 8...: visible, but a flood cannot flood the log
                logger.exception("bus callback for %s failed (%d failures so far)", what, n)


def _check_key(key: str) -> str:
    if not isinstance(key, str) or "*" in key:
        raise BusError(f"publish/token key must be a concrete key without wildcards: {key!r}")
    _key_expr(key)
    return key


def _key_expr(key_expr: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(key_expr)
    except (zenoh.ZError, TypeError) as exc:
        raise BusError(f"invalid key expression {key_expr!r}: {exc}") from None


# --- Zenoh ------------------------------------------------------------------------------------


class _Oversized:
    """Payloads dropped for their size, per key (a bounded table: keys come from the network)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}

    def drop(self, key: str, size: int) -> None:
        with self._lock:
            if key not in self._counts and len(self._counts) >= MAX_COUNTED_KEYS:
                key = "*"
            n = self._counts[key] = self._counts.get(key, 0) + 1
        if n & (n - 1) == 0:  # 1, 2, 4, 8...: visible, but a flood cannot flood the log
            logger.warning(
                "dropped a %d-byte payload on %s (over %d bytes; %d so far on this key)",
                size, key, MAX_PAYLOAD_BYTES, n,
            )  # fmt: skip

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class _BusBase:
    """What both adapters share: a context manager that closes, the callback error count and
    the count of payloads dropped for their size."""

    _guard: _Guard
    _oversized: _Oversized

    @property
    def callback_errors(self) -> int:
        """How many subscriber/liveliness callbacks raised (each was logged)."""
        return self._guard.errors

    @property
    def oversized(self) -> dict[str, int]:
        """``{key: payloads dropped}`` for payloads over ``MAX_PAYLOAD_BYTES`` received."""
        return self._oversized.counts()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        raise NotImplementedError


class ZenohBus(_BusBase):
    """A ``Bus`` over one Zenoh session. Use as a context manager; ``close()`` is idempotent.

    Raises ``BusError`` if the session cannot be opened (e.g. a client finds no router within
    ``connect_timeout_ms``, or the router refused its credentials: Zenoh reports both alike).

    ``security``: see ``zenoh_config_dict``.
    """

    def __init__(self, settings: ZenohSettings, security: SessionSecurity | None = None) -> None:
        self.settings = settings
        self.security = security
        try:
            self._session = zenoh.open(zenoh_config(settings, security))
        except zenoh.ZError as exc:
            who = f" as user {security.user!r}" if security is not None else ""
            hint = (
                " (or the router refused the credentials)"
                if security is not None and settings.mode != "router"
                else ""
            )
            raise BusError(
                f"cannot open Zenoh {settings.mode} session{who} "
                f"(listen={settings.listen}, connect={settings.connect}): {exc}{hint}"
            ) from None
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._declared: list[Any] = []
        self._guard = _Guard()
        self._oversized = _Oversized()
        self._closed = False

    def _alive(self) -> zenoh.Session:
        if self._closed:
            raise BusError("the bus is closed")
        return self._session

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key`` through a publisher declared once per key (BLOCK)."""
        pub = self._publisher(key)
        try:
            pub.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"publish on {key!r} failed: {exc}") from None

    def prepare(self, keys: Iterable[str]) -> None:
        """Declare the publishers of ``keys`` now. Declaring one costs this session, the router
        and every session whose subscription matches it (~0.4 ms in this process alone): a
        simulator of 1,000 drones that declared its Status keys at their first message did
        most of them in the 0.2 s of its fleet's take-off."""
        for key in keys:
            self._publisher(key)

    def has_subscribers(self, key: str) -> bool:
        """Zenoh's matching status of this key's publisher: a subscriber anywhere in the
        routed network (its declaration reached this session) matches ``key``."""
        try:
            return bool(self._publisher(key).matching_status.matching)
        except zenoh.ZError as exc:
            raise BusError(f"matching status of {key!r} failed: {exc}") from None

    def _publisher(self, key: str) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    session = self._alive()
                    try:
                        pub = session.declare_publisher(
                            _check_key(key),
                            encoding=zenoh.Encoding.APPLICATION_JSON,
                            congestion_control=zenoh.CongestionControl.BLOCK,
                        )
                    except zenoh.ZError as exc:
                        raise BusError(f"declaring a publisher on {key!r} failed: {exc}") from None
                    self._publishers[key] = pub
        return pub

    def subscribe_latest(
        self, key_expr: str, accept: Callable[[str, bytes], bool] | None = None
    ) -> Latest:
        """Keep the newest payload per concrete key matching ``key_expr`` (see ``Latest``)."""
        latest = Latest(accept)  # exists before declare: the callback may fire before it returns
        put = latest._put
        put_kind = zenoh.SampleKind.PUT
        oversized = self._oversized

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == put_kind:
                size = len(sample.payload)
                if size > MAX_PAYLOAD_BYTES:
                    oversized.drop(str(sample.key_expr), size)
                    return
                put(str(sample.key_expr), sample.payload.to_bytes())

        sub = self._declare(lambda s: s.declare_subscriber(_key_expr(key_expr), on_sample))
        latest._undeclare = sub.undeclare
        return latest

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        """Call ``callback(key, payload)`` on Zenoh's thread for each sample; must not block."""
        guard = self._guard
        put_kind = zenoh.SampleKind.PUT
        oversized = self._oversized

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == put_kind:
                size = len(sample.payload)
                if size > MAX_PAYLOAD_BYTES:
                    oversized.drop(str(sample.key_expr), size)
                    return
                guard.call(key_expr, callback, str(sample.key_expr), sample.payload.to_bytes())

        sub = self._declare(lambda s: s.declare_subscriber(_key_expr(key_expr), on_sample))
        return _CallbackHandle(sub.undeclare)

    def declare_token(self, key: str) -> Handle:
        """Declare a liveliness token; it vanishes on ``undeclare()``, close, crash or freeze."""
        token = self._declare(lambda s: s.liveliness().declare_token(_check_key(key)))
        return _CallbackHandle(token.undeclare)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        """Call ``callback(key, alive)`` per token appearing/disappearing, existing ones too."""
        guard = self._guard
        put_kind = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            guard.call(key_expr, callback, str(sample.key_expr), sample.kind == put_kind)

        sub = self._declare(
            lambda s: s.liveliness().declare_subscriber(
                _key_expr(key_expr), on_sample, history=True
            )
        )
        return _CallbackHandle(sub.undeclare)

    def alive_tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens alive now matching ``key_expr`` (Zenoh's query:
        it ends when every router and peer has answered, at most ``timeout_s``)."""
        replies = self._alive().liveliness().get(_key_expr(key_expr), timeout=timeout_s)
        keys = set()
        for reply in replies:
            if reply.ok is not None:
                keys.add(str(reply.ok.key_expr))
        return sorted(keys)

    def declare_queryable(self, key: str) -> QueryInbox:
        """Answer Zenoh gets on ``key`` (``QueryInbox.take`` them, e.g. once per tick)."""
        inbox = QueryInbox(key)
        inbox._queryable = self._declare(lambda s: s.declare_queryable(_check_key(key)))
        return inbox

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """A Zenoh get on ``key`` with ``payload``: the payloads of the replies (none when no
        queryable answered within ``timeout_s``, or the router's rules refused the get)."""
        try:
            replies = self._alive().get(_check_key(key), payload=payload, timeout=timeout_s)
            out = []
            for reply in replies:
                if reply.ok is not None:
                    out.append(reply.ok.payload.to_bytes())
                elif reply.err is not None:
                    out.append(reply.err.payload.to_bytes())
            return out
        except zenoh.ZError as exc:
            raise BusError(f"get on {key!r} failed: {exc}") from None

    def _declare(self, declare: Callable[[zenoh.Session], Any]) -> Any:
        with self._lock:
            session = self._alive()
            try:
                obj = declare(session)
            except zenoh.ZError as exc:
                raise BusError(str(exc)) from None
            self._declared.append(obj)  # keep a reference for the session's lifetime
            return obj

    def close(self) -> None:
        """Close the session: every publisher, subscriber and token goes with it."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._publishers.clear()
            self._declared.clear()
        self._session.close()


class QueryInbox:
    """The gets received on one key, waiting for an answer (``ZenohBus.declare_queryable``).

    ``take()`` never blocks; each item is (payload, reply): ``reply(bytes)`` answers the get
    and finalizes it (a get not answered ends at the querier's timeout).
    """

    def __init__(self, key: str) -> None:
        self.key = key
        self._queryable: Any = None

    def take(self, limit: int = 16) -> list[tuple[bytes, Callable[[bytes], None]]]:
        out: list[tuple[bytes, Callable[[bytes], None]]] = []
        while len(out) < limit and self._queryable is not None:
            q = self._queryable.try_recv()
            if q is None:
                break
            payload = q.payload.to_bytes() if q.payload is not None else b""
            out.append((payload, self._replier(q)))
        return out

    def _replier(self, q: Any) -> Callable[[bytes], None]:
        key = self.key

        def reply(answer: bytes) -> None:
            try:
                q.reply(key, answer)
            except zenoh.ZError as exc:
                logger.warning("reply on %s failed: %s", key, exc)
            finally:
                q.drop()

        return reply

    def undeclare(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None


# --- in-process -------------------------------------------------------------------------------


class MemoryBus(_BusBase):
    """An in-process ``Bus``: one instance is the whole network.

    Delivery is synchronous, on the publisher's thread, to every matching subscription (the
    publisher's own included, as in Zenoh). Key expressions follow Zenoh's rules exactly
    (matching is delegated to ``zenoh.KeyExpr``, which needs no session).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: dict[int, tuple[zenoh.KeyExpr, SampleCallback]] = {}
        self._watchers: dict[int, tuple[zenoh.KeyExpr, LivelinessCallback]] = {}
        self._tokens: dict[int, str] = {}
        self._next_id = 0
        self._guard = _Guard()
        self._oversized = _Oversized()
        self._closed = False
        self.published: dict[str, int] = {}  # messages published per key (for tests)
        self.prepared: list[str] = []  # keys given to prepare, in order (for tests)

    def _new_id(self) -> int:
        if self._closed:
            raise BusError("the bus is closed")
        self._next_id += 1
        return self._next_id

    def prepare(self, keys: Iterable[str]) -> None:
        for key in keys:
            _check_key(key)
            with self._lock:
                if self._closed:
                    raise BusError("the bus is closed")
                self.prepared.append(key)

    def publish(self, key: str, payload: bytes) -> None:
        _check_key(key)
        if not isinstance(payload, (bytes, bytearray, memoryview)):
            raise BusError(f"payload must be bytes, not {type(payload).__name__}")
        payload = bytes(payload)
        with self._lock:
            if self._closed:
                raise BusError("the bus is closed")
            self.published[key] = self.published.get(key, 0) + 1
            targets = [cb for ke, cb in self._subs.values() if ke.intersects(key)]
        for cb in targets:  # as ZenohBus: each receiving subscription drops and counts
            if len(payload) > MAX_PAYLOAD_BYTES:
                self._oversized.drop(key, len(payload))
                continue
            self._guard.call(key, cb, key, payload)

    def has_subscribers(self, key: str) -> bool:
        _check_key(key)
        with self._lock:
            return any(ke.intersects(key) for ke, _ in self._subs.values())

    def subscribe_latest(
        self, key_expr: str, accept: Callable[[str, bytes], bool] | None = None
    ) -> Latest:
        latest = Latest(accept)
        handle = self._add_sub(key_expr, latest._put)
        latest._undeclare = handle.undeclare
        return latest

    def subscribe(self, key_expr: str, callback: SampleCallback) -> Handle:
        return self._add_sub(key_expr, callback)

    def _add_sub(self, key_expr: str, callback: SampleCallback) -> Handle:
        ke = _key_expr(key_expr)
        with self._lock:
            sid = self._new_id()
            self._subs[sid] = (ke, callback)
        return _CallbackHandle(lambda: self._drop(self._subs, sid))

    def declare_token(self, key: str) -> Handle:
        _check_key(key)
        with self._lock:
            tid = self._new_id()
            already_alive = key in self._tokens.values()
            self._tokens[tid] = key
            watchers = [cb for ke, cb in self._watchers.values() if ke.intersects(key)]
            if already_alive:
                watchers = []  # Zenoh aggregates tokens per key: one alive event only
        for cb in watchers:
            self._guard.call(key, cb, key, True)
        return _CallbackHandle(lambda: self._undeclare_token(tid))

    def _undeclare_token(self, tid: int) -> None:
        with self._lock:
            key = self._tokens.pop(tid, None)
            if key is None or key in self._tokens.values():
                return  # another token on the same key keeps it alive, as in Zenoh
            watchers = [cb for ke, cb in self._watchers.values() if ke.intersects(key)]
        for cb in watchers:
            self._guard.call(key, cb, key, False)

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Handle:
        ke = _key_expr(key_expr)
        with self._lock:
            wid = self._new_id()
            self._watchers[wid] = (ke, callback)
            existing = sorted({k for k in self._tokens.values() if ke.intersects(k)})
        for key in existing:
            self._guard.call(key_expr, callback, key, True)
        return _CallbackHandle(lambda: self._drop(self._watchers, wid))

    def alive_tokens(self, key_expr: str, timeout_s: float = 1.0) -> list[str]:
        ke = _key_expr(key_expr)
        with self._lock:
            return sorted({k for k in self._tokens.values() if ke.intersects(k)})

    def _drop(self, table: dict[int, Any], entry_id: int) -> None:
        with self._lock:
            table.pop(entry_id, None)

    def close(self) -> None:
        """Undeclare everything; watchers are told that the remaining tokens died."""
        with self._lock:
            if self._closed:
                return
            tokens = list(self._tokens)
        for tid in tokens:
            self._undeclare_token(tid)
        with self._lock:
            self._closed = True
            self._subs.clear()
            self._watchers.clear()
