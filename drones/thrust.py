"""Normalized thrust (m/s^2) <-> Crazyflie motor PWM command.

Pure numpy. The station speaks normalized thrust T (collective thrust divided by mass, the
T of spec eq. 2); the Crazyflie RPYT commander takes a 16-bit PWM-like integer. This module
is the one place that relates the two.

Model (linear, an accepted simplification)::

    T(pwm) = g * pwm / hover_pwm          force F(pwm) = mass_kg * T(pwm)

so ``hover_pwm`` gives exactly T = g. A Crazyflie's thrust is closer to quadratic in the
PWM command (propeller thrust ~ rotor speed^2, rotor speed ~ affine in PWM), so the linear
model is exact at hover, and its error grows away from it: it over-states thrust at low PWM
and slightly mis-states it near full power. Around hover, where a position controller
operates (|T - g| of a few m/s^2), it is adequate; the closed loop absorbs the remainder.
Because T is force over mass, the mass cancels in T <-> pwm; it only enters the force in N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from station.config import PWM_MAX, PWM_MIN
from station.control.flat import G_MPS2
from station.errors import ConfigError

__all__ = ["PWM_MAX", "PWM_MIN", "ThrustModel"]


@dataclass(frozen=True)
class ThrustModel:
    """Linear thrust model of one drone or of a batch of drones.

    Parameters
    ----------
    mass_kg : float or (n,) mass, > 0.
    hover_pwm : float or (n,) PWM command that holds the drone in hover, in
        (PWM_MIN, PWM_MAX).
    """

    mass_kg: float | npt.NDArray[np.float64]
    hover_pwm: float | npt.NDArray[np.float64]

    def __post_init__(self) -> None:
        mass = np.asarray(self.mass_kg, dtype=float)
        hover = np.asarray(self.hover_pwm, dtype=float)
        if not np.all(np.isfinite(mass) & (mass > 0.0)):
            raise ConfigError(f"ThrustModel: mass_kg must be finite and > 0, got {self.mass_kg}")
        if not np.all(np.isfinite(hover) & (hover > PWM_MIN) & (hover < PWM_MAX)):
            raise ConfigError(
                f"ThrustModel: hover_pwm must lie in ({PWM_MIN}, {PWM_MAX}), got {self.hover_pwm}"
            )

    @property
    def tmax_mps2(self) -> npt.NDArray[np.float64]:
        """Normalized thrust at PWM_MAX (m/s^2), shape of hover_pwm."""
        return self.thrust_from_pwm(PWM_MAX)

    @property
    def tmin_flying_mps2(self) -> npt.NDArray[np.float64]:
        """Normalized thrust at PWM_MIN (m/s^2): the least a flying drone is sent."""
        return self.thrust_from_pwm(PWM_MIN)

    def pwm_from_thrust(self, thrust_mps2: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """PWM command for a normalized thrust, rounded and clipped to PWM_MIN..PWM_MAX.

        Parameters
        ----------
        thrust_mps2 : (n,) or scalar normalized thrust (m/s^2), finite. Broadcasts against
            hover_pwm.

        Returns
        -------
        (n,) int64 PWM in [PWM_MIN, PWM_MAX]. Stopping the motors (PWM 0) is not a thrust
        value: the caller sends 0 explicitly when the drone is meant to be off.
        """
        t = np.asarray(thrust_mps2, dtype=float)
        if not np.all(np.isfinite(t)):
            raise ValueError(f"pwm_from_thrust: thrust must be finite, got {thrust_mps2!r}")
        pwm = np.rint(t * np.asarray(self.hover_pwm, dtype=float) / G_MPS2)
        return np.asarray(np.clip(pwm, PWM_MIN, PWM_MAX), dtype=np.int64)

    def thrust_from_pwm(self, pwm: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Normalized thrust (m/s^2) produced by a PWM command (the model's inverse).

        Parameters
        ----------
        pwm : (n,) or scalar PWM, >= 0 (0 means motors off, thrust 0).

        Returns
        -------
        (n,) float thrust in m/s^2, broadcast against hover_pwm.
        """
        p = np.asarray(pwm, dtype=float)
        return np.asarray(G_MPS2 * p / np.asarray(self.hover_pwm, dtype=float), dtype=float)

    def force_n(self, thrust_mps2: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """Collective thrust force (N) for a normalized thrust (m/s^2)."""
        return np.asarray(
            np.asarray(self.mass_kg, dtype=float) * np.asarray(thrust_mps2, dtype=float),
            dtype=float,
        )
