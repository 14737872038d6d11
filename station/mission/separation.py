"""Swarm separation: no two drones inside each other's ellipsoid, planned and watched.

Pure numpy/scipy (no clock, no I/O). Used by ``station.mission.planning`` before take-off and
by ``station.mission.step`` at every tick; ``station.analysis.summary`` reports it after.

Distance. Drones i and j are apart when their *normalized distance*

    d_ij = || diag(1 / r_ij) (p_i - p_j) ||  >=  1

with ``r_ij`` the pair's radii: the larger of the two drones' radii on each axis (a drone with
a larger ellipsoid, e.g. a heavier one with more downwash, is protected whoever its
neighbour is). The defaults, 0.12 m in x-y and 0.3 m in z, are Crazyswarm's for Crazyflies.

Margin. Each drone flies within ``margin_m`` (Euclidean) of its reference, by assumption: the
explicit law's feasible set only bounds the error by ``controller.p_err_max_m`` (1.5 m by
default), far too loose to plan with, so the margin is a stated expectation that the in-flight
monitor enforces (a pair drifting towards each other holds). By the triangle inequality in the
normalized norm, two references ``d`` apart keep the drones at least
``d - 2 margin_m / min(r_ij)`` apart, so the plan requires ``d >= 1 + 2 margin_m / min(r_ij)``
(``plan_threshold``).

Whole-mission check (``check_reference``). Each segment of the reference is sampled with a time
step ``dt = 2 slack / L``, where ``L = 2 max_i ||vbar_i / r_min||`` bounds how fast any d_ij can
change (``vbar_i``: per axis, the largest velocity coefficient of drone i's B-spline, which
bounds its speed by the convex-hull property; ``r_min``: the smallest radius on each axis).
Between two samples d_ij can dip by at most ``L dt / 2 = slack`` below the nearer sample, so
requiring ``threshold + slack`` at the samples cannot miss a conflict.

Slots (``assign_slots``). For a formation (circle, square), the drone-to-slot assignment that
minimises the total squared (normalized) distance from take-off to the formation's first
point (``scipy.optimize.linear_sum_assignment``) has no two straight-line transfers crossing
(Turpin, Michael and Kumar, "CAPT", 2014: swapping the goals of two crossing paths would lower
the sum).

Staggering (``stagger_transfer``). What still conflicts is separated in time: the transfer is
split into waves, each a synchronous straight-line rest-to-rest move of some drones while the
others wait at their start or at their goal. A drone joins the first wave (or a new wave at
any place in the order) where every pair it forms is safe, checked in closed form (all moves
of a wave share one time law s(t), so relative positions run along straight segments).
Altitude layers were not used: with a 0.3 m z radius a layer costs 0.6 m of height or more
and every layer change is itself a vertical crossing; waiting always separates two moving
drones.

In flight (``monitor``). From the states the step uses, every pair with at least one drone
airborne is predicted at constant velocity over ``horizon_s``; the pair conflicts when the
smallest predicted d_ij falls below ``monitor_threshold`` = ``1 + margin_m / min(r_ij)``
(half the planning margin: a mission flown within ``margin_m / 2`` of its references never
trips it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from trajectories import Reference

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

SLACK = 0.02
"""How far (normalized units) d_ij may dip between two samples of the mission check."""
MAX_SAMPLES_PER_CHUNK = 2_000_000
"""Pair-samples evaluated at once by ``check_reference`` (memory: ~50 MB)."""


# --- pairs ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Pairs:
    """Every pair of a fleet with its radii and thresholds.

    Attributes
    ----------
    i, j : (P,) drone indices of each pair, i < j (``numpy.triu_indices`` order).
    radii_m : (P, 3) the pair's radii: the larger of the two drones' on each axis (m).
    margin_m : the tracking-error margin per drone (m).
    plan_threshold : (P,) the normalized distance references must keep: 1 + 2 margin / min(r).
    monitor_threshold : (P,) below this predicted distance a pair conflicts in flight:
        1 + margin / min(r).
    drone_radii_m : (n, 3) each drone's radii (m).
    """

    i: IntArray
    j: IntArray
    radii_m: Array
    margin_m: float
    plan_threshold: Array
    monitor_threshold: Array
    drone_radii_m: Array

    @classmethod
    def of(cls, radii_m: npt.ArrayLike, margin_m: float) -> Pairs:
        """The pairs of drones with ``radii_m`` (n, 3) (m) each."""
        r = np.asarray(radii_m, dtype=float).reshape(-1, 3)
        i, j = np.triu_indices(r.shape[0], 1)
        rij = np.maximum(r[i], r[j])
        small = rij.min(axis=1)
        m = float(margin_m)
        return cls(i, j, rij, m, 1.0 + 2.0 * m / small, 1.0 + m / small, r)

    @property
    def n(self) -> int:
        return int(self.drone_radii_m.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.i.size)

    def index(self, i: IntArray, j: IntArray) -> IntArray:
        """Pair index of drones (i, j), i < j (arrays)."""
        n = self.n
        out: IntArray = i * (2 * n - i - 1) // 2 + (j - i - 1)
        return out


def normalized_distance(pos_m: Array, pairs: Pairs) -> Array:
    """d_ij of every pair.

    Parameters
    ----------
    pos_m : (n, 3) or (n, k, 3) positions (m), k times.

    Returns
    -------
    (P,) or (P, k) normalized distances (1 = on the ellipsoid).
    """
    p = np.asarray(pos_m, dtype=float)
    r = pairs.radii_m if p.ndim == 2 else pairs.radii_m[:, None, :]
    d: Array = np.linalg.norm((p[pairs.i] - p[pairs.j]) / r, axis=-1)
    return d


def _segment_min(a: Array, b: Array) -> tuple[Array, Array]:
    """Smallest norm on the segments a + s (b - a), s in [0, 1]: (value (m,), s* (m,)).

    a, b : (m, 3) segment ends (already normalized).
    """
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(dd > 0.0, -np.einsum("ij,ij->i", a, d) / dd, 0.0)
    s = np.clip(s, 0.0, 1.0)
    return np.asarray(np.linalg.norm(a + s[:, None] * d, axis=1)), s


# --- the whole-mission check ------------------------------------------------------------------


@dataclass(frozen=True)
class Closest:
    """The closest approach of one pair over a reference (or a run)."""

    i: int
    j: int
    t_s: float
    distance_m: float
    normalized: float
    threshold: float

    @property
    def ok(self) -> bool:
        return self.normalized >= self.threshold


def _speed_bounds(ref: Reference) -> list[Array]:
    """Per segment, (n, 3) bounds of |velocity| per drone and axis (m/s): the largest absolute
    B-spline coefficient of the velocity (convex hull property)."""
    out = []
    for seg in ref.segments:
        c = np.asarray(seg.derivative(1).c, dtype=float)  # (n_coef, n, 3)
        out.append(np.abs(c).max(axis=0))
    return out


def _segment_grids(ref: Reference, pairs: Pairs, step: float) -> list[tuple[Array, float]]:
    """Per segment: its sample times (s), ends included, at a step of ``2 step / L``, and
    ``L`` (1/s), the bound on how fast any d_ij changes in it (see the module docstring)."""
    r_min = pairs.radii_m.min(axis=0) if pairs.n_pairs else np.ones(3)
    starts = ref.segment_starts_s
    out = []
    for k, vbar in enumerate(_speed_bounds(ref)):
        lip = 2.0 * float(np.max(np.linalg.norm(vbar / r_min, axis=1)))
        t0, t1 = float(starts[k]), float(starts[k + 1])
        steps = max(1, int(np.ceil((t1 - t0) * lip / (2.0 * step))))
        out.append((np.linspace(t0, t1, steps + 1), lip))
    return out


COARSE = 1.0
"""Dip of d_ij allowed between the samples of the first, coarse pass (normalized): only the
pairs and intervals that could come within ``threshold + slack`` are sampled finely."""


def check_reference(ref: Reference, pairs: Pairs, slack: float = SLACK) -> list[Closest]:
    """The closest approach of every pair over the whole reference.

    Two passes per segment: a coarse grid (d_ij can dip by ``COARSE`` between samples), then,
    for the pairs and intervals whose coarse samples come within ``threshold + slack +
    COARSE``, a fine grid (dip at most ``slack``). Both grids follow the module docstring's
    bound, so a pair reported ok is ok at every instant.

    Parameters
    ----------
    ref : the mission reference, drones in the order of ``pairs``.
    pairs : ``Pairs.of(radii, margin)``.
    slack : the largest dip of d_ij between fine samples (normalized); the threshold of each
        ``Closest`` is ``plan_threshold + slack``.

    Returns
    -------
    One ``Closest`` per pair (index order), at its smallest sampled distance.
    """
    if pairs.n_pairs == 0:
        return []
    n_p = pairs.n_pairs
    need = pairs.plan_threshold + slack
    best = np.full(n_p, np.inf)
    best_t = np.zeros(n_p)
    best_m = np.zeros(n_p)

    def sample(t: Array, rows: IntArray) -> Array:
        """d (len(rows), len(t)) of the pairs ``rows``; updates the best so far."""
        pos = ref.evaluate(t).pos_m  # (n, m, 3)
        diff = pos[pairs.i[rows]] - pos[pairs.j[rows]]
        d = np.linalg.norm(diff / pairs.radii_m[rows, None, :], axis=-1)
        arg = np.argmin(d, axis=1)
        k = np.arange(rows.size)
        dmin = d[k, arg]
        better = dmin < best[rows]
        upd = rows[better]
        best[upd] = dmin[better]
        best_t[upd] = t[arg[better]]
        best_m[upd] = np.linalg.norm(diff[k, arg], axis=-1)[better]
        return np.asarray(d)

    every = np.arange(n_p)
    coarse = _segment_grids(ref, pairs, COARSE)
    for t, _lip in coarse:
        chunk = max(2, MAX_SAMPLES_PER_CHUNK // n_p)
        for k0 in range(0, t.size - 1, chunk - 1):
            tc = t[k0 : k0 + chunk]
            d = sample(tc, every)
            near = np.minimum(d[:, :-1], d[:, 1:]) < (need + COARSE)[:, None]  # (P, m - 1)
            if not np.any(near):
                continue
            fine_steps = max(1, int(np.ceil(COARSE / slack)))
            for q in np.flatnonzero(np.any(near, axis=0)):
                rows = np.flatnonzero(near[:, q])
                sample(np.linspace(tc[q], tc[q + 1], fine_steps + 1), rows)
    thr = need
    return [
        Closest(int(a), int(b), float(tt), float(m), float(d), float(h))
        for a, b, tt, m, d, h in zip(pairs.i, pairs.j, best_t, best_m, best, thr, strict=True)
    ]


def describe(
    c: Closest, ids: Sequence[str], ref: Reference | None, pairs: Pairs,
    when: str = "into the mission",
) -> str:  # fmt: skip
    """A refusal that names the pair, the time (s ``when``), the segment and the distance."""
    where = ""
    if ref is not None:
        k = int(ref.segment_index([c.t_s])[0])
        k = min(max(k, 0), len(ref.segments) - 1)
        where = f" ({ref.segments[k].name})"
    p = int(np.flatnonzero((pairs.i == c.i) & (pairs.j == c.j))[0])
    r = ", ".join(f"{x:.2f}" for x in pairs.radii_m[p])
    return (
        f"{ids[c.i]} and {ids[c.j]} at {c.t_s:.2f} s {when}{where}: "
        f"{c.distance_m:.3f} m apart, {c.normalized:.2f} of their separation ellipsoid "
        f"(radii {r} m); the plan needs at least {c.threshold:.2f} "
        f"(margin {pairs.margin_m:g} m per drone for the tracking error)"
    )


# --- making transfers safe --------------------------------------------------------------------


def assign_slots(start_m: Array, slots_m: Array, scale_m: npt.ArrayLike) -> IntArray:
    """The slot of each drone that minimises the total squared normalized transfer length.

    Parameters
    ----------
    start_m : (n, 3) where the drones start their transfer (m).
    slots_m : (n, 3) the formation's first points (m), one per slot.
    scale_m : (3,) the radii the distances are normalized by (m).

    Returns
    -------
    (n,) slot index of each drone: drone i flies row ``slot[i]`` of the formation.
    """
    s = np.asarray(scale_m, dtype=float)
    diff = (start_m[:, None, :] - slots_m[None, :, :]) / s
    cost = np.einsum("ijk,ijk->ij", diff, diff)
    rows, cols = linear_sum_assignment(cost)
    slot = np.empty(len(rows), dtype=np.intp)
    slot[rows] = cols
    return slot


def _wave_safe(
    k: int, w: int, others: IntArray, their_w: IntArray, a: Array, b: Array, pairs: Pairs,
    pair_of: npt.NDArray[np.intp], slack: float,
) -> bool:  # fmt: skip
    """Whether drone ``k`` moving in wave ``w`` is safe with the drones ``others`` moving in
    their waves ``their_w`` (closed form, see the module docstring).

    a, b : (n, 3) transfer starts and ends (m).  pair_of : (n, n) pair index.
    """
    if others.size == 0:
        return True
    p = pair_of[k, others]
    r = pairs.radii_m[p]
    need = pairs.plan_threshold[p] + slack
    same, before, after = their_w == w, their_w < w, their_w > w
    # same wave: both move on one time law; the other moved before: k moves past its goal
    # and it moved while k waited at its start; the other moves after: the reverse.
    ok = np.ones(others.size, dtype=bool)
    ak, bk = a[k], b[k]
    ao, bo = a[others], b[others]
    cases = (
        (same, (ak - ao) / r, (bk - bo) / r),
        (before, (ak - bo) / r, (bk - bo) / r),
        (before, (ak - ao) / r, (ak - bo) / r),
        (after, (ak - ao) / r, (bk - ao) / r),
        (after, (bk - ao) / r, (bk - bo) / r),
    )
    for mask, lo, hi in cases:
        if np.any(mask):
            dmin, _ = _segment_min(lo[mask], hi[mask])
            ok[mask] &= dmin >= need[mask]
    return bool(np.all(ok))


def stagger_transfer(
    start_m: Array, end_m: Array, pairs: Pairs, slack: float = SLACK,
    ceiling_m: float = np.inf,
) -> list[Array]:  # fmt: skip
    """Split a transfer into waves whose straight-line moves are pairwise safe.

    Parameters
    ----------
    start_m, end_m : (n, 3) transfer starts and ends (m), drones in the order of ``pairs``.
    ceiling_m : highest altitude a detour may reach (m).

    Returns
    -------
    The positions (n, 3) at the end of each wave, in flight order (the first wave starts at
    ``start_m``, the last ends at ``end_m``); one wave when every simultaneous move is safe.
    A drone that fits in no wave (its path runs through another's start or goal, as in a
    swap) takes a detour in altitude: it climbs in a first wave of its own, crosses above
    everyone after the others have moved, then descends onto its goal. If even that comes too
    close, the whole-mission check refuses the mission naming the pair.
    """
    n = start_m.shape[0]
    pair_of = np.zeros((n, n), dtype=np.intp)
    pair_of[pairs.i, pairs.j] = np.arange(pairs.n_pairs)
    pair_of[pairs.j, pairs.i] = np.arange(pairs.n_pairs)
    moving = np.flatnonzero(np.linalg.norm(end_m - start_m, axis=1) > 1e-9)
    # longest moves first: they conflict most and set the waves' durations
    order = moving[np.argsort(-np.linalg.norm(end_m[moving] - start_m[moving], axis=1),
                              kind="stable")]  # fmt: skip
    waves: list[list[int]] = []
    unplaced: list[int] = []
    for k in (int(x) for x in order):
        placed = [d for wave in waves for d in wave]
        where = {d: w for w, wave in enumerate(waves) for d in wave}
        others = np.array(placed, dtype=np.intp)
        parked = np.setdiff1d(np.arange(n), np.concatenate([others, moving]))
        ok_parked = True
        if parked.size:  # drones that never move: k's path must pass them at any time
            r = pairs.radii_m[pair_of[k, parked]]
            dmin, _ = _segment_min((start_m[k] - start_m[parked]) / r,
                                   (end_m[k] - start_m[parked]) / r)  # fmt: skip
            ok_parked = bool(np.all(dmin >= pairs.plan_threshold[pair_of[k, parked]] + slack))
        # Places in the order of waves: wave w is at 2w, a new wave before it at 2w - 1.
        # Joining a wave is tried first (fewer waves), then a new wave at the end, then one
        # at any earlier place.
        places = [2 * w for w in range(len(waves))] + [2 * len(waves)]
        places += [2 * w - 1 for w in range(len(waves))]
        their = np.array([2 * where[d] for d in placed], dtype=np.intp)
        chosen = None
        if ok_parked:
            for place in places:
                if _wave_safe(k, place, others, their, start_m, end_m, pairs, pair_of, slack):
                    chosen = place
                    break
        if chosen is None:
            unplaced.append(k)
        elif chosen % 2 == 0 and chosen // 2 < len(waves):
            waves[chosen // 2].append(k)
        else:
            waves.insert((chosen + 1) // 2, [k])
    stages: list[Array] = []
    here = start_m.copy()
    up = np.array(unplaced, dtype=np.intp)
    lift = 0.0
    if up.size:  # straight above another drone is safe at this height difference
        need = float(np.max(pairs.plan_threshold + slack))
        lift = 1.05 * need * float(np.max(pairs.radii_m[:, 2]))
        top = float(np.max(np.maximum(start_m[up, 2], end_m[up, 2])))
        lift = max(0.0, min(lift, ceiling_m - top))
        here = here.copy()
        here[up, 2] += lift
        stages.append(here)
    for wave in waves:
        here = here.copy()
        here[wave] = end_m[wave]
        stages.append(here)
    if up.size:
        here = here.copy()
        here[up] = end_m[up]
        here[up, 2] += lift
        stages.append(here)
        stages.append(end_m.copy())
    return stages


# --- in flight --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class MonitorResult:
    """The separation of a fleet at one step.

    Attributes
    ----------
    now : (P,) normalized distance of every pair now (NaN where a drone has no position or
        both are on the ground).
    predicted : (P,) smallest normalized distance over the horizon (NaN likewise).
    in_s : (P,) when that smallest distance is reached (s from now).
    conflict : (P,) bool, predicted below the monitor threshold.
    pairs : the pairs these arrays are about.
    rows : the pairs computed, ascending (the others are NaN and not in conflict); None: any.
        Lets ``conflicts`` and ``worst`` look at those only (a 1000-drone fleet has 500k pairs
        and a few thousand computed), with the same answers.
    """

    pairs: Pairs
    now: Array
    predicted: Array
    in_s: Array
    conflict: BoolArray
    rows: IntArray | None = None

    def conflicts(self) -> list[tuple[int, int, float, float, float]]:
        """``(i, j, now, predicted, in_s)`` of every conflicting pair, closest first."""
        rows = (np.flatnonzero(self.conflict) if self.rows is None
                else self.rows[self.conflict[self.rows]])  # fmt: skip
        rows = rows[np.argsort(self.predicted[rows], kind="stable")]
        return [
            (int(self.pairs.i[p]), int(self.pairs.j[p]), float(self.now[p]),
             float(self.predicted[p]), float(self.in_s[p]))
            for p in rows
        ]  # fmt: skip

    def worst(self) -> int | None:
        """Index of the pair with the smallest distance now (None if none is watched)."""
        if self.rows is not None:  # ascending: the first smallest is nanargmin's over all
            now = self.now[self.rows]
            if now.size == 0 or not np.any(np.isfinite(now)):
                return None
            return int(self.rows[np.nanargmin(now)])
        if self.now.size == 0 or not np.any(np.isfinite(self.now)):
            return None
        return int(np.nanargmin(self.now))


PRUNE_ABOVE_PAIRS = 20_000
"""Fleets with more pairs than this are pruned with a k-d tree before the monitor's exact
computation (about 200 drones)."""
MAX_SLICES = 16
"""Most time slices of the horizon the pruning searches (one k-d tree query each)."""


def _candidates(
    pos: Array, vel: Array, known: BoolArray, pairs: Pairs, horizon_s: float
) -> IntArray:
    """Pair indices that can conflict within the horizon (a superset), by a k-d tree.

    In the space scaled by the largest radii of the fleet, r_max, every pair's normalized
    distance is at least the scaled one, ``||q_i(t) - q_j(t)||`` with ``q_i(t) = (p_i + t v_i)
    / r_max``. The horizon is cut into K slices of length h; in the slice centred on c, a
    drone stays within ``h/2 s_i`` (``s_i = ||v_i / r_max||``) of ``q_i(c)``, so a conflict
    there needs ``||q_i(c) - q_j(c)|| < thr_max + h/2 (s_i + s_j)``: each slice is one
    ``query_pairs`` at ``thr_max + h s_max``, its pairs then filtered by their own reach.
    K is chosen so that ``h s_max`` is about ``thr_max``: drones flying in all directions are
    searched within a few ellipsoids of each other, not within a whole horizon's flight.
    """
    from scipy.spatial import cKDTree

    r_max = pairs.drone_radii_m.max(axis=0)
    idx = np.flatnonzero(known)
    if idx.size < 2:
        return np.zeros(0, dtype=np.intp)
    q, w = pos[idx] / r_max, vel[idx] / r_max
    speed = np.linalg.norm(w, axis=1)
    thr = float(pairs.monitor_threshold.max())
    reach_all = horizon_s * float(speed.max())
    k = int(min(MAX_SLICES, max(1, np.ceil(reach_all / thr))))
    h = horizon_s / k
    found = []
    for c in (np.arange(k) + 0.5) * h:
        ab = cKDTree(q + c * w).query_pairs(thr + h * float(speed.max()), output_type="ndarray")
        if ab.size == 0:
            continue
        a, b = ab[:, 0], ab[:, 1]
        gap = np.linalg.norm((q[a] - q[b]) + c * (w[a] - w[b]), axis=1)
        keep = gap < thr + 0.5 * h * (speed[a] + speed[b])
        found.append(ab[keep])
    if not found:
        return np.zeros(0, dtype=np.intp)
    ab = np.concatenate(found)
    a, b = idx[ab[:, 0]], idx[ab[:, 1]]
    return np.unique(pairs.index(np.minimum(a, b), np.maximum(a, b)))


def monitor(
    pos_m: Array, vel_mps: Array, watched: BoolArray, pairs: Pairs, horizon_s: float
) -> MonitorResult:
    """Predict every pair at constant velocity over ``horizon_s`` and flag the conflicts.

    Parameters
    ----------
    pos_m, vel_mps : (n, 3) the states the step uses (m, m/s); NaN rows are ignored.
    watched : (n,) bool, the drone flies (a pair is watched when one of its drones does; a
        drone on the ground is an obstacle at rest).
    horizon_s : prediction horizon (s).

    Returns
    -------
    MonitorResult, arrays per pair of ``pairs``. In a fleet of more than
    ``PRUNE_ABOVE_PAIRS`` pairs, the pairs too far apart to conflict within the horizon
    (``_candidates``) are left out, NaN like unwatched ones.
    """
    pos = np.asarray(pos_m, dtype=float)
    vel = np.where(watched[:, None], np.asarray(vel_mps, dtype=float), 0.0)
    known = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1)
    if pairs.n_pairs > PRUNE_ABOVE_PAIRS:
        rows = _candidates(pos, vel, known, pairs, horizon_s)
    else:
        rows = np.arange(pairs.n_pairs)
    i, j = pairs.i[rows], pairs.j[rows]
    active = (watched[i] | watched[j]) & known[i] & known[j]
    rows, i, j = rows[active], i[active], j[active]
    r = pairs.radii_m[rows]
    dp = (pos[i] - pos[j]) / r
    dv = (vel[i] - vel[j]) / r
    pred, s = _segment_min(dp, dp + horizon_s * dv)
    now = np.full(pairs.n_pairs, np.nan)
    predicted = now.copy()
    in_s = now.copy()
    conflict = np.zeros(pairs.n_pairs, dtype=bool)
    now[rows] = np.linalg.norm(dp, axis=1)
    predicted[rows] = pred
    in_s[rows] = s * horizon_s
    conflict[rows] = pred < pairs.monitor_threshold[rows]
    return MonitorResult(pairs, now, predicted, in_s, conflict, rows)
