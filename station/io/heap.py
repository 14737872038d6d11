"""The garbage collector and a real-time loop.

A process that sets up a large heap (the station: a fleet's mission and laws; a simulator:
1,000 drones' models) and then runs a periodic loop pays, now and then, for a full
collection that re-scans that whole set-up: in the scale bench a simulator of 1,000 drones
stalled 30-55 ms mid-flight twice in 30 s, i.e. three to five frames late at once.
``settle_heap`` ends the set-up: it collects, then moves every object alive into Python's
permanent generation (``gc.freeze``), out of later collections. Objects made afterwards are
collected as usual; the frozen ones stay (as they would have: they are the set-up).
"""

from __future__ import annotations

import gc


def settle_heap() -> int:
    """Collect, then freeze every object alive (``gc.freeze``). Returns how many are frozen.

    Call once per process, where its set-up ends and its loop begins (the ``station up``
    command: ``UpOptions.settle_heap``; the simulator process); not in a process that goes
    on after the loop (a test process would keep its tests' objects)."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
