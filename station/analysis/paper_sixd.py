"""The paper's 6-D explicit MPC (its Sce. 2): synthesis, cache, and the comparison row.

``station paper --sixd-explicit --horizon 2`` runs ``run_sixd_explicit`` and prints it next
to the per-axis explicit law and the 6-D implicit MPC (``station.analysis.paper.run_paper``).

The 6-D problem is the one ``station.control.impc.ImplicitMPC6D`` solves online (same horizon,
Vc~ with the same l1, l2 defaults, state box, MPI terminal set): its condensed QP is handed
to the n-D mpQP solver as is, and the law is checked against ``ImplicitMPC6D.solve``.

Pure numeric apart from ``time.perf_counter`` for the timings it reports and the law cache
and checkpoint files (in ``station.control.cache_dir()``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from station.control import cache_dir
from station.control.flat import InputLimits, inverse_map
from station.control.impc import ImplicitMPC6D
from station.control.law_nd import ExplicitLawND
from station.control.mpqp_nd import ProblemData, Progress, first_input, solve_mpqp_nd
from station.errors import InfeasibleError, SynthesisError

Array = npt.NDArray[np.float64]

#: bumped whenever the n-D synthesis changes a law: part of the cache key
ALGORITHM_VERSION = 2
#: number of inputs of the 6-D MPC (v in m/s^2)
NU = 3


def law_key(mpc: ImplicitMPC6D) -> str:
    """The cache key of the explicit law of a 6-D MPC: its QP data and the algorithm."""
    blob = json.dumps({"v": ALGORITHM_VERSION, "qp": ProblemData(mpc.qp).fingerprint()})
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def law_path(mpc: ImplicitMPC6D) -> Path:
    return cache_dir() / f"law6d-Np{mpc.horizon}-{law_key(mpc)}.npz"


def checkpoint_path(mpc: ImplicitMPC6D) -> Path:
    """The default checkpoint of a synthesis (next to where the law will be cached)."""
    return cache_dir() / f"law6d-Np{mpc.horizon}-{law_key(mpc)}.ckpt"


def sixd_symmetries(mpc: ImplicitMPC6D) -> list[tuple[Array, Array]]:
    """Generators of the 6-D MPC's symmetries (theta -> T theta, z -> P z): the x flip,
    the y flip and the x-y swap.

    The state is [p_x, dp_x, p_y, dp_y, p_z, dp_z] and each input step [v_x, v_y, v_z]:
    the state box, Vc~ (its facets are symmetric about the v_x and v_y axes and the
    diagonal) and the cost are invariant under them (not under a z flip: thrust and
    gravity make Vc~ asymmetric in v_z). ``ProblemData`` verifies each element of the
    group they generate (order 8), so a Vc~ without these symmetries is refused.
    """
    steps = mpc.qp.H.shape[0] // NU
    flip_x = np.diag([-1.0, -1.0, 1.0, 1.0, 1.0, 1.0])
    flip_y = np.diag([1.0, 1.0, -1.0, -1.0, 1.0, 1.0])
    swap = np.eye(6)[[2, 3, 0, 1, 4, 5]]
    inputs = (np.diag([-1.0, 1.0, 1.0]), np.diag([1.0, -1.0, 1.0]), np.eye(3)[[1, 0, 2]])
    return [
        (t, np.kron(np.eye(steps), u)) for t, u in zip((flip_x, flip_y, swap), inputs, strict=True)
    ]


def synthesize_sixd(
    mpc: ImplicitMPC6D,
    progress: Callable[[Progress], None] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
) -> ExplicitLawND:
    """The explicit law of a 6-D MPC (no cache). See ``station.control.mpqp_nd.solve_mpqp_nd``.

    Raises KeyboardInterrupt after saving ``checkpoint`` when interrupted.
    """
    cpu0 = time.process_time()
    symmetries = sixd_symmetries(mpc)
    sol = solve_mpqp_nd(
        mpc.qp, nu=NU, progress=progress, report_every=50, checkpoint=checkpoint, resume=resume,
        symmetries=symmetries,
    )  # fmt: skip
    if not sol.regions:
        raise SynthesisError("6-D MPC: no critical region")
    t0 = time.perf_counter()
    gains, offs = first_input(sol, NU)
    data = ProblemData(mpc.qp, NU, symmetries)
    meta: dict[str, Any] = {
        "horizon": mpc.horizon, "l1": mpc.l1, "l2": mpc.l2, "qp": sol.fingerprint,
        "synthesis_s": sol.elapsed_s, "qp_solves": sol.qp_solves, "fast_steps": sol.fast_steps,
        "unresolved_facets": sol.unresolved_facets, "repairs": sol.repairs,
        "image_regions": sol.mirrors, "regions_total": len(sol.regions),
        # this process's CPU time (a resumed run: the last segment only)
        "synthesis_cpu_s": time.process_time() - cpu0,
    }  # fmt: skip
    law = ExplicitLawND.from_regions(
        law_key(mpc),
        meta,
        [(r.A, r.b) for r in sol.regions],
        gains,
        offs,
        (np.array([r.lo for r in sol.regions]), np.array([r.hi for r in sol.regions])),
        data.box_lo,
        data.box_hi,
        # the law stores the regions meeting one fundamental domain of the symmetry group
        [(g.T, g.Pu) for g in data.symmetries],
    )
    law.meta["tree_s"] = time.perf_counter() - t0
    return law


def cached_sixd_law(
    mpc: ImplicitMPC6D,
    progress: Callable[[Progress], None] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
) -> tuple[ExplicitLawND, bool]:
    """The law from the cache, synthesized (checkpointing to ``checkpoint`` or the default
    path, which is removed once the law is stored) and stored on a miss. Returns (law, hit)."""
    path = law_path(mpc)
    if path.exists():
        try:
            law = ExplicitLawND.load(path)
            if law.key == law_key(mpc):
                return law, True
        except (OSError, ValueError, KeyError, SynthesisError):
            pass  # a damaged or foreign file is replaced below
    ckpt = Path(checkpoint) if checkpoint is not None else checkpoint_path(mpc)
    law = synthesize_sixd(mpc, progress=progress, checkpoint=ckpt, resume=resume)
    law.save(path)
    if checkpoint is None:
        ckpt.unlink(missing_ok=True)  # hundreds of MB, and the law is cached now
    return law, False


def sample_feasible(
    mpc: ImplicitMPC6D, n: int, seed: int = 0, max_draws: int = 5_000_000
) -> tuple[Array, Array, int]:
    """States drawn uniformly in the state box X where the 6-D QP is feasible.

    Returns
    -------
    states (n, 6), the QP's first inputs there (n, 3) in m/s^2, and the number of draws.
    """
    rng = np.random.default_rng(seed)
    cx, cv = mpc.state_halfspaces
    hi = cv[:6]
    states: list[Array] = []
    inputs: list[Array] = []
    draws = 0
    while len(states) < n and draws < max_draws:
        batch = (2.0 * rng.random((4096, 6)) - 1.0) * hi
        draws += len(batch)
        for z in batch:
            try:
                res = mpc.solve(z)
            except InfeasibleError:
                continue
            states.append(z)
            inputs.append(res.v)
            if len(states) == n:
                break
    return np.array(states).reshape(-1, 6), np.array(inputs).reshape(-1, 3), draws


def run_sixd_explicit(
    horizon: int,
    law: ExplicitLawND | None = None,
    samples: int = 10_000,
    seed: int = 0,
    progress: Callable[[Progress], None] | None = None,
    checkpoint: str | Path | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """The 6-D explicit MPC on the paper's study (spec section 8) and its verification.

    The law is taken from the cache (or synthesized) unless given. The closed loop is the
    exact-linearized model from the paper's initial state for 60 s; each step is located,
    evaluated and mapped to (T, phi, theta) like the per-axis explicit step of ``run_paper``.
    The law is then compared with ``ImplicitMPC6D.solve`` on ``samples`` sampled feasible
    states (max |u - u_QP|, and the fraction of them the law locates: the coverage).
    """
    from station.analysis.paper import DURATION_S, PAPER_X0, PAPER_YAW_RAD, rms_cm, simulate

    limits = InputLimits.paper()
    mpc = ImplicitMPC6D(horizon, limits=limits)
    hit = law is not None
    if law is None:
        law, hit = cached_sixd_law(mpc, progress=progress, checkpoint=checkpoint, resume=resume)
    steps = round(DURATION_S / mpc.ts_s)

    def explicit_step(xi: Array) -> Array:
        v, reg = law.evaluate_one(xi.reshape(6))
        if reg < 0:
            raise InfeasibleError(f"state {xi.reshape(6).tolist()} left the law's regions")
        inverse_map(v[None], [PAPER_YAW_RAD])
        return v

    xi, v_cl, dt = simulate(explicit_step, PAPER_X0, steps, mpc.ts_s)
    v_qp_cl = np.array([mpc.step(xi[k].reshape(6)) for k in range(steps)])
    rms, rms_axis = rms_cm(xi[:, :, 0])

    states, u_qp, draws = sample_feasible(mpc, samples, seed)
    u, reg = law.evaluate(states)
    located = reg >= 0
    diff = np.abs(u[located] - u_qp[located])
    return {
        "horizon": horizon,
        "l1": mpc.l1,
        "l2": mpc.l2,
        "regions": int(law.meta.get("regions_total", law.n_regions)),
        "regions_stored": law.n_regions,
        "cached": hit,
        "synthesis_s": float(law.meta.get("synthesis_s", float("nan"))),
        "tree_s": float(law.meta.get("tree_s", float("nan"))),
        "synthesis_cpu_s": float(law.meta.get("synthesis_cpu_s", float("nan"))),
        "image_regions": int(law.meta.get("image_regions", 0)),
        "qp_solves": int(law.meta.get("qp_solves", 0)),
        "unresolved_facets": int(law.meta.get("unresolved_facets", 0)),
        "repairs": int(law.meta.get("repairs", 0)),
        "storage_bytes": law.nbytes,
        "size_mb": law.nbytes / 1e6,
        "tree_nodes": law.n_nodes,
        "tree_levels": len(law.level_ptr) - 1,
        "mean_step_ms": float(np.mean(dt) * 1e3),
        "max_step_ms": float(np.max(dt) * 1e3),
        "rms_cm": rms,
        "rms_axis_cm": dict(zip("xyz", rms_axis, strict=True)),
        "closed_loop_max_abs_u_diff_vs_qp": float(np.max(np.abs(v_cl - v_qp_cl))),
        "samples": len(states),
        "sample_draws": draws,
        "coverage": float(np.mean(located)) if len(states) else float("nan"),
        "max_abs_u_diff_vs_qp": float(diff.max()) if len(diff) else float("nan"),
    }


# ---- the command ------------------------------------------------------------------------------
def comparison(horizon: int, sixd: dict[str, Any], samples: int = 2000) -> list[dict[str, Any]]:
    """The table rows: per-axis explicit law, 6-D implicit MPC, 6-D explicit MPC."""
    from station.analysis.paper import run_paper
    from station.control import AxisProblem, synthesize

    t0 = time.perf_counter()
    laws = [synthesize(AxisProblem.paper(a, horizon)) for a in "xyz"]
    synth_s = time.perf_counter() - t0
    res = run_paper(horizon, laws=laws, impc=True)
    return [
        {"controller": "per-axis explicit", "regions": sum(res["regions"].values()),
         "synthesis_s": synth_s, "storage_MB": res["size_mb"],
         "step_ms": res["mean_step_ms"], "max_step_ms": res.get("max_step_ms", ""),
         "rms_cm": res["rms_cm"]},
        {"controller": "6-D implicit (daqp)", "regions": "-", "synthesis_s": "-",
         "storage_MB": "-", "step_ms": res["impc"]["mean_step_ms"],
         "max_step_ms": res["impc"].get("max_step_ms", ""), "rms_cm": res["impc"]["rms_cm"]},
        {"controller": "6-D explicit", "regions": sixd["regions"],
         "synthesis_s": sixd["synthesis_s"], "storage_MB": sixd["size_mb"],
         "step_ms": sixd["mean_step_ms"], "max_step_ms": sixd["max_step_ms"],
         "rms_cm": sixd["rms_cm"]},
    ]  # fmt: skip
