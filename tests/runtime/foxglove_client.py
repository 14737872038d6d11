"""A small Foxglove WebSocket client for tests (protocol ``foxglove.sdk.v1``, ``websockets``).

It runs its own asyncio loop on a thread: connects, collects ``serverInfo`` and the advertised
channels, subscribes to the topics asked for, and keeps every message data frame (opcode 1:
subscription id u32, log time u64, payload) with its arrival time. ``stall=True`` subscribes
and then never reads again: the client's receive queue (one frame) fills, the socket stops
being read, and the server must cope with a viewer that is stuck.
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    def __init__(self, url: str, topics: Callable[[str], bool] | None = None,
                 stall: bool = False) -> None:  # fmt: skip
        self.url = url
        self.want = topics or (lambda t: True)
        self.stall = stall
        self.cond = threading.Condition()
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[int, dict[str, Any]] = {}  # channel id -> advertised channel
        self.subscribed: dict[int, int] = {}  # subscription id -> channel id
        self.messages: list[tuple[float, str, int, bytes]] = []  # (t, topic, log_ns, payload)
        self.error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:  # seen by the test through wait()
            with self.cond:
                self.error = exc
                self.cond.notify_all()
        finally:
            self._loop.close()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        sock = None
        if self.stall:  # a tiny receive buffer: the kernel stops taking data soon
            host, port = self.url.removeprefix("ws://").rsplit(":", 1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            sock.connect((host, int(port)))
        async with websockets.connect(
            self.url, subprotocols=[SUBPROTOCOL], max_queue=1 if self.stall else 1024,
            open_timeout=10, sock=sock,
        ) as ws:  # fmt: skip
            reader = asyncio.create_task(self._read(ws))
            await self._stop.wait()
            reader.cancel()

    async def _read(self, ws: Any) -> None:
        next_sub = 0
        async for frame in ws:
            if isinstance(frame, bytes):
                if frame[0] == 1:
                    sub, log_ns = struct.unpack_from("<IQ", frame, 1)
                    ch = self.channels.get(self.subscribed.get(sub, -1), {})
                    with self.cond:
                        self.messages.append((time.monotonic(), ch.get("topic", "?"), log_ns,
                                              frame[13:]))  # fmt: skip
                        self.cond.notify_all()
                continue
            msg = json.loads(frame)
            if msg.get("op") == "serverInfo":
                with self.cond:
                    self.server_info = msg
                    self.cond.notify_all()
            elif msg.get("op") == "advertise":
                subs = []
                with self.cond:
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                        if self.want(ch["topic"]):
                            self.subscribed[next_sub] = ch["id"]
                            subs.append({"id": next_sub, "channelId": ch["id"]})
                            next_sub += 1
                    self.cond.notify_all()
                if subs:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                if self.stall:
                    await asyncio.Event().wait()  # never read again

    # -- for the test thread -------------------------------------------------------------------

    def topics(self) -> dict[str, dict[str, Any]]:
        with self.cond:
            return {ch["topic"]: ch for ch in self.channels.values()}

    def wait(self, predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
        with self.cond:
            ok = self.cond.wait_for(lambda: self.error is not None or predicate(), timeout_s)
            if self.error is not None:
                raise AssertionError(f"foxglove client failed: {self.error!r}")
            if not ok:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"{len(self.messages)} messages, "
                                     f"{len(self.channels)} channels")  # fmt: skip

    def received(self, topics: Iterable[str] | None = None) -> list[tuple[float, str, int, bytes]]:
        with self.cond:
            if topics is None:
                return list(self.messages)
            want = set(topics)
            return [m for m in self.messages if m[1] in want]

    def close(self) -> None:
        if self._stop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10.0)
