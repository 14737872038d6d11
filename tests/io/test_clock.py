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
            p.note(5 * MS + k * 10 * MS + c * MS // 5, k * 10 * MS)
    assert p.estimate() == (5 * MS + 11 * 10 * MS + 2 * MS // 5, 10 * MS)
    q = ArrivalPhase()  # no period to speak of
    for t in [0, 3, 17, 19, 40, 41, 66, 90, 91, 120, 150, 151]:
        q.note(t * MS, t * MS)
    assert q.estimate() is None


def test_arrival_phase_keeps_period_and_phase_through_late_bursts_and_catch_ups():
    """A 100 Hz source late by 4.7 ms every 10th burst, its next burst early to catch up
    (the simulator under load; stamps as sent, arrivals 1 ms later), and every 7th arrival
    noted 3 ms late by a busy receiver: the period stays 10 ms (2 % would miss
    ``locks_to``) and the phase is the typical burst's, not the late one's."""
    p = ArrivalPhase()
    for k in range(80):
        stamp = k * 10 * MS + (47 * MS // 10 if k % 10 == 5 else 0)
        arrival = stamp + MS + (3 * MS if k % 7 == 3 else 0)
        p.note(arrival, stamp)
        est = p.estimate()
        if k >= 20:
            # 0.5 %: a late newest burst tilts the least-squares fit (0.24 % at worst here),
            # 4 times inside locks_to's 2 %
            assert est is not None and abs(est[1] - 10 * MS) <= 10 * MS // 200, (k, est)
            # the typical end, late bursts or not (0.5 ms: the same tilt carried over the
            # history; the late burst is 4.7 ms off)
            assert abs(est[0] - (k * 10 * MS + MS)) <= MS // 2, (k, est)


def test_a_tick_waits_for_a_late_or_incomplete_burst_but_not_for_a_stalled_source():
    tick = 100 * MS
    p = ArrivalPhase()
    for k in range(20):  # bursts of 3 chunks at k * 10 ms + 1 ms, 0.2 ms apart
        for c in range(3):
            p.note(k * 10 * MS + MS + c * MS // 5, k * 10 * MS)
    end = 19 * 10 * MS + MS + 2 * MS // 5
    assert p.estimate() == (end, 10 * MS)
    assert p.due_until(end + MS, tick) is None  # the newest burst is complete: go
    assert p.due_until(end + 10 * MS + MS, tick) == end + 20 * MS  # the next is late: wait
    assert p.due_until(end + 20 * MS, tick) is None  # two periods late: stalled, go
    first = end + 10 * MS - MS // 5
    p.note(first, 200 * MS)  # the next burst begins: 1 chunk of 3, one stamp
    assert p.due_until(first + MS // 5, tick) == first + 5 * MS  # half a period for the rest
    p.note(first + 3 * MS, 200 * MS)  # a chunk of it, 3 ms late (a busy receiver)
    assert p.due_until(first + 3 * MS, tick) == first + 5 * MS
    assert p.due_until(first + 5 * MS, tick) is None  # the third never came: go
    p.note(first + 10 * MS, 210 * MS)  # and the next burst is held to the short one's 2
    p.note(first + 10 * MS + MS // 5, 210 * MS)
    assert p.due_until(first + 11 * MS, tick) is None
    slow = ArrivalPhase()  # a source as slow as the ticks is never waited for
    for k in range(20):
        slow.note(k * tick + MS, k * tick)
    assert slow.estimate() is not None and slow.due_until(20 * tick + 2 * MS, tick) is None


def test_a_sender_whose_stamps_jump_or_go_back_starts_a_new_history():
    p = ArrivalPhase()
    for k in range(20):
        p.note(k * 10 * MS + MS, k * 10 * MS)
    assert p.estimate() is not None
    p.note(200 * MS + MS, 5_000 * MS)  # its clock set 4.8 s ahead
    assert p.estimate() is None  # one burst of the new history
    for k in range(1, 12):
        p.note(200 * MS + k * 10 * MS + MS, 5_000 * MS + k * 10 * MS)
    assert p.estimate() == (200 * MS + 11 * 10 * MS + MS, 10 * MS)
    p.note(400 * MS, 0)  # restarted: stamps from the start again
    assert p.estimate() is None
    assert p.last_arrival_ns == 400 * MS


def test_phase_shift_lands_the_tick_just_after_every_source():
    # with a margin and a least gain of 1 ms, then the defaults
    tick = 100 * MS
    # one source at 10 ms, its newest burst ended 3 ms after a tick grid point
    assert (
        phase_shift_ns(1000 * MS, [(993 * MS, 10 * MS)], tick, MS, MS) == 4 * MS
    )  # not -6: nearer
    # already there: no move
    assert phase_shift_ns(1000 * MS, [(999 * MS, 10 * MS)], tick, MS, MS) == 0
    # two sources at 10 ms, bursts at phases 2 and 5 ms: after the later one (worst age 1 ms
    # for it, 4 ms for the other), not after the first (then the second is 7 ms old)
    shift = phase_shift_ns(1000 * MS, [(992 * MS, 10 * MS), (995 * MS, 10 * MS)], tick, MS, MS)
    assert (1000 * MS + shift) % (10 * MS) == 6 * MS
    # a source as slow as the ticks, or whose period does not divide them: left alone
    assert phase_shift_ns(1000 * MS, [(953 * MS, 100 * MS)], tick, MS, MS) == 0
    assert (
        phase_shift_ns(1000 * MS, [(953 * MS, 50 * MS)], tick, MS, MS) == 0
    )  # a poll, not a stream
    assert phase_shift_ns(1000 * MS, [(993 * MS, 30 * MS)], tick, MS, MS) == 0
    # the defaults: 0.5 ms after the burst (a later burst is waited for), moving for a gain
    # of 0.5 ms or more
    assert phase_shift_ns(1000 * MS, [(993 * MS, 10 * MS)], tick) == 3 * MS + MS // 2
    assert phase_shift_ns(1000 * MS, [(999 * MS + MS // 10, 10 * MS)], tick) == 0  # gains 0.4


def test_only_a_period_estimate_that_divides_the_ticks_closely_moves_them():
    """A 100 Hz source whose estimate reads 10.2 ms for a while (a simulator late in many
    periods) is within ``locks_to``'s 2 %, but moves no tick; one off by 0.2 % does, carried to
    the tick by the 10 ms it locks to, not by its estimate."""
    from station.io.clock import SHIFT_LOCK, locks_to

    tick = 100 * MS
    assert locks_to(10_200_000, tick) and not locks_to(10_200_000, tick, SHIFT_LOCK)
    assert phase_shift_ns(1000 * MS, [(993 * MS, 10_200_000)], tick, MS, MS) == 0
    # burst at 993 ms: the tick goes 1 ms after a burst, to 994 + 10 k ms, here 1004 ms (carried
    # by the estimate, 1004.02)
    assert phase_shift_ns(1000 * MS, [(993 * MS, 10_020_000)], tick, MS, MS) == 4 * MS
    # 120 Hz locks to 100 ms ticks (12 periods of 8.333 ms): a burst at 960 ms, carried 5
    # periods to 1 ms after the one before 1000 ms (by the estimate 8.34 ms: 2.70, not 2.67)
    p120 = tick // 12
    assert phase_shift_ns(1000 * MS, [(960 * MS, 8_340_000)], tick, MS, MS) == (-39 * MS) % p120
