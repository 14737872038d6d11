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

a first-order low-pass filter (time constant ``tau``) of d_raw, then clipped to |d_hat| <= D.
On the exact model d_raw = d whatever the law does, so the estimate's error decays as
exp(-t / tau) independently of the tracking loop (the two do not interact); the velocity
differences telescope, so a noisy or jittery sampling of the velocity averages out instead of
drifting. It is the disturbance observer of offset-free MPC reduced to the one state the law
does not measure.

Use (``station.mission.step``): the input applied is v = d_v + v_ref - d_hat, i.e. the
tracking controller gets the reference input v_ref - d_hat. Then the plant sees
p'' = d_v + v_ref + (d - d_hat): once d_hat = d, the error dynamics are the law's own and the
steady-state error is 0.

Certification. The tracking box is built inside Vc~ (-) (Vref (+) [-D, D] per axis)
(``TrackingController.from_reference(dist_bound_mps2=D)``), so v = d_v + (v_ref - d_hat) lies
in Vc~ for every d_hat with |d_hat| <= D: u stays in U. The clip to D is what makes that true
whatever the measurements say; an estimate at its bound is reported (``saturated``), since
then the true d is probably larger than D and the offset is no longer removed.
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
    bound_mps2 : (3,) D per axis (m/s^2); an axis with D = 0 is not estimated (stays 0).
    time_constant_s : tau (s).
    max_dt_s : a gap between the two steps longer than this gives no sample (s).
    """

    bound_mps2: tuple[float, float, float]
    time_constant_s: float = 1.0
    max_dt_s: float = 0.5

    def __post_init__(self) -> None:
        if len(self.bound_mps2) != 3 or min(self.bound_mps2) < 0.0:
            raise ValueError(f"bound_mps2 must be 3 values >= 0, got {self.bound_mps2}")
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
        d_hat : (n, 3) new estimate, |d_hat_i| <= bound_i.
        saturated : (n,) bool, some axis' estimate is at its bound.
        """
        d = np.array(d_hat, dtype=float)
        bound = np.asarray(self.bound_mps2, dtype=float)
        if not (0.0 < dt_s <= self.max_dt_s):
            d = np.clip(d, -bound, bound)
            return d, np.any((bound > 0.0) & (np.abs(d) >= bound), axis=1)
        raw = (np.asarray(vel_mps, float) - np.asarray(vel_prev_mps, float)) / dt_s
        raw = raw - np.asarray(v_sent_prev_mps2, float)
        use = np.asarray(ok, dtype=bool)[:, None] & np.isfinite(raw) & (bound > 0.0)
        alpha = -np.expm1(-dt_s / self.time_constant_s)
        d = np.where(use, d + alpha * (np.where(use, raw, 0.0) - d), d)
        d = np.clip(d, -bound, bound)
        saturated = np.any((bound > 0.0) & (np.abs(d) >= bound), axis=1)
        return d, saturated
