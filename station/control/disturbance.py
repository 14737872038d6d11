"""Offset-free tracking: an estimate of a constant acceleration disturbance per drone and axis.

Pure numpy. In the flat space each axis is a double integrator driven by the flat input sent,
v, plus what the model leaves out, d:

    p'' = v + d.

A drone heavier (or lighter) than its thrust model (``hover_pwm``) says, a battery that sags,
a deck or a marker: all give a d on the z axis that is constant over seconds (for a thrust
scale error s, d = (s - 1)(v3 + g), -0.1 g in hover for a drone 10 % heavier than believed).
The explicit laws have no integral action, so a d left alone leaves a steady position error
d / k_p (k_p ~ 2 s^-2 for the paper's Q, R: ~5 cm per 1 % of hover thrust).

The estimate. Between two steps with fresh measurements the mean acceleration is the change of
the measured velocity over the elapsed time; minus the input sent, that is a raw sample of d:

    d_raw(k) = (vel(k) - vel(k-1)) / dt - v_sent(k-1),
    d_hat(k) = d_hat(k-1) + alpha (d_raw(k) - d_hat(k-1)),   alpha = 1 - exp(-dt / tau),

a first-order low-pass filter (time constant ``tau``) of d_raw, then clipped to
[d_lo, d_hi] (d_lo <= 0 <= d_hi; the station takes d_lo = -0.15 g, d_hi = +0.05 g: drones
are mostly heavier than believed, and room for the estimate costs tracking authority).
On the exact model d_raw = d whatever the law does, so the estimate's error decays as
exp(-t / tau) independently of the tracking loop (the two do not interact); the velocity
differences telescope, so a noisy or jittery sampling of the velocity averages out instead of
drifting. It is the disturbance observer of offset-free MPC reduced to the one state the law
does not measure.

Use (``station.mission.step``): the input applied is v = d_v + v_ref - d_hat, i.e. the
tracking controller gets the reference input v_ref - d_hat. Then the plant sees
p'' = d_v + v_ref + (d - d_hat): once d_hat = d, the error dynamics are the law's own and the
steady-state error is 0.

Certification. The tracking box is built inside Vc~ (-) (Vref (+) [-d_hi, -d_lo] per axis)
(``TrackingController.from_reference(dist_lo_mps2=d_lo, dist_hi_mps2=d_hi)``), so
v = d_v + (v_ref - d_hat) lies in Vc~ for every d_hat in [d_lo, d_hi]: u stays in U. The clip
is what makes that true whatever the measurements say; an estimate at a bound is reported
(``saturated``), since then the true d probably lies beyond it and the offset is no longer
removed. Why one-sided room matters: Vc~ is a cone with its apex at v3 = Tmin - g or -g, so
room below the box (a lighter drone, d_hat > 0, asks for less thrust) narrows the x-y box;
room above it (a heavier drone) only meets the Tmax sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class DisturbanceObserver:
    """The filter above, for a fleet (arrays lead with the drone).

    Attributes
    ----------
    lo_mps2, hi_mps2 : (3,) the bounds d_lo <= 0 <= d_hi per axis (m/s^2); an axis with
        d_lo = d_hi = 0 is not estimated (stays 0).
    time_constant_s : tau (s).
    max_dt_s : a gap between the two steps longer than this gives no sample (s).
    """

    lo_mps2: tuple[float, float, float]
    hi_mps2: tuple[float, float, float]
    time_constant_s: float = 1.0
    max_dt_s: float = 0.5

    def __post_init__(self) -> None:
        if len(self.lo_mps2) != 3 or len(self.hi_mps2) != 3:
            raise ValueError("lo_mps2 and hi_mps2 need 3 values each")
        if max(self.lo_mps2) > 0.0 or min(self.hi_mps2) < 0.0:
            raise ValueError(
                f"the bounds must hold 0: lo_mps2 {self.lo_mps2} <= 0 <= hi_mps2 {self.hi_mps2}"
            )
        if not self.time_constant_s > 0.0 or not self.max_dt_s > 0.0:
            raise ValueError("time_constant_s and max_dt_s must be > 0")

    def update(
        self,
        d_hat: npt.ArrayLike,
        vel_prev_mps: npt.ArrayLike,
        vel_mps: npt.ArrayLike,
        v_sent_prev_mps2: npt.ArrayLike,
        dt_s: float,
        ok: npt.ArrayLike,
    ) -> tuple[Array, BoolArray]:
        """One step of the estimate.

        Parameters
        ----------
        d_hat : (n, 3) previous estimate (m/s^2).
        vel_prev_mps, vel_mps : (n, 3) measured velocity at the previous and this step (m/s).
        v_sent_prev_mps2 : (n, 3) flat input sent at the previous step (m/s^2).
        dt_s : time between the two steps (s).
        ok : (n,) bool, both velocities are fresh measurements of a drone in free flight
            (airborne, off the floor); the others keep their estimate.

        Returns
        -------
        d_hat : (n, 3) new estimate, lo_mps2 <= d_hat <= hi_mps2.
        saturated : (n,) bool, some axis' estimate is at a nonzero bound.
        """
        d = np.array(d_hat, dtype=float)
        lo = np.asarray(self.lo_mps2, dtype=float)
        hi = np.asarray(self.hi_mps2, dtype=float)
        if 0.0 < dt_s <= self.max_dt_s:
            raw = (np.asarray(vel_mps, float) - np.asarray(vel_prev_mps, float)) / dt_s
            raw = raw - np.asarray(v_sent_prev_mps2, float)
            use = np.asarray(ok, dtype=bool)[:, None] & np.isfinite(raw) & (lo < hi)
            alpha = -np.expm1(-dt_s / self.time_constant_s)
            d = np.where(use, d + alpha * (np.where(use, raw, 0.0) - d), d)
        d = np.clip(d, lo, hi)
        at_bound = ((lo < 0.0) & (d <= lo)) | ((hi > 0.0) & (d >= hi))
        return d, np.any(at_bound, axis=1)
