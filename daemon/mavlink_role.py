"""The daemon's MAVLink role: what it says to the autopilot and what it makes of the answers.

:class:`MavlinkRole` owns the sans-I/O codec and everything the daemon does per MAVLink
message, and nothing else: no supervisor, no controller, no serial port. Bytes come in
through :meth:`MavlinkRole.feed` (the transport's reader callback), frames go out through
an injected link (``connected`` and ``write``: :class:`daemon.transport.SerialTransport`,
or :class:`daemon.memlink.MemoryLink` in tests), time through injected clocks and an
injected ``sleep``, so a unit test drives it message by message.

Incoming, from the configured autopilot system/component only:

* ODOMETRY, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, HIGHRES_IMU → the
  :class:`~daemon.state.StateEstimator` (ODOMETRY on the hot path: its frame checked by the
  codec, not decoded, and only its fields the state needs unpacked: :class:`daemon.codec.RawFrame`,
  :func:`daemon.codec.unpack_odometry`); a read that brought new states calls
  ``on_state(t_rx_s)`` once (the ticker's notify/observe: states in one read are coalesced),
  and an autopilot reboot (the estimator's judgement) asks for the streams again. The work of
  one call is bounded by the transport's read size (4096 bytes: at most 16 ODOMETRY, about
  0.5 ms here), so a flood cannot hold the event loop for longer than that;
* HEARTBEAT (not type 18, our own kind): link up, armed flag, PX4 main mode
  (``custom_mode`` bits 16–23); the first after a silence longer than ``link_timeout_s``
  asks for the streams;
* COMMAND_ACK completes the pending :meth:`MavlinkRole.command`;
* TIMESYNC: a request (``tc1 = 0``) is answered, the answer to our own gives the RTT;
* PARAM_VALUE: the PX4 parameters the daemon's safety depends on
  (:mod:`daemon.px4_params`), read by :meth:`~MavlinkRole.params_loop` on link-up and after a
  reboot and handed to ``on_params``.

Only PARAM_VALUE and a composite state's messages are decoded by pymavlink; ODOMETRY (every
tick), TIMESYNC (ten a second), HEARTBEAT, SYSTEM_TIME, COMMAND_ACK and set-points are
unpacked from their checked frames (their fields only), and every other known message is
checked, recorded and not decoded. STATUSTEXT, TIMESYNC answers and the setpoints are packed
in place (:class:`daemon.codec.FrameTemplate`), byte for byte pymavlink's; a tick's
SET_ACTUATOR_CONTROL_TARGET groups 0 and 1 go out in one write. On link-up the streams the
state does not use are turned off (:data:`UNUSED_STREAMS`).

SET_POSITION_TARGET_LOCAL_NED addressed to us from a trusted source (``[mavlink]
setpoint_sources``: by default the GCS 255/190 and the autopilot) is handed to
``on_position_target`` as it is (the control core validates it); from anyone else it is refused
and counted (:attr:`MavlinkRole.untrusted_setpoints`, reported by the daemon at most once a
second). Everything else (COMMAND_LONG to us included) is recorded and ignored.

With a signing key (:class:`daemon.signing.Signing`) every frame we send is signed and only the
frames the signing policy accepts reach any of the above: a set-point must be validly signed
*and* come from a trusted source.

Background loops (run each as a named task): :meth:`~MavlinkRole.heartbeat_loop`,
:meth:`~MavlinkRole.streams_loop`, :meth:`~MavlinkRole.params_loop`,
:meth:`~MavlinkRole.timesync_loop`, :meth:`~MavlinkRole.offboard_loop`.

One class of ~450 lines (a third of it docstrings), not several: every part shares the
codec's sequence numbers, the link state and the pending commands.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from pymavlink.dialects.v20 import common as mavlink

from daemon.codec import (
    TIMESYNC,
    CodecCounters,
    FrameTemplate,
    MavlinkCodec,
    RawFrame,
    unpack_odometry,
    unpack_payload,
)
from daemon.config import MavlinkConfig, OffboardConfig
from daemon.core import POSITION_TARGET_YAW_IGNORE
from daemon.px4_params import WANTED, ParamReader
from daemon.scheduler import SimClock
from daemon.signing import Signing
from daemon.state import (
    MSG_ATTITUDE_QUATERNION,
    MSG_HIGHRES_IMU,
    MSG_LOCAL_POSITION_NED,
    MSG_ODOMETRY,
    StateEstimator,
)

logger = logging.getLogger(__name__)

MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_CMD_SET_MESSAGE_INTERVAL = 511
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
PX4_MAIN_MODE_OFFBOARD = 6
MAV_RESULT_ACCEPTED = 0
#: SET_POSITION_TARGET_LOCAL_NED type_mask bits: x, y, z ignored; yaw ignored.
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6
STATUSTEXT_MAX_BYTES = 50

_STATE_IDS = frozenset(
    (MSG_ODOMETRY, MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_HIGHRES_IMU)
)
_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
_COMMAND_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK
_TIMESYNC = mavlink.MAVLINK_MSG_ID_TIMESYNC
_POSITION_TARGET = mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
_PARAM_VALUE = mavlink.MAVLINK_MSG_ID_PARAM_VALUE
_SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
_DECODED_IDS = frozenset((_PARAM_VALUE,))
"""The messages the role handles as pymavlink messages (besides a composite state's)."""
# Payloads in wire order, unpacked from their checked frames (daemon.codec.unpack_payload).
_RAW_HANDLED = frozenset(
    (MSG_ODOMETRY, _SYSTEM_TIME, _TIMESYNC, _HEARTBEAT, _POSITION_TARGET, _COMMAND_ACK)
)
"""The raw message ids :meth:`MavlinkRole.feed` acts on; any other raw frame is recorded only."""
_POSITION_TARGET_PAYLOAD = mavlink.MAVLink_set_position_target_local_ned_message.unpacker
_HEARTBEAT_PAYLOAD = mavlink.MAVLink_heartbeat_message.unpacker
_SYSTEM_TIME_PAYLOAD = mavlink.MAVLink_system_time_message.unpacker
_COMMAND_ACK_PAYLOAD = mavlink.MAVLink_command_ack_message.unpacker
UNUSED_STREAMS = (
    mavlink.MAVLINK_MSG_ID_ATTITUDE,
    MSG_ATTITUDE_QUATERNION,
    MSG_LOCAL_POSITION_NED,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink.MAVLINK_MSG_ID_VFR_HUD,
    MSG_HIGHRES_IMU,
    MSG_ODOMETRY,
    mavlink.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
)
"""Telemetry a PX4 streams on a companion's link by default (tens of Hz each: ATTITUDE alone is
100 Hz) that the daemon does not read: those the state does not use
(:meth:`MavlinkRole.unused_stream_ids`) are turned off on link-up, so the read callback and
the .tlog carry what the state needs. The link is the daemon's alone (the port is opened
exclusively), so no other reader loses them. The 1 Hz status messages stay (the .tlog keeps
the battery, the estimator's status), as do HEARTBEAT, TIMESYNC (answered) and SYSTEM_TIME
(the lockstep beacon)."""
STREAM_OFF_US = -1.0
"""MAV_CMD_SET_MESSAGE_INTERVAL's param2 that turns a stream off."""
LOCKSTEP_ACK_NAME = b"lockstep"
"""NAMED_VALUE_INT name of the lockstep acknowledgement (docs/sitl.md, "Lockstep")."""


def _autopilot_time_s(m: Any, mid: int) -> float | None:
    """The autopilot time a message carries, s (None: it carries none we use)."""
    if mid in (MSG_ODOMETRY, MSG_HIGHRES_IMU):
        return int(m.time_usec) * 1e-6
    if mid in (MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, _SYSTEM_TIME):
        return int(m.time_boot_ms) * 1e-3
    return None


#: ``on_params(values, missing)``: the parameters read (decoded) and those that never answered.
ParamsCallback = Callable[[dict[str, float | int], list[str]], None]

#: ``on_position_target(position_ned_m, yaw_rad, coordinate_frame, type_mask)``; yaw None
#: when YAW_IGNORE is set. Nothing is checked: the frame, the mask and finiteness are the
#: caller's to validate.
PositionTargetCallback = Callable[[tuple[float, float, float], float | None, int, int], None]


class Link(Protocol):
    """What the role needs of a transport."""

    @property
    def connected(self) -> bool:
        """Whether the device is open now."""
        ...

    def write(self, frame: bytes) -> bool:
        """Write one complete frame without blocking; False when it was dropped."""
        ...


@dataclass(frozen=True, slots=True)
class CommandResult:
    """Outcome of one COMMAND_LONG.

    Attributes
    ----------
    command : int
        MAV_CMD id.
    result : int or None
        MAV_RESULT of the ACK; None when no ACK came after all retries.
    attempts : int
        Sends.
    """

    command: int
    result: int | None
    attempts: int

    @property
    def accepted(self) -> bool:
        """Whether the autopilot accepted it."""
        return self.result == MAV_RESULT_ACCEPTED


class MavlinkRole:
    """The companion's MAVLink endpoint (see the module docstring).

    Parameters
    ----------
    config : MavlinkConfig
        ``[mavlink]``: identities, streams, command timeout and retries, TIMESYNC period.
    link : Link
        Where frames are written (``connected``, ``write(frame) -> bool``).
    link_timeout_s : float
        No autopilot HEARTBEAT for longer than this: link down, s (``[supervisor]``).
    healthy : callable
        ``healthy(now_s)``: whether the loop deserves a HEARTBEAT now.
    record : callable
        ``record(frame, t_unix_s)`` for every frame received and accepted, and every write
        (one frame or several back to back; the link calls :meth:`frame_written`): the .tlog
        (:meth:`daemon.recorder.Recorder.raw`).
    on_state : callable
        ``on_state(t_rx_s)`` after each new vehicle state (monotonic receive time, s).
    on_position_target : callable
        See :data:`PositionTargetCallback`.
    estimator : StateEstimator, optional
        Default: a new one for ``config.state_source``; if given, its source must match.
    offboard : OffboardConfig, optional
        ``[offboard]`` for :meth:`offboard_loop` (default: disabled).
    supervisor_active, streaming_since_s : callable, optional
        For :meth:`offboard_loop`: whether the supervisor is ACTIVE, and since when
        (monotonic, s; NaN: not streaming) setpoints have been sent without a gap.
        Required when ``offboard.enable``.
    clock : callable
        Monotonic clock, s (the loops' ``now``).
    clock_ns : callable
        Monotonic clock, ns (TIMESYNC stamps).
    unix_clock : callable
        Wall clock, s since the epoch (record stamps).
    sleep : callable
        ``await sleep(delay_s)`` in the loops (a test passes a fake one).
    signing : Signing, optional
        MAVLink 2 signing (sign all we send, accept what its policy accepts); default: off.
    on_params : callable, optional
        See :data:`ParamsCallback`; called by :meth:`params_loop` after each read.
    sim_clock : SimClock, optional
        Lockstep: the simulator's clock, advanced by the autopilot time of each timed message
        (states, SYSTEM_TIME) before it is handled, and the receive time of every message
        (the transport's wall-clock read time is not used). ``clock`` should be the same.
    on_beacon : callable, optional
        Lockstep: ``on_beacon(t_s)`` on each autopilot SYSTEM_TIME (the simulator's clock
        beacon in a period without a state, :class:`daemon.scheduler.LockstepTicker`).
    extra_params : dict, optional
        Parameters to read besides :data:`daemon.px4_params.WANTED` (name → MAVLink type; a
        multirotor's :func:`daemon.px4_params.geometry_wanted`), before them.
    on_extra_params : callable, optional
        ``on_extra_params(values, missing)`` once the extra parameters are read (or have not
        answered after the retries), before the others are asked for.
    on_params_wanted : callable, optional
        ``on_params_wanted()`` when a read starts (link-up, a reboot).
    on_state_wall : callable, optional
        ``on_state_wall(t_read_s)`` before ``on_state``: the transport's read time of the new
        state (with ``sim_clock``, the wall time the latency is measured from).
    """

    def __init__(
        self,
        *,
        config: MavlinkConfig,
        link: Link,
        link_timeout_s: float,
        healthy: Callable[[float], bool],
        record: Callable[[bytes | bytearray, float], None],
        on_state: Callable[[float], None],
        on_position_target: PositionTargetCallback,
        estimator: StateEstimator | None = None,
        offboard: OffboardConfig | None = None,
        supervisor_active: Callable[[], bool] | None = None,
        streaming_since_s: Callable[[], float] | None = None,
        clock: Callable[[], float] = time.monotonic,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        unix_clock: Callable[[], float] = time.time,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        signing: Signing | None = None,
        on_params: ParamsCallback | None = None,
        sim_clock: SimClock | None = None,
        on_beacon: Callable[[float], None] | None = None,
        on_state_wall: Callable[[float], None] | None = None,
        extra_params: dict[str, int] | None = None,
        on_extra_params: ParamsCallback | None = None,
        on_params_wanted: Callable[[], None] | None = None,
    ) -> None:
        if not link_timeout_s > 0.0:
            raise ValueError(f"link_timeout_s must be > 0, not {link_timeout_s}")
        if estimator is None:
            estimator = StateEstimator(config.state_source)
        elif estimator.source != config.state_source:
            raise ValueError(
                f"estimator source {estimator.source!r} is not [mavlink] state_source"
                f" {config.state_source!r}"
            )
        offboard = offboard if offboard is not None else OffboardConfig()
        if offboard.enable and (supervisor_active is None or streaming_since_s is None):
            raise ValueError("[offboard] enable needs supervisor_active and streaming_since_s")
        self.config = config
        self.link = link
        self.link_timeout_s = link_timeout_s
        self.estimator = estimator
        self.offboard = offboard
        self.sysid = config.autopilot_system_id  # a companion speaks as its autopilot's system
        self.compid = config.component_id
        self.autopilot = (config.autopilot_system_id, config.autopilot_component_id)
        # Decoded by pymavlink: only the messages handled as messages. ODOMETRY and TIMESYNC
        # (each tick, ten a second) are checked and their fields unpacked on the hot path;
        # every other known message is checked and recorded, never decoded (RawFrame).
        decoded = set(_DECODED_IDS)
        if config.state_source == "composite":
            decoded |= {MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_HIGHRES_IMU}
        self.codec = MavlinkCodec(
            system_id=self.sysid,
            component_id=self.compid,
            signing=signing,
            raw_ids=frozenset(mavlink.mavlink_map) - decoded,
        )
        self.signing = signing
        sources = config.trusted_setpoint_sources()
        self._trusted_exact = frozenset(s for s in sources if s[1] != 0)
        self._trusted_any_comp = frozenset(s[0] for s in sources if s[1] == 0)
        self.untrusted_setpoints = 0
        """SET_POSITION_TARGET_LOCAL_NED to us from a source not in ``setpoint_sources``."""
        self.last_untrusted_source: tuple[int, int] | None = None
        self._healthy = healthy
        self._record = record
        self._on_state = on_state
        self._on_position_target = on_position_target
        self._supervisor_active = supervisor_active or (lambda: False)
        self._streaming_since_s = streaming_since_s or (lambda: math.nan)
        self._clock = clock
        self._clock_ns = clock_ns
        self._unix_clock = unix_clock
        self._sleep = sleep
        self._sim_clock = sim_clock
        self._on_beacon = on_beacon
        self._on_state_wall = on_state_wall
        self.lockstep_acks = 0
        """Lockstep: ticks answered with an acknowledgement instead of a setpoint."""
        # Link and autopilot status.
        self._hb_rx_s = -math.inf
        self._hb_lost = False
        self.autopilot_armed = False
        self.autopilot_main_mode = -1
        self._reboots_seen = estimator.reboots
        self._streams_wanted = asyncio.Event()
        self._params_wanted = asyncio.Event()
        self._params_read = asyncio.Event()
        self.params = ParamReader({**WANTED, **(extra_params or {})})
        # Read in two phases: the extra (a multirotor's geometry, which the daemon waits for
        # before it flies) first, so that an unanswered safety parameter cannot delay it.
        self._phases = [list(extra_params or {}), list(WANTED)]
        self._phase: list[str] = []
        self._on_params = on_params
        self._on_extra_params = on_extra_params
        self._on_params_wanted = on_params_wanted
        self._pending: dict[int, asyncio.Future[int]] = {}
        self.stream_results: dict[int, CommandResult] = {}
        self.rtt_s = math.nan
        self._timesync_sent_ns = 0
        # SET_ACTUATOR_CONTROL_TARGET groups 0 and 1, packed in place each tick.
        self._actuator_frames = FrameTemplate(
            self.codec, mavlink.MAVLink_set_actuator_control_target_message, count=2
        )
        self._timesync_frame = FrameTemplate(self.codec, mavlink.MAVLink_timesync_message)
        self._statustext_frame = FrameTemplate(self.codec, mavlink.MAVLink_statustext_message)

    # ================================================================= status
    @property
    def counters(self) -> CodecCounters:
        """The codec's counters now (frames in and out, CRC errors, garbage)."""
        return self.codec.counters

    @property
    def heartbeat_rx_s(self) -> float:
        """Receive time of the autopilot's last HEARTBEAT, monotonic s (−inf: none)."""
        return self._hb_rx_s

    def link_up(self, now_s: float) -> bool:
        """The device is open and the autopilot's HEARTBEAT is recent."""
        return self.link.connected and now_s - self._hb_rx_s <= self.link_timeout_s

    def stream_ids(self) -> list[int]:
        """Message ids whose rate is requested."""
        if self.config.state_source == "odometry":
            return [MSG_ODOMETRY]
        return [MSG_ATTITUDE_QUATERNION, MSG_LOCAL_POSITION_NED, MSG_HIGHRES_IMU]

    def unused_stream_ids(self) -> list[int]:
        """Message ids of :data:`UNUSED_STREAMS` the state does not use: turned off."""
        used = self.stream_ids()
        return [mid for mid in UNUSED_STREAMS if mid not in used]

    # ================================================================= input
    def on_connection(self, connected: bool) -> None:
        """The transport opened or closed the device."""
        if connected:
            self.codec.reset()
        else:
            self._hb_rx_s = -math.inf
            for fut in self._pending.values():
                if not fut.done():
                    fut.cancel()

    def feed(self, data: bytes, t_rx_s: float) -> None:
        """Parse received bytes and act on each complete message (the hot path).

        Parameters
        ----------
        data : bytes
            Bytes as read; frames may be split or surrounded by garbage.
        t_rx_s : float
            Monotonic time of the read, s.
        """
        msgs = self.codec.feed(data)
        if not msgs:
            return
        sim = self._sim_clock
        t_read_s = t_rx_s
        wall = self._unix_clock()
        record = self._record
        ap_sys, ap_comp = self.autopilot
        handled = _RAW_HANDLED
        new_state = False
        for m in msgs:
            if m.__class__ is RawFrame:  # not decoded (the hot path)
                mid = m.msg_id
                frame = m.frame
                if mid not in handled:  # recorded only (the 1 Hz status messages)
                    if sim is not None:
                        t_rx_s = sim()
                        wall = self._unix_clock()
                    record(frame, wall)
                    continue
                from_autopilot = m.system == ap_sys and m.component == ap_comp
                fields = None
                if from_autopilot and mid == MSG_ODOMETRY:
                    fields = unpack_odometry(frame)
                    ap_s: float | None = fields[0] * 1e-6
                elif sim is not None and from_autopilot and mid == _SYSTEM_TIME:
                    ap_s = unpack_payload(frame, _SYSTEM_TIME_PAYLOAD)[1] * 1e-3
                else:
                    ap_s = None  # (SYSTEM_TIME's time only moves a lockstep clock)
                if sim is not None:
                    # Lockstep: the message's own time is the clock (SimClock); stamps follow.
                    if ap_s is not None:
                        sim.advance(ap_s)
                    t_rx_s = sim()
                    wall = self._unix_clock()
                record(frame, wall)
                if fields is not None:
                    est = self.estimator
                    if est.update_odometry(fields, t_rx_s) is not None:
                        new_state = True
                        if est.reboots != self._reboots_seen:
                            self._reboots_seen = est.reboots
                            self._ask_autopilot()
                elif from_autopilot and mid == _TIMESYNC:
                    self._on_timesync_fields(*unpack_payload(frame, TIMESYNC))
                elif from_autopilot and mid == _HEARTBEAT:
                    custom_mode, mav_type, _, base_mode, _, _ = unpack_payload(
                        frame, _HEARTBEAT_PAYLOAD
                    )
                    self._on_heartbeat_fields(mav_type, base_mode, custom_mode, t_rx_s)
                elif from_autopilot and mid == _SYSTEM_TIME:
                    if self._on_beacon is not None:
                        self._on_beacon(t_rx_s)
                elif from_autopilot and mid == _COMMAND_ACK:
                    command, result = unpack_payload(frame, _COMMAND_ACK_PAYLOAD)[:2]
                    fut = self._pending.get(command)
                    if fut is not None and not fut.done():
                        fut.set_result(result)
                elif mid == _POSITION_TARGET:
                    (_, x, y, z, _, _, _, _, _, _, yaw, _, mask, target_sys, target_comp,
                     to_frame) = unpack_payload(frame, _POSITION_TARGET_PAYLOAD)  # fmt: skip
                    self._on_position_target_fields(
                        (m.system, m.component), x, y, z, yaw, mask, target_sys, target_comp,
                        to_frame,
                    )  # fmt: skip
                continue
            mid = m.get_msgId()
            from_autopilot = m.get_srcSystem() == ap_sys and m.get_srcComponent() == ap_comp
            if sim is not None:
                # Lockstep: the message's own time is the clock (SimClock); stamps follow it.
                if from_autopilot:
                    ap_s = _autopilot_time_s(m, mid)
                    if ap_s is not None:
                        sim.advance(ap_s)
                t_rx_s = sim()
                wall = self._unix_clock()
            record(m.get_msgbuf(), wall)
            if from_autopilot:
                if mid in _STATE_IDS:
                    est = self.estimator
                    if est.update(m, t_rx_s) is not None:
                        new_state = True
                        if est.reboots != self._reboots_seen:
                            self._reboots_seen = est.reboots
                            self._ask_autopilot()
                elif mid == _HEARTBEAT:
                    self._on_heartbeat(m, t_rx_s)
                elif mid == _TIMESYNC:
                    self._on_timesync(m)
                elif mid == _PARAM_VALUE:
                    self._on_param_value(m)
                elif mid == _SYSTEM_TIME and self._on_beacon is not None:
                    self._on_beacon(t_rx_s)
            if mid == _POSITION_TARGET:
                self._on_position_target_msg(m)
        if new_state:
            # States that came in one read are coalesced: the ticker hears of the newest only.
            if self._on_state_wall is not None:
                self._on_state_wall(t_read_s)
            self._on_state(t_rx_s)

    def _on_heartbeat(self, m: Any, t_rx_s: float) -> None:
        self._on_heartbeat_fields(int(m.type), int(m.base_mode), int(m.custom_mode), t_rx_s)

    def _on_heartbeat_fields(
        self, mav_type: int, base_mode: int, custom_mode: int, t_rx_s: float
    ) -> None:
        if mav_type == MAV_TYPE_ONBOARD_CONTROLLER:
            return
        if t_rx_s - self._hb_rx_s > self.link_timeout_s:
            if self._hb_rx_s > -math.inf:
                logger.info(
                    "autopilot %d/%d heartbeat back after %.1f s",
                    *self.autopilot,
                    t_rx_s - self._hb_rx_s,
                )
            else:
                logger.info("autopilot %d/%d heartbeat: link up", *self.autopilot)
            # A silence: the autopilot may have rebooted, so its clock may restart.
            self.estimator.heartbeat_gap()
            self._ask_autopilot()
        self._hb_lost = False
        self._hb_rx_s = t_rx_s
        self.autopilot_armed = bool(base_mode & MAV_MODE_FLAG_SAFETY_ARMED)
        self.autopilot_main_mode = (custom_mode >> 16) & 0xFF

    def _ask_autopilot(self) -> None:
        """Link up or a reboot: the streams and the parameters are to be asked for again."""
        self._streams_wanted.set()
        self._params_wanted.set()

    def _on_param_value(self, m: Any) -> None:
        wanted = self.params.on_param_value(m.param_id, m.param_value, m.param_type)
        if wanted and not self.params.missing(self._phase):
            self._params_read.set()

    def _on_timesync(self, m: Any) -> None:
        self._on_timesync_fields(int(m.tc1), int(m.ts1))

    def _on_timesync_fields(self, tc1: int, ts1: int) -> None:
        if tc1 == 0:  # a request from the autopilot: answer with our clock
            self.link.write(self._timesync_frame.frame(self._clock_ns(), ts1))
        elif ts1 == self._timesync_sent_ns:
            self.rtt_s = (self._clock_ns() - ts1) * 1e-9

    def _on_position_target_msg(self, m: Any) -> None:
        self._on_position_target_fields(
            (m.get_srcSystem(), m.get_srcComponent()),
            float(m.x), float(m.y), float(m.z), float(m.yaw), int(m.type_mask),
            int(m.target_system), int(m.target_component), int(m.coordinate_frame),
        )  # fmt: skip

    def _on_position_target_fields(
        self,
        src: tuple[int, int],
        x: float,
        y: float,
        z: float,
        yaw: float,
        mask: int,
        target_system: int,
        target_component: int,
        frame: int,
    ) -> None:
        if target_system != self.sysid or target_component != self.compid:
            return
        if src not in self._trusted_exact and src[0] not in self._trusted_any_comp:
            self.untrusted_setpoints += 1
            self.last_untrusted_source = src
            return
        self._on_position_target(
            (x, y, z), None if mask & POSITION_TARGET_YAW_IGNORE else yaw, frame, mask
        )

    # ================================================================= output
    def send(self, msg: Any) -> bool:
        """Encode and write one message; False when the link dropped it.

        It is recorded once the link has written it (:meth:`frame_written`), so the .tlog
        holds what went out, not what was queued and then dropped.
        """
        return self.link.write(self.codec.encode(msg))

    def frame_written(self, frame: bytes) -> None:
        """The link wrote ``frame`` whole (its ``on_written`` callback): record it (a write
        may hold several frames: the tick's setpoints; ``record`` takes them so)."""
        self._record(frame, self._unix_clock())

    def send_statustext(self, severity: int, text: str) -> None:
        """One STATUSTEXT (UTF-8, cut to 50 bytes), only while the device is open."""
        if self.link.connected:
            # pymavlink's statustext_encode and pack, in place (id and chunk_seq 0).
            raw = text.encode()[:STATUSTEXT_MAX_BYTES]
            self.link.write(self._statustext_frame.frame(severity, raw, 0, 0))

    def send_actuator_targets(
        self, controls: npt.NDArray[np.float64] | list[float], now_s: float
    ) -> bool:
        """SET_ACTUATOR_CONTROL_TARGET groups 0 then 1 (controls 0–7, 8–15).

        Parameters
        ----------
        controls : ndarray (16,) or list of 16 floats
            Normalised controls, already mapped and clamped.
        now_s : float
            The tick's time, s (sent as ``time_usec``).

        Returns
        -------
        bool
            Whether the frames were written: both in one write (one system call per tick on a
            serial port; the link drops or queues them together).
        """
        t_us = int(now_s * 1e6)
        c = controls if isinstance(controls, list) else controls.tolist()
        ap_sys, ap_comp = self.autopilot
        frames = self._actuator_frames.frames(
            (t_us, *c[:8], 0, ap_sys, ap_comp), (t_us, *c[8:], 1, ap_sys, ap_comp)
        )
        return self.link.write(frames)

    def send_lockstep_ack(self, tick: int, now_s: float) -> None:
        """Lockstep: tell the simulator a tick is done that sent no setpoint (WAIT_*, FAILSAFE,
        a refused command), so that it steps on without the autopilot seeing a setpoint: one
        NAMED_VALUE_INT ``lockstep`` = tick index (docs/sitl.md, "Lockstep")."""
        self.lockstep_acks += 1
        self.send(
            self.codec.mav.named_value_int_encode(
                int(now_s * 1e3) & 0xFFFFFFFF, LOCKSTEP_ACK_NAME, tick & 0x7FFFFFFF
            )
        )

    async def command(self, command: int, *params: float) -> CommandResult:
        """Send a COMMAND_LONG to the autopilot and wait for its COMMAND_ACK, with retries.

        A link going down cancels the wait and the next attempt follows at once; the
        task itself being cancelled re-raises.

        Parameters
        ----------
        command : int
            MAV_CMD id.
        *params : float
            param1 … param7 (missing ones are 0).
        """
        p = [*params, *([0.0] * (7 - len(params)))]
        loop = asyncio.get_running_loop()
        attempts = 0
        for attempt in range(self.config.command_retries + 1):
            fut: asyncio.Future[int] = loop.create_future()
            self._pending[command] = fut
            attempts += 1
            self.send(self.codec.mav.command_long_encode(*self.autopilot, command, attempt, *p))
            try:
                # asyncio.timeout, not wait_for: on 3.11 wait_for returns the result and drops
                # our own cancellation when the ACK lands in the same loop turn (a stop hang).
                async with asyncio.timeout(self.config.command_timeout_s):
                    result = await fut
            except (TimeoutError, asyncio.CancelledError) as exc:
                task = asyncio.current_task()
                if isinstance(exc, asyncio.CancelledError) and task and task.cancelling():
                    raise  # we are being cancelled (not just the link going down)
                continue
            finally:
                self._pending.pop(command, None)
            return CommandResult(command, result, attempts)
        return CommandResult(command, None, attempts)

    def check_heartbeat(self, now_s: float) -> bool:
        """Log (once per silence) that the autopilot's HEARTBEAT stopped; True when it has.

        Called by :meth:`heartbeat_loop` each second, so a loss is logged within a second of
        ``link_timeout_s``, with whether the supervisor was ACTIVE.
        """
        silent = now_s - self._hb_rx_s
        if self._hb_lost or self._hb_rx_s == -math.inf or silent <= self.link_timeout_s:
            return False
        self._hb_lost = True
        logger.warning(
            "autopilot %d/%d heartbeat lost: none for %.1f s%s",
            *self.autopilot,
            silent,
            " while ACTIVE" if self._supervisor_active() else "",
        )
        return True

    # ================================================================= loops
    async def heartbeat_loop(self) -> None:
        """HEARTBEAT (onboard controller) at 1 Hz, while the device is open and healthy."""
        while True:
            await self._sleep(1.0)
            self.check_heartbeat(self._clock())
            if self.link.connected and self._healthy(self._clock()):
                self.send(
                    self.codec.mav.heartbeat_encode(
                        MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, 0, 0, MAV_STATE_ACTIVE
                    )
                )

    async def streams_loop(self) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL per state stream on link-up and after a reboot, then
        interval −1 (off) for each of :meth:`unused_stream_ids`."""
        if not self.config.request_streams:
            return
        interval_us = 1e6 / self.config.stream_rate_hz
        while True:
            await self._streams_wanted.wait()
            self._streams_wanted.clear()
            for mid in self.stream_ids():
                res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, mid, interval_us)
                self.stream_results[mid] = res
                if res.accepted:
                    logger.info("stream %d at %.0f Hz: accepted", mid, 1e6 / interval_us)
                else:
                    logger.warning(
                        "stream %d at %.0f Hz: %s after %d tries",
                        mid,
                        1e6 / interval_us,
                        "no ACK" if res.result is None else f"result {res.result}",
                        res.attempts,
                    )
            for mid in self.unused_stream_ids():
                res = await self.command(MAV_CMD_SET_MESSAGE_INTERVAL, mid, STREAM_OFF_US)
                self.stream_results[mid] = res
                if res.accepted:
                    logger.info("stream %d: off", mid)
                else:  # the link carries it still: harmless, it is recorded and ignored
                    logger.info(
                        "stream %d off: %s after %d tries",
                        mid,
                        "no ACK" if res.result is None else f"result {res.result}",
                        res.attempts,
                    )

    async def params_loop(self) -> None:
        """PARAM_REQUEST_READ of the extra parameters, then of :data:`daemon.px4_params.WANTED`,
        on link-up and after a reboot; each unanswered name re-asked ``command_retries`` times;
        ``on_extra_params`` after the first phase, ``on_params`` with everything at the end."""
        if self._on_params is None:
            return
        while True:
            await self._params_wanted.wait()
            self._params_wanted.clear()
            self.params.reset()
            if self._on_params_wanted is not None:
                self._on_params_wanted()
            for phase in self._phases:
                if not phase:
                    continue
                self._phase = phase
                await self._read(phase)
                if phase is self._phases[0] and self._on_extra_params is not None:
                    self._on_extra_params(dict(self.params.values), self.params.missing(phase))
            self._on_params(dict(self.params.values), self.params.missing())

    async def _read(self, names: list[str]) -> None:
        """Ask for ``names`` until all answered or the retries are spent."""
        self._params_read.clear()
        for _ in range(self.config.command_retries + 1):
            for name in self.params.missing(names):
                self.send(
                    self.codec.mav.param_request_read_encode(*self.autopilot, name.encode(), -1)
                )
            try:
                async with asyncio.timeout(self.config.command_timeout_s):
                    await self._params_read.wait()
            except TimeoutError:
                pass
            if not self.params.missing(names):
                return

    async def timesync_loop(self) -> None:
        """A TIMESYNC request every ``timesync_period_s`` while the device is open."""
        while True:
            await self._sleep(self.config.timesync_period_s)
            if self.link.connected:
                self._timesync_sent_ns = self._clock_ns()
                self.send(self.codec.mav.timesync_encode(0, self._timesync_sent_ns))

    async def offboard_loop(self) -> None:
        """Once ACTIVE and streaming for ``stream_before_s``: OFFBOARD, then arm if asked."""
        oc = self.offboard
        while True:
            await self._sleep(0.1)
            now = self._clock()
            since = self._streaming_since_s()
            if not self._supervisor_active() or not now - since >= oc.stream_before_s:
                continue
            if self.autopilot_main_mode != PX4_MAIN_MODE_OFFBOARD:
                res = await self.command(MAV_CMD_DO_SET_MODE, 1, PX4_MAIN_MODE_OFFBOARD)
                logger.info("DO_SET_MODE OFFBOARD: %s", res)
                await self._sleep(oc.retry_period_s)
            elif oc.arm and not self.autopilot_armed:
                res = await self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1)
                logger.info("ARM: %s", res)
                await self._sleep(oc.retry_period_s)
