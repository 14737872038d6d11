"""The paper's simulation study (spec section 8): explicit per-axis laws, the same laws through
the nonlinear model, and the 6-D implicit MPC, 60 s from the paper's initial states.

Pure numeric apart from ``time.perf_counter`` for the per-step timings it reports.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from station.control import AxisProblem, ExplicitLaw, LawSet
from station.control.flat import InputLimits, input_map, inverse_map
from station.control.impc import ImplicitMPC6D
from station.control.mpc import double_integrator
from station.control.online import OnlineAxisMPC

#: xi_x, xi_y, xi_z at t = 0 (spec section 8): rows are axes, columns [p (m), dp (m/s)]
PAPER_X0 = np.array([[1.25, -0.8], [0.0, 0.2], [0.5, 0.2]])
DURATION_S = 60.0
#: constant yaw of the nonlinear run (rad): non-zero so that the map (4) is exercised
PAPER_YAW_RAD = 0.4


def rms_cm(pos_m: np.ndarray) -> tuple[float, list[float]]:
    """The paper's RMS error: sum over axes of the RMS position error, samples t=0..60 s.

    pos_m : (n_samples, 3). Returns (sum in cm, per-axis in cm).
    """
    per_axis = np.sqrt(np.mean(pos_m**2, axis=0)) * 100.0
    return float(per_axis.sum()), per_axis.tolist()


def simulate(
    controller: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, steps: int, ts_s: float,
    plant: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Closed loop. controller: xi (3, 2) -> v (3,); plant maps (xi, v) to the acceleration
    actually applied (default: v itself, the exact-linearized model).

    Returns xi (steps + 1, 3, 2), v (steps, 3), step times (steps,) in seconds.
    """
    a, b = double_integrator(ts_s)
    xi = np.zeros((steps + 1, 3, 2))
    xi[0] = x0
    vs = np.zeros((steps, 3))
    dt = np.zeros(steps)
    for k in range(steps):
        t0 = time.perf_counter()
        v = controller(xi[k])
        dt[k] = time.perf_counter() - t0
        acc = v if plant is None else plant(xi[k], v)
        vs[k] = v
        xi[k + 1] = xi[k] @ a.T + acc[:, None] * b[:, 0]
    return xi, vs, dt


def run_paper(horizon: int, laws: list[ExplicitLaw] | None = None, impc: bool = True) -> dict:
    """Reproduce the study for one horizon. ``laws`` (x, y, z) are synthesized when omitted."""
    from station.control import synthesize

    problems = [AxisProblem.paper(a, horizon) for a in "xyz"]
    laws = laws or [synthesize(p) for p in problems]
    ls = LawSet(laws)
    ts = problems[0].ts_s
    steps = round(DURATION_S / ts)
    limits = InputLimits.paper()

    def explicit(xi: np.ndarray) -> np.ndarray:
        u, reg = ls.evaluate(xi[:, None, :])
        if np.any(reg < 0):
            raise RuntimeError(f"state {xi.tolist()} left the feasible set")
        return u[:, 0]

    def explicit_step(xi: np.ndarray) -> np.ndarray:
        # what the station does per drone and step: locate, evaluate, map to (T, phi, theta)
        v = explicit(xi)
        inverse_map(v[None], [PAPER_YAW_RAD])
        return v

    xi_lin, v_lin, dt_lin = simulate(explicit_step, PAPER_X0, steps, ts)

    def nonlinear(_xi: np.ndarray, v: np.ndarray) -> np.ndarray:
        u = inverse_map(v[None], [PAPER_YAW_RAD])
        return input_map(u, [PAPER_YAW_RAD])[0]

    xi_nl, _, _ = simulate(explicit, PAPER_X0, steps, ts, plant=nonlinear)

    online = [OnlineAxisMPC(p) for p in problems]
    v_qp = np.array([[online[i].solve(xi_lin[k, i]).v0 for i in range(3)] for k in range(steps)])
    rms, rms_axis = rms_cm(xi_lin[:, :, 0])
    out = {
        "horizon": horizon,
        "regions": {a: law.n_regions for a, law in zip("xyz", laws, strict=True)},
        "size_mb": sum(law.nbytes for law in laws) / 1e6,
        "mean_step_ms": float(np.mean(dt_lin) * 1e3),
        "max_step_ms": float(np.max(dt_lin) * 1e3),
        "rms_cm": rms,
        "rms_axis_cm": dict(zip("xyz", rms_axis, strict=True)),
        "nonlinear_rms_cm": rms_cm(xi_nl[:, :, 0])[0],
        "max_nonlinear_gap_m": float(np.max(np.abs(xi_nl - xi_lin))),
        "max_abs_u_diff_vs_qp": float(np.max(np.abs(v_qp - v_lin))),
        "max_input_use": {
            a: float(np.max(np.abs(v_lin[:, i])) / p.u_max_mps2)
            for i, (a, p) in enumerate(zip("xyz", problems, strict=True))
        },  # fmt: skip
    }
    if impc:
        mpc6 = ImplicitMPC6D(horizon, limits=limits)

        def implicit(xi: np.ndarray) -> np.ndarray:
            return mpc6.step(xi.reshape(6))

        xi_6, _, dt_6 = simulate(implicit, PAPER_X0, steps, ts)
        out["impc"] = {
            "mean_step_ms": float(np.mean(dt_6) * 1e3),
            "max_step_ms": float(np.max(dt_6) * 1e3),
            "rms_cm": rms_cm(xi_6[:, :, 0])[0],
        }
    return out
