"""Vehicle state from MAVLink, and its mapping into the controller's 12-state vector.

Frames (docs/conventions.md): world NED, body FRD; quaternions are Hamilton, scalar first
``(w, x, y, z)``, rotating body FRD → world NED (MAVLink's convention in ODOMETRY and
ATTITUDE_QUATERNION). Attitude is ZYX Euler (roll φ, pitch θ, yaw ψ).

Sources (``[mavlink] state_source``):

* ``"odometry"``: ODOMETRY (331) alone. ``frame_id`` must be MAV_FRAME_LOCAL_NED (1) or
  MAV_FRAME_LOCAL_FRD (20); the velocity is rotated to NED when ``child_frame_id`` is
  MAV_FRAME_BODY_FRD (12) (PX4's choice), taken as is for LOCAL_NED/LOCAL_FRD; the rates
  are body FRD. Each valid ODOMETRY on an advancing clock (below) is a new state.
* ``"composite"``: ATTITUDE_QUATERNION (31, attitude and rates) + LOCAL_POSITION_NED (32,
  position and NED velocity) + HIGHRES_IMU (105, gyro rates, used instead of the
  quaternion message's rates when fresher). A new state is produced on each
  LOCAL_POSITION_NED once an attitude is known; its receive time is the *oldest* of the
  parts used, so its age is conservative.

A message with a non-finite field, a quaternion whose norm is off by more than 10 %, or (ODOMETRY)
a frame it does not know is rejected and counted; the previous state stays (and ages).

Autopilot clock
---------------
The receive time alone cannot tell a fresh state from an old one sent again, so a state must
also be new on the autopilot's clock (``time_usec``, ``time_boot_ms``) and move that clock as
much as the receive clock moved. Compared with the last *accepted* state (Δt_ap on the
autopilot's clock, Δt_rx on ours, error e = Δt_ap − Δt_rx, tolerance
τ = max(0.25 s, 0.5·Δt_rx)):

* Δt_ap = 0 (``frozen_clock``) or Δt_ap < 0 (``backward_clock``): not a new state, whatever its
  receive time. :meth:`StateEstimator.update` returns None and ``latest`` keeps the last
  accepted state, which ages on the receive clock until the supervisor sees it stale.
* Δt_ap > 0 and |e| ≤ τ: a new state (the hot path: a few float operations).
* e > τ (``clock_jump``: the autopilot clock ran ahead) or e < −τ (``late``: the state is
  older than its arrival says): not accepted either.

0.25 s is an order of magnitude above the bunching a serial link and this process produce
(a USB-serial latency timer of up to 16 ms, one read holding several periods' states, a slow
solve or a garbage collection of tens of ms: states that arrive together in one read with
advancing autopilot times are all accepted), and an order below what deserves the name of a
jump (seconds to hours) or a reboot (a few seconds of silence). The relative term is for long
intervals without an accepted state (a paused stream, a run of rejected states), where the two
clocks' rates matter more than jitter: 50 % admits a lockstep simulator running at 0.5–1.5×
real time and still calls a 1 h jump a jump unless nothing was accepted for 40 min. What this
does not see: a step in link latency below τ (the supervisor's receive age bounds the gap
before it; once delivered, the data are at most τ older than their arrival says).

A clock that jumped (ahead, behind or back) would leave the estimator stuck on the old base, so
the states the clock rules reject (frozen ones excepted: a stopped clock makes no base) are also
chained: each must be consistent (the rule above) with the previous one. Once **5** consecutive
states are, over at least two receive times (one read of old states bunched behind a stall
carries no evidence of a clock's rate), the fifth is accepted as the first state on a new time
base: ``clock_jumps`` += 1, one WARNING. So a jump costs 4 rejected states (40 ms at 100 Hz); a
lone state 1 h ahead costs one; a jump and a jump back cost 4 each and are no reboot; a lockstep
simulator that waited longer than τ for us comes back this way. By timing alone a clock stepped
back and a replay of its history are the same: either is taken after 5 states.

**Lockstep** (``lockstep=True``, the daemon's ``--lockstep``, for a simulator that steps only
when we answer): the simulator's clock and ours are decoupled by design (it runs as fast as we
answer, and stands still while it waits), and while it waits for our first set-point it sends its
t = 0 state again. So in lockstep a state whose clock advanced by any amount *or not at all* is
taken (a repeat is counted in ``repeats``); a clock going back follows the rules below. A real
autopilot never runs in lockstep, so the frozen-clock rule holds wherever it matters.

A clock that went back is a **reboot** only if the role said the autopilot's HEARTBEAT had
stopped for longer than the link timeout (:meth:`StateEstimator.heartbeat_gap`) since the last
accepted state, and the new boot time is no more than the time since that state (+ 0.25 s): a
rebooted autopilot cannot have been up longer than it was silent. A reboot is accepted at once
as the new base: ``reboots`` += 1 (the role then asks for the streams again). A state that
comes before the autopilot's first HEARTBEAT after its reboot is rejected like any other
backward one; were 5 to come first, the new base would already be taken as a clock jump (the
role asks for the streams on the returning HEARTBEAT anyway). :meth:`StateEstimator.reset`
(a reconnect) forgets the time base.

In composite mode the clock is LOCAL_POSITION_NED's ``time_boot_ms``; a part whose own autopilot
time lags the position's (an attitude sent again unchanged) is dated back by that lag, so the
state's receive time, and so its age, stays conservative.

Each rejection is counted by reason (:data:`REJECTION_REASONS`: ``rejected_by_reason``,
``rejected`` the total); :meth:`StateEstimator.take_rejections` gives the counts since its last
call, for a report at most once a second.

The controller's deviation vector (:func:`deviation_yaw_fixed`) is expressed in the
yaw-fixed frame: NED rotated about z by the current yaw ψ, so position error and velocity
are multiplied by R_z(ψ)ᵀ; the third attitude state is the yaw error ψ − ψ_ref wrapped to
(−π, π]. Roll, pitch and body rates are unchanged.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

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
_ODOMETRY_FRAMES = frozenset((MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD))
_ODOMETRY_CHILD_FRAMES = frozenset((MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD))

CLOCK_TOLERANCE_S = 0.25
"""Autopilot vs receive clock advance between accepted states, absolute part, s."""
CLOCK_TOLERANCE_FRACTION = 0.5
"""Idem, relative part (of the receive-time advance)."""
CLOCK_JUMP_STATES = 5
"""Consecutive consistent states that make a new time base after a clock jump."""
REJECTION_REASONS = (
    "nonfinite",
    "bad_quaternion",
    "bad_frame",
    "frozen_clock",
    "backward_clock",
    "late",
    "clock_jump",
)
"""Why a message or state is rejected (the keys of ``StateEstimator.rejected_by_reason``)."""


class VehicleState(NamedTuple):
    """One complete vehicle state.

    Immutable, a ``NamedTuple`` rather than a frozen dataclass: one is built every tick, and a
    frozen dataclass's ``__init__`` costs four times as much (issue 15).

    Attributes
    ----------
    t_rx_s : float
        Monotonic receive time (the oldest part's, a lagging part dated back), s.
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
    reset_counter : int
        ODOMETRY's ``reset_counter`` (the autopilot's estimator changes it on every reset, a
        step in the estimate); −1 where the source has none (composite).
    """

    t_rx_s: float
    time_boot_us: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]
    euler_rad: tuple[float, float, float]
    rates_frd_rad_s: tuple[float, float, float]
    reset_counter: int = -1

    def as_vector(self) -> npt.NDArray[np.float64]:
        """The absolute 12-state vector (NED position and velocity, Euler, FRD rates)."""
        return np.array(
            (*self.position_ned_m, *self.velocity_ned_m_s, *self.euler_rad, *self.rates_frd_rad_s)
        )


@dataclass(frozen=True, slots=True)
class EstimatorReset:
    """The autopilot's estimator reset between two accepted states.

    Attributes
    ----------
    t_rx_s : float
        Receive time of the first state after it, s.
    old_counter, new_counter : int
        ODOMETRY ``reset_counter`` before and after.
    position_step_m : float
        Distance between the two states' positions, m (the reset's step plus the motion
        between the two states).
    yaw_step_rad : float
        Their yaw difference, rad.
    """

    t_rx_s: float
    old_counter: int
    new_counter: int
    position_step_m: float
    yaw_step_rad: float

    def describe(self) -> str:
        """``estimator reset (counter 3 -> 4): position step 2.31 m, yaw step 0.0 deg``."""
        return (
            f"estimator reset (counter {self.old_counter} -> {self.new_counter}): position step"
            f" {self.position_step_m:.2f} m, yaw step {math.degrees(self.yaw_step_rad):.1f} deg"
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
    # One assignment (numpy converts the floats one by one: four slices cost twice as much).
    out[:] = state.position_ned_m + state.velocity_ned_m_s + state.euler_rad + state.rates_frd_rad_s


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
    # wrap_pi(yaw − ψ_ref), written out (the tick's).
    a = math.fmod(yaw - reference_yaw_rad + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    x_out[8] = reference_yaw_rad + (a - math.pi)
    frame_out[0, 0] = frame_out[1, 1] = frame_out[3, 3] = frame_out[4, 4] = c
    frame_out[0, 1] = frame_out[3, 4] = s
    frame_out[1, 0] = frame_out[4, 3] = -s


def _finite(*values: float) -> bool:
    return all(map(math.isfinite, values))


def _unit(q: Any) -> tuple[float, float, float, float] | None:
    w, x, y, z = map(float, q)
    if not _finite(w, x, y, z):
        return None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if abs(n - 1.0) > 0.1:
        return None
    return (w / n, x / n, y / n, z / n)


def _quaternion_reason(q: Any) -> str:
    """Why :func:`_unit` refused ``q`` (off the hot path)."""
    return "nonfinite" if not _finite(*(float(v) for v in q)) else "bad_quaternion"


def _consistent(d_ap_us: int, d_rx_s: float) -> bool:
    """Whether an autopilot clock advance matches a receive clock advance (module docstring)."""
    if d_ap_us <= 0:
        return False
    tol = CLOCK_TOLERANCE_FRACTION * d_rx_s
    if tol < CLOCK_TOLERANCE_S:
        tol = CLOCK_TOLERANCE_S
    return abs(d_ap_us * 1e-6 - d_rx_s) <= tol


class StateEstimator:
    """Assembles :class:`VehicleState` from state messages (no filtering, no prediction).

    Parameters
    ----------
    source : {"odometry", "composite"}
        Which messages make the state.

    Attributes
    ----------
    latest : VehicleState or None
        The last accepted state.
    rejected : int
        Messages and states rejected, in all.
    rejected_by_reason : dict[str, int]
        The same by reason (every key of :data:`REJECTION_REASONS`); read only.
    clock_jumps : int
        New time bases taken after a clock jump (module docstring).
    reboots : int
        Autopilot reboots: clock back after a :meth:`heartbeat_gap`.
    received, last_rx_s : dict[int, ...]
        Per state message id: how many arrived, and the last one's receive time, s.
    """

    def __init__(self, source: str, *, lockstep: bool = False) -> None:
        if source not in ("odometry", "composite"):
            raise ValueError(f"unknown state source {source!r}")
        self.source = source
        self.lockstep = lockstep
        self.repeats = 0
        """Lockstep only: states taken again with the autopilot clock unchanged."""
        self.latest: VehicleState | None = None
        self.rejected = 0
        self.rejected_by_reason: dict[str, int] = dict.fromkeys(REJECTION_REASONS, 0)
        self._rejected_taken = dict(self.rejected_by_reason)
        self._rejected_total_taken = 0
        self.received: dict[int, int] = {}
        self.last_rx_s: dict[int, float] = {}
        # Composite parts: (receive time s, autopilot time µs, values).
        self._att: tuple[float, int, tuple[float, float, float, float], tuple[float, ...]] | None
        self._att = None
        self._gyro: tuple[float, int, tuple[float, float, float]] | None = None
        self.clock_jumps = 0
        self.reboots = 0
        self.resets = 0
        """Estimator resets: accepted states whose ``reset_counter`` changed."""
        self.pending_reset: EstimatorReset | None = None
        """The last reset not yet taken by the control loop (:meth:`take_reset`)."""
        # Time base: the last accepted state's autopilot time (µs, −1: none) and receive time.
        self._base_us = -1
        self._base_rx_s = 0.0
        self._heartbeat_gap = False
        # Candidate new base: its last state's autopilot and receive times, its first
        # state's receive time, its length (0: none).
        self._chain_us = 0
        self._chain_rx_s = 0.0
        self._chain_first_rx_s = 0.0
        self._chain_len = 0

    @property
    def primary_id(self) -> int:
        """The message id whose arrival makes a new state (the lockstep trigger)."""
        return MSG_ODOMETRY if self.source == "odometry" else MSG_LOCAL_POSITION_NED

    def age(self, now_s: float) -> float | None:
        """Age of the latest state, s (None: none yet)."""
        return None if self.latest is None else now_s - self.latest.t_rx_s

    def reset(self) -> None:
        """Forget all state and the time base (after a reconnect); counters stay."""
        self.latest = None
        self._att = None
        self._gyro = None
        self._base_us = -1
        self._heartbeat_gap = False
        self._chain_len = 0

    def heartbeat_gap(self) -> None:
        """The autopilot's HEARTBEAT is back after a silence longer than the link timeout.

        Until the next accepted state, a state whose clock is behind (and whose boot time is
        no more than the time since the last accepted state) is taken as a reboot, at once.
        """
        self._heartbeat_gap = True

    def take_reset(self) -> EstimatorReset | None:
        """The last estimator reset since the previous call (None: none)."""
        reset, self.pending_reset = self.pending_reset, None
        return reset

    def take_rejections(self) -> dict[str, int]:
        """Rejections since the last call, by reason (only the reasons that occurred)."""
        if self.rejected == self._rejected_total_taken:
            return {}
        now = self.rejected_by_reason
        taken = self._rejected_taken
        out = {k: n - taken[k] for k, n in now.items() if n != taken[k]}
        self._rejected_taken = dict(now)
        self._rejected_total_taken = self.rejected
        return out

    def update(self, msg: Any, t_rx_s: float) -> VehicleState | None:
        """Take one message; return the new state when it completes one.

        Parameters
        ----------
        msg : pymavlink message
            Any message; irrelevant ones are ignored.
        t_rx_s : float
            Its monotonic receive time, s.

        Returns
        -------
        VehicleState or None
            The new state (also in ``latest``); None when the message makes none, is
            rejected, or its autopilot time is not new (module docstring).
        """
        mid: int = msg.get_msgId()
        if mid not in (MSG_ODOMETRY, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED) and (
            mid != MSG_HIGHRES_IMU
        ):
            return None
        if mid == MSG_ODOMETRY:
            m = msg
            q1, q2, q3, q4 = map(float, m.q)
            return self.update_odometry(
                (int(m.time_usec), float(m.x), float(m.y), float(m.z), q1, q2, q3, q4,
                 float(m.vx), float(m.vy), float(m.vz), float(m.rollspeed),
                 float(m.pitchspeed), float(m.yawspeed), m.frame_id, m.child_frame_id,
                 int(m.reset_counter)),
                t_rx_s,
            )  # fmt: skip
        self.received[mid] = self.received.get(mid, 0) + 1
        self.last_rx_s[mid] = t_rx_s
        state: VehicleState | None = None
        if self.source == "composite":
            if mid == MSG_ATTITUDE_QUATERNION:
                q = _unit((msg.q1, msg.q2, msg.q3, msg.q4))
                rates = (float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed))
                if q is None:
                    self._reject(_quaternion_reason((msg.q1, msg.q2, msg.q3, msg.q4)))
                elif not _finite(*rates):
                    self._reject("nonfinite")
                else:
                    self._att = (t_rx_s, int(msg.time_boot_ms) * 1000, q, rates)
            elif mid == MSG_HIGHRES_IMU:
                if msg.fields_updated & _GYRO_BITS == _GYRO_BITS:
                    g = (float(msg.xgyro), float(msg.ygyro), float(msg.zgyro))
                    if _finite(*g):
                        self._gyro = (t_rx_s, int(msg.time_usec), g)
                    else:
                        self._reject("nonfinite")
            else:
                state = self._composite(msg, t_rx_s)
        if state is None:
            return None
        return self._take(state, t_rx_s)

    def update_odometry(self, fields: tuple[Any, ...], t_rx_s: float) -> VehicleState | None:
        """Take one ODOMETRY given as its fields (the hot path: no message object).

        Parameters
        ----------
        fields : tuple
            ``(time_usec, x, y, z, q1, q2, q3, q4, vx, vy, vz, rollspeed, pitchspeed,
            yawspeed, frame_id, child_frame_id, reset_counter)``, ints and floats
            (:func:`daemon.codec.unpack_odometry`).
        t_rx_s : float
            Its monotonic receive time, s.

        Returns
        -------
        VehicleState or None
            As :meth:`update`.
        """
        received = self.received
        received[MSG_ODOMETRY] = received.get(MSG_ODOMETRY, 0) + 1
        self.last_rx_s[MSG_ODOMETRY] = t_rx_s
        if self.source != "odometry":
            return None
        state = self._odometry(fields, t_rx_s)
        if state is None:
            return None
        return self._take(state, t_rx_s)

    def _take(self, state: VehicleState, t_rx_s: float) -> VehicleState | None:
        """The clock rules (module docstring) for a complete state: it is accepted or not."""
        # The clock rules; the first test is the common case.
        base_us = self._base_us
        d_ap_us = state.time_boot_us - base_us
        d_rx_s = t_rx_s - self._base_rx_s
        new_base = False
        tol = CLOCK_TOLERANCE_FRACTION * d_rx_s  # _consistent, written out
        if tol < CLOCK_TOLERANCE_S:
            tol = CLOCK_TOLERANCE_S
        if self.lockstep and base_us >= 0 and d_ap_us >= 0:
            self.repeats += d_ap_us == 0  # lockstep: the clocks are decoupled, repeats are
        elif not (base_us >= 0 and d_ap_us > 0 and abs(d_ap_us * 1e-6 - d_rx_s) <= tol):
            if not self._new_base(state.time_boot_us, t_rx_s, d_ap_us, d_rx_s):
                return None
            new_base = True
        self._base_us = state.time_boot_us
        self._base_rx_s = t_rx_s
        self._heartbeat_gap = False
        self._chain_len = 0
        last = self.latest
        # A new time base (a reboot, a clock jump) restarts the counter too: not a reset.
        if not new_base and last is not None and state.reset_counter != last.reset_counter >= 0:
            self.resets += 1
            self.pending_reset = EstimatorReset(
                t_rx_s,
                last.reset_counter,
                state.reset_counter,
                math.dist(last.position_ned_m, state.position_ned_m),
                abs(wrap_pi(state.euler_rad[2] - last.euler_rad[2])),
            )
        self.latest = state
        return state

    def _reject(self, reason: str) -> None:
        self.rejected += 1
        self.rejected_by_reason[reason] += 1

    def _new_base(self, ap_us: int, t_rx_s: float, d_ap_us: int, d_rx_s: float) -> bool:
        """A state off the time base: whether it starts a new one (else it is rejected)."""
        if self._base_us < 0:
            return True  # the first state (or the first after a reset)
        if d_ap_us == 0:
            self._reject("frozen_clock")
            return False
        tol = max(CLOCK_TOLERANCE_S, CLOCK_TOLERANCE_FRACTION * d_rx_s)
        error_s = d_ap_us * 1e-6 - d_rx_s
        behind = d_ap_us < 0 or error_s < -tol
        if behind and self._heartbeat_gap and ap_us * 1e-6 <= d_rx_s + CLOCK_TOLERANCE_S:
            self.reboots += 1
            logger.warning(
                "autopilot clock back by %.3f s after a heartbeat gap: reboot", -d_ap_us * 1e-6
            )
            return True
        # A candidate for a new base: extend the chain or start one.
        if self._chain_len and _consistent(ap_us - self._chain_us, t_rx_s - self._chain_rx_s):
            self._chain_len += 1
        else:
            self._chain_len = 1
            self._chain_first_rx_s = t_rx_s
        self._chain_us = ap_us
        self._chain_rx_s = t_rx_s
        if self._chain_len >= CLOCK_JUMP_STATES and t_rx_s > self._chain_first_rx_s:
            self.clock_jumps += 1
            logger.warning(
                "autopilot clock jumped by %+.3f s against the receive clock: new time base "
                "after %d consistent states",
                error_s,
                self._chain_len,
            )
            return True
        self._reject("backward_clock" if d_ap_us < 0 else "late" if behind else "clock_jump")
        return False

    def _odometry(self, fields: tuple[Any, ...], t_rx_s: float) -> VehicleState | None:
        (time_usec, x, y, z, qw, qx, qy, qz, vx, vy, vz, wp, wq, wr, frame_id, child_frame_id,
         reset_counter) = fields  # fmt: skip
        if frame_id not in _ODOMETRY_FRAMES or child_frame_id not in _ODOMETRY_CHILD_FRAMES:
            self._reject("bad_frame")
            return None
        # _unit, written out (the hot path): a non-finite component fails the norm test too.
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not abs(norm - 1.0) <= 0.1:
            self._reject(_quaternion_reason((qw, qx, qy, qz)))
            return None
        q = (qw / norm, qx / norm, qy / norm, qz / norm)
        # The sum first (inf − inf is NaN): finite when every term is, unless finite terms
        # overflowed, which _finite then tells apart.
        if not math.isfinite(x + y + z + vx + vy + vz + wp + wq + wr) and not _finite(
            x, y, z, vx, vy, vz, wp, wq, wr
        ):
            self._reject("nonfinite")
            return None
        # rotate_body_to_ned and euler_from_quaternion, written out on shared products: each
        # product and sum is the same IEEE operation as theirs (x·y = y·x, x + y = y + x),
        # so the results are theirs to the bit.
        w, a, b, c = q
        aa, bb, cc = a * a, b * b, c * c
        ab, ac, bc, wa, wb, wc = a * b, a * c, b * c, w * a, w * b, w * c
        r00 = 1 - 2 * (bb + cc)  # the rotation matrix's entries used twice
        r10 = 2 * (ab + wc)
        r21 = 2 * (bc + wa)
        r22 = 1 - 2 * (aa + bb)
        if child_frame_id == MAV_FRAME_BODY_FRD:
            v = (
                r00 * vx + 2 * (ab - wc) * vy + 2 * (ac + wb) * vz,
                r10 * vx + (1 - 2 * (aa + cc)) * vy + 2 * (bc - wa) * vz,
                2 * (ac - wb) * vx + r21 * vy + r22 * vz,
            )
        else:
            v = (vx, vy, vz)
        sin_pitch = 2.0 * (wb - ac)
        euler = (
            math.atan2(r21, r22),
            math.asin(1.0 if sin_pitch > 1.0 else -1.0 if sin_pitch < -1.0 else sin_pitch),
            math.atan2(r10, r00),
        )
        return VehicleState(t_rx_s, time_usec, (x, y, z), v, q, euler, (wp, wq, wr), reset_counter)

    def _composite(self, msg: Any, t_rx_s: float) -> VehicleState | None:
        p = (float(msg.x), float(msg.y), float(msg.z))
        v = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not _finite(*p, *v):
            self._reject("nonfinite")
            return None
        if self._att is None:
            return None
        ap_us = int(msg.time_boot_ms) * 1000
        t_att, att_us, q, rates = self._att
        # A part is as old as its receive time, or as its autopilot time's lag behind the
        # position's says (a part sent again unchanged ages), whichever is older.
        t_oldest = min(t_rx_s, t_att, t_rx_s - (ap_us - att_us) * 1e-6)
        w = (rates[0], rates[1], rates[2])
        if self._gyro is not None and self._gyro[0] >= t_att:
            t_gyro, gyro_us, w = self._gyro
            t_oldest = min(t_oldest, t_gyro, t_rx_s - (ap_us - gyro_us) * 1e-6)
        return VehicleState(t_oldest, ap_us, p, v, q, euler_from_quaternion(*q), w)
