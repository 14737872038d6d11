"""Offset-free altitude: an online estimate of each drone's thrust scale (its hover thrust).

Pure numpy. In the flat space each axis is a double integrator driven by the flat input sent,
v. A drone whose thrust is not what its thrust model (``hover_pwm``) says (a heavier or
lighter airframe, a battery that sags, a deck or a marker) gets the thrust vector scaled by
1 + theta:

    p'' = (1 + theta) (v + g e3) - g e3,    i.e.  p'' = v + d,   d = theta (v + g e3),

theta = m_believed / m_true - 1 (-0.091 for a drone 10 % heavier than believed: d = -0.1 g
in hover, where its true hover thrust is 1.1 g through the model; in general the hover thrust
through the model is g / (1 + theta)). The explicit laws have no
integral action, so a d left alone leaves a steady position error d / k_p (k_p ~ 2 s^-2 for the
paper's Q, R: ~5 cm per 1 % of hover thrust). Only z is compensated (d_z = theta (v3 + g));
the horizontal part theta v_xy is a gain error of a few percent that the laws absorb.

The estimate. Between two steps with fresh measurements the mean acceleration is the change of
the measured velocity over the elapsed time; minus the input sent, it is a sample of d_z, and
divided by the vertical thrust sent (v3 + g, sent at the previous step) a sample of theta:

    theta_raw(k) = ((vz(k) - vz(k-1)) / dt - v3(k-1)) / (v3(k-1) + g),
    theta(k) = theta(k-1) + alpha_j (theta_raw(k) - theta(k-1)),
    alpha_j = max(1 / j, 1 - exp(-dt / tau))     (j: the samples so far, this one included)

the running mean of the first samples (the calibration at take-off: the first sample replaces
the fleet file's belief, the next ones average its noise down), then a first-order low-pass
filter with time constant ``tau`` (from j ~ tau / dt on it forgets, so a battery that sags is
followed). On the exact model every sample is theta itself, whatever the law does, so the
estimate does not interact with the tracking loop; the velocity differences telescope, so a
noisy or jittery velocity averages out instead of drifting. Why a scale and not a constant d:
in a climb the thrust and with it d change by tens of percent; a constant-d filter lags them
and overshoots the climb (2.3 cm on the firmware model), the scale is right at every thrust.

Compensation (``station.mission.step``): d_hat = theta (v3(k-1) + g) along z, clipped to
[d_lo, d_hi], and the tracking controller gets the reference input v_ref - d_hat, so the
plant sees p'' = d_v + v_ref + (d - d_hat). The thrust is the previous step's: the recursion
x(k) = w(k) - theta x(k-1) (x = v3 + g, w = d_v + v_ref3 + g) settles at the exact
x = w / (1 + theta) within a step or two (|theta| <= 0.15). Once theta is right the error
dynamics are the law's own and the steady-state error is 0.

Certification. d_hat in [d_lo, d_hi] whatever theta is (d_lo <= 0 <= d_hi; the station takes
-0.15 g and +0.05 g), and the tracking box is built inside Vc~ (-) (Vref (+) [-d_hi, -d_lo])
(``TrackingController.from_reference(dist_lo_mps2=..., dist_hi_mps2=...)``), so
v = d_v + (v_ref - d_hat) lies in Vc~ for every d_hat the step can apply: u stays in U. theta
is clipped to the range whose hover compensation is [d_lo, d_hi] (``theta_range``; in a hard
climb the compensation may reach a bound and stay there, slightly short: still certified); at
a bound (after ``settle_samples``) theta is reported
(``saturated``): the true thrust error then probably lies beyond it and the offset is no
longer removed. Why one-sided room: Vc~ is a cone with its apex at v3 = Tmin - g (or -g), so
room below the box (a lighter drone asks for less thrust) narrows the x-y box; room above it
(a heavier drone) only meets the Tmax sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from station.control.flat import G_MPS2

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

MIN_SAMPLE_THRUST_MPS2 = 0.3 * G_MPS2
"""A step whose vertical thrust sent (v3 + g) was under this gives no sample of theta: the
division would amplify the noise (in flight, Tmin keeps it far above)."""


@dataclass(frozen=True)
class HoverObserver:
    """The estimate above, for a fleet (arrays lead with the drone).

    Attributes
    ----------
    lo_mps2, hi_mps2 : the range d_lo <= 0 <= d_hi of the compensation d_hat along z
        (m/s^2); d_lo = d_hi = 0 estimates nothing. theta is clipped to the range whose hover
        compensation (d = theta g / (1 + theta) in hover) is [d_lo, d_hi]:
        [d_lo / (g - d_lo), d_hi / (g - d_hi)] (-0.130 to +0.053 for -0.15 g to +0.05 g).
    time_constant_s : tau (s).
    max_dt_s : a gap between the two steps longer than this gives no sample (s).
    settle_samples : an estimate at a bound is reported (``saturated``) only after this many
        samples: a noisy first sample may touch a bound on its way.
    g_mps2 : gravity.
    """

    lo_mps2: float
    hi_mps2: float
    time_constant_s: float = 1.0
    max_dt_s: float = 0.5
    settle_samples: int = 10
    g_mps2: float = G_MPS2

    def __post_init__(self) -> None:
        if not self.lo_mps2 <= 0.0 <= self.hi_mps2:
            raise ValueError(
                f"the range must hold 0: lo_mps2 {self.lo_mps2} <= 0 <= hi_mps2 {self.hi_mps2}"
            )
        if not self.time_constant_s > 0.0 or not self.max_dt_s > 0.0:
            raise ValueError("time_constant_s and max_dt_s must be > 0")

    @property
    def active(self) -> bool:
        return self.lo_mps2 < self.hi_mps2

    @property
    def theta_range(self) -> tuple[float, float]:
        """The bounds of theta: those whose hover compensation is d_lo and d_hi."""
        g = self.g_mps2
        return self.lo_mps2 / (g - self.lo_mps2), self.hi_mps2 / (g - self.hi_mps2)

    def update(
        self,
        theta: npt.ArrayLike,
        vz_prev_mps: npt.ArrayLike,
        vz_mps: npt.ArrayLike,
        v3_sent_prev_mps2: npt.ArrayLike,
        dt_s: float,
        ok: npt.ArrayLike,
        samples: npt.ArrayLike,
    ) -> tuple[Array, BoolArray, IntArray]:
        """One step of the estimate of theta.

        Parameters
        ----------
        theta : (n,) previous estimate (-).
        vz_prev_mps, vz_mps : (n,) measured vertical velocity at the previous and this step.
        v3_sent_prev_mps2 : (n,) vertical flat input sent at the previous step (m/s^2).
        dt_s : time between the two steps (s).
        ok : (n,) bool, both velocities are fresh measurements of a drone in free flight
            (airborne, off the floor); the others keep their estimate.
        samples : (n,) int, samples taken so far (0 before the first).

        Returns
        -------
        theta : (n,) new estimate, in ``theta_range``.
        saturated : (n,) bool, theta is at a nonzero bound (after ``settle_samples``).
        samples : (n,) int, the count with this step's samples.
        """
        th = np.array(theta, dtype=float)
        count = np.array(samples, dtype=np.int64)
        lo, hi = self.theta_range
        if self.active and 0.0 < dt_s <= self.max_dt_s:
            v3 = np.asarray(v3_sent_prev_mps2, dtype=float)
            thrust = v3 + self.g_mps2
            d_raw = (np.asarray(vz_mps, float) - np.asarray(vz_prev_mps, float)) / dt_s - v3
            with np.errstate(divide="ignore", invalid="ignore"):
                raw = d_raw / thrust
            use = np.asarray(ok, dtype=bool) & np.isfinite(raw)
            use &= thrust >= MIN_SAMPLE_THRUST_MPS2
            count = count + use
            fade = -np.expm1(-dt_s / self.time_constant_s)
            alpha = np.maximum(1.0 / np.maximum(count, 1), fade)
            th = np.where(use, th + alpha * (np.where(use, raw, 0.0) - th), th)
        th = np.clip(th, lo, hi)
        at_bound = ((lo < 0.0) & (th <= lo)) | ((hi > 0.0) & (th >= hi))
        return th, at_bound & (count >= self.settle_samples), count

    def compensation(self, theta: npt.ArrayLike, v3_sent_prev_mps2: npt.ArrayLike) -> Array:
        """d_hat (n, 3): theta (v3 + g) along z at the previous step's thrust, clipped to
        [lo_mps2, hi_mps2]; zeros along x and y."""
        th = np.asarray(theta, dtype=float)
        thrust = np.maximum(np.asarray(v3_sent_prev_mps2, dtype=float) + self.g_mps2, 0.0)
        d = np.zeros((th.shape[0], 3))
        d[:, 2] = np.clip(th * thrust, self.lo_mps2, self.hi_mps2)
        return d
