"""Vehicle state from MAVLink, and its mapping into the controller's 12-state vector.

Frames (docs/conventions.md): world NED, body FRD; quaternions are Hamilton, scalar first
``(w, x, y, z)``, rotating body FRD → world NED (MAVLink's convention in ODOMETRY and
ATTITUDE_QUATERNION). Attitude is ZYX Euler (roll φ, pitch θ, yaw ψ).

Sources (``[mavlink] state_source``):

* ``"odometry"``: ODOMETRY (331) alone. ``frame_id`` must be MAV_FRAME_LOCAL_NED (1) or
  MAV_FRAME_LOCAL_FRD (20); the velocity is rotated to NED when ``child_frame_id`` is
  MAV_FRAME_BODY_FRD (12) (PX4's choice), taken as is for LOCAL_NED/LOCAL_FRD; the rates
  are body FRD. Every ODOMETRY is a new state.
* ``"composite"``: ATTITUDE_QUATERNION (31, attitude and rates) + LOCAL_POSITION_NED (32,
  position and NED velocity) + HIGHRES_IMU (105, gyro rates, used instead of the
  quaternion message's rates when fresher). A new state is produced on each
  LOCAL_POSITION_NED once an attitude is known; its receive time is the *oldest* of the
  parts used, so its age is conservative.

A message with a non-finite field, or a quaternion whose norm is off by more than 10 %,
is rejected and counted; the previous state stays (and ages).

The controller's deviation vector (:func:`deviation_yaw_fixed`) is expressed in the
yaw-fixed frame: NED rotated about z by the current yaw ψ, so position error and velocity
are multiplied by R_z(ψ)ᵀ; the third attitude state is the yaw error ψ − ψ_ref wrapped to
(−π, π]. Roll, pitch and body rates are unchanged.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
MAV_FRAME_LOCAL_FRD = 20
MSG_ODOMETRY = 331
MSG_ATTITUDE_QUATERNION = 31
MSG_LOCAL_POSITION_NED = 32
MSG_HIGHRES_IMU = 105
_GYRO_BITS = 0b111000  # HIGHRES_IMU fields_updated: xgyro, ygyro, zgyro


@dataclass(frozen=True, slots=True)
class VehicleState:
    """One complete vehicle state.

    Attributes
    ----------
    t_rx_s : float
        Monotonic receive time (oldest part), s.
    time_boot_us : int
        Autopilot's timestamp of the message, µs since its boot.
    position_ned_m, velocity_ned_m_s : tuple of 3 floats
        Position and velocity in NED, m and m/s.
    quaternion_wxyz : tuple of 4 floats
        Unit quaternion body FRD → NED.
    euler_rad : tuple of 3 floats
        Roll, pitch, yaw (ZYX), rad.
    rates_frd_rad_s : tuple of 3 floats
        Body rates p, q, r, rad/s.
    """

    t_rx_s: float
    time_boot_us: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]
    rates_frd_rad_s: tuple[float, float, float]

    def as_vector(self) -> npt.NDArray[np.float64]:
        """The absolute 12-state vector (NED position and velocity, Euler, FRD rates)."""
        return np.array(
            (*self.position_ned_m, *self.velocity_ned_m_s, *self.euler_rad, *self.rates_frd_rad_s)
        )


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to (−π, π], rad."""
    a = math.fmod(angle_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def euler_from_quaternion(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """ZYX Euler angles (roll, pitch, yaw), rad, of a unit quaternion body → world."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.asin(1.0 if s > 1.0 else -1.0 if s < -1.0 else s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def rotate_body_to_ned(
    q: tuple[float, float, float, float], v: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Rotate a body-FRD vector into NED by the unit quaternion ``q = (w, x, y, z)``."""
    w, x, y, z = q
    a, b, c = v
    return (
        (1 - 2 * (y * y + z * z)) * a + 2 * (x * y - w * z) * b + 2 * (x * z + w * y) * c,
        2 * (x * y + w * z) * a + (1 - 2 * (x * x + z * z)) * b + 2 * (y * z - w * x) * c,
        2 * (x * z - w * y) * a + 2 * (y * z + w * x) * b + (1 - 2 * (x * x + y * y)) * c,
    )


def deviation_yaw_fixed(
    state: VehicleState,
    reference_position_ned_m: tuple[float, float, float],
    reference_yaw_rad: float,
    out: npt.NDArray[np.float64] | None = None,
) -> npt.NDArray[np.float64]:
    """The controller's 12-state deviation from the reference, in the yaw-fixed frame.

    Parameters
    ----------
    state : VehicleState
        Current state.
    reference_position_ned_m : tuple of 3 floats
        Set-point, NED, m (the reference velocity, roll, pitch and rates are zero).
    reference_yaw_rad : float
        Reference yaw, rad.
    out : ndarray (12,), optional
        Array to fill (no allocation on the hot path).

    Returns
    -------
    ndarray (12,)
        ``(R_z(ψ)ᵀ(p − p_ref), R_z(ψ)ᵀ v, φ, θ, wrap(ψ − ψ_ref), p, q, r)``.
    """
    x = np.empty(12) if out is None else out
    roll, pitch, yaw = state.euler_rad
    c, s = math.cos(yaw), math.sin(yaw)
    px, py, pz = state.position_ned_m
    rx, ry, rz = reference_position_ned_m
    dx, dy = px - rx, py - ry
    vx, vy, vz = state.velocity_ned_m_s
    x[0] = c * dx + s * dy
    x[1] = -s * dx + c * dy
    x[2] = pz - rz
    x[3] = c * vx + s * vy
    x[4] = -s * vx + c * vy
    x[5] = vz
    x[6] = roll
    x[7] = pitch
    x[8] = wrap_pi(yaw - reference_yaw_rad)
    x[9], x[10], x[11] = state.rates_frd_rad_s
    return x


def state_vector(state: VehicleState, out: npt.NDArray[np.float64]) -> None:
    """Fill ``out`` (12,) with the absolute state: NED position m, NED velocity m/s, roll,
    pitch, yaw rad, FRD rates rad/s (the tick log's ``state`` layout)."""
    out[0:3] = state.position_ned_m
    out[3:6] = state.velocity_ned_m_s
    out[6:9] = state.euler_rad
    out[9:12] = state.rates_frd_rad_s


def yaw_fixed_frame(
    state_abs: npt.NDArray[np.float64],
    reference_yaw_rad: float,
    x_out: npt.NDArray[np.float64],
    frame_out: npt.NDArray[np.float64],
) -> None:
    """The state in the references' coordinates and the map of deviations to the model's.

    The controller's governor keeps its effective reference in coordinates where references
    are constant (NED position, unwrapped yaw); the model wants deviations in the yaw-fixed
    frame. So ``x_out`` is ``state_abs`` with yaw ``ψ_ref + wrap(ψ − ψ_ref)``, and
    ``frame_out`` is the identity but for ``R_z(ψ)ᵀ`` on the position and velocity blocks:
    ``frame_out @ (x_out − r)`` equals :func:`deviation_yaw_fixed` for a reference ``r`` with
    yaw ``ψ_ref``.

    Parameters
    ----------
    state_abs : ndarray (12,)
        Absolute state, :func:`state_vector`'s layout.
    reference_yaw_rad : float
        The requested yaw (unwrapped by the caller), rad.
    x_out : ndarray (12,)
        Filled with the state.
    frame_out : ndarray (12, 12)
        Filled with the frame map (entries outside the two rotation blocks are left as they
        are: start from the identity).
    """
    yaw = float(state_abs[8])
    c, s = math.cos(yaw), math.sin(yaw)
    x_out[:] = state_abs
    x_out[8] = reference_yaw_rad + wrap_pi(yaw - reference_yaw_rad)
    for k in (0, 3):
        frame_out[k, k] = c
        frame_out[k, k + 1] = s
        frame_out[k + 1, k] = -s
        frame_out[k + 1, k + 1] = c


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _unit(q: Any) -> tuple[float, float, float, float] | None:
    w, x, y, z = (float(v) for v in q)
    if not _finite(w, x, y, z):
        return None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(n - 1.0) > 0.1:
        return None
    return (w / n, x / n, y / n, z / n)


class StateEstimator:
    """Assembles :class:`VehicleState` from state messages (no filtering, no prediction).

    Parameters
    ----------
    source : {"odometry", "composite"}
        Which messages make the state.
    """

    def __init__(self, source: str) -> None:
        if source not in ("odometry", "composite"):
            raise ValueError(f"unknown state source {source!r}")
        self.source = source
        self.latest: VehicleState | None = None
        self.rejected = 0
        self.received: dict[int, int] = {}
        self.last_rx_s: dict[int, float] = {}
        self._att: tuple[float, tuple[float, float, float, float], tuple[float, ...]] | None = None
        self._gyro: tuple[float, tuple[float, float, float]] | None = None
        self._boot_us = -1
        self.reboots = 0

    @property
    def primary_id(self) -> int:
        """The message id whose arrival makes a new state (the lockstep trigger)."""
        return MSG_ODOMETRY if self.source == "odometry" else MSG_LOCAL_POSITION_NED

    def age(self, now_s: float) -> float | None:
        """Age of the latest state, s (None: none yet)."""
        return None if self.latest is None else now_s - self.latest.t_rx_s

    def reset(self) -> None:
        """Forget all state (after a reconnect)."""
        self.latest = None
        self._att = None
        self._gyro = None

    def update(self, msg: Any, t_rx_s: float) -> VehicleState | None:
        """Take one message; return the new state when it completes one.

        Parameters
        ----------
        msg : pymavlink message
            Any message; irrelevant ones are ignored.
        t_rx_s : float
            Its monotonic receive time, s.
        """
        mid: int = msg.get_msgId()
        if mid not in (MSG_ODOMETRY, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED) and (
            mid != MSG_HIGHRES_IMU
        ):
            return None
        self.received[mid] = self.received.get(mid, 0) + 1
        self.last_rx_s[mid] = t_rx_s
        state: VehicleState | None = None
        if mid == MSG_ODOMETRY:
            if self.source == "odometry":
                state = self._odometry(msg, t_rx_s)
        elif self.source == "composite":
            if mid == MSG_ATTITUDE_QUATERNION:
                q = _unit((msg.q1, msg.q2, msg.q3, msg.q4))
                rates = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
                if q is None or not _finite(*rates):
                    self.rejected += 1
                else:
                    self._att = (t_rx_s, q, rates)
            elif mid == MSG_HIGHRES_IMU:
                g = (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))
                if msg.fields_updated & _GYRO_BITS == _GYRO_BITS and _finite(*g):
                    self._gyro = (t_rx_s, g)
            else:
                state = self._composite(msg, t_rx_s)
        if state is not None:
            self._check_reboot(state.time_boot_us)
            self.latest = state
        return state

    def _check_reboot(self, boot_us: int) -> None:
        if 0 <= boot_us + 1_000_000 < self._boot_us:
            self.reboots += 1
            logger.warning(
                "autopilot clock went back %.1f s: reboot", (self._boot_us - boot_us) / 1e6
            )
        self._boot_us = boot_us

    def _odometry(self, msg: Any, t_rx_s: float) -> VehicleState | None:
        if msg.frame_id not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD) or (
            msg.child_frame_id not in (MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD)
        ):
            self.rejected += 1
            return None
        q = _unit(msg.q)
        p = (float(msg.x), float(msg.y), float(msg.z))
        v = (float(msg.vx), float(msg.vy), float(msg.vz))
        w = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
        if q is None or not _finite(*p, *v, *w):
            self.rejected += 1
            return None
        if msg.child_frame_id == MAV_FRAME_BODY_FRD:
            v = rotate_body_to_ned(q, v)
        return VehicleState(t_rx_s, int(msg.time_usec), p, v, q, euler_from_quaternion(*q), w)

    def _composite(self, msg: Any, t_rx_s: float) -> VehicleState | None:
        p = (float(msg.x), float(msg.y), float(msg.z))
        v = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not _finite(*p, *v):
            self.rejected += 1
            return None
        if self._att is None:
            return None
        t_att, q, rates = self._att
        t_oldest = min(t_rx_s, t_att)
        w = (rates[0], rates[1], rates[2])
        if self._gyro is not None and self._gyro[0] >= t_att:
            w = self._gyro[1]
            t_oldest = min(t_oldest, self._gyro[0])
        return VehicleState(
            t_oldest, int(msg.time_boot_ms) * 1000, p, v, q, euler_from_quaternion(*q), w
        )
