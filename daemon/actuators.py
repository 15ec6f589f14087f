"""Thrust vectors → physical actuator commands (fan thrust, flap angles), with the final clamp.

The map is the vehicle model's one-to-one map of Section V-A (fan thrust and two flap angles
per fan, ``FlyingPlatform.thrust_to_actuators``). Outputs (:mod:`daemon.output`) take the
physical :class:`ActuatorCommand`; the 16 normalised controls of MAVLink's
SET_ACTUATOR_CONTROL_TARGET (``mpc.models.actuator_controls``) are one encoding of it, and the
tick log's ``actuators`` field (:meth:`ActuatorMap.controls`).

The final clamp is the last line of defence and does not trust the mapping: a non-finite thrust
input is replaced by the hover trim before mapping (counted), a non-finite actuator value by the
trim's value of that actuator, and every value is clipped into its limits (fans [0, T_max],
flaps ±ψ_max; counted). Nothing can reach an actuator as NaN or out of its limits.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = ["ActuatorCommand", "ActuatorMap"]


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """One tick's physical command.

    Attributes
    ----------
    fan_thrust_n : ndarray (3,)
        Thrust of fans 1–3, N, within [0, T_max].
    flap_rad : ndarray (3, 2)
        Flap angles, rad, within ±ψ_max; row i is fan i+1, columns flap a and b.
    """

    fan_thrust_n: FloatArray
    flap_rad: FloatArray


class ActuatorMap:
    """Absolute thrust vectors ``u`` (9,) → clamped :class:`ActuatorCommand`.

    Parameters
    ----------
    to_actuators : callable
        ``u (9,) -> (fan_thrust_n (3,), flap_rad (3, 2))``.
    trim_u : array (9,)
        Hover trim input, N: the substitute for a non-finite input.
    max_thrust_n, max_flap_rad : float
        Actuator limits: fan thrust N, flap angle rad.
    """

    def __init__(
        self,
        *,
        to_actuators: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
        trim_u: npt.ArrayLike,
        max_thrust_n: float,
        max_flap_rad: float,
    ) -> None:
        from mpc.models.actuator_controls import encode_controls

        if not (max_thrust_n > 0 and max_flap_rad > 0):
            raise ValueError("max_thrust_n and max_flap_rad must be > 0")
        self._to_actuators = to_actuators
        self.max_thrust_n = float(max_thrust_n)
        self.max_flap_rad = float(max_flap_rad)
        self._encode = encode_controls
        self.trim_u: FloatArray = np.asarray(trim_u, dtype=np.float64).copy()
        if self.trim_u.shape != (9,) or not np.isfinite(self.trim_u).all():
            raise ValueError("trim_u must be 9 finite values")
        fan, flap = to_actuators(self.trim_u)
        self._trim_fan = np.clip(np.asarray(fan, dtype=np.float64), 0.0, self.max_thrust_n)
        self._trim_flap = np.clip(
            np.asarray(flap, dtype=np.float64), -self.max_flap_rad, self.max_flap_rad
        )
        if (
            self._trim_fan.shape != (3,)
            or self._trim_flap.shape != (3, 2)
            or not (np.isfinite(self._trim_fan).all() and np.isfinite(self._trim_flap).all())
        ):
            raise ValueError("the trim does not map to 3 fan thrusts and 3×2 flap angles")
        self.trim_command = ActuatorCommand(self._trim_fan.copy(), self._trim_flap.copy())
        self.nonfinite_inputs = 0
        self.clamped_controls = 0
        self._controls: FloatArray = np.zeros(16)
        self._encoded: ActuatorCommand | None = None

    @classmethod
    def for_model(cls, model: Any) -> ActuatorMap:
        """The Flying Platform's map (``mpc.models``), limits from ``model.params``."""
        return cls(
            to_actuators=model.thrust_to_actuators,
            trim_u=model.trim_input(),
            max_thrust_n=float(model.params.max_fan_thrust_n),
            max_flap_rad=float(model.params.flap_limit_rad),
        )

    def command(self, u: FloatArray) -> tuple[FloatArray, ActuatorCommand]:
        """Map and clamp.

        Parameters
        ----------
        u : array (9,)
            Absolute thrust vectors, N. Replaced by the trim if not finite.

        Returns
        -------
        u_applied : array (9,)
            The input actually mapped, N.
        command : ActuatorCommand
            Finite and within the limits.
        """
        if u.shape != (9,) or not np.isfinite(u).all():
            self.nonfinite_inputs += 1
            u = self.trim_u
        try:
            fan_, flap_ = self._to_actuators(u)
            fan = np.array(fan_, dtype=np.float64).reshape(3)
            flap = np.array(flap_, dtype=np.float64).reshape(3, 2)
        except Exception:  # a mapping bug must not kill the loop nor send garbage
            logger.exception("actuator map failed; sending the trim")
            return u, self.trim_command
        within = (
            fan.min() >= 0.0
            and fan.max() <= self.max_thrust_n
            and np.abs(flap).max() <= self.max_flap_rad
        )  # False for NaN too: the clamp below then runs
        if not within:
            for value, trim, limit_lo, limit_hi in (
                (fan, self._trim_fan, 0.0, self.max_thrust_n),
                (flap, self._trim_flap, -self.max_flap_rad, self.max_flap_rad),
            ):
                bad = ~np.isfinite(value)
                if bad.any():
                    value[bad] = trim[bad]
                    self.clamped_controls += int(bad.sum())
                over = (value < limit_lo) | (value > limit_hi)
                if over.any():
                    self.clamped_controls += int(over.sum())
                    np.clip(value, limit_lo, limit_hi, out=value)
        return u, ActuatorCommand(fan, flap)

    def controls(self, command: ActuatorCommand) -> FloatArray:
        """The 16 normalised SET_ACTUATOR_CONTROL_TARGET controls of ``command`` (groups 0
        and 1; a view of an internal buffer: copy it to keep it past the next call). The
        record and the MAVLink output ask for the same command: encoded once."""
        if command is self._encoded:
            return self._controls
        self._encoded = command
        g0, g1 = self._encode(
            command.fan_thrust_n,
            command.flap_rad,
            max_thrust_n=self.max_thrust_n,
            max_flap_rad=self.max_flap_rad,
        )
        out = self._controls
        out[:8] = g0
        out[8:] = g1
        return out
