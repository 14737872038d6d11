"""The clock seam: periodic work on absolute deadlines, with one stated catch-up policy.

Used by the station's 10 Hz loop, the simulator process and the radio worker::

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
starts on time and covers the whole elapsed time (the simulator's physics step follows the
grid, so simulated time stays equal to the wall clock).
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
