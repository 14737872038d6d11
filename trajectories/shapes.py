"""Reference shapes: set-point, take-off, landing, hold, circle, square formation, waypoints.

Pure numpy/scipy. Every function returns a :class:`~trajectories.reference.Reference` for a
whole fleet (one drone is a fleet of one). All curves are quintic B-splines (degree 5), so
position, velocity, acceleration (v_ref) and jerk are continuous inside a segment; the
rest-to-rest shapes start and end with zero velocity and acceleration, so they concatenate
smoothly with each other.

Positions are in metres in the motion-capture frame, z up.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt
import scipy.linalg
from scipy.interpolate import BSpline, make_interp_spline

from station.errors import ConfigError
from trajectories.reference import Reference, Segment

Array = npt.NDArray[np.float64]

DEGREE = 5
# Peaks of the quintic smoothstep s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 on [0, 1]:
# max s' = 15/8 at tau = 1/2, max |s''| = 10/sqrt(3) at tau = 1/2 -+ sqrt(3)/6.
_SMOOTHSTEP_PEAK_VEL = 15.0 / 8.0
_SMOOTHSTEP_PEAK_ACC = 10.0 / np.sqrt(3.0)


def _fleet_points(p: npt.ArrayLike, what: str) -> Array:
    """(n_drones, 3) from (3,) or (n_drones, 3)."""
    a = np.asarray(p, dtype=float)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] != 3:
        raise ConfigError(f"{what} must be (3,) or (n_drones, 3) metres, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{what} has non-finite entries")
    return a


def _positive(value: float, what: str) -> float:
    if not np.isfinite(value) or value <= 0.0:
        raise ConfigError(f"{what} must be > 0, got {value}")
    return float(value)


def _rest_to_rest_spline(p0: Array, p1: Array, duration_s: float) -> BSpline:
    """Quintic from p0 to p1 with zero velocity and acceleration at both ends.

    One knot interval with coefficients (p0, p0, p0, p1, p1, p1): in the Bernstein basis this
    is p0 + (p1 - p0) s(t / T) with the quintic smoothstep s, the minimum-jerk rest-to-rest
    motion along the straight line.
    """
    knots = np.concatenate([np.zeros(DEGREE + 1), np.full(DEGREE + 1, duration_s)])
    coef = np.stack([p0, p0, p0, p1, p1, p1])  # (6, n_drones, 3)
    return BSpline(knots, coef, DEGREE)


def setpoint(
    start_m: npt.ArrayLike,
    target_m: npt.ArrayLike,
    *,
    duration_s: float | None = None,
    max_speed_mps: float = 0.5,
    max_accel_mps2: float = 1.0,
    min_duration_s: float = 1.0,
    name: str = "setpoint",
) -> Reference:
    """Smooth rest-to-rest transfer from the current position to a target, then hold.

    The path is the straight line, timed by the quintic smoothstep (minimum jerk). The whole
    fleet moves in the same time, set by the drone with the longest way to go.

    Parameters
    ----------
    start_m : (3,) or (n_drones, 3) current positions (m).
    target_m : (3,) or (n_drones, 3) targets (m); broadcast against ``start_m``.
    duration_s : transfer time (s); if None, the shortest time for which the speed stays
        within ``max_speed_mps`` and the acceleration norm within ``max_accel_mps2``, but at
        least ``min_duration_s``.
    name : segment label for messages (e.g. the paper's Test 1 goes to (0.6, 0.6, 0.8) m).

    Returns
    -------
    Reference with one segment of duration ``duration_s``.
    """
    p0 = _fleet_points(start_m, "start_m")
    p1 = np.broadcast_to(np.asarray(target_m, dtype=float), p0.shape).copy()
    p1 = _fleet_points(p1, "target_m")
    if duration_s is None:
        dist = float(np.max(np.linalg.norm(p1 - p0, axis=1)))
        vmax = _positive(max_speed_mps, "max_speed_mps")
        amax = _positive(max_accel_mps2, "max_accel_mps2")
        duration_s = max(
            _SMOOTHSTEP_PEAK_VEL * dist / vmax,
            np.sqrt(_SMOOTHSTEP_PEAK_ACC * dist / amax),
            _positive(min_duration_s, "min_duration_s"),
        )
    duration_s = _positive(float(duration_s), "duration_s")
    return Reference((Segment(name, _rest_to_rest_spline(p0, p1, duration_s)),))


def hold(pos_m: npt.ArrayLike, duration_s: float, *, name: str = "hold") -> Reference:
    """Stay at ``pos_m`` ((3,) or (n_drones, 3), m) for ``duration_s`` seconds."""
    p = _fleet_points(pos_m, "pos_m")
    return Reference(
        (Segment(name, _rest_to_rest_spline(p, p, _positive(duration_s, "duration_s"))),)
    )


def takeoff(
    start_m: npt.ArrayLike,
    hover_z_m: float,
    *,
    duration_s: float | None = None,
    max_speed_mps: float = 0.3,
    max_accel_mps2: float = 0.5,
) -> Reference:
    """Rest-to-rest climb straight up from the current position to altitude ``hover_z_m`` (m).

    Parameters
    ----------
    start_m : (3,) or (n_drones, 3) current positions (m).
    hover_z_m : hover altitude (m), the same for every drone.
    duration_s, max_speed_mps, max_accel_mps2 : as in :func:`setpoint`.
    """
    p0 = _fleet_points(start_m, "start_m")
    p1 = p0.copy()
    p1[:, 2] = _positive(hover_z_m, "hover_z_m")
    return setpoint(
        p0,
        p1,
        duration_s=duration_s,
        max_speed_mps=max_speed_mps,
        max_accel_mps2=max_accel_mps2,
        name="takeoff",
    )


def landing(
    start_m: npt.ArrayLike,
    *,
    ground_z_m: float = 0.0,
    duration_s: float | None = None,
    max_speed_mps: float = 0.3,
    max_accel_mps2: float = 0.5,
) -> Reference:
    """Rest-to-rest descent from wherever the drones are to the ground right below them.

    Parameters
    ----------
    start_m : (3,) or (n_drones, 3) current positions (m).
    ground_z_m : altitude of the ground (m).
    duration_s, max_speed_mps, max_accel_mps2 : as in :func:`setpoint`.
    """
    p0 = _fleet_points(start_m, "start_m")
    p1 = p0.copy()
    p1[:, 2] = float(ground_z_m)
    return setpoint(
        p0,
        p1,
        duration_s=duration_s,
        max_speed_mps=max_speed_mps,
        max_accel_mps2=max_accel_mps2,
        name="landing",
    )


# --- closed paths -----------------------------------------------------------------------------


def _phase(t_s: Array, omega: float, spin_s: float, cruise_s: float) -> Array:
    """Angle travelled Phi(t) (rad): spin-up, constant rate omega, spin-down.

    During spin-up the rate is omega s(t / spin_s) with the quintic smoothstep s, so the rate
    and its first two derivatives are continuous and Phi' = Phi'' = 0 at both ends.
    """
    if spin_s == 0.0:
        return omega * t_s
    total = 2.0 * spin_s + cruise_s

    def ramp(u: Array) -> Array:  # integral of s over [0, u/spin_s], times spin_s
        tau = np.clip(u / spin_s, 0.0, 1.0)
        return spin_s * (2.5 * tau**4 - 3.0 * tau**5 + tau**6)

    up = 0.5 * spin_s  # ramp(spin_s)
    phi_end = omega * (2.0 * up + cruise_s)
    return np.where(
        t_s <= spin_s,
        omega * ramp(t_s),
        np.where(
            t_s <= spin_s + cruise_s,
            omega * (up + (t_s - spin_s)),
            phi_end - omega * ramp(total - t_s),
        ),
    )


def _closed_path(
    curve_xy: Callable[[Array], Array],
    altitude_m: float,
    period_s: float,
    laps: float,
    spin_s: float,
    samples_per_period: int,
    name: str,
) -> Reference:
    """Fit a quintic B-spline to a fleet moving along closed plane curves.

    ``curve_xy(phi)`` maps the angle travelled, phi (n,) rad, to xy positions
    (n, n_drones, 2) m, with period 2 pi in phi. Without spin-up (``spin_s == 0``) the fit is a
    periodic interpolating spline over ``laps`` whole laps (it starts moving); with spin-up it
    is an interpolating spline with zero velocity and acceleration at both ends.
    """
    period_s = _positive(period_s, "period_s")
    laps = _positive(laps, "laps")
    if samples_per_period < 16:
        raise ConfigError(f"samples_per_period must be >= 16, got {samples_per_period}")
    if not np.isfinite(spin_s) or spin_s < 0.0:
        raise ConfigError(f"spin_s must be >= 0, got {spin_s}")
    omega = 2.0 * np.pi / period_s
    cruise_s = laps * period_s
    total_s = cruise_s + 2.0 * spin_s
    if spin_s == 0.0 and abs(laps - round(laps)) > 1e-9:
        raise ConfigError(f"a periodic path (spin_s = 0) needs a whole number of laps, got {laps}")
    n = int(np.ceil(total_s / period_s * samples_per_period))
    t = np.linspace(0.0, total_s, n + 1)
    xy = curve_xy(_phase(t, omega, spin_s, cruise_s))
    pos = np.concatenate([xy, np.full(xy.shape[:2] + (1,), float(altitude_m))], axis=2)
    if spin_s == 0.0:
        pos[-1] = pos[0]  # exact closure, required by the periodic fit
        spl = make_interp_spline(t, pos, k=DEGREE, bc_type="periodic")
    else:
        zero = np.zeros(pos.shape[1:])
        spl = make_interp_spline(
            t, pos, k=DEGREE, bc_type=([(1, zero), (2, zero)], [(1, zero), (2, zero)])
        )
    return Reference((Segment(name, spl),))


def circle(
    centre_xy_m: npt.ArrayLike,
    radius_m: float,
    altitude_m: float,
    period_s: float,
    *,
    n_drones: int = 1,
    laps: float = 1.0,
    ccw: bool = True,
    phase0_rad: float = 0.0,
    spin_s: float = 0.0,
    samples_per_period: int = 64,
) -> Reference:
    """A fleet flying one circle at constant altitude, spread evenly by phase.

    Drone i starts at angle ``phase0_rad + 2 pi i / n_drones`` and moves at angular rate
    2 pi / period_s (counter-clockwise seen from above if ``ccw``).

    Parameters
    ----------
    centre_xy_m : (2,) circle centre (m).
    radius_m, altitude_m : (m).
    period_s : time of one lap at cruise speed (s).
    laps : laps at cruise speed; a whole number when ``spin_s == 0``.
    spin_s : if > 0, a smooth spin-up from rest on the circle before, and a spin-down to rest
        after, each lasting ``spin_s`` (the reference then starts and ends at rest and can be
        concatenated). If 0 the curve is a periodic B-spline that starts and ends at cruise
        speed, and holding after the end is a jump in velocity.
    samples_per_period : interpolation points per lap (the fit error falls as h^6).

    Returns
    -------
    Reference with one segment "circle" of duration ``laps * period_s + 2 spin_s``.
    """
    c = np.asarray(centre_xy_m, dtype=float).reshape(-1)
    if c.shape != (2,):
        raise ConfigError(f"centre_xy_m must be (2,) metres, got shape {c.shape}")
    radius_m = _positive(radius_m, "radius_m")
    if n_drones < 1:
        raise ConfigError(f"n_drones must be >= 1, got {n_drones}")
    phases = phase0_rad + 2.0 * np.pi * np.arange(n_drones) / n_drones
    sign = 1.0 if ccw else -1.0

    def curve(phi: Array) -> Array:
        ang = phases[None, :] + sign * phi[:, None]
        return c + radius_m * np.stack([np.cos(ang), np.sin(ang)], axis=2)

    return _closed_path(curve, altitude_m, period_s, laps, spin_s, samples_per_period, "circle")


def square_offsets(side_m: float, n_drones: int = 4) -> Array:
    """(n_drones, 2) xy offsets (m) evenly spaced along a square's perimeter, from a corner.

    With 4 drones they are the corners (-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2).
    """
    side_m = _positive(side_m, "side_m")
    if n_drones < 1:
        raise ConfigError(f"n_drones must be >= 1, got {n_drones}")
    corners = 0.5 * side_m * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    arc = 4.0 * np.arange(n_drones) / n_drones  # in units of sides
    k = np.floor(arc).astype(int)
    frac = (arc - k)[:, None]
    return np.asarray(corners[k] + frac * (corners[(k + 1) % 4] - corners[k]), dtype=float)


def _rounded_square(side_m: float, ctrl_per_side: int = 4) -> BSpline:
    """Closed quintic B-spline on sigma in [0, 1) whose control polygon is a square.

    The control points are spread evenly along the square (side ``side_m``, centred at 0),
    counter-clockwise; the curve runs inside the square with rounded corners.
    """
    sq = square_offsets(side_m, 4 * ctrl_per_side)  # (n, 2)
    n = sq.shape[0]
    knots = (np.arange(n + 2 * DEGREE + 1) - DEGREE) / n
    coef = np.concatenate([sq, sq[:DEGREE]])
    return BSpline(knots, coef, DEGREE, extrapolate="periodic")


def square_formation(
    side_m: float,
    centre_xy_m: npt.ArrayLike,
    altitude_m: float,
    period_s: float,
    *,
    path: str = "circle",
    path_size_m: float = 0.5,
    n_drones: int = 4,
    laps: float = 1.0,
    ccw: bool = True,
    spin_s: float = 0.0,
    samples_per_period: int = 64,
) -> Reference:
    """Drones holding a square formation while its centre follows a closed path.

    The formation translates without rotating: drone i stays at ``square_offsets(side_m,
    n_drones)[i]`` from the formation centre.

    Parameters
    ----------
    side_m : side of the formation square (m).
    centre_xy_m : (2,) centre of the path (m).
    altitude_m : flight altitude (m).
    period_s : time of one lap of the formation centre at cruise speed (s).
    path : "circle" (radius ``path_size_m``) or "rounded_square" (a closed B-spline whose
        control polygon is a square of side ``path_size_m``; the curve lies inside it).
    laps, ccw, spin_s, samples_per_period : as in :func:`circle`.

    Returns
    -------
    Reference with one segment "square_formation".
    """
    c = np.asarray(centre_xy_m, dtype=float).reshape(-1)
    if c.shape != (2,):
        raise ConfigError(f"centre_xy_m must be (2,) metres, got shape {c.shape}")
    offsets = square_offsets(side_m, n_drones)
    size = _positive(path_size_m, "path_size_m")
    sign = 1.0 if ccw else -1.0
    if path == "circle":

        def centre(phi: Array) -> Array:
            return c + size * np.stack([np.cos(sign * phi), np.sin(sign * phi)], axis=1)

    elif path == "rounded_square":
        rs = _rounded_square(size)

        def centre(phi: Array) -> Array:
            return np.asarray(c + rs(np.mod(sign * phi / (2.0 * np.pi), 1.0)), dtype=float)

    else:
        raise ConfigError(f"path must be 'circle' or 'rounded_square', got {path!r}")

    def curve(phi: Array) -> Array:
        return centre(phi)[:, None, :] + offsets[None, :, :]

    return _closed_path(
        curve, altitude_m, period_s, laps, spin_s, samples_per_period, "square_formation"
    )


# --- waypoints --------------------------------------------------------------------------------


def waypoints(
    points_m: npt.ArrayLike,
    *,
    duration_s: float | None = None,
    max_speed_mps: float = 0.5,
    max_accel_mps2: float = 1.0,
    knots_per_leg: int = 2,
    name: str = "waypoints",
) -> Reference:
    """Rest-to-rest path through waypoints by a minimum-length B-spline parameterization.

    Formulation (one equality-constrained QP, solved once for the whole fleet):

    * Waypoint times: tau_j proportional to the cumulative chord length (the longest leg over
      the fleet, so all drones share the knots).
    * Curve: a clamped quintic B-spline p(t) = sum_i c_i B_i(t) with simple knots at the
      waypoint times and ``knots_per_leg - 1`` more evenly inside each leg, hence C^4 (C^2,
      position to acceleration, is what concatenation and v_ref need).
    * Objective: the convex surrogate of the curve length sum_i ||c_{i+1} - c_i||^2. The curve
      lies in the convex hull of its control polygon and is at most as long as it, and by
      Cauchy-Schwarz (polygon length)^2 <= (n_c - 1) sum ||c_{i+1} - c_i||^2, so the objective
      pulls the control polygon, hence the curve, taut between the waypoints (a discrete
      length / energy).
    * Constraints: p(tau_j) = w_j for every waypoint; p' = p'' = 0 at both ends (rest to rest).

    The KKT system [[2 D'D, E'], [E, 0]] [c; lambda] = [0; f] is solved directly; D'D is
    positive definite on the null space of E as soon as one position is fixed, so the
    solution is unique. The time is then scaled so that the fleet's peak speed and
    acceleration norm stay within the limits (or to ``duration_s`` exactly); time scaling does
    not change the geometry.

    Parameters
    ----------
    points_m : (m, 3) or (n_drones, m, 3) waypoints (m), m >= 2, consecutive ones distinct.
    duration_s : total time (s); if None, derived from ``max_speed_mps``, ``max_accel_mps2``.
    knots_per_leg : knot intervals per leg (>= 1); 1 leaves no freedom beyond interpolation.

    Returns
    -------
    Reference with one segment.
    """
    w = np.asarray(points_m, dtype=float)
    if w.ndim == 2:
        w = w[None]
    if w.ndim != 3 or w.shape[2] != 3 or w.shape[1] < 2:
        raise ConfigError(f"points_m must be (m, 3) or (n_drones, m, 3) with m >= 2, got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise ConfigError("points_m has non-finite entries")
    if knots_per_leg < 1:
        raise ConfigError(f"knots_per_leg must be >= 1, got {knots_per_leg}")
    legs = np.max(np.linalg.norm(np.diff(w, axis=1), axis=2), axis=0)  # (m - 1,)
    if np.any(legs <= 1e-9):
        j = int(np.argmin(legs))
        raise ConfigError(f"waypoints {j} and {j + 1} coincide for every drone")
    k = DEGREE
    tau = np.concatenate([[0.0], np.cumsum(legs)])  # nominal: unit chord speed
    breaks = np.concatenate(
        [np.linspace(tau[j], tau[j + 1], knots_per_leg + 1)[:-1] for j in range(len(legs))]
        + [tau[-1:]]
    )
    knots = np.concatenate([np.full(k, 0.0), breaks, np.full(k, tau[-1])])
    n_c = knots.size - k - 1
    basis = BSpline(knots, np.eye(n_c), k)
    ends = np.array([0.0, tau[-1]])
    e_mat = np.vstack([basis(tau), basis(ends, nu=1), basis(ends, nu=2)])  # (m + 4, n_c)
    n_con = e_mat.shape[0]
    n_drones = w.shape[0]
    rhs_con = np.concatenate([np.moveaxis(w, 1, 0), np.zeros((4, n_drones, 3))])
    d_mat = np.diff(np.eye(n_c), axis=0)
    kkt = np.block([[2.0 * d_mat.T @ d_mat, e_mat.T], [e_mat, np.zeros((n_con, n_con))]])
    rhs = np.concatenate([np.zeros((n_c, n_drones * 3)), rhs_con.reshape(n_con, -1)])
    try:
        sol = scipy.linalg.solve(kkt, rhs, assume_a="sym")
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgWarning) as exc:
        raise ConfigError(f"waypoint problem is singular (waypoints too close?): {exc}") from exc
    coef = sol[:n_c].reshape(n_c, n_drones, 3)
    spl = BSpline(knots, coef, k)
    if not np.allclose(spl(tau), np.moveaxis(w, 1, 0), atol=1e-8):
        raise ConfigError("waypoint problem is ill-conditioned: the fit misses a waypoint")
    if duration_s is None:
        vmax = _positive(max_speed_mps, "max_speed_mps")
        amax = _positive(max_accel_mps2, "max_accel_mps2")
        ts = np.linspace(0.0, tau[-1], 256 * len(legs) * knots_per_leg + 1)
        vpeak = float(np.max(np.linalg.norm(spl.derivative(1)(ts), axis=2)))
        apeak = float(np.max(np.linalg.norm(spl.derivative(2)(ts), axis=2)))
        factor = max(vpeak / vmax, np.sqrt(apeak / amax))
    else:
        factor = _positive(float(duration_s), "duration_s") / tau[-1]
    return Reference((Segment(name, spl),)).time_scaled(factor)
