"""Sans-I/O emulation of PX4's commander, navigator and MAVLink receiver: messages in → state and
replies out.

What it models, as PX4 v1.13 does (docs/sitl.md lists the sources and where the SITL had to
guess):

* command intake: COMMAND_LONG and COMMAND_INT become one parameter set as PX4's receiver makes
  them (COMMAND_INT x/y in 1e-7 degrees, INT32_MAX = unused), and every command addressed to us
  is answered by exactly one COMMAND_ACK to its sender — whatever its parameters (NaN = unused,
  ±inf, huge values: nothing is cast to an integer before a finiteness and range check) and even
  if a handler fails (MAV_RESULT_FAILED, the failure logged and counted);
* arming (400; disarming in the air needs the 21196 force code), modes (176 DO_SET_MODE and the
  legacy SET_MODE message): AUTO_LOITER, AUTO_LAND, AUTO_TAKEOFF, AUTO_RTL, POSCTL, OFFBOARD;
* the navigator's commands: NAV_TAKEOFF (22), NAV_LAND (21), NAV_RETURN_TO_LAUNCH (20),
  NAV_LOITER_UNLIM (17), DO_REPOSITION (192), flown by the SITL's own hold controller
  (:mod:`sitl.hold`) on the reference :meth:`Px4Emulator.setpoint` gives;
* the offboard rules: OFFBOARD is accepted only after setpoints have streamed above
  ``offboard_min_rate_hz`` for ``offboard_min_stream_s``; in OFFBOARD, no setpoint for
  ``COM_OF_LOSS_T`` triggers the failsafe (AUTO_LAND: level, hold horizontal position, descend),
  announced by STATUSTEXT and the HEARTBEAT mode; landing in AUTO_LAND (or at the end of AUTO_RTL)
  disarms after ``COM_DISARM_LAND``;
* SET_ACTUATOR_CONTROL_TARGET groups 0 and 1 (dropped whole if any control is not finite, as
  PX4's receiver does; clamped otherwise by :func:`mpc.models.actuator_controls.decode_controls`);
* streams: MAV_CMD_SET_MESSAGE_INTERVAL (511), GET_MESSAGE_INTERVAL (510), REQUEST_MESSAGE (512),
  REQUEST_AUTOPILOT_CAPABILITIES (520), GET_HOME_POSITION (410); TIMESYNC;
* a PX4 without a mission and without files: the mission protocol answers an empty mission and
  refuses uploads, MAVLink FTP answers every request with a NAK.

Every message goes through :meth:`Px4Emulator.handle`, which never raises: an unexpected
exception in a handler is logged (at most once per :data:`ERROR_LOG_INTERVAL_S` of sim time) and
counted in :attr:`Px4Stats.handler_errors`. Time is always passed in (sim seconds); nothing here
reads a clock or does I/O. One file for the commander and the navigator, as in PX4 the two share
the mode state; the message building is :mod:`sitl.telemetry`'s, the flying :mod:`sitl.hold`'s.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from mpc.models.actuator_controls import N_CONTROLS, ActuatorLayout
from sitl.config import Px4Config
from sitl.geometry import wrap_angle_rad
from sitl.hold import GeoOrigin, Leg
from sitl.modes import FlightMode, is_auto_mission
from sitl.params import HANDLED_MESSAGES as PARAM_MESSAGES
from sitl.params import ParamServer
from sitl.streams import STREAM_NAMES, StreamScheduler

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

FORCE_DISARM_MAGIC = 21196
ERROR_LOG_INTERVAL_S = 1.0
LOCKSTEP_ACK_NAME = "lockstep"  # NAMED_VALUE_INT: a lockstep period answered without setpoint
"""A failing handler is logged at most once per this much sim time (the rest are counted)."""
NAV_MC_ALT_RAD_M = 0.8
"""PX4's NAV_MC_ALT_RAD: the takeoff is done when the altitude is this close to the target."""
MAX_GROUND_SPEED_M_S = 1.0
"""DO_REPOSITION's ground speed (param1) is honoured up to this (the hold diverges ≳ 1.5 m/s)."""
_INT32_MAX = 2**31 - 1
_INT32_MAX_AS_FLOAT = (2147483520.0, 2147483904.0)  # float32 neighbours of float(INT32_MAX)
_NAN_AS_INT = 0x7FF80000  # the upper word of a double NaN, sent as an int by mistake

RESULT_ACCEPTED = int(mavlink2.MAV_RESULT_ACCEPTED)
RESULT_TEMPORARILY_REJECTED = int(mavlink2.MAV_RESULT_TEMPORARILY_REJECTED)
RESULT_DENIED = int(mavlink2.MAV_RESULT_DENIED)
RESULT_UNSUPPORTED = int(mavlink2.MAV_RESULT_UNSUPPORTED)
RESULT_FAILED = int(mavlink2.MAV_RESULT_FAILED)

MISSION_TYPES = (
    mavlink2.MAV_MISSION_TYPE_MISSION,
    mavlink2.MAV_MISSION_TYPE_FENCE,
    mavlink2.MAV_MISSION_TYPE_RALLY,
)

# MAVLink FTP (https://mavlink.io/en/services/ftp.html; PX4's mavlink_ftp.h)
FTP_OPCODE_ACK = 128
FTP_OPCODE_NAK = 129
FTP_ERR_INVALID_SESSION = 4
FTP_ERR_UNKNOWN_COMMAND = 7
FTP_ERR_FILE_NOT_FOUND = 10
_FTP_ACKED = frozenset({0, 1, 2})  # None, TerminateSession, ResetSessions: nothing to do
_FTP_SESSION_OPS = frozenset({5, 7, 15})  # ReadFile, WriteFile, BurstReadFile: no open session
_FTP_PATH_OPS = frozenset({3, 4, 6, 8, 9, 10, 11, 12, 13, 14})  # List, Open, Create, Remove, ...
_FTP_PAYLOAD_BYTES = 251


def _finite(value: float) -> bool:
    return math.isfinite(value)


def _rounded(value: float, lo: int = -_INT32_MAX - 1, hi: int = _INT32_MAX) -> int | None:
    """``round(value)`` if it is finite and within [lo, hi] (PX4's ``lroundf``), else None."""
    if not math.isfinite(value):
        return None
    rounded = round(value)
    return rounded if lo <= rounded <= hi else None


@dataclass
class Px4Stats:
    """Receiver counters."""

    setpoints: int = 0
    setpoints_nonfinite: int = 0  # dropped whole
    setpoints_bad_group: int = 0
    commands: int = 0
    ignored_messages: int = 0  # valid MAVLink we do not act on
    companion_heartbeats: int = 0
    mission_requests: int = 0
    ftp_requests: int = 0
    handler_errors: int = 0  # exceptions caught in a handler (logged, rate-limited)


@dataclass
class OffboardMonitor:
    """PX4's offboard-signal bookkeeping: when the setpoint stream started, and if it is alive.

    Parameters
    ----------
    min_rate_hz : float
        A gap longer than ``1 / min_rate_hz`` restarts the stream.
    min_stream_s : float
        How long the stream must have lasted before OFFBOARD is accepted, s.
    """

    min_rate_hz: float
    min_stream_s: float
    stream_start_s: float | None = None
    last_setpoint_s: float | None = None

    def on_setpoint(self, now_s: float) -> None:
        """Record one accepted setpoint at ``now_s``."""
        if self.last_setpoint_s is None or now_s - self.last_setpoint_s > 1.0 / self.min_rate_hz:
            self.stream_start_s = now_s
        self.last_setpoint_s = now_s

    def stream_ok(self, now_s: float) -> bool:
        """True if OFFBOARD may be engaged at ``now_s``."""
        if self.last_setpoint_s is None or self.stream_start_s is None:
            return False
        alive = now_s - self.last_setpoint_s <= 1.0 / self.min_rate_hz
        return alive and now_s - self.stream_start_s >= self.min_stream_s

    def lost(self, now_s: float, timeout_s: float) -> bool:
        """True if no setpoint arrived for longer than ``timeout_s``."""
        return self.last_setpoint_s is None or now_s - self.last_setpoint_s > timeout_s


@dataclass(frozen=True)
class Px4Event:
    """Something worth a line in the events log."""

    time_s: float
    name: str
    detail: str = ""


@dataclass
class HoldReference:
    """Where the emulated PX4's own controller holds the vehicle, or moves it to.

    ``leg`` set: the reference moves along it to ``position_ned_m``. ``landing``: the reference
    descends at ``land_descent_m_s`` from ``position_ned_m``'s height since ``since_s``, the
    horizontal position held.
    """

    position_ned_m: FloatArray
    yaw_rad: float
    since_s: float
    leg: Leg | None = None
    landing: bool = False


@dataclass(frozen=True)
class Command:
    """One COMMAND_LONG or COMMAND_INT as PX4's receiver turns it into a ``vehicle_command``.

    ``params`` are param1..param7 as floats; for COMMAND_INT, param5/param6 are x/y in degrees
    (NaN when both are INT32_MAX, "unused") and param7 is z. Nothing here is an integer yet.
    """

    command: int
    params: tuple[float, float, float, float, float, float, float]
    source_system: int
    source_component: int


class Px4Emulator:
    """The emulated PX4's commander, navigator and MAVLink receiver.

    Parameters
    ----------
    config : Px4Config
        PX4 parameters.
    max_thrust_n, max_flap_rad : float
        The Flying Platform's actuator scaling, when no ``layout`` is given.
    layout : ActuatorLayout, optional
        The vehicle's pass-through outputs (motors in group 0, servos in group 1).
    armed : bool
        Armed at start.
    mode : FlightMode
        Mode at start.
    hold_position_ned_m : array_like, shape (3,)
        Initial hold position, m.
    system_id, component_id : int
        Our MAVLink identity (targets we answer to).
    ground_z_ned_m : float
        The ground plane, NED z, m (where a landing descent ends).
    home_position_ned_m : array_like, shape (3,), optional
        Initial home (default: below the hold position, on the ground). Arming on the ground
        moves it to the vehicle, as PX4's commander does.
    landed : bool
        On the ground at start.
    """

    def __init__(
        self,
        *,
        config: Px4Config,
        max_thrust_n: float,
        max_flap_rad: float,
        armed: bool,
        mode: FlightMode,
        hold_position_ned_m: FloatArray,
        system_id: int = 1,
        component_id: int = 1,
        ground_z_ned_m: float = 0.0,
        home_position_ned_m: FloatArray | None = None,
        landed: bool = False,
        params: ParamServer | None = None,
        layout: ActuatorLayout | None = None,
    ) -> None:
        self.config = config
        # The parameter protocol (sitl/params.py); a ground station's PARAM_SET of a parameter
        # the emulation reads (COM_OF_LOSS_T, COM_DISARM_LAND, MIS_TAKEOFF_ALT, …) changes it.
        self.params = (
            params
            if params is not None
            else ParamServer.from_px4_config(config, system_id=system_id, component_id=component_id)
        )
        # The pass-through mixer's outputs (default: the Flying Platform's 3 fans and 6 flaps).
        self.layout = (
            layout
            if layout is not None
            else ActuatorLayout(np.full(3, max_thrust_n), np.full(6, max_flap_rad))
        )
        self.armed = armed
        self.mode = mode
        self.failsafe = False
        self.system_id = system_id
        self.component_id = component_id
        self.streams = StreamScheduler(config.stream_rates_hz)
        self.offboard = OffboardMonitor(config.offboard_min_rate_hz, config.offboard_min_stream_s)
        self.hold = HoldReference(np.asarray(hold_position_ned_m, dtype=float).copy(), 0.0, 0.0)
        self.origin = GeoOrigin(config.origin_lat_deg, config.origin_lon_deg, config.origin_alt_m)
        self._ground_z_ned_m = ground_z_ned_m
        if home_position_ned_m is None:
            home_position_ned_m = np.array([*self.hold.position_ned_m[:2], ground_z_ned_m])
        self.home_position_ned_m = np.asarray(home_position_ned_m, dtype=float).copy()
        self.home_yaw_rad = 0.0
        self.stats = Px4Stats()
        self.controls: dict[int, NDArray[np.float64]] = {}
        self.groups_since_step: set[int] = set()
        self.lockstep_acked = False
        """Lockstep: the companion acknowledged this period without a setpoint."""
        self.lockstep_acks = 0
        self.offboard_engaged_s: float | None = None  # first time OFFBOARD was entered
        self._estimate_position_ned_m = self.hold.position_ned_m.copy()
        self._estimate_yaw_rad = 0.0
        self._landed = landed
        self._landed_since_s: float | None = None
        self._taken_off_since_arming = armed and not landed
        self._takeoff_z_ned_m: float | None = None  # AUTO_TAKEOFF's target height
        self._last_error_log_s = -math.inf
        self._replies: list[mavlink2.MAVLink_message] = []
        self._requested: list[str] = []
        self.events: list[Px4Event] = []
        self._handlers: dict[str, Callable[[mavlink2.MAVLink_message, float], None]] = {
            "SET_ACTUATOR_CONTROL_TARGET": self._on_actuator_target,
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "TIMESYNC": self._on_timesync,
            "HEARTBEAT": self._on_heartbeat,
            "PING": self._on_ping,
            "NAMED_VALUE_INT": self._on_named_value_int,
            "MISSION_REQUEST_LIST": self._on_mission_request_list,
            "MISSION_COUNT": self._on_mission_count,
            "MISSION_CLEAR_ALL": self._on_mission_clear_all,
            "MISSION_SET_CURRENT": self._on_mission_set_current,
            "MISSION_REQUEST_INT": self._on_mission_request,
            "MISSION_REQUEST": self._on_mission_request,
            "FILE_TRANSFER_PROTOCOL": self._on_ftp,
            **dict.fromkeys(PARAM_MESSAGES, self._on_param_message),
        }
        self._commands: dict[int, Callable[[Command, float], int]] = {
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            mavlink2.MAV_CMD_DO_SET_MODE: self._cmd_do_set_mode,
            mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            mavlink2.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
            mavlink2.MAV_CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            mavlink2.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            mavlink2.MAV_CMD_NAV_LAND: self._cmd_land,
            mavlink2.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_return_to_launch,
            mavlink2.MAV_CMD_NAV_LOITER_UNLIM: self._cmd_loiter_unlimited,
            mavlink2.MAV_CMD_DO_REPOSITION: self._cmd_reposition,
        }

    def _on_param_message(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        self._replies.extend(self.params.handle(msg))
        changes = self.params.take_changes()
        if changes:
            self.config = self.params.to_px4_config(self.config)
            for c in changes:
                self.events.append(Px4Event(now_s, "param_set", f"{c.name} {c.old}->{c.new}"))
                logger.info("t=%.3f param %s: %s -> %s", now_s, c.name, c.old, c.new)

    def poll_params(
        self, now_s: float, *, tx_free_bytes: int | None = None
    ) -> list[mavlink2.MAVLink_message]:
        """The next PARAM_VALUEs of a list transfer (paced: :meth:`ParamServer.poll`)."""
        return self.params.poll(now_s, tx_free_bytes=tx_free_bytes)

    @property
    def handled_commands(self) -> frozenset[int]:
        """MAV_CMD ids with a handler (any other is answered UNSUPPORTED)."""
        return frozenset(self._commands)

    # ------------------------------------------------------------------ outputs
    def take_replies(self) -> list[mavlink2.MAVLink_message]:
        """Replies and announcements queued since the last call."""
        out, self._replies = self._replies, []
        return out

    def take_requested(self) -> list[str]:
        """Stream names to send once (requested, or changed: HOME_POSITION) since the last call."""
        out, self._requested = self._requested, []
        return out

    def take_events(self) -> list[Px4Event]:
        """Events since the last call."""
        out, self.events = self.events, []
        return out

    def offboard_actuators(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Motor thrusts (M,), N, and servo angles (S,), rad, of the last offboard controls
        (the Flying Platform: fans 1–3, then flaps 1a, 1b, 2a, …)."""
        zero = np.zeros(N_CONTROLS)
        return self.layout.decode(
            self.controls.get(0, np.array([-1.0] + [0.0] * (N_CONTROLS - 1))),
            self.controls.get(1, zero),
        )

    def setpoint(self, now_s: float) -> tuple[FloatArray, FloatArray, FloatArray, float]:
        """What the hold controller tracks at ``now_s`` (outside OFFBOARD).

        Returns
        -------
        position_ned_m, velocity_ned_m_s, acceleration_ned_m_s2 : ndarray, shape (3,)
            Reference, NED.
        yaw_rad : float
            Reference yaw.
        """
        hold = self.hold
        if hold.leg is not None:
            position, velocity, acceleration = hold.leg.at(now_s)
        else:
            position, velocity, acceleration = (
                hold.position_ned_m.copy(),
                np.zeros(3),
                np.zeros(3),
            )
        if hold.landing:
            descent = self.config.land_descent_m_s
            position[2] = min(
                self._ground_z_ned_m + 0.1,
                hold.position_ned_m[2] + descent * (now_s - hold.since_s),
            )
            velocity[2] = descent
        return position, velocity, acceleration, hold.yaw_rad

    def complete_setpoint(self) -> bool:
        """True if both groups arrived since the last :meth:`clear_step`, or the companion
        acknowledged the period without a setpoint (lockstep)."""
        return self.lockstep_acked or {0, 1} <= self.groups_since_step

    def clear_step(self) -> None:
        """Start collecting the groups for the next lockstep period."""
        self.groups_since_step.clear()
        self.lockstep_acked = False

    def _on_named_value_int(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        # The companion's lockstep acknowledgement (docs/sitl.md, "Lockstep"); a real PX4
        # forwards NAMED_VALUE_INT and otherwise ignores it, as do we for any other name.
        if str(msg.name).rstrip("\0") == LOCKSTEP_ACK_NAME:
            self.lockstep_acked = True
            self.lockstep_acks += 1

    @property
    def system_status(self) -> int:
        """HEARTBEAT.system_status."""
        if self.failsafe:
            return int(mavlink2.MAV_STATE_CRITICAL)
        return int(mavlink2.MAV_STATE_ACTIVE if self.armed else mavlink2.MAV_STATE_STANDBY)

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE.landed_state, as PX4 derives it from its land detector and the
        navigator's setpoint type."""
        if self._landed:
            return int(mavlink2.MAV_LANDED_STATE_ON_GROUND)
        if self.mode is FlightMode.AUTO_TAKEOFF:
            return int(mavlink2.MAV_LANDED_STATE_TAKEOFF)
        if self.hold.landing and self.mode is not FlightMode.OFFBOARD:
            return int(mavlink2.MAV_LANDED_STATE_LANDING)
        return int(mavlink2.MAV_LANDED_STATE_IN_AIR)

    @property
    def prearm_ok(self) -> bool:
        """SYS_STATUS's pre-arm check health: the SITL's arming never refuses, so always True."""
        return True

    # ------------------------------------------------------------------ inputs
    def observe(self, position_ned_m: NDArray[np.float64], yaw_rad: float) -> None:
        """Latest estimated position and yaw (used when a hold mode is entered)."""
        self._estimate_position_ned_m = position_ned_m
        self._estimate_yaw_rad = yaw_rad

    def handle(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """Act on one received message at sim time ``now_s``; never raises."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            self.stats.ignored_messages += 1
            return
        try:
            handler(msg, now_s)
        except Exception:  # a client must not be able to end the process
            self.note_failure(msg.get_type(), now_s)

    def update(self, now_s: float, landed: bool) -> None:
        """Failsafe, navigation and landing logic at sim time ``now_s``."""
        self._landed = landed
        if self.mode is FlightMode.OFFBOARD and self.offboard.lost(
            now_s, self.config.com_of_loss_t_s
        ):
            self.failsafe = True
            self._set_mode(FlightMode.AUTO_LAND, now_s)
            self._announce(now_s, mavlink2.MAV_SEVERITY_CRITICAL, "Failsafe enabled: no offboard")
            self.events.append(Px4Event(now_s, "failsafe", "offboard lost: AUTO_LAND"))
        self._navigate(now_s)
        if not landed:
            self._landed_since_s = None
            if self.armed:
                self._taken_off_since_arming = True
            return
        if self._landed_since_s is None:
            self._landed_since_s = now_s
        if (
            self.armed
            and self._taken_off_since_arming  # PX4: COM_DISARM_LAND only after a takeoff
            and self.hold.landing
            and self.mode in (FlightMode.AUTO_LAND, FlightMode.AUTO_RTL)
            and now_s - self._landed_since_s >= self.config.disarm_after_land_s
        ):
            self.armed = False
            self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, "Disarmed by landing")
            self.events.append(Px4Event(now_s, "disarm", "landed"))

    def _navigate(self, now_s: float) -> None:
        """The navigator's progress: takeoff climb and its end, the return's end."""
        hold = self.hold
        if self.mode is FlightMode.AUTO_TAKEOFF:
            if not self.armed:
                if hold.leg is not None:  # disarmed on the way up: start again when armed
                    self.hold = HoldReference(
                        self._estimate_position_ned_m.copy(), hold.yaw_rad, now_s
                    )
                return
            if hold.leg is None:
                self._start_takeoff_leg(now_s)
            elif hold.leg.done(now_s) and (
                abs(float(self._estimate_position_ned_m[2]) - float(hold.leg.goal_ned_m[2]))
                <= NAV_MC_ALT_RAD_M
            ):
                goal = hold.leg.goal_ned_m.copy()
                self._set_mode(FlightMode.AUTO_LOITER, now_s)
                self.hold = HoldReference(goal, hold.yaw_rad, now_s)
        elif (
            self.mode is FlightMode.AUTO_RTL
            and hold.leg is not None
            and not hold.landing
            and hold.leg.done(now_s)
        ):
            self.hold = HoldReference(hold.leg.goal_ned_m.copy(), hold.yaw_rad, now_s, landing=True)

    # ------------------------------------------------------------------ helpers
    def note_failure(self, what: str, now_s: float) -> None:
        """Count an exception (call it in the ``except`` block); log it with its traceback at
        most once per :data:`ERROR_LOG_INTERVAL_S` of sim time."""
        self.stats.handler_errors += 1
        if now_s - self._last_error_log_s >= ERROR_LOG_INTERVAL_S:
            self._last_error_log_s = now_s
            logger.exception(
                "t=%.3f handling %s failed (%d so far; further failures within %.0f s are only "
                "counted)",
                now_s,
                what,
                self.stats.handler_errors,
                ERROR_LOG_INTERVAL_S,
            )

    def _addressed_to_us(self, target_system: int, target_component: int) -> bool:
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    def _announce(self, now_s: float, severity: int, text: str) -> None:
        logger.info("t=%.3f STATUSTEXT %s", now_s, text)
        self._replies.append(mavlink2.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _request(self, name: str) -> None:
        self._requested.append(name)

    def _set_mode(self, mode: FlightMode, now_s: float) -> None:
        """Enter ``mode`` and set up what the hold controller tracks in it."""
        logger.info("t=%.3f mode %s -> %s", now_s, self.mode.name, mode.name)
        self.events.append(Px4Event(now_s, "mode", f"{self.mode.name}->{mode.name}"))
        self.mode = mode
        if mode is FlightMode.OFFBOARD:
            if self.offboard_engaged_s is None:
                self.offboard_engaged_s = now_s
                self.events.append(Px4Event(now_s, "offboard_engaged"))
            return
        self.hold = HoldReference(
            self._estimate_position_ned_m.copy(),
            self._estimate_yaw_rad,
            now_s,
            landing=mode is FlightMode.AUTO_LAND,
        )
        if mode is FlightMode.AUTO_TAKEOFF:
            if self._takeoff_z_ned_m is None:
                self._takeoff_z_ned_m = self._takeoff_target_z(math.nan, now_s)
            if self.armed:
                self._start_takeoff_leg(now_s)
        elif mode is FlightMode.AUTO_RTL:
            if self._landed:  # PX4's RTL does not take off again: it stays landed
                self.hold.landing = True
            else:
                start = self.hold.position_ned_m
                goal = np.array([*self.home_position_ned_m[:2], start[2]])
                self.hold = HoldReference(
                    goal, self.hold.yaw_rad, now_s, leg=self._leg(start, goal, now_s)
                )

    def _operator_mode(self, mode: FlightMode, now_s: float) -> None:
        """A mode a client asked for: clears the failsafe; re-entering a mode changes nothing."""
        if mode is not self.mode:
            self.failsafe = False
            self._set_mode(mode, now_s)

    def _leg(
        self, start: FloatArray, goal: FloatArray, now_s: float, xy_speed_m_s: float | None = None
    ) -> Leg:
        cfg = self.config
        return Leg.between(
            start,
            goal,
            now_s,
            xy_speed_m_s=cfg.xy_cruise_m_s if xy_speed_m_s is None else xy_speed_m_s,
            up_speed_m_s=cfg.z_vel_max_up_m_s,
            down_speed_m_s=cfg.z_vel_max_dn_m_s,
        )

    def _takeoff_target_z(self, alt_amsl_m: float, now_s: float) -> float:
        """AUTO_TAKEOFF's target height, NED z, as PX4's ``Takeoff::set_takeoff_position``:
        param7 (AMSL) but at least MIS_TAKEOFF_ALT above home, never below where we are."""
        minimum_z = float(self.home_position_ned_m[2]) - self.config.takeoff_alt_m
        text = f"Using minimum takeoff altitude: {self.config.takeoff_alt_m:.2f} m"
        if math.isfinite(alt_amsl_m):
            target_z = self.origin.alt_m - alt_amsl_m
            if target_z > minimum_z + 0.1:
                self._announce(now_s, mavlink2.MAV_SEVERITY_CRITICAL, text)
            target_z = min(target_z, minimum_z)
        else:
            self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, text)
            target_z = minimum_z
        current_z = float(self._estimate_position_ned_m[2])
        if target_z > current_z:
            self._announce(
                now_s, mavlink2.MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude"
            )
            target_z = current_z
        return target_z

    def _start_takeoff_leg(self, now_s: float) -> None:
        start = self._estimate_position_ned_m.copy()
        target_z = start[2] if self._takeoff_z_ned_m is None else self._takeoff_z_ned_m
        goal = np.array([start[0], start[1], target_z])
        cfg = self.config
        leg = Leg.between(
            start,
            goal,
            now_s,
            xy_speed_m_s=cfg.xy_cruise_m_s,
            up_speed_m_s=cfg.takeoff_speed_m_s,
            down_speed_m_s=cfg.z_vel_max_dn_m_s,
        )
        self.hold = HoldReference(goal, self.hold.yaw_rad, now_s, leg=leg)

    def _set_home_here(self) -> None:
        self.home_position_ned_m = np.asarray(self._estimate_position_ned_m, dtype=float).copy()
        self.home_yaw_rad = self._estimate_yaw_rad
        self._request("HOME_POSITION")  # PX4 sends HOME_POSITION when home changes

    # ------------------------------------------------------------------ message handlers
    def _on_heartbeat(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        self.stats.companion_heartbeats += 1

    def _on_ping(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """PX4 returns a PING request (target 0/0) to its sender, stamps unchanged (MAVSDK
        measures the link's round trip with it)."""
        if msg.target_system != 0 or msg.target_component != 0:
            self.stats.ignored_messages += 1
            return
        self._replies.append(
            mavlink2.MAVLink_ping_message(
                msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _on_actuator_target(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        if not self._addressed_to_us(msg.target_system, msg.target_component):
            self.stats.ignored_messages += 1
            return
        controls = np.asarray(msg.controls, dtype=np.float64)
        if not np.all(np.isfinite(controls)):
            self.stats.setpoints_nonfinite += 1
            return
        if msg.group_mlx not in (0, 1):
            self.stats.setpoints_bad_group += 1
            return
        self.stats.setpoints += 1
        self.controls[msg.group_mlx] = controls
        self.groups_since_step.add(msg.group_mlx)
        self.offboard.on_setpoint(now_s)

    def _on_timesync(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        if msg.tc1 != 0:  # a reply to our own request: PX4 uses it for its offset estimate
            return
        self._replies.append(mavlink2.MAVLink_timesync_message(int(now_s * 1e9), msg.ts1))

    def _on_set_mode(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """Legacy SET_MODE: PX4's receiver turns it into DO_SET_MODE (main mode from bits 16–23
        of custom_mode, sub mode from 24–31), and the commander's answer goes back as a
        COMMAND_ACK for command 176."""
        if msg.target_system not in (0, self.system_id):
            self.stats.ignored_messages += 1
            return
        self.stats.commands += 1
        custom = int(msg.custom_mode)
        command = Command(
            mavlink2.MAV_CMD_DO_SET_MODE,
            (float(msg.base_mode), float((custom >> 16) & 0xFF), float((custom >> 24) & 0xFF),
             math.nan, math.nan, math.nan, math.nan),
            msg.get_srcSystem(),
            msg.get_srcComponent(),
        )  # fmt: skip
        self._execute(command, now_s)

    def _on_command_long(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        params = (
            msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7,
        )  # fmt: skip
        command = Command(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())
        # PX4 denies a COMMAND_LONG whose param5 and param6 look like INT32_MAX (a COMMAND_INT
        # "unused" sent in the wrong message).
        lo, hi = _INT32_MAX_AS_FLOAT
        suspicious = lo <= msg.param5 <= hi and lo <= msg.param6 <= hi
        self._on_command(msg, command, now_s, denied=suspicious)

    def _on_command_int(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        x, y = int(msg.x), int(msg.y)
        if x == _INT32_MAX and y == _INT32_MAX:  # INT32_MAX for x and y: unused
            lat, lon = math.nan, math.nan
        else:
            lat, lon = x * 1e-7, y * 1e-7
        params = (msg.param1, msg.param2, msg.param3, msg.param4, lat, lon, msg.z)
        command = Command(msg.command, params, msg.get_srcSystem(), msg.get_srcComponent())
        # PX4 denies x and y that are the upper word of a NaN (a float NaN sent as an int).
        self._on_command(msg, command, now_s, denied=x == _NAN_AS_INT and y == _NAN_AS_INT)

    def _on_command(
        self, msg: mavlink2.MAVLink_message, command: Command, now_s: float, *, denied: bool
    ) -> None:
        """Answer a command addressed to us with exactly one COMMAND_ACK."""
        broadcast = command.command in (
            mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
            mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION,
        )  # PX4 takes these whatever the target component
        component_ok = broadcast or msg.target_component in (0, self.component_id)
        if msg.target_system not in (0, self.system_id) or not component_ok:
            self.stats.ignored_messages += 1
            return
        self.stats.commands += 1
        if denied:
            self._ack(command, RESULT_DENIED)
            return
        self._execute(command, now_s)

    def _execute(self, command: Command, now_s: float) -> None:
        handler = self._commands.get(command.command)
        result = RESULT_UNSUPPORTED
        if handler is not None:
            try:
                result = handler(command, now_s)
            except Exception:  # answered FAILED, so the client does not wait for nothing
                self.note_failure(f"command {command.command}", now_s)
                result = RESULT_FAILED
        self._ack(command, result)

    def _ack(self, command: Command, result: int) -> None:
        self._replies.append(
            mavlink2.MAVLink_command_ack_message(
                command.command, result, 0, 0, command.source_system, command.source_component
            )
        )

    # ------------------------------------------------------------------ commands
    def _cmd_arm_disarm(self, command: Command, now_s: float) -> int:
        param1, param2 = command.params[0], command.params[1]
        action = _rounded(param1)
        if action not in (0, 1):
            # PX4 v1.13 logs this and sends no ACK at all; the SITL answers, as the issue asks.
            self._announce(
                now_s, mavlink2.MAV_SEVERITY_CRITICAL, f"Unsupported ARM_DISARM param: {param1:.3f}"
            )
            return RESULT_DENIED
        forced = _rounded(param2) == FORCE_DISARM_MAGIC
        if action == 1:
            if not self.armed:
                self.armed = True
                self._landed_since_s = None
                self._taken_off_since_arming = not self._landed
                self.events.append(Px4Event(now_s, "arm"))
                self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, "Armed by external command")
                if self._landed:
                    self._set_home_here()
            return RESULT_ACCEPTED
        if not self.armed:
            return RESULT_ACCEPTED
        if self._landed_since_s is None and not forced:
            self._announce(now_s, mavlink2.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return RESULT_TEMPORARILY_REJECTED
        self.armed = False
        self.events.append(Px4Event(now_s, "disarm", "external command"))
        self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, "Disarmed by external command")
        return RESULT_ACCEPTED

    def _cmd_do_set_mode(self, command: Command, now_s: float) -> int:
        base = _rounded(command.params[0], 0, 255)
        main = _rounded(command.params[1], 0, 255)
        sub = _rounded(command.params[2], 0, 255)
        if base is None or main is None:
            return RESULT_DENIED
        return self._set_mode_request(base, main, 0 if sub is None else sub, now_s)

    def _set_mode_request(self, base: int, main: int, sub: int, now_s: float) -> int:
        """DO_SET_MODE as PX4's commander answers it, for the modes the SITL flies."""
        if not base & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            if base & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED:  # PX4: AUTO_MISSION, and no mission
                return RESULT_TEMPORARILY_REJECTED
            manual_guided = (
                mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            )
            if base & manual_guided == manual_guided:
                self._operator_mode(FlightMode.POSCTL, now_s)
                return RESULT_ACCEPTED
            return RESULT_DENIED
        if is_auto_mission(main, sub):  # PX4's transition is denied without a valid mission
            return RESULT_TEMPORARILY_REJECTED
        mode = FlightMode.from_main_sub(main, sub)
        if mode is None:
            self._announce(now_s, mavlink2.MAV_SEVERITY_CRITICAL, "Mode not supported by SITL")
            return RESULT_DENIED
        if mode is FlightMode.OFFBOARD and not self.offboard.stream_ok(now_s):
            self._announce(
                now_s,
                mavlink2.MAV_SEVERITY_CRITICAL,
                "Switching to Offboard is currently not available",
            )
            self.events.append(Px4Event(now_s, "mode_rejected", "OFFBOARD: no setpoint stream"))
            return RESULT_TEMPORARILY_REJECTED
        if mode is FlightMode.AUTO_TAKEOFF and self.mode is not mode:
            self._takeoff_z_ned_m = self._takeoff_target_z(math.nan, now_s)
        self._operator_mode(mode, now_s)
        return RESULT_ACCEPTED

    def _cmd_set_message_interval(self, command: Command, now_s: float) -> int:
        message_id = _rounded(command.params[0], 1, 2**24 - 1)
        if message_id is None:
            return RESULT_FAILED
        ok = self.streams.set_interval(message_id, command.params[1], now_s)
        return RESULT_ACCEPTED if ok else RESULT_FAILED  # PX4: FAILED for a message it lacks

    def _message_interval(self, message_id: int | None) -> int:
        if message_id is None:
            return RESULT_DENIED
        self._replies.append(
            mavlink2.MAVLink_message_interval_message(
                message_id, self.streams.interval_us(message_id)
            )
        )
        return RESULT_ACCEPTED

    def _cmd_get_message_interval(self, command: Command, now_s: float) -> int:
        return self._message_interval(_rounded(command.params[0], 0, 65535))

    def _cmd_request_message(self, command: Command, now_s: float) -> int:
        message_id = _rounded(command.params[0], 0, 2**24 - 1)
        if message_id == mavlink2.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._message_interval(_rounded(command.params[1], 0, 65535))
        name = None if message_id is None else STREAM_NAMES.get(message_id)
        if name is None:
            return RESULT_DENIED
        self._request(name)
        return RESULT_ACCEPTED

    def _cmd_request_capabilities(self, command: Command, now_s: float) -> int:
        self._request("AUTOPILOT_VERSION")
        return RESULT_ACCEPTED

    def _cmd_get_home_position(self, command: Command, now_s: float) -> int:
        self._request("HOME_POSITION")
        return RESULT_ACCEPTED

    def _cmd_takeoff(self, command: Command, now_s: float) -> int:
        """NAV_TAKEOFF: AUTO_TAKEOFF to param7 (AMSL, NaN: MIS_TAKEOFF_ALT above home). Accepted
        disarmed as well (PX4's mode switch does not need arming); the climb starts on arming."""
        self._takeoff_z_ned_m = self._takeoff_target_z(command.params[6], now_s)
        if self.mode is FlightMode.AUTO_TAKEOFF:
            if self.armed:
                self._start_takeoff_leg(now_s)
        else:
            self._operator_mode(FlightMode.AUTO_TAKEOFF, now_s)
        return RESULT_ACCEPTED

    def _cmd_land(self, command: Command, now_s: float) -> int:
        self._operator_mode(FlightMode.AUTO_LAND, now_s)
        self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, "Landing at current position")
        return RESULT_ACCEPTED

    def _cmd_return_to_launch(self, command: Command, now_s: float) -> int:
        if self.mode is FlightMode.AUTO_RTL:  # PX4 wants TRANSITION_CHANGED here
            self._announce(now_s, mavlink2.MAV_SEVERITY_CRITICAL, "Return to launch denied")
            return RESULT_TEMPORARILY_REJECTED
        self._operator_mode(FlightMode.AUTO_RTL, now_s)
        self._announce(now_s, mavlink2.MAV_SEVERITY_INFO, "Returning to launch")
        return RESULT_ACCEPTED

    def _cmd_loiter_unlimited(self, command: Command, now_s: float) -> int:
        """NAV_LOITER_UNLIM: AUTO_LOITER here, or at param5/6/7 (lat, lon, alt AMSL) if given."""
        lat, lon, alt = command.params[4], command.params[5], command.params[6]
        if not self._valid_lat_lon(lat, lon):
            return RESULT_DENIED
        self._operator_mode(FlightMode.AUTO_LOITER, now_s)
        if self.armed and ((_finite(lat) and _finite(lon)) or _finite(alt)):
            self._move_to(lat, lon, alt, math.nan, math.nan, now_s)
        return RESULT_ACCEPTED

    def _cmd_reposition(self, command: Command, now_s: float) -> int:
        """DO_REPOSITION as PX4's commander (mode switch if param2 bit 0) and navigator (a move,
        only when armed and in AUTO_LOITER): param1 ground speed (≤ 0 or NaN: default), param4
        yaw (radians, as PX4 reads it; NaN: keep), param5/6 latitude/longitude (NaN: keep),
        param7 altitude AMSL (NaN: keep). All of 4–7 NaN: stop where it is."""
        speed, flags, _, yaw, lat, lon, alt = command.params
        if not self._valid_lat_lon(lat, lon):
            return RESULT_DENIED
        mode_flags = _rounded(flags, 0, 2**31 - 1)
        if mode_flags is not None and mode_flags & mavlink2.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
            self._operator_mode(FlightMode.AUTO_LOITER, now_s)
        if self.armed and self.mode is FlightMode.AUTO_LOITER:
            self._move_to(lat, lon, alt, yaw, speed, now_s)
        return RESULT_ACCEPTED

    @staticmethod
    def _valid_lat_lon(lat: float, lon: float) -> bool:
        """False for a finite latitude or longitude off the globe."""
        return not (_finite(lat) and abs(lat) > 90.0) and not (_finite(lon) and abs(lon) > 180.0)

    def _move_to(
        self, lat: float, lon: float, alt: float, yaw: float, speed: float, now_s: float
    ) -> None:
        """A leg from the current reference to the global target (NaN fields: keep)."""
        start, _, _, _ = self.setpoint(now_s)
        goal = start.copy()
        if _finite(lat) and _finite(lon):
            goal[:2] = self.origin.ned_from_global(lat, lon, self.origin.alt_m)[:2]
        if _finite(alt):
            goal[2] = self.origin.alt_m - alt
        yaw_rad = wrap_angle_rad(yaw) if _finite(yaw) else self.hold.yaw_rad
        xy_speed = self.config.xy_cruise_m_s
        if _finite(speed) and speed > 0.0:
            xy_speed = min(speed, MAX_GROUND_SPEED_M_S)
        self.hold = HoldReference(goal, yaw_rad, now_s, leg=self._leg(start, goal, now_s, xy_speed))

    # ------------------------------------------------------------------ mission protocol
    def _mission_for_us(self, msg: mavlink2.MAVLink_message) -> bool:
        """PX4's mission manager also takes the mission planner's component (190)."""
        ok = msg.target_system in (0, self.system_id) and msg.target_component in (
            0,
            self.component_id,
            mavlink2.MAV_COMP_ID_MISSIONPLANNER,
        )
        if ok:
            self.stats.mission_requests += 1
        else:
            self.stats.ignored_messages += 1
        return ok

    def _mission_ack(self, msg: mavlink2.MAVLink_message, result: int, mission_type: int) -> None:
        self._replies.append(
            mavlink2.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type
            )
        )

    def _on_mission_request_list(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """An empty mission (and fence and rally point list): MISSION_COUNT 0 of that type."""
        if not self._mission_for_us(msg):
            return
        if msg.mission_type not in MISSION_TYPES:
            self._mission_ack(msg, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)
            return
        self._replies.append(
            mavlink2.MAVLink_mission_count_message(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    def _on_mission_count(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """An upload: count 0 clears (ACCEPTED, as PX4); the SITL flies no missions, so any
        other count is DENIED at once instead of a transfer the vehicle would ignore."""
        if not self._mission_for_us(msg):
            return
        if msg.mission_type not in MISSION_TYPES:
            self._mission_ack(msg, mavlink2.MAV_MISSION_UNSUPPORTED, msg.mission_type)
        elif msg.count == 0:
            self._mission_ack(msg, mavlink2.MAV_MISSION_ACCEPTED, msg.mission_type)
        else:
            self._announce(now_s, mavlink2.MAV_SEVERITY_WARNING, "Mission upload denied by SITL")
            self._mission_ack(msg, mavlink2.MAV_MISSION_DENIED, msg.mission_type)

    def _on_mission_clear_all(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        if self._mission_for_us(msg):
            self._mission_ack(msg, mavlink2.MAV_MISSION_ACCEPTED, msg.mission_type)

    def _on_mission_set_current(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """No mission: MISSION_CURRENT seq 0, total UINT16_MAX ("no mission"), NO_MISSION."""
        if self._mission_for_us(msg):
            self._replies.append(
                mavlink2.MAVLink_mission_current_message(
                    0, 65535, mavlink2.MISSION_STATE_NO_MISSION, 0
                )
            )

    def _on_mission_request(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """A download of an item that does not exist (the mission is empty)."""
        if self._mission_for_us(msg):
            self._mission_ack(msg, mavlink2.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type)

    # ------------------------------------------------------------------ FTP
    def _on_ftp(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        """MAVLink FTP without files: a NAK for every request that needs one (FileNotFound for a
        path, InvalidSession for a read or write, UnknownCommand for an unknown opcode), an ACK
        for None, TerminateSession and ResetSessions. The reply's sequence number is the
        request's plus one, as the protocol (and PX4's server) has it."""
        if msg.target_network != 0 or not self._addressed_to_us(
            msg.target_system, msg.target_component
        ):
            self.stats.ignored_messages += 1
            return
        self.stats.ftp_requests += 1
        request = bytes(msg.payload)
        seq = int.from_bytes(request[0:2], "little")
        session, opcode = request[2], request[3]
        reply = bytearray(_FTP_PAYLOAD_BYTES)
        reply[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        reply[2] = session
        reply[5] = opcode  # req_opcode
        if opcode in _FTP_ACKED:
            reply[3] = FTP_OPCODE_ACK
        else:
            reply[3] = FTP_OPCODE_NAK
            reply[4] = 1  # size: one error byte
            if opcode in _FTP_PATH_OPS:
                reply[12] = FTP_ERR_FILE_NOT_FOUND
            elif opcode in _FTP_SESSION_OPS:
                reply[12] = FTP_ERR_INVALID_SESSION
            else:
                reply[12] = FTP_ERR_UNKNOWN_COMMAND
        self._replies.append(
            mavlink2.MAVLink_file_transfer_protocol_message(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(reply)
            )
        )
