"""The model's input ``u`` → physical actuator commands (motors, servos), with the final clamp.

Every vehicle is motors (thrust, N) and servos (angle, rad):

* the Flying Platform: 3 ducted fans and 6 flaps (fan 1 flap a, fan 1 flap b, fan 2 a, …); ``u``
  is the 9 thrust-vector components, mapped by the model's one-to-one map of Section V-A
  (``FlyingPlatform.thrust_to_actuators``, flattened);
* a multirotor: N rotors in PX4's motor order and no servo; ``u`` is the rotor thrusts (the map is
  the identity).

Outputs (:mod:`daemon.output`) take the physical :class:`ActuatorCommand`; the 16 normalised
controls of MAVLink's SET_ACTUATOR_CONTROL_TARGET (motors in group 0, servos in group 1:
:class:`mpc.models.actuator_controls.ActuatorLayout`) are one encoding of it, and the tick log's
``actuators`` field (:meth:`ActuatorMap.controls`).

The final clamp is the last line of defence and does not trust the mapping: a non-finite input is
replaced by the hover trim before mapping (counted), a non-finite actuator value by the trim's
value of that actuator, and every value is clipped into its limits (a motor's ``[lower, upper]``,
N — a multirotor rotor's ``[min_thrust_n, max_thrust_n]``, a fan's ``[0, T_max]``; a servo's,
rad; counted). Nothing can reach an actuator as NaN or out of its limits.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from mpc.models.actuator_controls import N_CONTROLS, ActuatorLayout

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
ToActuators = Callable[[FloatArray], tuple[npt.ArrayLike, npt.ArrayLike]]
"""``u (n_inputs,) -> (motor_thrust_n (M,), servo_rad (S,))`` (any shapes of M and S values)."""
ToInput = Callable[[FloatArray, FloatArray], npt.ArrayLike]
"""``(motor_thrust_n (M,), servo_rad (S,)) -> u (n_inputs,)``: the inverse map."""

__all__ = ["ActuatorCommand", "ActuatorMap"]


@dataclass(frozen=True, slots=True)
class ActuatorCommand:
    """One tick's physical command.

    Attributes
    ----------
    motor_thrust_n : ndarray (M,)
        Thrust of each motor, N, in the layout's order (the Flying Platform: fans 1–3; a
        multirotor: its rotors in PX4's motor order).
    servo_rad : ndarray (S,)
        Angle of each servo, rad (the Flying Platform: fan 1 flap a, fan 1 flap b, fan 2 a, …;
        a multirotor: none).
    """

    motor_thrust_n: FloatArray
    servo_rad: FloatArray


class ActuatorMap:
    """The model's input ``u`` → clamped :class:`ActuatorCommand`.

    Parameters
    ----------
    layout : ActuatorLayout
        The vehicle's M motors and S servos and their SET_ACTUATOR_CONTROL_TARGET scaling.
    to_actuators : callable
        ``u (n_inputs,) -> (motor_thrust_n (M,), servo_rad (S,))``.
    trim_u : array (n_inputs,)
        Hover trim input: the substitute for a non-finite input.
    lower, upper : arrays (M + S,)
        Each actuator's limits, motors first (N), then servos (rad): the final clamp's bounds.
        Default: a motor's ``[0, motor_max_thrust_n]``, a servo's ``±servo_limit_rad`` (the
        layout's).
    to_input : callable, optional
        ``(motor_thrust_n, servo_rad) -> u``, the inverse of ``to_actuators`` (for
        :meth:`to_input`; replay and tests).
    """

    def __init__(
        self,
        *,
        layout: ActuatorLayout,
        to_actuators: ToActuators,
        trim_u: npt.ArrayLike,
        lower: npt.ArrayLike | None = None,
        upper: npt.ArrayLike | None = None,
        to_input: ToInput | None = None,
    ) -> None:
        m, s = layout.n_motors, layout.n_servos
        self.layout = layout
        self.n_motors = m
        self.n_servos = s
        default_lower = np.concatenate((np.zeros(m), -layout.servo_limit_rad))
        default_upper = np.concatenate((layout.motor_max_thrust_n, layout.servo_limit_rad))
        self.lower: FloatArray = (
            default_lower if lower is None else np.asarray(lower, dtype=np.float64).copy()
        )
        self.upper: FloatArray = (
            default_upper if upper is None else np.asarray(upper, dtype=np.float64).copy()
        )
        if self.lower.shape != (m + s,) or self.upper.shape != (m + s,):
            raise ValueError(f"lower and upper must have {m + s} values (motors, then servos)")
        if not (
            np.isfinite(self.lower).all()
            and np.isfinite(self.upper).all()
            and (self.lower < self.upper).all()
        ):
            raise ValueError("actuator limits must be finite with lower < upper")
        self._to_actuators = to_actuators
        self._to_input = to_input
        self.trim_u: FloatArray = np.asarray(trim_u, dtype=np.float64).copy()
        if self.trim_u.ndim != 1 or not np.isfinite(self.trim_u).all():
            raise ValueError("trim_u must be a vector of finite values")
        self.n_inputs = int(self.trim_u.size)
        trim = self._flat(*to_actuators(self.trim_u))
        if trim is None or not np.isfinite(trim).all():
            raise ValueError(f"the trim does not map to {m} motor thrusts and {s} servo angles")
        np.clip(trim, self.lower, self.upper, out=trim)
        self._trim = trim
        self.trim_command = ActuatorCommand(trim[:m].copy(), trim[m:].copy())
        self.nonfinite_inputs = 0
        self.clamped_controls = 0
        self._controls: FloatArray = np.zeros(2 * N_CONTROLS)
        self._encoded: ActuatorCommand | None = None

    @classmethod
    def for_model(cls, model: Any) -> ActuatorMap:
        """The map of a vehicle model (``mpc.models``): a multirotor (it has
        ``rotor_positions_frd_m``) has its rotors as motors, limits ``thrust_limits_n()``, the
        identity map; the Flying Platform its 3 fans ([0, ``max_fan_thrust_n``]) and 6 flaps
        (±``flap_limit_rad``), ``thrust_to_actuators`` flattened."""
        if hasattr(model, "rotor_positions_frd_m"):
            low, high = model.thrust_limits_n()
            high = np.asarray(high, dtype=np.float64)
            n = int(model.n_inputs)
            return cls(
                layout=ActuatorLayout(high),
                to_actuators=lambda u: (u, ()),
                trim_u=model.trim_input(),
                lower=np.asarray(low, dtype=np.float64),
                upper=high,
                to_input=lambda motors, servos: np.array(motors, dtype=np.float64).reshape(n),
            )
        p = model.params
        thrust_to_actuators = model.thrust_to_actuators
        actuators_to_thrust = model.actuators_to_thrust

        def to_actuators(u: FloatArray) -> tuple[npt.ArrayLike, npt.ArrayLike]:
            fan, flap = thrust_to_actuators(u)
            return fan, np.reshape(flap, -1)

        return cls(
            layout=ActuatorLayout(
                np.full(3, float(p.max_fan_thrust_n)), np.full(6, float(p.flap_limit_rad))
            ),
            to_actuators=to_actuators,
            trim_u=model.trim_input(),
            to_input=lambda fan, flap: actuators_to_thrust(fan, np.reshape(flap, (3, 2))),
        )

    # ------------------------------------------------------------------ limits
    @property
    def motor_max_thrust_n(self) -> FloatArray:
        """Each motor's thrust at control +1 (RawCommand 8191), N (M,)."""
        return self.layout.motor_max_thrust_n

    @property
    def servo_limit_rad(self) -> FloatArray:
        """Each servo's angle at control ±1, rad (S,)."""
        return self.layout.servo_limit_rad

    @property
    def max_thrust_n(self) -> float:
        """The largest motor's thrust at control +1, N (the Flying Platform:
        ``max_fan_thrust_n``)."""
        return float(self.layout.motor_max_thrust_n.max())

    @property
    def max_flap_rad(self) -> float:
        """The largest servo limit, rad (the Flying Platform: ``flap_limit_rad``; 0 with no
        servo)."""
        limits = self.layout.servo_limit_rad
        return float(limits.max()) if limits.size else 0.0

    # ------------------------------------------------------------------ map
    def _flat(self, motors: npt.ArrayLike, servos: npt.ArrayLike) -> FloatArray | None:
        """Motors then servos as one new vector (M + S,); None if the counts are wrong."""
        m = np.asarray(motors, dtype=np.float64).reshape(-1)
        s = np.asarray(servos, dtype=np.float64).reshape(-1)
        if m.size != self.n_motors or s.size != self.n_servos:
            return None
        return np.concatenate((m, s))

    def command(self, u: FloatArray) -> tuple[FloatArray, ActuatorCommand]:
        """Map and clamp.

        Parameters
        ----------
        u : array (n_inputs,)
            The model's input (the Flying Platform: 9 thrust-vector components; a multirotor:
            N rotor thrusts), N. Replaced by the trim if not finite or of another shape.

        Returns
        -------
        u_applied : array (n_inputs,)
            The input actually mapped, N.
        command : ActuatorCommand
            Finite and within the limits.
        """
        if u.shape != self.trim_u.shape or not np.isfinite(u).all():
            self.nonfinite_inputs += 1
            u = self.trim_u
        try:
            value = self._flat(*self._to_actuators(u))
            if value is None:
                raise ValueError(
                    f"the actuator map gave another number of values than {self.n_motors}"
                    f" motors and {self.n_servos} servos"
                )
        except Exception:  # a mapping bug must not kill the loop nor send garbage
            logger.exception("actuator map failed; sending the trim")
            return u, self.trim_command
        # False for NaN too: the clamp below then runs.
        if not ((value >= self.lower).all() and (value <= self.upper).all()):
            bad = ~np.isfinite(value)
            if bad.any():
                value[bad] = self._trim[bad]
                self.clamped_controls += int(bad.sum())
            over = (value < self.lower) | (value > self.upper)
            if over.any():
                self.clamped_controls += int(over.sum())
                np.clip(value, self.lower, self.upper, out=value)
        m = self.n_motors
        return u, ActuatorCommand(value[:m], value[m:])

    def to_input(self, command: ActuatorCommand) -> FloatArray:
        """The model's input ``u`` that ``command`` makes (the inverse map; needs ``to_input``)."""
        if self._to_input is None:
            raise ValueError("this actuator map has no inverse (to_input)")
        return np.asarray(
            self._to_input(command.motor_thrust_n, command.servo_rad), dtype=np.float64
        )

    # ------------------------------------------------------------------ controls
    def controls(self, command: ActuatorCommand) -> FloatArray:
        """The 16 normalised SET_ACTUATOR_CONTROL_TARGET controls of ``command`` (group 0:
        motors at 0 … M−1, group 1: servos at 8 … 8+S−1, the rest 0; a view of an internal
        buffer: copy it to keep it past the next call). The record and the MAVLink output ask
        for the same command: encoded once."""
        if command is self._encoded:
            return self._controls
        self._encoded = command
        g0, g1 = self.layout.encode(command.motor_thrust_n, command.servo_rad)
        out = self._controls
        out[:N_CONTROLS] = g0
        out[N_CONTROLS:] = g1
        return out

    def decode(self, controls: npt.ArrayLike) -> ActuatorCommand:
        """The command that 16 controls stand for (``layout.decode``; a non-finite control
        gives its channel's safe value: motor 0 N, servo 0 rad)."""
        c = np.asarray(controls, dtype=np.float64)
        motors, servos = self.layout.decode(c[:N_CONTROLS], c[N_CONTROLS:])
        return ActuatorCommand(motors, servos)
