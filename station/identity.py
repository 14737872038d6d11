"""Who sent a message, and is it new: sender sessions, sequence numbers, freshness.

Every message carries ``sender`` (a random session id per process run, ``new_sender_id``) and
``seq`` (counting per sender). Used on both sides of the bus:

- ``SeqGuard``: per key, a message is new only with a higher ``seq`` than the last one from the
  same sender; a different sender (a restarted worker) starts its own count.
- ``freshness``: a stamp older than the stale limit or ahead of the receiver's clock by more
  than ``FUTURE_TOL_S`` is refused (sender and receiver share a clock: one machine, or hosts
  kept within that tolerance by NTP/PTP).
- ``StationFollower``: a worker obeys one station, the first whose setpoints arrive while its
  liveliness token is alive, until that token disappears; setpoints of any other sender are
  refused. A second station of the same fleet can therefore not steer or stop the drones.
- Shards (``station.runtime.shards``): a sharded station also declares
  ``swarm/<fleet>/@alive/shard/<shard>/<its id>`` (``shard_alive_key``); a worker of a sharded
  fleet follows only a station that holds its shard's token, and a second copy of a shard
  refuses to start while one holds it (two shards of one fleet are fine).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import TYPE_CHECKING

from station.errors import ConfigError
from station.messages import Setpoint, SetpointBatch, check_name, fleet_prefix
from station.netconfig import ZenohSettings, is_loopback_endpoint

if TYPE_CHECKING:
    from station.config import Fleet

FUTURE_TOL_S = 0.5
"""How far a stamp may lie ahead of the receiver's wall clock (s) before it is refused."""

MAX_KEYS = 100_000
"""Keys a ``SeqGuard`` remembers at most (a flood of new keys cannot grow it without bound)."""


class SeqGuard:
    """Per key, the last sender and its last ``seq`` (see the module docstring)."""

    def __init__(self, max_keys: int = MAX_KEYS) -> None:
        self._last: dict[str, tuple[str, int]] = {}
        self.max_keys = max_keys

    def check(self, key: str, sender: str, seq: int) -> str:
        """ "" and remember, when the message is new; else why it is not."""
        last = self._last.get(key)
        if last is not None and last[0] == sender and seq <= last[1]:
            what = "repeated" if seq == last[1] else "older"
            return f"{what} seq {seq} (last {last[1]} from sender {sender or '-'})"
        if last is None and len(self._last) >= self.max_keys:
            return f"too many keys ({self.max_keys})"
        self._last[key] = (sender, seq)
        return ""

    def is_old(self, key: str, sender: str, seq: int) -> bool:
        """True when ``check`` would refuse ``seq`` as repeated or older (remembers nothing;
        safe from another thread than the one calling ``check``)."""
        last = self._last.get(key)
        return last is not None and last[0] == sender and seq <= last[1]

    def forget(self, key: str) -> None:
        self._last.pop(key, None)


def freshness(
    stamp_ns: int, now_ns: int, max_age_s: float, future_tol_s: float = FUTURE_TOL_S
) -> str:
    """ "" when ``stamp_ns`` (wall clock) is neither too old nor too far ahead of ``now_ns``."""
    age_s = (now_ns - stamp_ns) / 1e9
    if age_s > max_age_s:
        return f"stamped {age_s:.3g} s ago (limit {max_age_s:g} s)"
    if -age_s > future_tol_s:
        return f"stamped {-age_s:.3g} s in the future (tolerance {future_tol_s:g} s)"
    return ""


def shard_alive_key(fleet: str, shard: str = "*", station: str = "*") -> str:
    """``swarm/<fleet>/@alive/shard/<shard>/<station id>`` (``"*"``: any shard, any station).

    Declared by the station of a shard next to its ``station_alive_key`` token; the station
    id is the last chunk in both, so ``StationFollower.on_token`` reads either.
    """
    if shard != "*":
        check_name(shard, "shard name")
    if station != "*" and not re.fullmatch(r"[0-9a-f]{1,32}", station):
        raise ValueError(f"a station id is 1-32 lowercase hex characters, got {station!r}")
    return f"{fleet_prefix(fleet)}/@alive/shard/{shard}/{station}"


def worker_shard(fleet: Fleet, drone_ids: Sequence[str]) -> str | None:
    """The shard owning every one of a worker's ``drone_ids`` (None: the fleet has no shards);
    ConfigError naming the file when they belong to several (a worker follows one shard)."""
    if not fleet.shards:
        return None
    owners = {d: fleet.shard_of(d) for d in drone_ids}
    found = sorted({s for s in owners.values() if s is not None})
    if len(found) != 1:
        raise ConfigError(
            f"{fleet.source_path or fleet.name}: shards: one worker's drones must belong to one "
            f"shard; {', '.join(f'{d} is in {s}' for d, s in owners.items())}"
        )
    return found[0]


def shard_client(fleet: Fleet, shard: str) -> ZenohSettings:
    """A worker's client session in a sharded fleet: its shard's router first, then the other
    shards' routers that listen on loopback (a worker outlives a killed shard in sight of the
    rest of the fleet; it still follows only its own shard's station)."""
    own = fleet.shard_zenoh(shard).client_of()
    others = [e for s in fleet.shards or {} if s != shard
              for e in fleet.shard_zenoh(s).listen if is_loopback_endpoint(e)]  # fmt: skip
    return own.model_copy(update={"connect": [*own.connect, *others]})


class StationFollower:
    """Which station a worker obeys (see the module docstring)."""

    def __init__(self) -> None:
        self.station: str | None = None
        """The station followed, None before the first setpoint or after it went away."""
        self.alive: set[str] = set()
        self.refused = 0

    def on_token(self, key: str, alive: bool) -> None:
        """A liveliness callback for ``station_alive_key(fleet)``: a station came or went."""
        station = key.rsplit("/", 1)[-1]
        if alive:
            self.alive.add(station)
            return
        self.alive.discard(station)
        if station == self.station:
            self.station = None  # gone: the next station to speak may be followed

    def accept(self, sp: Setpoint | SetpointBatch) -> str:
        """ "" when ``sp`` comes from the station followed (adopting one if none); else why not."""
        if self.station is None:
            if sp.sender not in self.alive:
                self.refused += 1
                return f"setpoint from {sp.sender or 'an anonymous sender'}, not a live station"
            self.station = sp.sender
            return ""
        if sp.sender != self.station:
            self.refused += 1
            return f"setpoint from station {sp.sender or '-'}: this worker follows {self.station}"
        return ""
