"""Closed-loop tracking scenarios: the paper's Test 1 and Test 2 on the linearized model.

``station track --scenario circle|square|setpoint`` runs ``run_scenario``: four drones (or one)
start at rest off their reference and fly it with the fleet's tracking controller, on the
exact-linearized plant or through the nonlinear model.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from station.control.flat import in_U, input_map
from station.control.mpc import double_integrator
from station.control.tracking import AXES, DEFAULT_L1, DEFAULT_L2, TrackingController
from station.errors import ConfigError
from trajectories import Reference

Array = npt.NDArray[np.float64]


SCENARIOS = ("circle", "square", "setpoint")


def scenario_reference(name: str) -> Reference:
    """The reference of a scenario of the paper's experiments (spec section 8).

    - ``circle`` (Test 2a): 4 drones evenly spaced on a circle of radius 0.5 m about (0, 0)
      at 1 m, 10 s per lap, 2 laps, with 2 s spin-up and spin-down (starts and ends at rest).
    - ``square`` (Test 2b): 4 drones in a 0.8 m square formation at 1 m whose centre follows
      a rounded square (control polygon 0.6 m), 12 s per lap, 1 lap, 2 s spin-up/down.
    - ``setpoint`` (Test 1): 1 drone, minimum-jerk transfer from (0, 0, 0.5) m to the
      set-point (0.6, 0.6, 0.8) m, then held.
    """
    from trajectories import circle, setpoint, square_formation

    if name == "circle":
        return circle((0.0, 0.0), 0.5, 1.0, 10.0, n_drones=4, laps=2, spin_s=2.0)
    if name == "square":
        return square_formation(
            0.8, (0.0, 0.0), 1.0, 12.0, path="rounded_square", path_size_m=0.6,
            n_drones=4, laps=1, spin_s=2.0,
        )  # fmt: skip
    if name == "setpoint":
        return setpoint((0.0, 0.0, 0.5), (0.6, 0.6, 0.8))
    raise ConfigError(f"scenario must be one of {', '.join(SCENARIOS)}; got {name!r}")


def _axes_dict(x: Array) -> dict[str, float]:
    return {a: float(x[i]) for i, a in enumerate(AXES)}


def run_scenario(
    name: str,
    offset_m: Sequence[float] = (0.3, 0.3, 0.2),
    horizon: int = 30,
    *,
    plant: str = "linear",
    yaw_rad: float = 0.4,
    settle_s: float = 5.0,
    transient_s: float = 5.0,
    l1: int = DEFAULT_L1,
    l2: int = DEFAULT_L2,
    controller: TrackingController | None = None,
    timer: Callable[[], float] | None = None,
) -> dict:
    """Fly a scenario in closed loop and report tracking errors and input-set membership.

    Every drone starts at rest at its reference's first point plus ``offset_m``. Each step
    the controller sees the reference at t_k = k ts, and the plant is
    xi(k+1) = A xi(k) + B a(k) per axis with a = v (``plant="linear"``, the exact-linearized
    model) or a = h(u, yaw) (``plant="nonlinear"``, spec eq. 2, u after the map (4)). The
    run lasts the reference's duration plus ``settle_s``.

    Parameters
    ----------
    name : "circle", "square" or "setpoint" (see :func:`scenario_reference`).
    offset_m : (3,) initial position offset from the reference (m).
    yaw_rad : the drones' constant yaw (rad); non-zero so the map (4) is exercised.
    transient_s : errors from this time on make the ``*_after_transient`` figures.
    controller : reuse a controller (built from the scenario's reference when None).
    timer : a clock in seconds (e.g. ``time.perf_counter``) to time the steps; no timing
        when None (this function reads no clock itself).

    Returns
    -------
    dict (JSON-ready): ``rms_cm`` per drone (sum over axes of the per-axis RMS position error
    over every sample, the paper's definition), ``rms_axis_cm`` per drone, the same after the
    transient, ``inside_U`` (fraction of drone-steps with u in U, no tolerance),
    ``boxes`` (tracking box per axis), ``vref_box``, ``fallback_steps`` / ``clipped_steps``
    / ``outside_law_steps`` per drone, the law sizes and keys, and ``mean_step_ms`` with a
    timer.
    """
    if plant not in ("linear", "nonlinear"):
        raise ConfigError(f"plant must be 'linear' or 'nonlinear', got {plant!r}")
    off = np.asarray(offset_m, dtype=float).reshape(-1)
    if off.shape != (3,) or not np.all(np.isfinite(off)):
        raise ConfigError(f"offset_m must be 3 finite numbers (m), got {offset_m!r}")
    ref = scenario_reference(name)
    ctrl = controller or TrackingController.from_reference(ref, horizon=horizon, l1=l1, l2=l2)
    ts = ctrl.ts_s
    steps = int(round((ref.duration_s + settle_s) / ts))
    t = np.arange(steps + 1) * ts
    rs = ref.evaluate(t)  # (n_drones, steps + 1, 3)
    n = ref.n_drones
    a_mat, b_mat = double_integrator(ts)
    pos = rs.pos_m[:, 0] + off
    vel = np.zeros((n, 3))
    yaw = np.full(n, float(yaw_rad))
    err = np.empty((steps + 1, n, 3))
    inside = np.empty((steps, n), dtype=bool)
    fallback = np.zeros(n, dtype=int)
    clipped = np.zeros(n, dtype=int)
    outside = np.zeros(n, dtype=int)
    dt = np.empty(steps)
    for k in range(steps):
        err[k] = pos - rs.pos_m[:, k]
        t0 = timer() if timer else 0.0
        o = ctrl.step(pos, vel, yaw, rs.pos_m[:, k], rs.vel_mps[:, k], rs.acc_mps2[:, k])
        dt[k] = (timer() - t0) if timer else 0.0
        inside[k] = in_U(o.u, ctrl.limits) & np.all(np.isfinite(o.u), axis=1)
        fallback += o.fallback
        clipped += o.clipped
        outside += ~np.all(o.in_law, axis=1)
        acc = o.v_mps2 if plant == "linear" else input_map(o.u, yaw)
        pos, vel = (
            a_mat[0, 0] * pos + a_mat[0, 1] * vel + b_mat[0, 0] * acc,
            a_mat[1, 0] * pos + a_mat[1, 1] * vel + b_mat[1, 0] * acc,
        )
    err[steps] = pos - rs.pos_m[:, steps]
    rms_axis = np.sqrt(np.mean(err**2, axis=0)) * 100.0  # (n, 3) cm
    late = err[t >= transient_s - 1e-9]
    rms_late = np.sqrt(np.mean(late**2, axis=0)) * 100.0
    out = {
        "scenario": name,
        "horizon": ctrl.horizon,
        "plant": plant,
        "n_drones": n,
        "duration_s": float(t[-1]),
        "steps": steps,
        "offset_m": off.tolist(),
        "yaw_rad": float(yaw_rad),
        "transient_s": transient_s,
        "rms_cm": rms_axis.sum(axis=1).tolist(),
        "rms_axis_cm": [_axes_dict(r) for r in rms_axis],
        "rms_after_transient_cm": rms_late.sum(axis=1).tolist(),
        "rms_axis_after_transient_cm": [_axes_dict(r) for r in rms_late],
        "max_err_after_transient_cm": (np.max(np.abs(late), axis=(0, 2)) * 100.0).tolist(),
        "inside_U": float(np.mean(inside)),
        "fallback_steps": fallback.tolist(),
        "clipped_steps": clipped.tolist(),
        "outside_law_steps": outside.tolist(),
        "boxes": {
            a: {"lo": float(ctrl.box.lo_mps2[i]), "hi": float(ctrl.box.hi_mps2[i])}
            for i, a in enumerate(AXES)
        },
        "regions": {a: law.n_regions for a, law in zip(AXES, ctrl.laws, strict=True)},
        "law_keys": dict(zip(AXES, ctrl.law_keys, strict=True)),
        "vc_tilde": {"l1": ctrl.l1, "l2": ctrl.l2},
    }
    if ctrl.vref_lo is not None and ctrl.vref_hi is not None:
        out["vref_box"] = {
            a: {"lo": float(ctrl.vref_lo[i]), "hi": float(ctrl.vref_hi[i])}
            for i, a in enumerate(AXES)
        }
    if timer:
        out["mean_step_ms"] = float(np.mean(dt) * 1e3)
        out["max_step_ms"] = float(np.max(dt) * 1e3)
    return out
