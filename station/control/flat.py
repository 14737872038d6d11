"""Flat-output maps and constraint sets of the quadcopter's translational dynamics.

Pure numpy/scipy. Spec: ``method.md`` sections 1 to 4. Every function works on a batch of
drones: the leading axis of an array is the drone.

u = [T, phi, theta]: normalized thrust (m/s^2), roll and pitch (rad).
v = [v1, v2, v3]: the flat input, the acceleration of the flat output (m/s^2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]

G_MPS2 = 9.81


@dataclass(frozen=True)
class InputLimits:
    """The input set U (spec eq. 3): tmin_mps2 <= T <= tmax_mps2, |phi|, |theta| <= eps_max_rad.

    ``tmin_mps2`` (default 0, the paper's U) is a minimum thrust in flight: the Crazyflie
    firmware calls a flying drone that measures under 0.5 g for over 1 s a crash, so the
    station's certified inputs keep T >= Tmin. The flat sets follow: Vc and Vc~ gain the floor
    v3 >= Tmin - g (every v with v3 + g >= Tmin has T = |v + g e3| >= Tmin), and it must lie
    below the ring of Vc~ (Tmin < Tmax cos eps_max) and below hover (Tmin < g).
    """

    tmax_mps2: float = 1.45 * G_MPS2
    eps_max_rad: float = 0.1745
    g_mps2: float = G_MPS2
    tmin_mps2: float = 0.0

    def __post_init__(self) -> None:
        ceiling = min(self.g_mps2, self.tmax_mps2 * np.cos(self.eps_max_rad))
        if not 0.0 <= self.tmin_mps2 < ceiling:
            raise ValueError(
                f"InputLimits: tmin_mps2 {self.tmin_mps2:.4g} must lie in [0, {ceiling:.4g}) "
                "(below hover thrust g and below Tmax cos(eps_max), the ring of Vc~)"
            )

    @classmethod
    def paper(cls) -> InputLimits:
        """The parameters of the paper's study (spec section 8)."""
        return cls()


def input_map(u: npt.ArrayLike, yaw_rad: npt.ArrayLike) -> Array:
    """The map v = h(u, psi) (spec eq. 2).

    Parameters
    ----------
    u : (n, 3) thrust (m/s^2), roll (rad), pitch (rad).
    yaw_rad : (n,) measured yaw.

    Returns
    -------
    v : (n, 3) flat input (m/s^2).
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    psi = np.broadcast_to(np.asarray(yaw_rad, dtype=float), u.shape[:1])
    return input_map_columns(u[:, 0], u[:, 1], u[:, 2], psi)


def input_map_columns(thrust_mps2: Array, roll_rad: Array, pitch_rad: Array,
                      yaw_rad: Array) -> Array:  # fmt: skip
    """``input_map`` of (n,) float arrays, unchecked (a simulator's physics substep)."""
    t, phi, theta, psi = thrust_mps2, roll_rad, pitch_rad, yaw_rad
    # each factor once (a simulator evaluates this every physics substep for the whole fleet)
    c_phi, s_phi, s_psi, c_psi = np.cos(phi), np.sin(phi), np.sin(psi), np.cos(psi)
    c_phi_s_theta = c_phi * np.sin(theta)
    v = np.empty((t.shape[0], 3))
    v[:, 0] = t * (c_phi_s_theta * c_psi + s_phi * s_psi)
    v[:, 1] = t * (c_phi_s_theta * s_psi - s_phi * c_psi)
    v[:, 2] = -G_MPS2 + t * c_phi * np.cos(theta)
    return v


def inverse_map(v: npt.ArrayLike, yaw_rad: npt.ArrayLike, g_mps2: float = G_MPS2) -> Array:
    """The map u = u(v, psi) (spec eq. 4), defined for v3 > -g.

    Parameters
    ----------
    v : (n, 3) flat input (m/s^2).
    yaw_rad : (n,) measured yaw.

    Returns
    -------
    u : (n, 3) thrust (m/s^2), roll (rad), pitch (rad).
    """
    v = np.atleast_2d(np.asarray(v, dtype=float))
    psi = np.broadcast_to(np.asarray(yaw_rad, dtype=float), v.shape[:1])
    s, c = np.sin(psi), np.cos(psi)
    vz = v[:, 2] + g_mps2
    t = np.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2 + vz**2)
    u = np.empty_like(v)
    u[:, 0] = t
    with np.errstate(invalid="ignore", divide="ignore"):
        u[:, 1] = np.arcsin(np.clip((v[:, 0] * s - v[:, 1] * c) / t, -1.0, 1.0))
    u[:, 2] = np.arctan2(v[:, 0] * c + v[:, 1] * s, vz)
    return u


def in_U(u: npt.ArrayLike, limits: InputLimits, tol: float = 0.0) -> npt.NDArray[np.bool_]:
    """Membership in U (spec eq. 3, with T >= tmin_mps2). u: (n, 3). Returns (n,) bool."""
    u = np.atleast_2d(np.asarray(u, dtype=float))
    inside: npt.NDArray[np.bool_] = (
        (u[:, 0] >= limits.tmin_mps2 - tol)
        & (u[:, 0] <= limits.tmax_mps2 + tol)
        & (np.abs(u[:, 1]) <= limits.eps_max_rad + tol)
        & (np.abs(u[:, 2]) <= limits.eps_max_rad + tol)
    )
    return inside


def in_Vc(v: npt.ArrayLike, limits: InputLimits, tol: float = 0.0) -> npt.NDArray[np.bool_]:
    """Membership in the convex inner set Vc (spec eq. 5; with a Tmin, also v3 + g >= Tmin).
    v: (n, 3). Returns (n,) bool."""
    v = np.atleast_2d(np.asarray(v, dtype=float))
    vz = v[:, 2] + limits.g_mps2
    r2 = v[:, 0] ** 2 + v[:, 1] ** 2
    inside: npt.NDArray[np.bool_] = (
        (r2 + vz**2 <= limits.tmax_mps2**2 + tol)
        & (r2 <= vz**2 * np.tan(limits.eps_max_rad) ** 2 + tol)
        & (vz >= limits.tmin_mps2 - tol)
    )
    return inside


def vc_tilde_vertices(limits: InputLimits, l1: int = 5, l2: int = 2) -> Array:
    """Vertices of the polytope Vc~ (spec eq. 6), duplicates removed.

    With a minimum thrust (``limits.tmin_mps2 > 0``) the apex [0, 0, -g] is cut off by the
    plane v3 = Tmin - g: the hull's only edges from the apex run to the ring (the cone's
    generators; the cap lies above the ring), so the cut polytope is the hull of the ring, the
    cap and the ring scaled about the apex to height Tmin, i.e. (Tmin / (Tmax cos eps)) times
    the ring's offset from the apex. Those points lie on the cone of Vc with T >= Tmin.

    Returns
    -------
    (n, 3) points; every one lies in Vc, so their hull does (Vc is convex).
    """
    if l1 < 4 or l2 < 2:
        raise ValueError(f"Vc~ needs l1 >= 4 and l2 >= 2 for a 3-D polytope, got l1={l1}, l2={l2}")
    g, tmax, eps = limits.g_mps2, limits.tmax_mps2, limits.eps_max_rad
    r_star = tmax * np.sin(eps)
    v3_star = tmax * np.cos(eps) - g
    a = np.linspace(0.0, 2.0 * np.pi, l1)
    r = np.linspace(0.0, r_star, l2)
    ring = np.column_stack([r_star * np.cos(a), r_star * np.sin(a), np.full(l1, v3_star)])
    rr, aa = np.meshgrid(r, a, indexing="ij")
    cap = np.column_stack(
        [
            (rr * np.cos(aa)).ravel(),
            (rr * np.sin(aa)).ravel(),
            (np.sqrt(tmax**2 - rr**2) - g).ravel(),
        ]
    )
    if limits.tmin_mps2 > 0.0:
        apex = np.array([0.0, 0.0, -g])
        floor = apex + (limits.tmin_mps2 / (tmax * np.cos(eps))) * (ring - apex)
    else:
        floor = np.array([[0.0, 0.0, -g]])
    pts = np.vstack([floor, ring, cap])
    # linspace(0, 2 pi) repeats its first angle and r = 0 repeats the apex of the cap.
    return np.unique(np.round(pts, 12), axis=0)


def vc_tilde_halfspaces(limits: InputLimits, l1: int = 5, l2: int = 2) -> tuple[Array, Array]:
    """Vc~ (spec eq. 6) as { v : A v <= b }, one row per facet (coplanar triangles merged).

    Returns
    -------
    A : (m, 3) unit outward normals.  b : (m,) offsets (m/s^2).
    """
    from scipy.spatial import ConvexHull  # here: a drone worker imports this module, not it

    hull = ConvexHull(vc_tilde_vertices(limits, l1, l2))
    eq = hull.equations  # rows [n, d] with n . x + d <= 0 inside, n unit length
    eq = np.unique(np.round(eq, 10), axis=0)
    return eq[:, :3].copy(), -eq[:, 3].copy()


def box_B(limits: InputLimits) -> Array:
    """Half-widths vB of the maximum-volume box B = {|v_i| <= vB_i} inside Vc (spec eq. 7).

    With a minimum thrust the box's floor -vB_3 may not go under Tmin - g: vB_3 is capped at
    g - Tmin (lowering vB_3 only moves the box's corners away from the cone and the sphere,
    so vB_1 = vB_2 stay valid; the box is then inside Vc, not of maximum volume). Tmin = 0
    (the paper) changes nothing.

    Returns
    -------
    (3,) half-widths (m/s^2): (vB_1, vB_2, vB_3) with vB_1 = vB_2.
    """
    g, tmax, tan_e = limits.g_mps2, limits.tmax_mps2, np.tan(limits.eps_max_rad)
    c = (-2.0 * g + np.sqrt(g**2 + 3.0 * tmax**2)) / 3.0
    if 2.0 * c * (g + c) - tan_e**2 * (c - g) ** 2 < 0.0:
        v3 = c
        v12 = np.sqrt(c * (c + g))
    else:
        v3 = g / 3.0
        v12 = tan_e * np.sqrt(v3 * (g - v3))
    v3 = min(v3, g - limits.tmin_mps2)
    return np.array([v12, v12, v3])
