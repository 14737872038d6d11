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

Whole-mission check (``check_reference``). ``L = 2 max_i ||vbar_i / r_min||`` bounds how fast
any d_ij can change in a segment (``vbar_i``: per axis, the largest velocity coefficient of
drone i's B-spline, which bounds its speed by the convex-hull property; ``r_min``: the smallest
radius of any pair on each axis): ``|d/dt d_ij| <= ||(v_i - v_j) / r_ij|| <= L``. Between two
samples ``dt`` apart, d_ij is then at least ``(d_q + d_q+1 - L dt) / 2 >= min(d_q, d_q+1) -
L dt / 2``. A coarse grid (``L dt / 2 = COARSE``) is sampled first: an interval whose two ends
are at least ``threshold + slack + COARSE`` stays above ``threshold + slack``; the pairs with
an end below that ("near") are sampled on that interval on a fine grid (``L dt / 2 = slack``),
where requiring ``threshold + slack`` at the samples cannot miss a conflict. So a pair
reported ok is ok at every instant.

Which pairs are near at a coarse sample: below ``PRUNE_ABOVE_PAIRS`` pairs, all are computed;
above, a k-d tree finds them. With ``r_max`` the largest drone radius per axis, ``r_ij <=
r_max`` and so ``||(p_i - p_j) / r_max|| <= d_ij``: a near pair (``d_ij < threshold_ij + slack
+ COARSE <= R``, R with the largest threshold) lies within R of each other in the positions
scaled by ``1 / r_max``, and one ``query_pairs`` at R returns all of them (a superset, then
filtered by its own d_ij and threshold). Scaling by the smallest radii would not do: the
scaled distance would be the larger one and a pair of larger drones could be missed. The
check returns the failing pairs and the closest pair (``MissionCheck``), not one answer per
pair: a spread-out fleet of 10,000 drones costs O(n log n) per coarse sample, not 50 M pairs.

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
trips it). Above ``PRUNE_ABOVE_PAIRS`` pairs a sliced k-d tree (``_candidates``) leaves out the
pairs that cannot meet within the horizon; the result holds the pairs computed only.

Memory. ``Pairs`` holds each drone's radii (O(n)); the arrays of every pair (``Pairs.every``)
are made only on demand, for small fleets and tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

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
"""Positions (drone-samples) or pair-samples evaluated at once by ``check_reference``
(memory: ~50 MB)."""


# --- pairs ------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PairSet:
    """Some pairs of a fleet with their radii and thresholds (``Pairs.among``).

    Attributes
    ----------
    i, j : (P,) drone indices of each pair, i < j.
    radii_m : (P, 3) the pair's radii: the larger of the two drones' on each axis (m).
    plan_threshold : (P,) the normalized distance references must keep: 1 + 2 margin / min(r).
    monitor_threshold : (P,) below this predicted distance a pair conflicts in flight:
        1 + margin / min(r).
    margin_m : the tracking-error margin per drone (m).
    """

    i: IntArray
    j: IntArray
    radii_m: Array
    plan_threshold: Array
    monitor_threshold: Array
    margin_m: float

    @property
    def n_pairs(self) -> int:
        return int(self.i.size)


@dataclass(frozen=True, eq=False)
class Pairs:
    """The drones of a fleet as pairs: each drone's radii and the margin, O(n) memory.

    The pairs themselves are made on demand: ``among(i, j)`` for the pairs a computation
    needs (a spatial index finds them), ``every`` (and ``i``, ``j``, ``radii_m``,
    ``plan_threshold``, ``monitor_threshold``, which are its arrays) for all n(n-1)/2 of them
    in ``numpy.triu_indices`` order: small fleets and tests only (10,000 drones: 50 M pairs,
    gigabytes). The station's planning and its loop never touch ``every`` above
    ``PRUNE_ABOVE_PAIRS`` pairs.

    Attributes
    ----------
    drone_radii_m : (n, 3) each drone's radii (m).
    margin_m : the tracking-error margin per drone (m).
    """

    drone_radii_m: Array
    margin_m: float

    @classmethod
    def of(cls, radii_m: npt.ArrayLike, margin_m: float) -> Pairs:
        """The pairs of drones with ``radii_m`` (n, 3) (m) each."""
        return cls(np.asarray(radii_m, dtype=float).reshape(-1, 3), float(margin_m))

    @property
    def n(self) -> int:
        return int(self.drone_radii_m.shape[0])

    @property
    def n_pairs(self) -> int:
        return self.n * (self.n - 1) // 2

    def among(self, i: IntArray, j: IntArray) -> PairSet:
        """The pairs (i[k], j[k]) (arrays of drone indices, i < j) with their radii."""
        r = self.drone_radii_m
        i, j = np.asarray(i, dtype=np.intp), np.asarray(j, dtype=np.intp)
        rij = np.maximum(r[i], r[j])
        small = rij.min(axis=1) if rij.size else np.zeros(0)
        m = self.margin_m
        return PairSet(i, j, rij, 1.0 + 2.0 * m / small, 1.0 + m / small, m)

    @cached_property
    def every(self) -> PairSet:
        """Every pair, ``numpy.triu_indices`` order: n(n-1)/2 rows (see the class docstring)."""
        i, j = np.triu_indices(self.n, 1)
        return self.among(i, j)

    @property
    def every_built(self) -> bool:
        """Whether ``every`` was made (the all-pairs arrays exist)."""
        return "every" in self.__dict__

    @property
    def i(self) -> IntArray:
        return self.every.i

    @property
    def j(self) -> IntArray:
        return self.every.j

    @property
    def radii_m(self) -> Array:
        return self.every.radii_m

    @property
    def plan_threshold(self) -> Array:
        return self.every.plan_threshold

    @property
    def monitor_threshold(self) -> Array:
        return self.every.monitor_threshold

    def index(self, i: IntArray, j: IntArray) -> IntArray:
        """Pair index of drones (i, j), i < j (arrays), in the order of ``every``."""
        n = self.n
        out: IntArray = i * (2 * n - i - 1) // 2 + (j - i - 1)
        return out

    @cached_property
    def r_min_m(self) -> Array:
        """(3,) the smallest radius of any pair on each axis (m): the second smallest drone
        radius per axis (a pair takes the larger of its two; ones with fewer than two
        drones)."""
        if self.n < 2:
            return np.ones(3)
        return np.asarray(np.partition(self.drone_radii_m, 1, axis=0)[1])

    @cached_property
    def r_max_m(self) -> Array:
        """(3,) the largest radius of any drone on each axis (m)."""
        return np.asarray(self.drone_radii_m.max(axis=0)) if self.n else np.ones(3)

    @property
    def plan_threshold_max(self) -> float:
        """The largest ``plan_threshold`` of any pair (exact: the smallest min(r_ij) of all
        pairs is ``min(r_min_m)``)."""
        return 1.0 + 2.0 * self.margin_m / float(self.r_min_m.min())

    @property
    def monitor_threshold_max(self) -> float:
        """The largest ``monitor_threshold`` of any pair (exact, as ``plan_threshold_max``)."""
        return 1.0 + self.margin_m / float(self.r_min_m.min())


def normalized_distance(pos_m: Array, pairs: Pairs | PairSet) -> Array:
    """d_ij of every pair (of ``pairs.every`` for a ``Pairs``: small fleets).

    Parameters
    ----------
    pos_m : (n, 3) or (n, k, 3) positions (m), k times.

    Returns
    -------
    (P,) or (P, k) normalized distances (1 = on the ellipsoid).
    """
    ps = pairs.every if isinstance(pairs, Pairs) else pairs
    p = np.asarray(pos_m, dtype=float)
    r = ps.radii_m if p.ndim == 2 else ps.radii_m[:, None, :]
    d: Array = np.linalg.norm((p[ps.i] - p[ps.j]) / r, axis=-1)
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


def _pairs_within(x: Array, reach: float) -> IntArray:
    """(P, 2) the pairs (a < b, ascending) of points ``x`` (n, 3) at most ``reach`` apart."""
    from scipy.spatial import cKDTree

    if x.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.intp)
    ab = np.asarray(cKDTree(x).query_pairs(reach, output_type="ndarray"), dtype=np.intp)
    ab = ab.reshape(-1, 2)
    ab = np.sort(ab, axis=1)  # query_pairs gives i < j already; kept explicit
    return ab[np.lexsort((ab[:, 1], ab[:, 0]))]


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


@dataclass(frozen=True)
class MissionCheck:
    """What ``check_reference`` found over a whole reference.

    Attributes
    ----------
    failing : the pairs whose sampled distance fell below their threshold, each at its
        closest approach, in pair order (i, then j).
    closest : the pair with the smallest sampled normalized distance (ties: the first in pair
        order, its earliest time); None with fewer than two drones.
    """

    failing: tuple[Closest, ...] = ()
    closest: Closest | None = None

    @property
    def ok(self) -> bool:
        return not self.failing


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
    r_min = pairs.r_min_m
    starts = ref.segment_starts_s
    out = []
    for k, vbar in enumerate(_speed_bounds(ref)):
        lip = 2.0 * float(np.max(np.linalg.norm(vbar / r_min, axis=1)))
        t0, t1 = float(starts[k]), float(starts[k + 1])
        steps = max(1, int(np.ceil((t1 - t0) * lip / (2.0 * step))))
        out.append((np.linspace(t0, t1, steps + 1), lip))
    return out


def _positions(ref: Reference, t_s: Array, drones: IntArray | None = None) -> Array:
    """(n', m, 3) reference positions of ``drones`` (all: None) at times ``t_s`` (m,), inside
    [0, duration_s]; the same numbers as ``ref.evaluate(t_s).pos_m`` (rows ``drones``)."""
    from scipy.interpolate import BSpline

    idx = ref.segment_index(t_s)
    starts = ref.segment_starts_s
    n = ref.n_drones if drones is None else int(drones.size)
    out = np.zeros((t_s.size, n, 3))
    for k, seg in enumerate(ref.segments):
        mask = idx == k
        if not np.any(mask):
            continue
        spl = seg.spline
        if drones is not None:
            spl = BSpline(spl.t, spl.c[:, drones, :], spl.k, extrapolate=False)
        out[mask] = spl(np.clip(t_s[mask] - starts[k], 0.0, seg.duration_s))
    return np.swapaxes(out, 0, 1)


COARSE = 1.0
"""Dip of d_ij allowed between the samples of the first, coarse pass (normalized): only the
pairs and intervals that could come within ``threshold + slack`` are sampled finely."""
PRUNE_ABOVE_PAIRS = 20_000
"""Fleets with more pairs than this are searched with a k-d tree (the mission check at each
coarse sample, the monitor at each step) instead of taking every pair (about 200 drones)."""


def _coarse_pairs(pos: Array, pairs: Pairs, reach: float) -> tuple[IntArray, IntArray]:
    """(a, b) the pairs to look at in the positions ``pos`` (n, 3) (m): a superset of those
    with ``d_ij <= reach``, and the pair with the smallest d_ij (see ``check_reference``)."""
    if pairs.n_pairs <= PRUNE_ABOVE_PAIRS:
        return pairs.every.i, pairs.every.j
    from scipy.spatial import cKDTree

    x = pos / pairs.r_max_m
    tree = cKDTree(x)
    _, nn = tree.query(x, k=2)
    a = np.arange(pairs.n)
    b = np.where(nn[:, 1] == a, nn[:, 0], nn[:, 1])  # a drone's own point may come second
    ps = pairs.among(np.minimum(a, b), np.maximum(a, b))
    upper = float(np.linalg.norm((pos[ps.i] - pos[ps.j]) / ps.radii_m, axis=1).min())
    # d_ij >= ||(p_i - p_j) / r_max||: every pair within max(reach, upper) in d is within it
    # in the scaled space (a relative 1e-9 for rounding)
    ab = _pairs_within(x, max(reach, upper) * (1.0 + 1e-9) + 1e-12)
    return ab[:, 0], ab[:, 1]


def box_pairs(
    lo_m: Array, hi_m: Array, ok: BoolArray, pairs: Pairs, reach: float
) -> tuple[IntArray, IntArray]:
    """(a, b) drone pairs, a < b in pair order: a superset of the pairs of drones ``ok`` whose
    boxes [lo_m, hi_m] ((n, 3) each, m) are less than ``reach`` apart in normalized distance
    (the norm of the per-axis gap over r_ij).

    Every pair of a fleet of at most ``PRUNE_ABOVE_PAIRS`` pairs; above, a k-d tree on the
    boxes' centres c, scaled by the largest radii (r_ij <= r_max: the scaled gap is the
    smaller): with e_i the scaled half-diagonal of box i, the gap g of two boxes obeys
    ``||g|| >= ||c_i - c_j|| - e_i - e_j``, so a pair within reach has ``||c_i - c_j|| < reach +
    e_i + e_j``. Boxes with ``e_i <= reach`` (drones at rest or slow) are paired in one query
    at ``3 reach``, each other one (a drone moving far) by a ball query at ``reach + e_i + max
    e``.
    """
    if pairs.n_pairs <= PRUNE_ABOVE_PAIRS:
        return pairs.every.i, pairs.every.j
    from scipy.spatial import cKDTree

    idx = np.flatnonzero(ok)
    none = np.zeros(0, dtype=np.intp)
    if idx.size < 2:
        return none, none
    c = (lo_m[idx] + hi_m[idx]) / 2.0 / pairs.r_max_m
    e = np.linalg.norm((hi_m[idx] - lo_m[idx]) / 2.0 / pairs.r_max_m, axis=1)
    r = float(reach) * (1.0 + 1e-9)  # rounding: a superset
    small = np.flatnonzero(e <= r)
    keys = []
    if small.size >= 2:
        ab = cKDTree(c[small]).query_pairs(3.0 * r, output_type="ndarray").reshape(-1, 2)
        keys.append(np.sort(idx[small[ab]], axis=1))
    big = np.flatnonzero(e > r)
    if big.size:
        balls = cKDTree(c).query_ball_point(c[big], r + e[big] + e.max())
        for k, near in zip(big, balls, strict=True):
            other = np.asarray(near, dtype=np.intp)
            other = other[other != k]
            mine = np.full(other.size, idx[k])
            keys.append(np.sort(np.column_stack([mine, idx[other]]), axis=1))
    if not keys:
        return none, none
    ab = np.concatenate(keys).astype(np.int64)
    key = np.unique(ab[:, 0] * pairs.n + ab[:, 1])
    return (key // pairs.n).astype(np.intp), (key % pairs.n).astype(np.intp)


def check_reference(ref: Reference, pairs: Pairs, slack: float = SLACK) -> MissionCheck:
    """The pairs that come too close over the whole reference, and the closest pair.

    Two passes per segment: a coarse grid (d_ij can dip by ``COARSE`` between samples), then,
    for the pairs and intervals whose coarse samples come within ``threshold + slack +
    COARSE``, a fine grid (dip at most ``slack``). Both grids follow the module docstring's
    bound, so a pair reported ok is ok at every instant: a pair none of whose coarse samples
    comes within ``threshold + slack + COARSE`` stays above ``threshold + slack`` between
    them; a pair sampled finely on an interval is known there to within ``slack``.

    Candidates. Above ``PRUNE_ABOVE_PAIRS`` pairs, the pairs of each coarse sample are
    found with a k-d tree, not taken all: with ``r_max`` the largest drone radius on each
    axis, ``r_ij <= r_max`` per axis, so ``d_ij >= ||(p_i - p_j) / r_max||``, and every pair
    with ``d_ij <= R`` lies within ``R`` in the positions scaled by ``1 / r_max``: one
    ``query_pairs`` at ``R = max plan_threshold + slack + COARSE`` returns (a superset of)
    every pair that can make an interval near, then filtered by its own d_ij and threshold.
    (Scaling by the smallest radii instead would make the scaled distance the larger one and
    the query could miss a pair with larger radii.) For the closest pair, each drone's
    nearest neighbour in the scaled space gives an upper bound ``U`` on the smallest d_ij of
    that sample; the query runs at ``max(R, U)``, so the sample's closest pair is among its
    answers. Cost per coarse sample: O(n log n) plus the pairs found, instead of n(n-1)/2.

    Parameters
    ----------
    ref : the mission reference, drones in the order of ``pairs``.
    pairs : ``Pairs.of(radii, margin)``.
    slack : the largest dip of d_ij between fine samples (normalized); the threshold of each
        ``Closest`` is ``plan_threshold + slack``.

    Returns
    -------
    MissionCheck: the failing pairs and the closest pair, each at its smallest sampled
    distance (the same numbers a check of every pair on the same grids gives).
    """
    n = pairs.n
    if n < 2:
        return MissionCheck()
    reach = pairs.plan_threshold_max + slack + COARSE
    fine_steps = max(1, int(np.ceil(COARSE / slack)))
    chunk = max(2, MAX_SAMPLES_PER_CHUNK // n)
    # per interval and pair sampled finely: its key a * n + b, smallest d, when, metres
    keys: list[npt.NDArray[np.int64]] = []
    vals: list[Array] = []
    times: list[Array] = []
    metres: list[Array] = []
    best: tuple[float, int, int, float, float] | None = None  # d, a, b, t, m: the closest

    def keep(d: Array, a: IntArray, b: IntArray, t: Array, m: Array) -> None:
        nonlocal best
        if d.size:
            k = int(np.lexsort((t, b, a, d))[0])
            c = (float(d[k]), int(a[k]), int(b[k]), float(t[k]), float(m[k]))
            if best is None or c < best:
                best = c

    def fine(t0: float, t1: float, key: npt.NDArray[np.int64]) -> None:
        t = np.linspace(t0, t1, fine_steps + 1)
        a, b = key // n, key % n
        drones, inv = np.unique(np.concatenate([a, b]), return_inverse=True)
        pos = _positions(ref, t, drones)
        ps = pairs.among(a, b)
        for s in range(0, key.size, max(1, MAX_SAMPLES_PER_CHUNK // t.size)):
            sl = slice(s, s + max(1, MAX_SAMPLES_PER_CHUNK // t.size))
            diff = pos[inv[: key.size][sl]] - pos[inv[key.size :][sl]]
            d = np.linalg.norm(diff / ps.radii_m[sl, None, :], axis=-1)
            arg = np.argmin(d, axis=1)
            r = np.arange(arg.size)
            keys.append(key[sl])
            vals.append(d[r, arg])
            times.append(t[arg])
            metres.append(np.linalg.norm(diff[r, arg], axis=-1))

    for grid, _lip in _segment_grids(ref, pairs, COARSE):
        for k0 in range(0, grid.size - 1, chunk - 1):
            tc = grid[k0 : k0 + chunk]
            pos = _positions(ref, tc)  # (n, m, 3)
            near: list[npt.NDArray[np.int64]] = []
            for q in range(tc.size):
                a, b = _coarse_pairs(pos[:, q], pairs, reach)
                ps = pairs.among(a, b)
                diff = pos[a, q] - pos[b, q]
                d = np.linalg.norm(diff / ps.radii_m, axis=1)
                keep(d, a, b, np.full(d.size, tc[q]), np.linalg.norm(diff, axis=1))
                close = d < ps.plan_threshold + slack + COARSE
                near.append(a[close].astype(np.int64) * n + b[close])
            for q in range(tc.size - 1):
                both = np.union1d(near[q], near[q + 1])
                if both.size:
                    fine(float(tc[q]), float(tc[q + 1]), both)
    failing: tuple[Closest, ...] = ()
    if keys:
        key = np.concatenate(keys)
        d, t, m = (np.concatenate(x) for x in (vals, times, metres))
        order = np.lexsort((t, d, key))  # per pair: its smallest d first, earliest time first
        first = order[np.flatnonzero(np.r_[True, key[order][1:] != key[order][:-1]])]
        key, d, t, m = key[first], d[first], t[first], m[first]
        a, b = (key // n).astype(np.intp), (key % n).astype(np.intp)
        keep(d, a, b, t, m)
        need = pairs.among(a, b).plan_threshold + slack
        bad = np.flatnonzero(d < need)
        failing = tuple(
            Closest(int(a[k]), int(b[k]), float(t[k]), float(m[k]), float(d[k]), float(need[k]))
            for k in bad
        )
    if best is None:
        return MissionCheck(failing)
    bd, ba, bb, bt, bm = best
    thr = float(pairs.among(np.array([ba]), np.array([bb])).plan_threshold[0]) + slack
    return MissionCheck(failing, Closest(ba, bb, bt, bm, bd, thr))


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
    rij = np.maximum(pairs.drone_radii_m[c.i], pairs.drone_radii_m[c.j])
    r = ", ".join(f"{x:.2f}" for x in rij)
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


def _with(k: int, others: IntArray, pairs: Pairs) -> PairSet:
    """The pairs of drone ``k`` with each of ``others`` (radii and thresholds; the pair's
    order of drones does not matter to them)."""
    return pairs.among(np.full(others.size, k, dtype=np.intp), others)


def _wave_safe(
    k: int, w: int, others: IntArray, their_w: IntArray, a: Array, b: Array, pairs: Pairs,
    slack: float,
) -> bool:  # fmt: skip
    """Whether drone ``k`` moving in wave ``w`` is safe with the drones ``others`` moving in
    their waves ``their_w`` (closed form, see the module docstring).

    a, b : (n, 3) transfer starts and ends (m).
    """
    if others.size == 0:
        return True
    ps = _with(k, others, pairs)
    r = ps.radii_m
    need = ps.plan_threshold + slack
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
    moving = np.flatnonzero(np.linalg.norm(end_m - start_m, axis=1) > 1e-9)
    is_moving = np.zeros(n, dtype=bool)
    is_moving[moving] = True
    # Each drone stays in the box of its move during the whole transfer (at its start, on
    # its segment or at its goal): a pair whose boxes are at least the threshold apart is
    # safe in any order of waves, so only the pairs ``box_pairs`` returns are checked
    # (every pair of a small fleet).
    a, b = box_pairs(np.minimum(start_m, end_m), np.maximum(start_m, end_m),
                     np.ones(n, dtype=bool), pairs, pairs.plan_threshold_max + slack)  # fmt: skip
    src, dst = np.concatenate([a, b]), np.concatenate([b, a])
    by = np.argsort(src, kind="stable")
    dst = dst[by]
    first = np.searchsorted(src[by], np.arange(n + 1))
    # longest moves first: they conflict most and set the waves' durations
    order = moving[np.argsort(-np.linalg.norm(end_m[moving] - start_m[moving], axis=1),
                              kind="stable")]  # fmt: skip
    waves: list[list[int]] = []
    wave_of = np.full(n, -1, dtype=np.intp)  # the wave of each placed drone
    unplaced: list[int] = []
    for k in (int(x) for x in order):
        near = dst[first[k] : first[k + 1]]
        others = near[wave_of[near] >= 0]
        parked = near[~is_moving[near]]
        ok_parked = True
        if parked.size:  # drones that never move: k's path must pass them at any time
            ps = _with(k, parked, pairs)
            r = ps.radii_m
            dmin, _ = _segment_min((start_m[k] - start_m[parked]) / r,
                                   (end_m[k] - start_m[parked]) / r)  # fmt: skip
            ok_parked = bool(np.all(dmin >= ps.plan_threshold + slack))
        # Places in the order of waves: wave w is at 2w, a new wave before it at 2w - 1.
        # Joining a wave is tried first (fewer waves), then a new wave at the end, then one
        # at any earlier place.
        places = [2 * w for w in range(len(waves))] + [2 * len(waves)]
        places += [2 * w - 1 for w in range(len(waves))]
        their = 2 * wave_of[others]
        chosen = None
        if ok_parked:
            for place in places:
                if _wave_safe(k, place, others, their, start_m, end_m, pairs, slack):
                    chosen = place
                    break
        if chosen is None:
            unplaced.append(k)
        elif chosen % 2 == 0 and chosen // 2 < len(waves):
            waves[chosen // 2].append(k)
            wave_of[k] = chosen // 2
        else:
            w = (chosen + 1) // 2
            wave_of[wave_of >= w] += 1
            waves.insert(w, [k])
            wave_of[k] = w
    stages: list[Array] = []
    here = start_m.copy()
    up = np.array(unplaced, dtype=np.intp)
    lift = 0.0
    if up.size:  # straight above another drone is safe at this height difference
        need = pairs.plan_threshold_max + slack
        lift = 1.05 * need * float(pairs.r_max_m[2])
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
    """The separation of a fleet at one step, for the pairs computed.

    Attributes
    ----------
    pairs : the pairs computed, in pair order (i, then j): both drones' states known and one
        of them airborne; in a fleet of more than ``PRUNE_ABOVE_PAIRS`` pairs only those
        near enough to conflict within the horizon (``_candidates``). A pair left out is not
        in conflict.
    now : (P,) normalized distance of each pair now.
    predicted : (P,) smallest normalized distance over the horizon.
    in_s : (P,) when that smallest distance is reached (s from now).
    conflict : (P,) bool, predicted below the pair's monitor threshold.
    """

    pairs: PairSet
    now: Array
    predicted: Array
    in_s: Array
    conflict: BoolArray

    def conflicts(self) -> list[tuple[int, int, float, float, float]]:
        """``(i, j, now, predicted, in_s)`` of every conflicting pair, closest first."""
        rows = np.flatnonzero(self.conflict)
        rows = rows[np.argsort(self.predicted[rows], kind="stable")]
        return [
            (int(self.pairs.i[p]), int(self.pairs.j[p]), float(self.now[p]),
             float(self.predicted[p]), float(self.in_s[p]))
            for p in rows
        ]  # fmt: skip

    def worst(self) -> int | None:
        """Index (in ``pairs``) of the pair with the smallest distance now (None if none)."""
        if self.now.size == 0:
            return None
        return int(np.argmin(self.now))


TREE_BUILD = {"leafsize": 32, "balanced_tree": False}
"""How the monitor builds its k-d trees (one or more per tick): the same answers, built
faster than the defaults (10,000 drones: 3.0 ms per query against 4.9 ms)."""
MAX_SLICES = 16
"""Most time slices of the horizon the pruning searches (one k-d tree query each)."""


def _candidates(
    pos: Array, vel: Array, known: BoolArray, pairs: Pairs, horizon_s: float
) -> tuple[IntArray, IntArray]:
    """(a, b) drone pairs (a < b, pair order) that can conflict within the horizon (a
    superset), by a k-d tree.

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

    none = np.zeros(0, dtype=np.intp)
    r_max = pairs.r_max_m
    idx = np.flatnonzero(known)
    if idx.size < 2:
        return none, none
    q, w = pos[idx] / r_max, vel[idx] / r_max
    speed = np.linalg.norm(w, axis=1)
    thr = pairs.monitor_threshold_max
    reach_all = horizon_s * float(speed.max())
    k = int(min(MAX_SLICES, max(1, np.ceil(reach_all / thr))))
    h = horizon_s / k
    found = []
    for c in (np.arange(k) + 0.5) * h:
        tree = cKDTree(q + c * w, **TREE_BUILD)
        ab = tree.query_pairs(thr + h * float(speed.max()), output_type="ndarray")
        if ab.size == 0:
            continue
        a, b = ab[:, 0], ab[:, 1]
        gap = np.linalg.norm((q[a] - q[b]) + c * (w[a] - w[b]), axis=1)
        keep = gap < thr + 0.5 * h * (speed[a] + speed[b])
        found.append(ab[keep])
    if not found:
        return none, none
    ab = np.concatenate(found)
    a, b = idx[ab[:, 0]], idx[ab[:, 1]]
    key = np.unique(np.minimum(a, b).astype(np.int64) * pairs.n + np.maximum(a, b))
    return (key // pairs.n).astype(np.intp), (key % pairs.n).astype(np.intp)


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
    MonitorResult over the pairs computed (its docstring). In a fleet of more than
    ``PRUNE_ABOVE_PAIRS`` pairs, the pairs too far apart to conflict within the horizon
    (``_candidates``) are left out: memory and time grow with the pairs near each other, not
    with n(n-1)/2; the conflicts are the same as over every pair.
    """
    pos = np.asarray(pos_m, dtype=float)
    vel = np.where(watched[:, None], np.asarray(vel_mps, dtype=float), 0.0)
    known = np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1)
    if pairs.n_pairs > PRUNE_ABOVE_PAIRS:
        i, j = _candidates(pos, vel, known, pairs, horizon_s)
    else:
        i, j = pairs.every.i, pairs.every.j
    active = (watched[i] | watched[j]) & known[i] & known[j]
    ps = pairs.among(i[active], j[active])
    r = ps.radii_m
    dp = (pos[ps.i] - pos[ps.j]) / r
    dv = (vel[ps.i] - vel[ps.j]) / r
    pred, s = _segment_min(dp, dp + horizon_s * dv)
    now = np.linalg.norm(dp, axis=1)
    return MonitorResult(ps, now, pred, s * horizon_s, pred < ps.monitor_threshold)
