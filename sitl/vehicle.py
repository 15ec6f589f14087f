"""What the simulator needs to know of a vehicle's actuators, for any vehicle model.

A vehicle model (:mod:`mpc.models`) gives the rigid body's ``dynamics(x, u, …)`` in its own input
``u``; the simulator integrates physical actuators and maps them to ``u``. :class:`SimVehicle` is
that map with the actuators' limits and lags, for the two kinds of vehicle:

* the Flying Platform: 9 actuators — 3 fans (thrust, N) then 6 flaps (angle, rad; fan 1 a, fan 1
  b, fan 2 a, …) — with the lags and rate limits of ``[actuators]`` in sitl.toml; ``u`` is the
  9 thrust vectors (``FlyingPlatform.actuators_to_thrust``);
* a multirotor: N rotors (thrust, N; PX4's motor order) with the first-order motor time
  constants of the model's rotor table (up and down), no rate limit; ``u`` is the rotor thrusts.

Motors come first, then servos, in the actuator vector, in ``truth.csv`` and in the
SET_ACTUATOR_CONTROL_TARGET pass-through layout (:class:`mpc.models.actuator_controls
.ActuatorLayout`: motors in group 0, servos in group 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc.models.actuator_controls import ActuatorLayout
from sitl.config import ActuatorConfig

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SimVehicle:
    """A vehicle model with its actuators (see the module docstring).

    Attributes
    ----------
    model : object
        The vehicle model (``dynamics``, ``linearize``, ``cost_matrices``, ``trim_input``).
    kind : str
        ``"flying_platform"`` or ``"multirotor"``.
    layout : ActuatorLayout
        The actuators as PX4's pass-through controls.
    lower, upper : ndarray (A,)
        Actuator limits (N for a motor, rad for a servo).
    inv_tau_up, inv_tau_down : ndarray (A,)
        1 / time constant of each actuator's first-order lag when it rises and when it falls,
        1/s.
    rate : ndarray (A,)
        Largest rate of each actuator (N/s or rad/s; inf: none).
    names : tuple of str
        ``truth.csv`` names of the actuators (``fan1_n`` … ``flap3b_rad``, ``rotor1_n`` …).
    input_names : tuple of str
        ``truth.csv`` names of the model's input ``u`` (``T1x_n`` …, ``T1_n`` …).
    """

    model: Any
    kind: str
    layout: ActuatorLayout
    lower: FloatArray
    upper: FloatArray
    inv_tau_up: FloatArray
    inv_tau_down: FloatArray
    rate: FloatArray
    names: tuple[str, ...]
    input_names: tuple[str, ...]

    @property
    def n_actuators(self) -> int:
        """A: motors then servos."""
        return int(self.lower.shape[0])

    @property
    def n_motors(self) -> int:
        """M: the actuators that make thrust (group 0)."""
        return self.layout.n_motors

    def split(self, actuators: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Actuator vector (A,) → ``(motors (M,), servos (S,))`` (views)."""
        m = self.layout.n_motors
        return actuators[:m], actuators[m:]

    def to_input(self, actuators: FloatArray) -> FloatArray:
        """The model's input ``u`` produced by actuator positions ``actuators`` (A,)."""
        if self.kind == "multirotor":
            return np.array(actuators, dtype=np.float64)
        fan, flap = self.split(actuators)
        out: FloatArray = self.model.actuators_to_thrust(fan, flap.reshape(3, 2))
        return out

    def from_input(self, u: FloatArray) -> FloatArray:
        """The actuator positions (A,) that produce the model's input ``u`` (not saturated)."""
        if self.kind == "multirotor":
            return np.array(u, dtype=np.float64)
        fan, flap = self.model.thrust_to_actuators(u)
        return np.concatenate([np.asarray(fan, dtype=np.float64), np.ravel(flap)])

    def encode(self, actuators: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Actuator vector → SET_ACTUATOR_CONTROL_TARGET groups 0 and 1 (8 controls each)."""
        return self.layout.encode(*self.split(actuators))

    @property
    def hover_motor_thrust_n(self) -> FloatArray:
        """Each motor's thrust at hover, N (M,)."""
        motors, _ = self.split(self.from_input(self.model.trim_input()))
        return np.asarray(motors, dtype=np.float64)


def sim_vehicle(model: Any, actuators: ActuatorConfig) -> SimVehicle:
    """The :class:`SimVehicle` of a vehicle model (a ``FlyingPlatform`` or a ``Multirotor``)."""
    if hasattr(model, "rotor_positions_frd_m"):
        low, high = model.thrust_limits_n()
        n = int(model.n_inputs)
        return SimVehicle(
            model=model,
            kind="multirotor",
            layout=ActuatorLayout(high),
            lower=np.asarray(low, dtype=np.float64),
            upper=np.asarray(high, dtype=np.float64),
            inv_tau_up=1.0 / np.maximum(model.time_constants_up_s, 1e-6),
            inv_tau_down=1.0 / np.maximum(model.time_constants_down_s, 1e-6),
            rate=np.full(n, math.inf),
            names=tuple(f"rotor{i + 1}_n" for i in range(n)),
            input_names=tuple(f"T{i + 1}_n" for i in range(n)),
        )
    p = model.params
    inv_tau = np.concatenate(
        [
            np.full(3, 1.0 / actuators.fan_time_constant_s),
            np.full(6, 1.0 / actuators.flap_time_constant_s),
        ]
    )
    return SimVehicle(
        model=model,
        kind="flying_platform",
        layout=ActuatorLayout(np.full(3, p.max_fan_thrust_n), np.full(6, p.flap_limit_rad)),
        lower=np.concatenate([np.zeros(3), np.full(6, -p.flap_limit_rad)]),
        upper=np.concatenate([np.full(3, p.max_fan_thrust_n), np.full(6, p.flap_limit_rad)]),
        inv_tau_up=inv_tau,
        inv_tau_down=inv_tau,
        rate=np.concatenate(
            [np.full(3, actuators.fan_rate_limit_n_s), np.full(6, actuators.flap_rate_limit_rad_s)]
        ),
        names=(
            "fan1_n",
            "fan2_n",
            "fan3_n",
            *(f"flap{i}{ab}_rad" for i in (1, 2, 3) for ab in "ab"),
        ),
        input_names=tuple(f"T{i}{axis}_n" for i in (1, 2, 3) for axis in ("x", "y", "z")),
    )
