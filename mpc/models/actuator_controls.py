"""The one mapping between the Flying Platform's actuators and SET_ACTUATOR_CONTROL_TARGET controls.

PX4 up to v1.13 takes SET_ACTUATOR_CONTROL_TARGET (MAVLink 139) in OFFBOARD mode and, with a
pass-through mixer, sends each normalised control in [−1, 1] straight to one output. The nine
actuators of the Flying Platform (three electric ducted fans, six flaps) need two control groups.
The layout is fixed here and used by both the daemon (encode) and the SITL (decode):

=========  ==============  ================================================================
group_mlx  controls index  actuator and scaling
=========  ==============  ================================================================
0          0, 1, 2         fan 1, 2, 3 thrust, linear: −1 ↔ 0 N, +1 ↔ ``max_thrust_n`` (40 N)
0          3 … 7           unused, always 0
1          0, 1            fan 1 flap a, flap b
1          2, 3            fan 2 flap a, flap b
1          4, 5            fan 3 flap a, flap b
           (all flaps)     −1 ↔ −``max_flap_rad``, +1 ↔ +``max_flap_rad`` (12°)
1          6, 7            unused, always 0
=========  ==============  ================================================================

Flap a/b are the columns of the ``flap_rad`` array of shape (3, 2) that
``FlyingPlatform.thrust_to_actuators`` returns and ``actuators_to_thrust`` takes.

Safe values: a fan at 0 N (control −1) and a flap at 0 rad (control 0) — what PX4's output stage
puts out for a disarmed or invalid channel.

Non-finite values
-----------------
``encode_controls`` maps NaN to the safe value of that channel and clamps everything else
(±inf included) into [−1, 1], so the daemon never puts a NaN on the wire.

``decode_controls`` clamps out-of-range controls into [−1, 1] as PX4's mixer output limit does and
maps a non-finite control to the channel's safe value, as PX4 v1.13's output stage does for an
invalid channel (it outputs the disarmed value). Note that PX4 v1.13's MAVLink receiver already
drops a whole SET_ACTUATOR_CONTROL_TARGET that contains any non-finite control (its
``values_finite`` check); the SITL does that before calling ``decode_controls``, so the per-channel
rule here is the second line of defence.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "N_CONTROLS",
    "N_FANS",
    "ActuatorLayout",
    "decode_controls",
    "encode_controls",
]

N_CONTROLS = 8
"""Controls per SET_ACTUATOR_CONTROL_TARGET group."""
N_FANS = 3
"""Number of ducted fans (each with two flaps)."""


def _check_limits(max_thrust_n: float, max_flap_rad: float) -> None:
    if not (np.isfinite(max_thrust_n) and max_thrust_n > 0.0):
        raise ValueError(f"max_thrust_n must be finite and > 0, got {max_thrust_n}")
    if not (np.isfinite(max_flap_rad) and max_flap_rad > 0.0):
        raise ValueError(f"max_flap_rad must be finite and > 0, got {max_flap_rad}")


def encode_controls(
    fan_thrust_n: ArrayLike,
    flap_rad: ArrayLike,
    *,
    max_thrust_n: float,
    max_flap_rad: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Map fan thrusts and flap angles to the controls of groups 0 and 1.

    Parameters
    ----------
    fan_thrust_n : array_like, shape (3,)
        Thrust magnitude of fans 1..3, N. Values outside [0, ``max_thrust_n``] are clamped;
        NaN becomes 0 N.
    flap_rad : array_like, shape (3, 2)
        Flap angles, rad; row i is fan i+1, columns are flap a and flap b. Values outside
        ±``max_flap_rad`` are clamped; NaN becomes 0 rad.
    max_thrust_n : float
        Thrust at control +1, N (40 N on the Flying Platform).
    max_flap_rad : float
        Flap angle at control ±1, rad (12° on the Flying Platform).

    Returns
    -------
    group0, group1 : ndarray, shape (8,)
        Controls in [−1, 1] for ``group_mlx`` 0 (fans) and 1 (flaps).
    """
    _check_limits(max_thrust_n, max_flap_rad)
    fan = np.asarray(fan_thrust_n, dtype=np.float64)
    flap = np.asarray(flap_rad, dtype=np.float64)
    if fan.shape != (N_FANS,):
        raise ValueError(f"fan_thrust_n must have shape (3,), got {fan.shape}")
    if flap.shape != (N_FANS, 2):
        raise ValueError(f"flap_rad must have shape (3, 2), got {flap.shape}")

    fan_ctrl = 2.0 * fan / max_thrust_n - 1.0
    fan_ctrl = np.where(np.isnan(fan_ctrl), -1.0, fan_ctrl)
    flap_ctrl = flap.reshape(-1) / max_flap_rad
    flap_ctrl = np.where(np.isnan(flap_ctrl), 0.0, flap_ctrl)

    group0 = np.zeros(N_CONTROLS)
    group1 = np.zeros(N_CONTROLS)
    group0[:N_FANS] = np.clip(fan_ctrl, -1.0, 1.0)
    group1[: 2 * N_FANS] = np.clip(flap_ctrl, -1.0, 1.0)
    return group0, group1


def decode_controls(
    group0: ArrayLike,
    group1: ArrayLike,
    *,
    max_thrust_n: float,
    max_flap_rad: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Map the controls of groups 0 and 1 back to fan thrusts and flap angles.

    Parameters
    ----------
    group0, group1 : array_like, shape (8,)
        Controls of ``group_mlx`` 0 and 1. Out-of-range values are clamped into [−1, 1]; a
        non-finite value gives the channel's safe value (fan 0 N, flap 0 rad). Unused controls
        (group 0 indices 3..7, group 1 indices 6..7) are ignored.
    max_thrust_n : float
        Thrust at control +1, N.
    max_flap_rad : float
        Flap angle at control ±1, rad.

    Returns
    -------
    fan_thrust_n : ndarray, shape (3,)
        Fan thrusts in [0, ``max_thrust_n``], N.
    flap_rad : ndarray, shape (3, 2)
        Flap angles in ±``max_flap_rad``, rad.
    """
    _check_limits(max_thrust_n, max_flap_rad)
    g0 = np.asarray(group0, dtype=np.float64)
    g1 = np.asarray(group1, dtype=np.float64)
    if g0.shape != (N_CONTROLS,) or g1.shape != (N_CONTROLS,):
        raise ValueError(f"groups must have shape (8,), got {g0.shape} and {g1.shape}")

    fan_ctrl = g0[:N_FANS]
    fan_ctrl = np.clip(np.where(np.isfinite(fan_ctrl), fan_ctrl, -1.0), -1.0, 1.0)
    flap_ctrl = g1[: 2 * N_FANS]
    flap_ctrl = np.clip(np.where(np.isfinite(flap_ctrl), flap_ctrl, 0.0), -1.0, 1.0)

    fan_thrust_n = 0.5 * (fan_ctrl + 1.0) * max_thrust_n
    flap_rad = (flap_ctrl * max_flap_rad).reshape(N_FANS, 2)
    return fan_thrust_n, flap_rad


class ActuatorLayout:
    """Any vehicle's actuators in the pass-through layout: motors in group 0, servos in group 1.

    The Flying Platform's table above is one instance (3 motors of 40 N, 6 servos of 12°); a
    multirotor's is its N ≤ 8 rotors in group 0 (PX4's motor order) and no servo. A motor's
    control is linear in thrust, −1 ↔ 0 N, +1 ↔ its ``max_thrust_n``; a servo's in angle,
    ±1 ↔ ±its limit. Non-finite values and out-of-range ones follow the rules of
    :func:`encode_controls` and :func:`decode_controls` channel by channel (safe values: a motor
    at 0 N, a servo at 0 rad); unused controls are 0.

    Parameters
    ----------
    motor_max_thrust_n : sequence of float
        Thrust at control +1 of each motor, N (at most 8, at least 1).
    servo_limit_rad : sequence of float
        Angle at control ±1 of each servo, rad (at most 8).
    """

    __slots__ = ("_g0", "_g1", "motor_max_thrust_n", "n_motors", "n_servos", "servo_limit_rad")

    def __init__(self, motor_max_thrust_n: ArrayLike, servo_limit_rad: ArrayLike = ()) -> None:
        motors = np.asarray(motor_max_thrust_n, dtype=np.float64).reshape(-1)
        servos = np.asarray(servo_limit_rad, dtype=np.float64).reshape(-1)
        if not 1 <= motors.size <= N_CONTROLS or servos.size > N_CONTROLS:
            raise ValueError(
                f"a pass-through layout has 1-8 motors and 0-8 servos, got {motors.size} and"
                f" {servos.size}"
            )
        if not (np.isfinite(motors).all() and (motors > 0).all()):
            raise ValueError(f"motor thrusts at +1 must be finite and > 0, got {motors}")
        if not (np.isfinite(servos).all() and (servos > 0).all()):
            raise ValueError(f"servo limits must be finite and > 0, got {servos}")
        self.motor_max_thrust_n = motors
        self.servo_limit_rad = servos
        self.n_motors = int(motors.size)
        self.n_servos = int(servos.size)
        self._g0 = np.zeros(N_CONTROLS)
        self._g1 = np.zeros(N_CONTROLS)

    def encode(
        self, motor_thrust_n: ArrayLike, servo_rad: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Motor thrusts (M,) N and servo angles (S,) rad → the controls of groups 0 and 1
        (new arrays, shape (8,)); NaN to the safe value, everything clamped into [−1, 1]."""
        motor = np.asarray(motor_thrust_n, dtype=np.float64).reshape(-1)
        servo = np.asarray(servo_rad, dtype=np.float64).reshape(-1)
        if motor.size != self.n_motors or servo.size != self.n_servos:
            raise ValueError(
                f"expected {self.n_motors} motors and {self.n_servos} servos, got {motor.size}"
                f" and {servo.size}"
            )
        group0 = np.zeros(N_CONTROLS)
        group1 = np.zeros(N_CONTROLS)
        m = 2.0 * motor / self.motor_max_thrust_n - 1.0
        group0[: self.n_motors] = np.clip(np.where(np.isnan(m), -1.0, m), -1.0, 1.0)
        if self.n_servos:
            v = servo / self.servo_limit_rad
            group1[: self.n_servos] = np.clip(np.where(np.isnan(v), 0.0, v), -1.0, 1.0)
        return group0, group1

    def decode(
        self, group0: ArrayLike, group1: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The controls of groups 0 and 1 → motor thrusts (M,) N within [0, max] and servo
        angles (S,) rad within ±limit; a non-finite control gives the channel's safe value."""
        g0 = np.asarray(group0, dtype=np.float64)
        g1 = np.asarray(group1, dtype=np.float64)
        if g0.shape != (N_CONTROLS,) or g1.shape != (N_CONTROLS,):
            raise ValueError(f"groups must have shape (8,), got {g0.shape} and {g1.shape}")
        m = g0[: self.n_motors]
        m = np.clip(np.where(np.isfinite(m), m, -1.0), -1.0, 1.0)
        v = g1[: self.n_servos]
        v = np.clip(np.where(np.isfinite(v), v, 0.0), -1.0, 1.0)
        return 0.5 * (m + 1.0) * self.motor_max_thrust_n, v * self.servo_limit_rad

    def __repr__(self) -> str:
        return f"ActuatorLayout({self.n_motors} motors, {self.n_servos} servos)"
