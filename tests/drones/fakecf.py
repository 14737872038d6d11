"""A fake Crazyflie below cflib: a CRTP link driver and a firmware that answers like one.

cflib's own ``Crazyflie`` (its connection sequence, TOC fetchers, ``Log`` blocks, ``Commander``,
``Supervisor``, ``Localization``, callbacks and link-error handling) runs unchanged on top of
:class:`FakeLinkDriver`, a subclass of cflib's ``CRTPDriver`` registered in
``cflib.crtp.CLASSES`` (the list ``get_link_driver`` walks; ``init_drivers`` fills it) for the
URI scheme ``fakecf://``. Each URI is served by one :class:`FakeFirmware`, which answers what
cflib 0.1.34 asks while it connects (read from its source):

    LINKCTRL source    -> "Bitcraze Crazyflie" (then cflib asks the protocol version)
    PLATFORM version   -> protocol 12 (supervisor port; TOC and log blocks in their V2 form)
    LOG reset, TOC     -> the variables of LOG_TOC (floats); create/append/start/stop blocks,
                          then log data packets at each started block's period
    MEM count          -> 0 memories
    PARAM TOC          -> 0 parameters (cflib then calls ``connected``)
    LINKCTRL echo      -> echoed (cflib's latency pings)

Everything else is recorded with its arrival time: RPYT setpoints (port 3), high-level
commands (port 8), arming requests (supervisor port 9), external poses (port 6). A firmware
can go off the air (:meth:`FakeFirmware.go_silent`: it answers nothing; with ``report=True``
the driver calls cflib's link-error callback as the radio driver does after too many lost
packets) and come back (:meth:`FakeFirmware.come_back`).
"""

from __future__ import annotations

import queue
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import cflib.crtp
from cflib.crtp.crtpdriver import CRTPDriver
from cflib.crtp.crtpstack import CRTPPacket, CRTPPort
from cflib.crtp.exceptions import WrongUriType

SCHEME = "fakecf://"
PROTOCOL_VERSION = 12
FLOAT = 0x07  # LogTocElement type id of float

LOG_TOC = [
    ("pm", "vbat"),
    ("stateEstimate", "x"),
    ("stateEstimate", "y"),
    ("stateEstimate", "z"),
    ("stateEstimate", "vx"),
    ("stateEstimate", "vy"),
    ("stateEstimate", "vz"),
    ("stabilizer", "yaw"),
]
LOG_NAMES = [f"{g}.{n}" for g, n in LOG_TOC]

# the commands cflib sends (cflib/crazyflie/log.py, toc.py, mem, supervisor, localization)
LOG_TOC_ITEM_V2, LOG_TOC_INFO_V2 = 2, 3
LOG_DELETE, LOG_START, LOG_STOP, LOG_RESET, LOG_CREATE_V2, LOG_APPEND_V2 = 2, 3, 4, 5, 6, 7
MEM_INFO_NBR = 1
SUPERVISOR_ARM = 1
EXT_POSE = 8


def _reply(port: int, channel: int, data: bytes) -> CRTPPacket:
    pk = CRTPPacket()
    pk.set_header(port, channel)
    pk.data = data
    return pk


@dataclass
class _Block:
    ids: list[int]
    period_s: float = 0.0
    next_s: float = 0.0
    started: bool = False


@dataclass
class FakeFirmware:
    """One fake Crazyflie. ``values``: the log variables' values (``pm.vbat`` ...), which
    ``on_packet`` (called with every packet the station sends) may change."""

    uri: str
    values: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LOG_NAMES, 0.0))
    on_packet: Callable[[int, int, bytes], None] | None = None
    received: list[tuple[float, int, int, bytes]] = field(default_factory=list)
    connects: int = 0
    _blocks: dict[int, _Block] = field(default_factory=dict)
    _on_air: bool = True
    _report_loss: bool = False
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.values.setdefault("pm.vbat", 3.9)

    # -- what the test sees --------------------------------------------------------------------

    def packets(self, port: int, channel: int | None = None) -> list[tuple[float, bytes]]:
        """(monotonic time, payload) of every received packet on ``port`` (and ``channel``)."""
        with self._lock:
            return [
                (t, d)
                for t, p, c, d in self.received
                if p == port and (channel is None or c == channel)
            ]

    def setpoints(self) -> list[tuple[float, bytes]]:
        """The RPYT setpoints (commander port 3, channel 0): 14-byte payloads."""
        return self.packets(CRTPPort.COMMANDER, 0)

    def arming_requests(self) -> list[tuple[float, bool]]:
        return [
            (t, bool(d[1]))
            for t, d in self.packets(CRTPPort.SUPERVISOR, 1)
            if d and d[0] == SUPERVISOR_ARM
        ]

    def extposes(self) -> list[tuple[float, tuple[float, ...]]]:
        """(time, (x, y, z, qx, qy, qz, qw)) of every external pose."""
        return [
            (t, struct.unpack("<7f", d[1:]))
            for t, d in self.packets(CRTPPort.LOCALIZATION, 1)
            if d and d[0] == EXT_POSE
        ]

    def extpos(self) -> list[tuple[float, tuple[float, ...]]]:
        """(time, (x, y, z)) of every external position (localization port, channel 0)."""
        return [(t, struct.unpack("<3f", d)) for t, d in self.packets(CRTPPort.LOCALIZATION, 0)]

    def go_silent(self, report: bool = True) -> None:
        """Off the air: no packet reaches it, nothing answers (``report``: cflib is told)."""
        with self._lock:
            self._on_air = False
            self._report_loss = report

    def come_back(self) -> None:
        """Back on the air (the link must be opened again, as after a real loss)."""
        with self._lock:
            self._on_air = True
            self._report_loss = False
            self._blocks.clear()

    @property
    def on_air(self) -> bool:
        with self._lock:
            return self._on_air

    # -- the protocol --------------------------------------------------------------------------

    def handle(self, pk: CRTPPacket, now_s: float) -> list[CRTPPacket]:
        """One packet from cflib -> the packets the firmware answers with."""
        port, ch, data = pk.port, pk.channel, bytes(pk.data)
        with self._lock:
            if not self._on_air:
                return []
            self.received.append((now_s, port, ch, data))
        if self.on_packet is not None:
            self.on_packet(port, ch, data)
        if port == CRTPPort.LINKCTRL:
            if ch == 1:  # source: the magic string says "protocol versioning supported"
                return [_reply(port, ch, b"Bitcraze Crazyflie".ljust(30, b"\0"))]
            if ch == 0:  # echo (cflib's latency ping)
                return [_reply(port, ch, data)]
            return []
        if port == CRTPPort.PLATFORM and ch == 1 and data[:1] == b"\0":
            self.connects += 1
            return [_reply(port, ch, bytes([0, PROTOCOL_VERSION]))]
        if port == CRTPPort.LOGGING:
            return self._log(ch, data, now_s)
        if port == CRTPPort.MEM and ch == 0 and data[:1] == bytes([MEM_INFO_NBR]):
            return [_reply(port, ch, bytes([MEM_INFO_NBR, 0]))]
        if port == CRTPPort.PARAM and ch == 0 and data[:1] == bytes([LOG_TOC_INFO_V2]):
            return [_reply(port, ch, bytes([LOG_TOC_INFO_V2]) + struct.pack("<HI", 0, 0x5A5A))]
        return []

    def _log(self, ch: int, data: bytes, now_s: float) -> list[CRTPPacket]:
        port = CRTPPort.LOGGING
        cmd = data[0]
        if ch == 0 and cmd == LOG_TOC_INFO_V2:
            crc = zlib.crc32(",".join(LOG_NAMES).encode())
            return [_reply(port, 0, bytes([cmd]) + struct.pack("<HI", len(LOG_TOC), crc))]
        if ch == 0 and cmd == LOG_TOC_ITEM_V2:
            index = data[1] | data[2] << 8
            group, name = LOG_TOC[index]
            item = bytes([FLOAT]) + group.encode() + b"\0" + name.encode() + b"\0"
            return [_reply(port, 0, data[:3] + item)]
        if ch != 1:
            return []
        if cmd == LOG_RESET:
            with self._lock:
                self._blocks.clear()
            return [_reply(port, 1, bytes([cmd, 0, 0]))]
        block_id = data[1]
        with self._lock:
            if cmd in (LOG_CREATE_V2, LOG_APPEND_V2):
                block = self._blocks.setdefault(block_id, _Block([]))
                items = data[2:]
                for k in range(0, len(items) - 2, 3):  # (storage/fetch type, id lo, id hi)
                    block.ids.append(items[k + 1] | items[k + 2] << 8)
            elif cmd == LOG_START and block_id in self._blocks:
                b = self._blocks[block_id]
                b.period_s, b.next_s, b.started = data[2] * 0.01, now_s, True
            elif cmd == LOG_STOP and block_id in self._blocks:
                self._blocks[block_id].started = False
            elif cmd == LOG_DELETE:
                self._blocks.pop(block_id, None)
        return [_reply(port, 1, bytes([cmd, block_id, 0]))]

    def due_log_data(self, now_s: float) -> tuple[list[CRTPPacket], float]:
        """Log data packets due by ``now_s``, and the time the next one is due."""
        out = []
        next_s = now_s + 0.05
        with self._lock:
            if not self._on_air:
                return [], next_s
            values = [self.values.get(n, 0.0) for n in LOG_NAMES]
            for block_id, b in self._blocks.items():
                if not b.started or b.period_s <= 0.0:
                    continue
                if b.next_s <= now_s:
                    ms = int(now_s * 1000) & 0xFFFFFF
                    payload = bytes([block_id]) + ms.to_bytes(3, "little")
                    payload += b"".join(struct.pack("<f", values[i]) for i in b.ids)
                    out.append(_reply(CRTPPort.LOGGING, 2, payload))
                    b.next_s = max(b.next_s + b.period_s, now_s)
                next_s = min(next_s, b.next_s)
        return out, next_s

    def loss_to_report(self) -> bool:
        with self._lock:
            report, self._report_loss = self._report_loss, False
            return report


class FakeLinkDriver(CRTPDriver):  # type: ignore[misc]
    """cflib link driver for ``fakecf://`` URIs, served by registered FakeFirmware objects."""

    firmwares: dict[str, FakeFirmware] = {}

    def __init__(self) -> None:
        super().__init__()
        self.needs_resending = False  # a lossless link: cflib's resend timers stay off
        self.fw: FakeFirmware | None = None
        self._rx: queue.Queue[CRTPPacket] = queue.Queue()
        self._error_cb: Callable[[str], None] | None = None
        self._closed = False

    def connect(self, uri: str, radio_link_statistics_callback, link_error_callback) -> None:
        if not uri.startswith(SCHEME):
            raise WrongUriType("not a fakecf:// URI")
        fw = self.firmwares.get(uri)
        if fw is None:
            raise WrongUriType(f"no fake Crazyflie registered at {uri}")
        self.fw = fw
        self._error_cb = link_error_callback

    def send_packet(self, pk: CRTPPacket) -> None:
        if self._closed or self.fw is None:
            return
        for reply in self.fw.handle(pk, time.monotonic()):
            self._rx.put(reply)

    def receive_packet(self, wait: float = 0) -> CRTPPacket | None:
        if self.fw is None or self._closed:
            return None
        if self.fw.loss_to_report() and self._error_cb is not None:
            self._error_cb("Too many packets lost!")  # what cflib's radio driver says
            return None
        end = time.monotonic() + (3600.0 if wait < 0 else wait)
        while True:
            now = time.monotonic()
            data, next_s = self.fw.due_log_data(now)
            for pk in data:
                self._rx.put(pk)
            try:
                return self._rx.get(timeout=max(0.0, min(end, next_s) - now))
            except queue.Empty:
                if time.monotonic() >= end:
                    return None
            if self.fw.loss_to_report() and self._error_cb is not None:
                self._error_cb("Too many packets lost!")
                return None

    def get_status(self) -> str:
        return "fake link"

    def get_name(self) -> str:
        return "fakecf"

    def scan_interface(self, address=None) -> list:
        return []

    def close(self) -> None:
        self._closed = True


def register(fw: FakeFirmware) -> FakeFirmware:
    """Serve ``fw.uri`` with ``fw`` (and make cflib find the driver, first in its list)."""
    from drones.cflib_link import init_drivers_once

    init_drivers_once()  # the real drivers, once per process, as the worker does
    if FakeLinkDriver not in cflib.crtp.CLASSES:
        cflib.crtp.CLASSES.insert(0, FakeLinkDriver)
    FakeLinkDriver.firmwares[fw.uri] = fw
    return fw


def unregister(fw: FakeFirmware) -> None:
    FakeLinkDriver.firmwares.pop(fw.uri, None)
