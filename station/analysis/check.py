"""Re-running the controller on a log: is each recorded setpoint what the laws give?

    result = check(log)          # CheckResult: compared, max |recorded - recomputed|, ok

What ``check`` needs. The controller is re-run on exactly the inputs the station fed it: for each
recorded setpoint of a controlled mode, the state sample the station used and the reference of
the same tick. See ``inputs_of`` for how they are found (an explicit record, else inference).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from station.analysis.logs import CONTROLLED_MODES, Array, IntArray, RunLog, ints, seconds, vecs
from station.mission.planning import build_controller, build_mission

CHECK_ATOL = 1e-9
"""Largest |recorded - recomputed| accepted by ``check`` (m/s^2 for thrust and v, rad for
angles). The station and the replay run the same float64 code on the same inputs (JSON keeps
every float exactly: it is written as the shortest repr that reads back to the same double), so
with the same law file the difference is exactly 0. The margin covers what may legitimately
differ: a law re-synthesized on another machine (gains agree to ~1e-13, see ``station
verify``), a libm whose sin/cos/arctan differ in the last bit, summation order in numpy. Any
change of the law, the inputs or the inverse map moves a setpoint by far more (a 1 mm change of
position moves v by ~1e-3 m/s^2)."""


# --- re-running the controller ----------------------------------------------------------------


@dataclass(frozen=True)
class TickInputs:
    """What the controller was fed for a batch of k setpoints.

    index : (k, 2) rows of (drone number in ``drones``, setpoint index in that drone's log).
    pos_m, vel_mps : (k, 3).  yaw_rad : (k,).  ref_pos_m, ref_vel_mps, ref_acc_mps2 : (k, 3);
    ref_acc_mps2 is the reference input the controller got: the recorded reference's
    acceleration minus the recorded hover-thrust estimate (``/<drone>/input`` dist_mps2).
    tick_ns : (k,) the setpoint stamp (one tick shares one stamp).
    explicit : (k,) bool, the state came from an ``/<drone>/input`` record.
    maybe_dead_reckoned : (k,) bool, an inferred state old enough that the station may have
    flown the drone on its dead-reckoned prediction instead (see ``inputs_of``).
    unmatched : controlled setpoints without a state or reference before them (left out).
    """

    drones: list[str]
    index: IntArray
    pos_m: Array
    vel_mps: Array
    yaw_rad: Array
    ref_pos_m: Array
    ref_vel_mps: Array
    ref_acc_mps2: Array
    tick_ns: IntArray
    explicit: npt.NDArray[np.bool_]
    maybe_dead_reckoned: npt.NDArray[np.bool_]
    unmatched: int


def inputs_of(log: RunLog, stale_s: float = math.inf, ts_s: float = 0.1) -> TickInputs:
    """The controller's inputs for every setpoint of a controlled (airborne) mode.

    Reference: the drone's reference record with the setpoint's ``stamp_ns`` (the station
    stamps both with the tick's time); else the latest one logged at or before the setpoint.

    State, explicit: the ``/<drone>/input`` record with the setpoint's ``stamp_ns``, if the
    station wrote one (exactly the arrays it passed to the controller).

    State, inferred otherwise: the drone's latest state *logged* (MCAP log time) at or before
    the setpoint, ties broken by file order. The station's runner logs a state only when a tick
    takes it (the newest per drone) and logs it, the tick's references and its setpoints with
    one log time, so this is the state that tick used, with one exception: a drone whose state
    is older than ``stale_s`` is flown on a dead-reckoned prediction (``mission.step``), which
    the log does not hold. Such setpoints (state logged more than ``stale_s - ts_s / 2`` before
    the setpoint: the age is measured on another clock, so the boundary tick is included) are
    flagged ``maybe_dead_reckoned``.
    """
    names = list(log.drones)
    rows: list[tuple[int, int]] = []
    pos, vel, yaw, rp, rv, ra, tick, explicit, dead = [], [], [], [], [], [], [], [], []
    unmatched = 0
    stale_ns = (stale_s - 0.5 * ts_s) * 1e9
    for di, name in enumerate(names):
        d = log.drones[name]
        controlled = [j for j, m in enumerate(d.sp_mode) if m in CONTROLLED_MODES]
        if not controlled:
            continue
        s_order = np.argsort(d.state_log_ns, kind="stable")
        s_log = d.state_log_ns[s_order]
        r_by_stamp = {int(t): j for j, t in enumerate(d.ref_t_ns)}
        r_order = np.argsort(d.ref_log_ns, kind="stable")
        r_log = d.ref_log_ns[r_order]
        for j in controlled:
            stamp = int(d.sp_t_ns[j])
            ri = r_by_stamp.get(stamp)
            if ri is None:
                k = int(np.searchsorted(r_log, d.sp_log_ns[j], side="right")) - 1
                ri = int(r_order[k]) if k >= 0 else None
            given = d.inputs.get(stamp)
            si = int(np.searchsorted(s_log, d.sp_log_ns[j], side="right")) - 1
            if ri is None or (given is None and si < 0):
                unmatched += 1
                continue
            if given is not None:
                p, v, y, _ = given
                pos.append(p)
                vel.append(v)
                yaw.append(y)
                dead.append(False)
            else:
                s = int(s_order[si])
                pos.append(d.state_pos_m[s])
                vel.append(d.state_vel_mps[s])
                yaw.append(d.state_yaw_rad[s])
                dead.append(bool(d.sp_log_ns[j] - s_log[si] > stale_ns))
            explicit.append(given is not None)
            rows.append((di, j))
            rp.append(d.ref_pos_m[ri])
            rv.append(d.ref_vel_mps[ri])
            # the controller got the reference input minus the hover-thrust estimate
            ra.append(np.asarray(d.ref_acc_mps2[ri]) - np.asarray(d.input_dist.get(stamp, 0.0)))
            tick.append(stamp)
    return TickInputs(
        drones=names,
        index=np.array(rows, dtype=np.int64).reshape(-1, 2),
        pos_m=vecs(pos),
        vel_mps=vecs(vel),
        yaw_rad=np.array(yaw, dtype=float),
        ref_pos_m=vecs(rp),
        ref_vel_mps=vecs(rv),
        ref_acc_mps2=vecs(ra),
        tick_ns=ints(tick),
        explicit=np.array(explicit, dtype=bool),
        maybe_dead_reckoned=np.array(dead, dtype=bool),
        unmatched=unmatched,
    )


ControllerFactory = Callable[[Any, Sequence[str]], Any]
"""``factory(fleet, drone_ids) -> controller`` with ``.step(...)`` and ``.law_keys``."""


def default_controller(
    fleet: Any, drone_ids: Sequence[str], on_synthesize: Callable[[Any], None] | None = None
) -> Any:
    """The controller ``station up`` flies the recorded fleet with: the mission reference of
    the fleet file and the tracking controller built for it (``station.mission.planning``),
    its laws from the law cache (``on_synthesize(problem)`` is called before a missing law is
    synthesized)."""
    return build_controller(fleet, build_mission(fleet), on_synthesize)


_QUANTITIES = ("thrust", "roll", "pitch", "v")


@dataclass(frozen=True)
class CheckResult:
    """The controller re-run against the recorded setpoints.

    compared : setpoints re-run and compared.  explicit : of those, with a recorded input.
    skipped : setpoints that differ but whose state may have been dead-reckoned (not in the
    log: not counted as a difference).  unmatched : controlled setpoints without inputs.
    max_abs : largest |recorded - recomputed| per quantity over the compared setpoints.
    worst : where the largest difference is (drone, t_s, quantity, recorded, recomputed).
    exceed : compared setpoints beyond the tolerance.  laws_recorded, laws_rebuilt : hash per
    axis; laws_ok : they agree.  tolerance : CHECK_ATOL.
    ok : laws agree, something was compared, nothing beyond the tolerance.
    """

    compared: int
    explicit: int
    skipped: int
    unmatched: int
    max_abs: dict[str, float]
    worst: dict[str, Any] | None
    exceed: int
    laws_recorded: dict[str, str]
    laws_rebuilt: dict[str, str]
    laws_ok: bool
    tolerance: float
    ok: bool
    problems: list[str]
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "compared": self.compared,
            "explicit_inputs": self.explicit,
            "skipped_dead_reckoned": self.skipped,
            "unmatched": self.unmatched,
            "tolerance": self.tolerance,
            "max_abs": self.max_abs,
            "exceed": self.exceed,
            "worst": self.worst,
            "laws_ok": self.laws_ok,
            "laws_recorded": self.laws_recorded,
            "laws_rebuilt": self.laws_rebuilt,
            "problems": self.problems,
            "notes": self.notes,
        }


def _law_keys(controller: Any) -> dict[str, str]:
    keys = controller.law_keys
    if isinstance(keys, Mapping):
        return {str(k): str(v) for k, v in keys.items()}
    return {a: str(k) for a, k in zip("xyz", keys, strict=True)}


def _law_digests(controller: Any) -> dict[str, str]:
    laws = getattr(controller, "laws", None)
    if laws is None:
        return {}
    return {f"{a}_digest": law.digest() for a, law in zip("xyz", laws, strict=True)}


def _laws_agree(recorded: Mapping[str, str], rebuilt: Mapping[str, str]) -> bool:
    """Every rebuilt key is recorded with the same value; recorded keys that the replay does
    not compute are ignored (a digest is compared when both sides have it)."""
    return bool(recorded) and all(str(recorded.get(k)) == v for k, v in rebuilt.items())


def _law_verdict(log: RunLog, ctrl: Any) -> tuple[bool, dict[str, str], list[str], list[str]]:
    """Do the rebuilt laws equal the recorded ones? (ok, rebuilt keys, problems, notes)."""
    problems: list[str] = []
    notes: list[str] = []
    rebuilt = _law_keys(ctrl)
    digests = _law_digests(ctrl)
    laws_ok = _laws_agree(log.laws, rebuilt) and all(
        log.laws[k] == v for k, v in digests.items() if k in log.laws
    )
    rebuilt = {**rebuilt, **digests}
    if not log.laws:
        problems.append("the log has no 'laws' metadata record: cannot confirm the law")
    elif not laws_ok:
        problems.append(f"law hashes differ: recorded {log.laws}, rebuilt {rebuilt}")
    if laws_ok and not any(k in log.laws for k in digests):
        notes.append(
            "the log records problem hashes only: a law synthesized differently for the same "
            "problem would pass the hash check (the setpoint comparison still catches it)"
        )
    return laws_ok, rebuilt, problems, notes


def _rerun(ctrl: Any, inp: TickInputs) -> tuple[Array, Array]:
    """The controller stepped once per recorded tick, in time order: (u (k, 3), v (k, 3))."""
    k = len(inp.index)
    new_u, new_v = np.zeros((k, 3)), np.zeros((k, 3))
    order = np.argsort(inp.tick_ns, kind="stable")
    _, starts = np.unique(inp.tick_ns[order], return_index=True)
    bounds = [*starts.tolist(), k]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        sel = order[a:b]
        out = ctrl.step(
            inp.pos_m[sel], inp.vel_mps[sel], inp.yaw_rad[sel],
            inp.ref_pos_m[sel], inp.ref_vel_mps[sel], inp.ref_acc_mps2[sel],
        )  # fmt: skip
        new_u[sel] = np.asarray(out.u, dtype=float).reshape(-1, 3)
        new_v[sel] = np.asarray(out.v_mps2, dtype=float).reshape(-1, 3)
    return new_u, new_v


def check(
    log: RunLog,
    factory: ControllerFactory | None = None,
    tolerance: float = CHECK_ATOL,
) -> CheckResult:
    """Re-run the tracking controller on the recorded inputs; compare with the setpoints.

    The controller is rebuilt from the recorded fleet file (its law hashes must equal the
    recorded ones) and stepped once per tick with that tick's drones as one batch, in time
    order. Thrust, roll, pitch and the flat input v of each setpoint are compared.

    Raises
    ------
    ConfigError
        The log holds no valid fleet file.
    """
    fleet = log.fleet()
    ctrl = (factory or default_controller)(fleet, list(log.drones))
    laws_ok, rebuilt, problems, notes = _law_verdict(log, ctrl)
    c = fleet.controller
    inp = inputs_of(log, stale_s=c.stale_state_s, ts_s=c.ts_s)
    k = len(inp.index)
    rec_u, rec_v = np.zeros((k, 3)), np.zeros((k, 3))
    for row, (di, j) in enumerate(inp.index):
        d = log.drones[inp.drones[di]]
        rec_u[row], rec_v[row] = d.sp_u[j], d.sp_v_mps2[j]
    new_u, new_v = _rerun(ctrl, inp)
    diff = np.column_stack([np.abs(rec_u - new_u), np.abs(rec_v - new_v).max(axis=1)])
    diff = np.where(np.isnan(diff), np.inf, diff)  # NaN is a difference, never agreement
    beyond = diff.max(axis=1) > tolerance if k else np.zeros(0, dtype=bool)
    skip = beyond & inp.maybe_dead_reckoned
    keep = ~skip
    exceed = int((beyond & keep).sum())
    compared = int(keep.sum())
    max_abs = {
        q: float(diff[keep, i].max()) if compared else 0.0 for i, q in enumerate(_QUANTITIES)
    }
    worst = None
    if compared:
        masked = np.where(keep[:, None], diff, -1.0)
        row, col = (int(i) for i in np.unravel_index(int(np.argmax(masked)), masked.shape))
        q = _QUANTITIES[col]
        di, _ = inp.index[row]
        worst = {
            "drone": inp.drones[di],
            "t_s": seconds(inp.tick_ns[row], log.first_log_ns),
            "quantity": q,
            "recorded": rec_v[row].tolist() if q == "v" else float(rec_u[row, col]),
            "recomputed": new_v[row].tolist() if q == "v" else float(new_u[row, col]),
            "abs_diff": float(diff[row, col]),
        }
    if compared == 0:
        problems.append("no setpoint of an airborne mode with a state and reference to re-run")
    if exceed:
        problems.append(f"{exceed} of {compared} setpoints differ by more than {tolerance:g}")
    if skip.any():
        notes.append(
            f"{int(skip.sum())} setpoints of drones whose state was stale were not compared: "
            "the station flew them on a dead-reckoned state the log does not hold"
        )
    ok = laws_ok and compared > 0 and exceed == 0
    return CheckResult(
        compared,
        int(inp.explicit[keep].sum()),
        int(skip.sum()),
        inp.unmatched,
        max_abs,
        worst,
        exceed,
        dict(log.laws),
        rebuilt,
        laws_ok,
        tolerance,
        ok,
        problems,
        notes,
    )
