"""The clock seam: periodic work on absolute deadlines, with one stated catch-up policy.

Used by the station's 10 Hz loop and the radio worker::

    deadlines = Deadlines(period_ns)
    while not stop.is_set():
        work()
        missed = deadlines.advance()      # periods whose deadline passed during the work
        deadlines.sleep(stop)             # until the next deadline (or stop)

Deadlines lie on one grid, ``start_ns + k * period_ns`` (``time.monotonic_ns``): they never
drift with the time the work takes. Catch-up policy: **skip, never bunch**. When the work of
one period ends after the next deadline, that period is an overrun; every deadline already
past is skipped and the next one is the first in the future on the same grid. Late periods
are never run back to back to make up for lost time: the station would send stale setpoints
in a burst and the simulator would step the physics in a hurry; instead the next period
starts on time and covers the whole elapsed time.

The simulator process (``drones.simproc``) keeps the same grid with one difference: the
period after a late one starts at once (its physics steps to the wall clock), so a frame is
late rather than missing. Late twice in a row, it skips to the next deadline ahead like this
class; deadlines further back are never run in a burst.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class Deadlines:
    """Absolute periodic deadlines on a monotonic clock (see the module docstring).

    Parameters
    ----------
    period_ns : the period (ns), > 0.
    clock_ns : the monotonic clock (ns); tests pass a simulated one.
    sleep : waits a number of seconds when no stop event is given.
    start_ns : the first deadline (default: now); the first ``advance`` moves to the second.
    """

    def __init__(
        self,
        period_ns: int,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        start_ns: int | None = None,
    ) -> None:
        if period_ns <= 0:
            raise ValueError(f"Deadlines: period_ns must be > 0, got {period_ns}")
        self.period_ns = int(period_ns)
        self.clock_ns = clock_ns
        self._sleep = sleep
        self.start_ns = clock_ns() if start_ns is None else int(start_ns)
        self.next_ns = self.start_ns
        self.periods = 0
        """Periods completed (``advance`` calls)."""
        self.overruns = 0
        """Periods whose work ended after the next deadline."""
        self.skipped = 0
        """Deadlines skipped in all (an overrun skips at least one)."""

    def advance(self) -> int:
        """End the current period: move to the next deadline in the future.

        Returns the number of deadlines skipped (0 when the work ended in time).
        """
        self.periods += 1
        self.next_ns += self.period_ns
        now = self.clock_ns()
        if now <= self.next_ns:
            return 0
        missed = (now - self.next_ns) // self.period_ns + 1
        self.next_ns += missed * self.period_ns
        self.overruns += 1
        self.skipped += missed
        return int(missed)

    def sleep(self, stop: threading.Event | None = None) -> None:
        """Wait until the next deadline (returns early when ``stop`` is set)."""
        delay_s = (self.next_ns - self.clock_ns()) / 1e9
        if delay_s <= 0.0:
            return
        if stop is not None:
            stop.wait(delay_s)
        else:
            self._sleep(delay_s)

    def shift(self, delta_ns: int) -> None:
        """Move the grid by ``delta_ns`` from the next deadline on (``ArrivalPhase``)."""
        self.next_ns += int(delta_ns)
        self.start_ns += int(delta_ns)


BURST_NS = 1_500_000
"""Messages of one source stamped closer than this (ns) belong to one burst: the chunks of
one frame period (a 1,000-drone simulator sends 3, with one stamp)."""
PHASE_HISTORY = 64
"""Bursts kept per source to estimate its period and phase (0.64 s of a 100 Hz source)."""
PHASE_MIN_BURSTS = 9
"""Bursts seen before a source's period is estimated at all."""
PHASE_RESET_NS = 1_000_000_000
"""A sender's stamps going backwards, or jumping ahead by more than this, restart its
history (a restarted sender, or its clock set)."""


class ArrivalPhase:
    """When a periodic source's messages arrive: the end of its newest burst and its period.

    ``note`` is called on the subscriber thread at each arrival (monotonic ns, the clock of
    the ``Deadlines``, with the sender's stamp of the message); ``estimate`` gives
    ``(typical end of the newest burst, period)`` once the period is steady, else None;
    ``due_until`` says whether a tick should wait a moment for a burst that is late or still
    coming. Thread-safe enough: one writer, and a reader that sees a burst half updated
    at worst waits one poll more or less.

    A burst is the messages of one sender stamp (a worker's chunks of one period). The period
    and the bursts' slots on the source's grid come from the stamps, the phase from the
    arrivals: arrivals are noted late whenever the receiver is busy (its tick holds the
    interpreter for a few ms), and at 1,000 drones 13 % of the estimates from arrivals alone
    missed ``locks_to``; from the stamps, 1 %. A source whose messages come from several
    senders (the per-drone states together) is noted with its arrivals as stamps.
    """

    def __init__(self) -> None:
        self._history: tuple[tuple[int, ...], tuple[int, ...]] = ((), ())
        """(stamp, last arrival) of the last ``PHASE_HISTORY`` bursts, oldest first."""
        self._burst = (-1, -1, 0, 0)
        """The newest burst: (first arrival, last arrival, messages, messages in the burst
        before)."""
        self._estimated: tuple[object, tuple[int, int] | None] = (None, None)
        """(history, its estimate): the last estimate and what it was made of."""

    def note(self, t_ns: int, stamp_ns: int) -> None:
        """A message arrived at ``t_ns`` (monotonic), stamped ``stamp_ns`` by its sender."""
        t_ns, stamp_ns = int(t_ns), int(stamp_ns)
        stamps, ends = self._history
        last = stamps[-1] if stamps else None
        if last is not None and abs(stamp_ns - last) < BURST_NS:  # the same burst
            self._history = (stamps, (*ends[:-1], t_ns))
            start, _, count, size = self._burst
            self._burst = (start, t_ns, count + 1, size)
            return
        if last is not None and not 0 < stamp_ns - last <= PHASE_RESET_NS:
            stamps, ends = (), ()
        keep = PHASE_HISTORY - 1
        self._history = ((*stamps[-keep:], stamp_ns), (*ends[-keep:], t_ns))
        self._burst = (t_ns, t_ns, 1, self._burst[2])

    @property
    def last_arrival_ns(self) -> int:
        """The newest message's arrival (-1 before any)."""
        return self._burst[1]

    def estimate(self) -> tuple[int, int] | None:
        """``(end, period)`` (ns): ``end`` where the newest burst would have ended had it come
        like the typical one (the median over the history of each burst's end, carried
        forward by whole periods: a late burst does not move it), ``period`` the least-squares
        slope of the bursts' stamps against their slots on the source's grid. None until
        ``PHASE_MIN_BURSTS`` bursts, or while the stamps' intervals are not steady (fewer than
        half of them within 20 % of their median).

        Slots, not intervals: a source that is late now and then (by 4 ms, say) sends the next
        burst early to catch up (a 14.7 ms interval, then 3.8 ms), and the median interval
        comes out 2-3 % off. Slots are the nearest whole number of periods from the oldest
        burst, refined twice; a skipped burst leaves an empty slot."""
        history = self._history
        cached = self._estimated
        if cached[0] is history:
            return cached[1]
        out = _estimate(*history)
        self._estimated = (history, out)
        return out

    def due_until(self, now_ns: int, tick_ns: int) -> int | None:
        """Until when (clock ns) a tick that starts at ``now_ns`` should wait for this
        source's next states, or None: it should not.

        Only a steady source that ``locks_to`` the ticks is waited for, in two cases: the
        burst of the next slot is late (``now_ns`` is one to two periods after the typical
        end of the newest burst, ``estimate``): until two periods after that end; or the
        newest burst is incomplete (fewer messages than the burst before): until half a
        period after its first message. A source two periods late has stalled: it is not
        waited for; a burst that stays short sets the size the next one is held to.
        """
        est = self.estimate()
        if est is None or not locks_to(est[1], tick_ns):
            return None
        end, period = est
        late = now_ns - end
        if late >= period:
            return end + 2 * period if late < 2 * period else None
        start, _, count, size = self._burst
        if count < size and now_ns < start + period // 2:
            return start + period // 2
        return None


def _estimate(stamps: tuple[int, ...], ends: tuple[int, ...]) -> tuple[int, int] | None:
    """``ArrivalPhase.estimate`` of the bursts' sender stamps and arrival ends (oldest first)."""
    if len(stamps) < PHASE_MIN_BURSTS:
        return None
    gaps = [b - a for a, b in zip(stamps[:-1], stamps[1:], strict=True)]
    rough = sorted(gaps)[len(gaps) // 2]
    if rough <= 0 or sum(abs(g - rough) <= 0.2 * rough for g in gaps) * 2 < len(gaps):
        return None
    t0 = stamps[0]
    y = [s - t0 for s in stamps]
    period = float(rough)
    for _ in range(2):
        slots = [round(v / period) for v in y]
        n = len(slots)
        mk, my = sum(slots) / n, sum(y) / n
        sxx = sum((k - mk) ** 2 for k in slots)
        if sxx <= 0:
            return None
        period = sum((k - mk) * (v - my) for k, v in zip(slots, y, strict=True)) / sxx
        if period <= 0:
            return None
    slots = [round(v / period) for v in y]
    newest = slots[-1]
    carried = sorted(e + (newest - k) * period for e, k in zip(ends, slots, strict=True))
    return round(carried[len(carried) // 2]), round(period)


def locks_to(period_ns: int, tick_ns: int, within: float = 0.02) -> bool:
    """Whether a source of this period can set the ticks' phase: at least 4 times as fast as
    the ticks, and its period divides theirs (within 2 %, or ``within``)."""
    if period_ns <= 0:
        return False
    ratio = tick_ns / period_ns
    return ratio >= 4.0 and abs(ratio - round(ratio)) <= within * ratio


SHIFT_LOCK = 0.005
"""A source moves the tick grid only while its period estimate divides the ticks within this
(0.5 %; a steady 100 Hz simulator's estimates stayed within 0.3 % at 1,000 drones). A
simulator late by 6-8 ms in many periods of its last 0.64 s (the end of a 1,000-drone take-off
on 2 cores) read as 10.1-10.2 ms: within ``locks_to``'s 2 %, but carried over the history and
the ~9 periods to the next tick, that put the grid 5 ms after the bursts for the 10 ticks
until the next shift."""


PHASE_MARGIN_NS = 500_000
"""How long after a periodic source's typical burst end the tick grid is put (``phase_shift_ns``).
A burst later than that is waited for (``ArrivalPhase.due_until``): a smaller margin only costs
those ticks a wait, a larger one costs every tick its states' age (it was 1 ms)."""
PHASE_MIN_GAIN_NS = 500_000
"""The least gain in the states' age for which the grid moves (``phase_shift_ns``)."""


def phase_shift_ns(next_ns: int, sources: list[tuple[int, int]], tick_ns: int,
                   margin_ns: int = PHASE_MARGIN_NS,
                   min_gain_ns: int = PHASE_MIN_GAIN_NS) -> int:  # fmt: skip
    """How far to move the next deadline ``next_ns`` so that it falls just after the sources'
    bursts: ``margin_ns`` after the predicted end of a burst of every source at once as far
    as can be (the largest age over the sources, smallest), moving by at most half a period.

    ``sources``: ``(burst end, period)`` (ns, ``ArrivalPhase.estimate``). Only sources at
    least 4 times as fast as the ticks (``tick_ns``) whose period divides it (within
    ``SHIFT_LOCK``) count: their phase against the ticks stays put, so one shift holds, and
    it is carried to ``next_ns`` by the divisor of the tick they lock to (exact), not by the
    estimate. 0 when no shift gains ``min_gain_ns`` of age.
    """
    useful = [
        (last, tick_ns // round(tick_ns / period))
        for last, period in sources
        if locks_to(period, tick_ns, SHIFT_LOCK)
    ]
    if not useful:
        return 0

    def worst_age(t: int) -> int:
        return max((t - last - margin_ns) % period for last, period in useful)

    candidates = [0]
    for last, period in useful:
        d = (last + margin_ns - next_ns) % period
        candidates.append(d - period if d > period // 2 else d)
    best = min(candidates, key=lambda d: (worst_age(next_ns + d), abs(d)))
    if worst_age(next_ns) - worst_age(next_ns + best) < min_gain_ns:
        return 0
    return int(best)
