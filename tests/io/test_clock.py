"""The clock seam: deadlines on a grid, and the arrival phase of periodic sources."""

from __future__ import annotations

from station.io.clock import ArrivalPhase, Deadlines, phase_shift_ns

MS = 1_000_000


def test_deadlines_skip_never_bunch_and_shift_moves_the_grid():
    now = [0]
    d = Deadlines(100 * MS, clock_ns=lambda: now[0], start_ns=0)
    now[0] = 250 * MS  # the work of the first period took 2.5 periods
    assert d.advance() == 2 and d.next_ns == 300 * MS
    d.shift(-4 * MS)
    now[0] = 310 * MS
    assert d.advance() == 0 and d.next_ns == 396 * MS  # on the moved grid


def test_arrival_phase_sees_bursts_and_their_period():
    p = ArrivalPhase()
    assert p.estimate() is None
    for k in range(12):  # a burst of 3 chunks every 10 ms, 0.2 ms apart
        for c in range(3):
            p.note(5 * MS + k * 10 * MS + c * MS // 5)
    assert p.estimate() == (5 * MS + 11 * 10 * MS + 2 * MS // 5, 10 * MS)
    q = ArrivalPhase()  # no period to speak of
    for t in [0, 3, 17, 19, 40, 41, 66, 90, 91, 120, 150, 151]:
        q.note(t * MS)
    assert q.estimate() is None


def test_phase_shift_lands_the_tick_just_after_every_source():
    tick = 100 * MS
    # one source at 10 ms, its newest burst ended 3 ms after a tick grid point
    assert phase_shift_ns(1000 * MS, [(993 * MS, 10 * MS)], tick) == 4 * MS  # not -6: nearer
    # already there: no move
    assert phase_shift_ns(1000 * MS, [(999 * MS, 10 * MS)], tick) == 0
    # two sources at 10 ms, bursts at phases 2 and 5 ms: after the later one (worst age 1 ms
    # for it, 4 ms for the other), not after the first (then the second is 7 ms old)
    shift = phase_shift_ns(1000 * MS, [(992 * MS, 10 * MS), (995 * MS, 10 * MS)], tick)
    assert (1000 * MS + shift) % (10 * MS) == 6 * MS
    # a source as slow as the ticks, or whose period does not divide them: left alone
    assert phase_shift_ns(1000 * MS, [(953 * MS, 100 * MS)], tick) == 0
    assert phase_shift_ns(1000 * MS, [(953 * MS, 50 * MS)], tick) == 0  # a poll, not a stream
    assert phase_shift_ns(1000 * MS, [(993 * MS, 30 * MS)], tick) == 0
