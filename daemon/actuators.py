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

The tick's path (:meth:`ActuatorMap.for_model`'s maps): the map, the clamp and the controls are
computed on Python floats, a few hundred operations instead of some thirty numpy calls on
arrays of 3 to 16 values (issue 15). The Flying Platform's flap angles still come from one
``numpy.arctan2`` call: numpy's vectorised arctan2 and ``math.atan2`` differ in the last bit
for some inputs on this machine (AVX-512), and the commands must stay those of
``FlyingPlatform.thrust_to_actuators`` bit for bit. A map given as a callable takes the general
path (numpy, as before).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
from numpy.lib.stride_tricks import as_strided

from mpc.models.actuator_controls import N_CONTROLS, ActuatorLayout

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
ToActuators = Callable[[FloatArray], tuple[npt.ArrayLike, npt.ArrayLike]]
"""``u (n_inputs,) -> (motor_thrust_n (M,), servo_rad (S,))`` (any shapes of M and S values)."""
ToInput = Callable[[FloatArray, FloatArray], npt.ArrayLike]
"""``(motor_thrust_n (M,), servo_rad (S,)) -> u (n_inputs,)``: the inverse map."""

__all__ = ["ActuatorCommand", "ActuatorMap"]


class ActuatorCommand(NamedTuple):
    """One tick's physical command.

    Immutable, a ``NamedTuple`` rather than a frozen dataclass: one is built every tick, and a
    frozen dataclass's ``__init__`` costs four times as much (issue 15).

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
    flap_ratios : tuple of 2 floats, optional
        The Flying Platform's map on the scalar path: ``to_actuators`` is its
        ``thrust_to_actuators`` with flap ratios ``(c_1, c_2)`` (:meth:`for_model`).
    identity : bool
        ``to_actuators`` is the identity (a multirotor: the motors are the inputs); the scalar
        path.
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
        flap_ratios: tuple[float, float] | None = None,
        identity: bool = False,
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
        # The scalar path: limits, trim and scales as floats; the arctan2 buffers.
        self._scalar = flap_ratios is not None or identity
        if flap_ratios is not None and (m, s, self.n_inputs) != (3, 6, 9):
            raise ValueError(
                "flap_ratios: the Flying Platform's map has 9 inputs, 3 motors, 6 servos"
            )
        if identity and (s, self.n_inputs) != (0, m):
            raise ValueError("identity: as many inputs as motors and no servo")
        self._flap_ratios = (0.0, 0.0) if flap_ratios is None else flap_ratios
        self._bounds = list(
            zip(self.lower.tolist(), self.upper.tolist(), trim.tolist(), strict=True)
        )
        self._trim_list: list[float] = self.trim_u.tolist()
        self._motor_scale = layout.motor_max_thrust_n.tolist()
        self._servo_scale = layout.servo_limit_rad.tolist()
        # The clamp's bounds within the controls' range [0, T_max], ±δ_max (for_model's are).
        lo_m, hi_m = self.lower[:m], self.upper[:m]
        lo_s, hi_s = self.lower[m:], self.upper[m:]
        self._in_range = bool(
            (lo_m >= 0.0).all()
            and (hi_m <= layout.motor_max_thrust_n).all()
            and (lo_s >= -layout.servo_limit_rad).all()
            and (hi_s <= layout.servo_limit_rad).all()
        )
        self._controls_list = [0.0] * (2 * N_CONTROLS)
        # Of the command last encoded (_encoded): whether _controls holds its controls, and
        # whether _controls_list does (the scalar path fills the list, the array on demand).
        self._array_filled = True
        self._list_filled = False
        # The thrust vectors T_i in one buffer and, as strided views of it, the arctan2's
        # arguments: rows (T_i1), (T_i2) over rows (T_i3), (T_i3) (a stride of 0 repeats
        # them), so that one call gives the flap-a and flap-b angles of the three fans.
        self._thrust = np.zeros(9)
        it = self._thrust.itemsize
        self._atan_y = as_strided(self._thrust, (2, 3), (it, 3 * it), writeable=False)
        self._atan_x = as_strided(self._thrust[2:], (2, 3), (0, 3 * it), writeable=False)
        self._angles = np.zeros((2, 3))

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
                identity=True,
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
            flap_ratios=(float(p.flap_ratio_c1), float(p.flap_ratio_c2)),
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
        if self._scalar and u.shape == self.trim_u.shape:
            return self._command_scalar(u)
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

    def _command_scalar(self, u: FloatArray) -> tuple[FloatArray, ActuatorCommand]:
        """:meth:`command` of the maps of :meth:`for_model`, on floats; the controls encoded at
        the same time (:meth:`controls` of the command returned is then a lookup)."""
        values: list[float] = u.tolist()
        if not all(map(math.isfinite, values)):
            self.nonfinite_inputs += 1
            u = self.trim_u
            values = self._trim_list
        sqrt = math.sqrt
        if self.n_servos:  # the Flying Platform (Section V-A's map, as thrust_to_actuators)
            self._thrust[:] = u
            (a1, a2, a3), (b1, b2, b3) = np.arctan2(
                self._atan_y, self._atan_x, out=self._angles
            ).tolist()
            c1, c2 = self._flap_ratios
            t11, t12, t13, t21, t22, t23, t31, t32, t33 = values
            actuators = [
                sqrt(t11 * t11 + t12 * t12 + t13 * t13),
                sqrt(t21 * t21 + t22 * t22 + t23 * t23),
                sqrt(t31 * t31 + t32 * t32 + t33 * t33),
                c1 * a1, c2 * b1, c1 * a2, c2 * b2, c1 * a3, c2 * b3,
            ]  # fmt: skip
        else:  # a multirotor: the rotor thrusts
            actuators = list(values)
        m = self.n_motors
        out = self._controls_list
        bounds = self._bounds
        if self._in_range:
            # The clamp and the controls in one pass (ActuatorLayout.encode's 2·T/T_max − 1 and
            # δ/δ_max). Clamped within [0, T_max] and ±δ_max, a control is within ±1 (division
            # is monotone): it needs no NaN test nor clip.
            for k, scale in enumerate(self._motor_scale):
                v = actuators[k]
                lo, hi, _ = bounds[k]
                if not lo <= v <= hi:  # also NaN
                    v = actuators[k] = self._clamp(k, v)
                out[k] = 2.0 * v / scale - 1.0
            for j, scale in enumerate(self._servo_scale, m):
                v = actuators[j]
                lo, hi, _ = bounds[j]
                if not lo <= v <= hi:
                    v = actuators[j] = self._clamp(j, v)
                out[N_CONTROLS - m + j] = v / scale
        else:
            for k, (lo, hi, _) in enumerate(bounds):
                v = actuators[k]
                if not lo <= v <= hi:
                    actuators[k] = self._clamp(k, v)
            for k, scale in enumerate(self._motor_scale):
                c = 2.0 * actuators[k] / scale - 1.0
                out[k] = -1.0 if c != c or c < -1.0 else 1.0 if c > 1.0 else c
            for j, scale in enumerate(self._servo_scale):
                c = actuators[m + j] / scale
                out[N_CONTROLS + j] = 0.0 if c != c else -1.0 if c < -1.0 else 1.0 if c > 1.0 else c
        value = np.array(actuators)
        command = ActuatorCommand(value[:m], value[m:])
        self._encoded = command
        self._array_filled = False
        self._list_filled = True
        return u, command

    def _clamp(self, k: int, v: float) -> float:
        """Actuator ``k``'s value ``v`` off its limits (or NaN) → the value sent, counted: a
        non-finite value takes the trim's, then it is clipped into the limits."""
        lo, hi, trim = self._bounds[k]
        if not math.isfinite(v):
            v = trim
            self.clamped_controls += 1
        if v < lo or v > hi:
            v = lo if v < lo else hi
            self.clamped_controls += 1
        return v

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
            if not self._array_filled:
                self._controls[:] = self._controls_list
                self._array_filled = True
            return self._controls
        self._encoded = command
        g0, g1 = self.layout.encode(command.motor_thrust_n, command.servo_rad)
        out = self._controls
        out[:N_CONTROLS] = g0
        out[N_CONTROLS:] = g1
        self._array_filled = True
        self._list_filled = False
        return out

    def controls_list(self, command: ActuatorCommand) -> list[float]:
        """:meth:`controls` as a list of 16 floats (the tick's: the map's own list when the
        command came from :meth:`command`'s scalar path; read it before the next command)."""
        if command is self._encoded and self._list_filled:
            return self._controls_list
        return list(self.controls(command).tolist())

    def decode(self, controls: npt.ArrayLike) -> ActuatorCommand:
        """The command that 16 controls stand for (``layout.decode``; a non-finite control
        gives its channel's safe value: motor 0 N, servo 0 rad)."""
        c = np.asarray(controls, dtype=np.float64)
        motors, servos = self.layout.decode(c[:N_CONTROLS], c[N_CONTROLS:])
        return ActuatorCommand(motors, servos)
