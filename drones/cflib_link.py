"""The real cflib link to one Crazyflie: connection with a timeout, on-board logging.

cflib's own callbacks (connection, link lost, log blocks) run on cflib's threads: they only
store values under a lock; the radio worker (``drones.radio``) reads them each period.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

from station.errors import StationError

logger = logging.getLogger(__name__)


class LinkError(StationError):
    """A Crazyflie link could not be opened (timeout, no radio, no answer)."""


_drivers_lock = threading.Lock()
_drivers_ready = False


def init_drivers_once() -> None:
    """``cflib.crtp.init_drivers()`` exactly once per process (it appends drivers per call)."""
    global _drivers_ready
    with _drivers_lock:
        if not _drivers_ready:
            import cflib.crtp

            cflib.crtp.init_drivers()
            _drivers_ready = True


Link = Literal["connecting", "up", "lost", "closed"]


class CrazyflieConnection:
    """One cflib ``Crazyflie`` link with a connection timeout and on-board logging.

    cflib callbacks run on cflib threads: they only store values (battery, estimate, link
    state) under a lock; the worker loop reads them.

    Parameters
    ----------
    uri : cflib link URI, e.g. ``radio://0/80/2M/E7E7E7E7E7``.
    log_estimate : also log the on-board state estimate (pose_source ``onboard``).
    crazyflie_factory : builds the ``Crazyflie`` object (tests may pass a fake).
    """

    def __init__(
        self,
        uri: str,
        *,
        log_estimate: bool = False,
        crazyflie_factory: Callable[[], Any] | None = None,
    ) -> None:
        self.uri = uri
        self.log_estimate = log_estimate
        self._factory = crazyflie_factory
        self._lock = threading.Lock()
        self.cf: Any = None
        self.link: Link = "closed"
        self.detail = ""
        self.battery_v: float | None = None
        self._pose: tuple[float, float, float, float] | None = None  # x, y, z (m), yaw (deg)
        self._vel: tuple[float, float, float] | None = None
        self._estimate_seq = 0
        self._estimate_taken = 0
        self.last_rx_ns: int | None = None
        """Monotonic time of the last packet from the drone (cflib's latency pings echo at
        10 Hz): when cflib reports a loss, the link was last known to work then."""

    def open(self, timeout_s: float) -> None:
        """Connect and start logging; raises LinkError after ``timeout_s`` without success.

        cflib's ``open_link`` has no timeout and can block forever against a silent link, so
        the link is opened from a helper thread and abandoned (closed) on timeout.
        """
        with self._lock:
            old, self.cf = self.cf, None
        if old is not None:  # a reconnect: the lost link's Crazyflie is closed first
            try:
                old.close_link()
            except Exception:
                logger.debug("close_link of the lost link raised", exc_info=True)
        if self._factory is None:
            init_drivers_once()
            from cflib.crazyflie import Crazyflie

            cf = Crazyflie(rw_cache=None)
        else:
            cf = self._factory()
        done = threading.Event()
        failure: list[str] = []
        with self._lock:
            self.cf = cf
            self.link = "connecting"
            self.detail = f"connecting to {self.uri}"

        def connected(uri: str) -> None:
            done.set()

        def failed(uri: str, msg: str) -> None:
            # cflib appends a traceback to some messages: the first line says what failed
            failure.append(str(msg).strip().splitlines()[0] if str(msg).strip() else "failed")
            done.set()

        def lost(uri: str, msg: str) -> None:
            with self._lock:
                self.link = "lost"
                self.detail = f"link lost: {msg}"

        def received(pk: Any) -> None:
            self.last_rx_ns = time.monotonic_ns()

        cf.packet_received.add_callback(received)
        cf.connected.add_callback(connected)
        cf.connection_failed.add_callback(failed)
        cf.connection_lost.add_callback(lost)
        opener = threading.Thread(
            target=lambda: cf.open_link(self.uri), name=f"cflib-open {self.uri}", daemon=True
        )
        opener.start()
        if not done.wait(timeout_s) or failure:
            why = failure[0] if failure else f"no answer within {timeout_s:g} s"
            with self._lock:
                self.link = "lost"
                self.detail = f"cannot connect to {self.uri}: {why}"
            try:
                cf.close_link()
            except Exception:  # closing a half-open link may fail: the reason is the timeout
                logger.debug("close_link after a failed open raised", exc_info=True)
            raise LinkError(f"cannot connect to {self.uri}: {why}")
        self._start_logging(cf)
        with self._lock:
            self.link = "up"
            self.detail = ""

    def _start_logging(self, cf: Any) -> None:
        from cflib.crazyflie.log import LogConfig

        battery = LogConfig(name="battery", period_in_ms=500)
        battery.add_variable("pm.vbat", "float")
        battery.data_received_cb.add_callback(self._on_battery)
        configs = [battery]
        if self.log_estimate:
            # A log packet carries at most 26 bytes: 7 floats need two blocks.
            pose = LogConfig(name="pose", period_in_ms=10)
            for var in ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "stabilizer.yaw"):
                pose.add_variable(var, "float")
            pose.data_received_cb.add_callback(self._on_pose)
            vel = LogConfig(name="vel", period_in_ms=10)
            for var in ("stateEstimate.vx", "stateEstimate.vy", "stateEstimate.vz"):
                vel.add_variable(var, "float")
            vel.data_received_cb.add_callback(self._on_vel)
            configs += [pose, vel]
        for conf in configs:
            cf.log.add_config(conf)
            conf.start()

    def _on_battery(self, timestamp: int, data: dict[str, float], conf: Any) -> None:
        with self._lock:
            self.battery_v = float(data["pm.vbat"])

    def _on_pose(self, timestamp: int, data: dict[str, float], conf: Any) -> None:
        with self._lock:
            self._pose = (
                float(data["stateEstimate.x"]),
                float(data["stateEstimate.y"]),
                float(data["stateEstimate.z"]),
                float(data["stabilizer.yaw"]),
            )
            self._estimate_seq += 1

    def _on_vel(self, timestamp: int, data: dict[str, float], conf: Any) -> None:
        with self._lock:
            self._vel = (
                float(data["stateEstimate.vx"]),
                float(data["stateEstimate.vy"]),
                float(data["stateEstimate.vz"]),
            )

    def take_estimate(
        self,
    ) -> tuple[tuple[float, float, float], tuple[float, float, float], float] | None:
        """The on-board estimate (pos_m, vel_mps, yaw_rad) if a new pose arrived since last call.

        ``stabilizer.yaw`` is in degrees and not inverted (only pitch is, in the legacy frame).
        """
        with self._lock:
            if self._pose is None or self._estimate_seq == self._estimate_taken:
                return None
            self._estimate_taken = self._estimate_seq
            x, y, z, yaw_deg = self._pose
            vel = self._vel if self._vel is not None else (0.0, 0.0, 0.0)
        return (x, y, z), vel, math.radians(yaw_deg)

    def snapshot(self) -> tuple[Link, float | None, str]:
        """(link, battery_v, detail) now."""
        with self._lock:
            return self.link, self.battery_v, self.detail

    def __enter__(self) -> CrazyflieConnection:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the link (idempotent)."""
        with self._lock:
            cf, self.cf = self.cf, None
            self.link = "closed"
            self.detail = "closed by the worker"
        if cf is not None:
            try:
                cf.close_link()
            except Exception:
                logger.warning("%s: close_link failed", self.uri, exc_info=True)
