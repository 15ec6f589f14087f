"""The emulated PX4's own controller and the reference it tracks, in the local NED frame.

A real PX4 flies its hold and failsafe modes with its own cascaded controllers; the SITL stands in
an LQR on the Flying Platform's hover linearisation (``scipy.linalg.solve_continuous_are``), acting
on the estimate PX4 has (noise and delays included). Errors are taken in the yaw-fixed frame of
docs/conventions.md, so it holds at any heading.

What it tracks is a position (AUTO_LOITER, POSCTL), a :class:`Leg` — a straight move at bounded
speed (AUTO_TAKEOFF, DO_REPOSITION, the return of AUTO_RTL) — or a descent at
``land_descent_m_s`` (AUTO_LAND and the end of AUTO_RTL; the emulated commander in
:mod:`sitl.px4` picks which). Global positions (latitude, longitude, altitude AMSL) convert to the
local frame about a fixed origin with the flat-earth approximation of :class:`GeoOrigin`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from sitl.geometry import wrap_angle_rad

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class HoldController:
    r"""LQR about hover with a steady-state feedforward: ``u = u_trim + δu_ff − K (x − x_ref)``.

    ``K`` is the LQR gain of the hover linearisation :math:`\dot x = A x + B u` with the model's
    Q and ``input_weight`` · R. Errors are taken in the yaw-fixed frame. A reference that moves
    (velocity :math:`v`, acceleration :math:`a`, in the yaw-fixed frame) needs a steady attitude
    and thrust: the Flying Platform's crosswind effect puts about 11 rad/s² of pitch or roll
    acceleration on every m/s of horizontal speed. The feedforward is the cheapest
    :math:`z = (\phi, \theta, \delta u)` that keeps velocity and rates on the reference,

    .. math::

        \min_z\ z^\top W z \quad \text{s.t.}\quad
        A_{va}\,(v, \phi, \theta) + B_{va}\,\delta u = (a, 0),

    with :math:`A_{va}, B_{va}` the rows of the linear and angular accelerations and
    :math:`W` = diag(Q_roll, Q_pitch, input_weight · R) — the LQR's own weights; it is linear in
    :math:`(v, a)`, so two constant matrices. Holding still (``v = a = 0``) it is exactly zero.
    Without it the hold trails a 1 m/s reference by more than a metre and diverges at 2 m/s;
    with it the error is a few centimetres at 0.5 m/s (tests/sitl/test_sitl_commands.py).

    Parameters
    ----------
    model : FlyingPlatform or Multirotor
        The vehicle model (A, B, Q from it).
    input_weight : float
        R = ``input_weight`` · model R (the paper's input cost, scaled), 1/N².
    """

    def __init__(self, model: Any, *, input_weight: float = 10.0) -> None:
        self.model = model
        A, B = model.linearize()
        Q, R = model.cost_matrices()
        R = input_weight * R
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
        self.gain: FloatArray = np.linalg.solve(R, B.T @ P)
        closed = np.linalg.eigvals(A - B @ self.gain)
        if np.max(closed.real) >= 0.0:
            raise RuntimeError("hold LQR is not stabilising")
        self._u_trim = model.trim_input()
        rows = [3, 4, 5, 9, 10, 11]  # linear and angular accelerations
        constraint = np.hstack([A[np.ix_(rows, [6, 7])], B[rows]])  # unknowns (roll, pitch, δu)
        w_inv = np.diag(1.0 / np.concatenate([np.diag(Q)[6:8], np.diag(R)]))
        solve = w_inv @ constraint.T @ np.linalg.inv(constraint @ w_inv @ constraint.T)
        self._ff_velocity: FloatArray = -solve @ A[np.ix_(rows, [3, 4, 5])]
        self._ff_acceleration: FloatArray = solve[:, 0:3]

    def thrust_vectors(
        self,
        state: FloatArray,
        position_ned_m: FloatArray,
        velocity_ned_m_s: FloatArray,
        yaw_rad: float,
        acceleration_ned_m_s2: FloatArray | None = None,
    ) -> FloatArray:
        """Thrust vectors u (9,), N, that hold ``state`` at the reference.

        Parameters
        ----------
        state : ndarray, shape (12,)
            Estimated state.
        position_ned_m, velocity_ned_m_s : ndarray, shape (3,)
            Reference position and velocity, NED.
        yaw_rad : float
            Reference yaw, rad.
        acceleration_ned_m_s2 : ndarray, shape (3,), optional
            Reference acceleration, NED (default zero).
        """
        yaw = float(state[8])
        c, s = np.cos(yaw), np.sin(yaw)
        rz_t = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        velocity = rz_t @ velocity_ned_m_s
        feedforward = self._ff_velocity @ velocity
        if acceleration_ned_m_s2 is not None:
            feedforward = feedforward + self._ff_acceleration @ (rz_t @ acceleration_ned_m_s2)
        error = np.empty(12)
        error[0:3] = rz_t @ (state[0:3] - position_ned_m)
        error[3:6] = rz_t @ state[3:6] - velocity
        error[6:8] = state[6:8] - feedforward[0:2]
        error[8] = wrap_angle_rad(yaw - yaw_rad)
        error[9:12] = state[9:12]
        u: FloatArray = self._u_trim + feedforward[2:] - self.gain @ error
        return u

    def actuators(
        self,
        state: FloatArray,
        position_ned_m: FloatArray,
        velocity_ned_m_s: FloatArray,
        yaw_rad: float,
        acceleration_ned_m_s2: FloatArray | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """``(motors, servos)`` commands: the Flying Platform's ``(fan_thrust_n (3,), flap_rad
        (3, 2))``, a multirotor's ``(rotor thrusts (N,), none)``; the plant saturates them."""
        u = self.thrust_vectors(
            state, position_ned_m, velocity_ned_m_s, yaw_rad, acceleration_ned_m_s2
        )
        to_actuators = getattr(self.model, "thrust_to_actuators", None)
        if to_actuators is None:  # a multirotor: its inputs are its rotors' thrusts
            return u, np.zeros(0)
        fan, flap = to_actuators(u)
        return fan, flap


EARTH_RADIUS_M = 6_371_000.0
"""Mean earth radius, m (PX4's ``CONSTANTS_RADIUS_OF_EARTH``)."""


@dataclass(frozen=True)
class GeoOrigin:
    """Where the local NED frame's origin (0, 0, 0) is on earth, and the conversions about it.

    Flat earth (equirectangular about the origin): north = R·Δφ, east = R·cos φ₀·Δλ, down = −Δh,
    with R = 6371 km. Within 1 km of the origin this differs from PX4's azimuthal equidistant
    projection by less than a millimetre; it is meant for a lab, not for a cross-country flight.

    Parameters
    ----------
    lat_deg, lon_deg : float
        Latitude and longitude of the origin, degrees.
    alt_m : float
        Altitude of the origin above mean sea level, m.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def ned_from_global(self, lat_deg: float, lon_deg: float, alt_m: float) -> FloatArray:
        """Local NED position, m, of a latitude, longitude (degrees) and altitude AMSL (m)."""
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = (
            math.radians(lon_deg - self.lon_deg)
            * EARTH_RADIUS_M
            * math.cos(math.radians(self.lat_deg))
        )
        return np.array([north, east, self.alt_m - alt_m])

    def global_from_ned(self, position_ned_m: FloatArray) -> tuple[float, float, float]:
        """(latitude deg, longitude deg, altitude AMSL m) of a local NED position, m."""
        north, east, down = (float(v) for v in position_ned_m)
        lat = self.lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return lat, lon, self.alt_m - down


@dataclass(frozen=True)
class Leg:
    r"""A straight move from ``start_ned_m`` to ``goal_ned_m`` that starts and ends at rest.

    The path parameter follows the smoothstep :math:`s(\tau) = 3\tau^2 - 2\tau^3`,
    :math:`\tau = (t - t_0) / T`, so the reference velocity is continuous, zero at both ends and
    peaks at :math:`1.5\,d / T` half-way. :meth:`between` picks the shortest :math:`T` whose peak
    horizontal and vertical speeds stay within the given limits.
    """

    start_ned_m: FloatArray
    goal_ned_m: FloatArray
    start_s: float
    duration_s: float

    @classmethod
    def between(
        cls,
        start_ned_m: FloatArray,
        goal_ned_m: FloatArray,
        start_s: float,
        *,
        xy_speed_m_s: float,
        up_speed_m_s: float,
        down_speed_m_s: float,
    ) -> Leg:
        """The leg from ``start_ned_m`` to ``goal_ned_m`` at the given peak speeds, m/s."""
        start = np.asarray(start_ned_m, dtype=float).copy()
        goal = np.asarray(goal_ned_m, dtype=float).copy()
        delta = goal - start
        dz = float(delta[2])
        vertical_speed = up_speed_m_s if dz < 0.0 else down_speed_m_s
        duration = 1.5 * max(
            float(np.hypot(delta[0], delta[1])) / xy_speed_m_s, abs(dz) / vertical_speed
        )
        return cls(start, goal, start_s, duration)

    @property
    def end_s(self) -> float:
        """When the reference reaches the goal, s."""
        return self.start_s + self.duration_s

    def done(self, now_s: float) -> bool:
        """True once the reference is at the goal."""
        return now_s >= self.end_s

    def at(self, now_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Reference position, m, velocity, m/s, and acceleration, m/s², NED, at ``now_s``."""
        if self.duration_s <= 0.0 or now_s >= self.end_s:
            return self.goal_ned_m.copy(), np.zeros(3), np.zeros(3)
        tau = max(0.0, (now_s - self.start_s) / self.duration_s)
        delta = self.goal_ned_m - self.start_ned_m
        s = tau * tau * (3.0 - 2.0 * tau)
        ds = 6.0 * tau * (1.0 - tau) / self.duration_s
        dds = 6.0 * (1.0 - 2.0 * tau) / self.duration_s**2
        return self.start_ned_m + s * delta, ds * delta, dds * delta
