"""The simulated vehicle: actuator dynamics, the Flying Platform's rigid body, disturbances, ground.

Chain per physics step (the actuators integrated exactly, the rigid body with fixed-step RK4):

1. commands are saturated: fan thrust to [0, ``max_fan_thrust_n``], flaps to ±``flap_limit_rad``;
2. actuators follow with a first-order lag and a rate limit,
   ``ȧ = clip((a_cmd − a) / τ, −rate, +rate)`` (τ and rate from ``[actuators]`` in sitl.toml);
3. ``FlyingPlatform.actuators_to_thrust`` maps actuator positions to the thrust vectors ``u``;
4. ``FlyingPlatform.dynamics(x, u, wind, force, torque)`` gives the rigid-body derivative (gravity
   and the crosswind effect are in the model).

Ground: a flat plane at NED z = ``ground_z_ned_m``; when the vehicle reaches it moving down it is
held there at rest, level, until the thrust lifts it again.

A :class:`~sitl.perturbation.Perturbation` makes the plant differ from the model: the actuators'
lags, the thrust each motor makes, the servos' offsets (in step 3) and the rigid body
(:class:`~sitl.perturbation.PerturbedRigidBody`, step 4). Identity changes nothing.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl.config import ActuatorConfig
from sitl.geometry import rotation_ned_from_frd
from sitl.perturbation import Perturbation, PerturbedRigidBody
from sitl.vehicle import sim_vehicle

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
N_STATES = 12


@dataclass(frozen=True)
class Disturbance:
    """External disturbances acting during a physics step."""

    wind_ned_m_s: FloatArray | None = None
    force_ned_n: FloatArray | None = None
    torque_frd_nm: FloatArray | None = None


NO_DISTURBANCE = Disturbance()


class Plant:
    """The Flying Platform with its actuators, integrated with fixed-step RK4.

    Parameters
    ----------
    model : FlyingPlatform
        The vehicle model (parameters from configs/flying_platform.toml).
    actuators : ActuatorConfig
        Time constants and rate limits.
    ground_z_ned_m : float
        Ground plane, NED z, m.
    state : array_like, shape (12,)
        Initial state.
    perturbation : Perturbation, optional
        How the plant differs from ``model`` (None or identity: not at all).

    Raises
    ------
    configs.schema.FieldError
        A perturbation that does not fit the vehicle (:meth:`Perturbation.for_vehicle`).
    """

    def __init__(
        self,
        model: Any,
        actuators: ActuatorConfig,
        *,
        ground_z_ned_m: float,
        state: FloatArray,
        perturbation: Perturbation | None = None,
    ) -> None:
        self.model = model
        self.vehicle = sim_vehicle(model, actuators)
        # The rigid body's derivative and the actuator → thrust map; the model's own unless
        # perturbed (identity wraps nothing: the same floating-point operations as before).
        self._dynamics = model.dynamics
        self._motor_gain: FloatArray | None = None
        self._servo_offset_rad: FloatArray | None = None
        self.perturbation: Perturbation | None = None
        if perturbation is not None and not perturbation.is_identity:
            p = perturbation.for_vehicle(self.vehicle)
            self.perturbation = p
            self.vehicle = p.vehicle(self.vehicle)
            if p.changes_rigid_body:
                self._dynamics = PerturbedRigidBody(model, p).dynamics
            if any(g != 1.0 for g in p.motor_thrust_gain):
                self._motor_gain = np.asarray(p.motor_thrust_gain, dtype=np.float64)
            if any(o != 0.0 for o in p.servo_offset_rad):
                self._servo_offset_rad = np.asarray(p.servo_offset_rad, dtype=np.float64)
        v = self.vehicle
        self._lower, self._upper, self._rate = v.lower, v.upper, v.rate
        self._inv_tau_up, self._inv_tau_down = v.inv_tau_up, v.inv_tau_down
        self._asymmetric = bool(np.any(v.inv_tau_up != v.inv_tau_down))
        self.ground_z_ned_m = ground_z_ned_m
        self.state = np.asarray(state, dtype=np.float64).copy()
        self.actuators = self._saturate(v.from_input(model.trim_input()))
        self.commands = self.actuators.copy()
        self._thrust_u = self.thrust_vectors(self.actuators)
        self.on_ground = False

    # ------------------------------------------------------------------ helpers
    def _saturate(self, actuators: FloatArray) -> FloatArray:
        return np.clip(actuators, self._lower, self._upper)

    @property
    def n_actuators(self) -> int:
        """Actuators: motors, then servos."""
        return self.vehicle.n_actuators

    def thrust_vectors(self, actuators: FloatArray | None = None) -> FloatArray:
        """The model's input u (thrust vectors, or rotor thrusts), N, produced by actuator
        positions (default: now)."""
        if actuators is None:
            return self._thrust_u.copy()
        if self._motor_gain is not None or self._servo_offset_rad is not None:
            actuators = self._produced(actuators)
        return self.vehicle.to_input(actuators)

    def _produced(self, actuators: FloatArray) -> FloatArray:
        """What perturbed actuators make of their positions: each motor's thrust times its
        gain, each servo's angle plus its offset."""
        out = np.array(actuators, dtype=np.float64)
        m = self.vehicle.n_motors
        if self._motor_gain is not None:
            out[:m] *= self._motor_gain
        if self._servo_offset_rad is not None:
            out[m:] += self._servo_offset_rad
        return out

    def set_actuators(self, actuators: FloatArray) -> None:
        """Put the actuators (and their commands) at ``actuators`` at once (saturated)."""
        self.actuators = self._saturate(np.asarray(actuators, dtype=np.float64))
        self.commands = self.actuators.copy()
        self._thrust_u = self.thrust_vectors(self.actuators)

    def command(self, motors: FloatArray, servos: FloatArray) -> None:
        """Set actuator commands: motor thrusts (M,), N, and servo angles (any shape, S in all),
        rad; saturated to the physical limits (NaN: 0)."""
        cmd = np.concatenate(
            [np.ravel(np.asarray(motors, float)), np.ravel(np.asarray(servos, float))]
        )
        cmd = np.where(np.isnan(cmd), 0.0, cmd)
        self.commands = np.minimum(np.maximum(cmd, self._lower), self._upper)

    def actuator_step(self, actuators: FloatArray, dt_s: float) -> FloatArray:
        """Actuator positions after ``dt_s`` from ``actuators`` under the current commands.

        Exact for the first-order lag; the rate limit caps the change at ``rate · dt_s``.
        """
        inv_tau = (
            np.where(self.commands >= actuators, self._inv_tau_up, self._inv_tau_down)
            if self._asymmetric
            else self._inv_tau_up
        )
        lag = (self.commands - actuators) * -np.expm1(-dt_s * inv_tau)
        step = np.minimum(np.maximum(lag, -self._rate * dt_s), self._rate * dt_s)
        out: FloatArray = np.minimum(np.maximum(actuators + step, self._lower), self._upper)
        return out

    def rigid_body_derivative(
        self, state: FloatArray, thrust_u: FloatArray, disturbance: Disturbance = NO_DISTURBANCE
    ) -> FloatArray:
        """ẋ (12,) of the rigid body at ``state`` under the model's input ``thrust_u``, N."""
        xdot: FloatArray = self._dynamics(
            state,
            thrust_u,
            wind_ned_m_s=disturbance.wind_ned_m_s,
            force_ned_n=disturbance.force_ned_n,
            torque_frd_nm=disturbance.torque_frd_nm,
        )
        return xdot

    def specific_force_frd_m_s2(self, disturbance: Disturbance = NO_DISTURBANCE) -> FloatArray:
        """What an accelerometer at the centre of mass reads now, FRD, m/s²."""
        g = self.model.params.gravity_m_s2
        if self.on_ground:
            accel_ned = np.zeros(3)
        else:
            accel_ned = self.rigid_body_derivative(self.state, self._thrust_u, disturbance)[3:6]
        rot = rotation_ned_from_frd(*(float(a) for a in self.state[6:9]))
        out: FloatArray = rot.T @ (accel_ned - np.array([0.0, 0.0, g]))
        return out

    # ------------------------------------------------------------------ stepping
    def step(self, dt_s: float, disturbance: Disturbance = NO_DISTURBANCE) -> None:
        """Advance by ``dt_s``: actuators exactly, then the rigid body with classic RK4.

        The thrust vectors are held over the step at the value of the mid-step actuator
        positions (second-order accurate like the lag itself; at 500 Hz the actuators move
        by less than 4 % of a step change within one step).
        """
        a0 = self.actuators
        a1 = self.actuator_step(a0, dt_s)
        u = self.thrust_vectors(0.5 * (a0 + a1))
        x0 = self.state
        k1 = self.rigid_body_derivative(x0, u, disturbance)
        k2 = self.rigid_body_derivative(x0 + 0.5 * dt_s * k1, u, disturbance)
        k3 = self.rigid_body_derivative(x0 + 0.5 * dt_s * k2, u, disturbance)
        k4 = self.rigid_body_derivative(x0 + dt_s * k3, u, disturbance)
        self.state = x0 + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        self.actuators = a1
        self._thrust_u = self.thrust_vectors(a1)
        self._ground_contact()

    def _ground_contact(self) -> None:
        x = self.state
        if x[2] >= self.ground_z_ned_m and x[5] >= 0.0:
            x[2] = self.ground_z_ned_m
            x[3:6] = 0.0
            x[6:8] = 0.0
            x[9:12] = 0.0
            self.on_ground = True
        else:
            self.on_ground = bool(x[2] >= self.ground_z_ned_m - 1e-6 and abs(x[5]) < 1e-3)

    def apply_rate_impulse(self, delta_rates_frd_rad_s: FloatArray) -> None:
        """Add an instantaneous change of body rates (a push), rad/s."""
        self.state[9:12] += np.asarray(delta_rates_frd_rad_s, dtype=np.float64)
