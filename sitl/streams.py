"""Message stream scheduling, as PX4's MAVLink module does it: one interval per message.

Every message the SITL can send is a stream here (:data:`STREAM_IDS`), so that
MAV_CMD_SET_MESSAGE_INTERVAL (511), MAV_CMD_GET_MESSAGE_INTERVAL (510) and
MAV_CMD_REQUEST_MESSAGE (512) work for all of them. Rates start at the defaults of
``configs/sitl.toml`` ``[px4.stream_rates_hz]`` (0 = off until asked for, as AUTOPILOT_VERSION)
and change with SET_MESSAGE_INTERVAL: param2 is the interval in µs,
``0`` the default rate, a negative value (−1) off; NaN also means the default (PX4's
``set_message_interval`` falls into its default branch for NaN), +inf off. A stream is due when
sim time reaches its next slot; slots advance by whole intervals so the mean rate is exact on
the physics-step grid.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

logger = logging.getLogger(__name__)

STREAM_IDS: dict[str, int] = {
    "HEARTBEAT": mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    "ATTITUDE": mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "HIGHRES_IMU": mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU,
    "ODOMETRY": mavlink2.MAVLINK_MSG_ID_ODOMETRY,
    "LOCAL_POSITION_NED": mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "TIMESYNC": mavlink2.MAVLINK_MSG_ID_TIMESYNC,
    "ACTUATOR_OUTPUT_STATUS": mavlink2.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS,
    "EXTENDED_SYS_STATE": mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "SYSTEM_TIME": mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME,
    "BATTERY_STATUS": mavlink2.MAVLINK_MSG_ID_BATTERY_STATUS,
    "ESTIMATOR_STATUS": mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS,
    "VFR_HUD": mavlink2.MAVLINK_MSG_ID_VFR_HUD,
    "GLOBAL_POSITION_INT": mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "HOME_POSITION": mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    "AUTOPILOT_VERSION": mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
}
"""Messages the SITL can send (as streams or once on request), by name."""

STREAM_NAMES: dict[int, str] = {msg_id: name for name, msg_id in STREAM_IDS.items()}
"""The inverse of :data:`STREAM_IDS`."""

MAX_RATE_HZ = 1000.0
"""Faster requests are clamped to this (one per physics step at most in practice)."""

FIXED_RATE = frozenset({"HEARTBEAT"})
"""Streams whose interval cannot be changed (PX4 refuses SET_MESSAGE_INTERVAL for HEARTBEAT)."""


@dataclass
class _Stream:
    default_interval_s: float  # inf = off
    interval_s: float
    next_due_s: float


class StreamScheduler:
    """Which streams are due at a given sim time.

    Parameters
    ----------
    default_rates_hz : dict[str, float]
        Default rate per stream name (keys of :data:`STREAM_IDS`), Hz; 0 disables. Messages
        not listed are off until a client asks for them.
    """

    def __init__(self, default_rates_hz: dict[str, float]) -> None:
        for name in default_rates_hz:
            if name not in STREAM_IDS:
                raise ValueError(f"unknown stream {name}")
        self._streams: dict[str, _Stream] = {}
        for name in STREAM_IDS:
            rate = default_rates_hz.get(name, 0.0)
            interval = 1.0 / rate if rate > 0 else math.inf
            self._streams[name] = _Stream(interval, interval, 0.0)

    def interval_s(self, name: str) -> float:
        """Current interval of a stream, s (inf when off)."""
        return self._streams[name].interval_s

    def interval_us(self, message_id: int) -> int:
        """MESSAGE_INTERVAL.interval_us of a message: µs, −1 when off, 0 when not sendable."""
        name = STREAM_NAMES.get(message_id)
        if name is None:
            return 0
        interval = self._streams[name].interval_s
        return -1 if math.isinf(interval) else min(2**31 - 1, round(interval * 1e6))

    def set_interval(self, message_id: int, interval_us: float, now_s: float) -> bool:
        """Apply MAV_CMD_SET_MESSAGE_INTERVAL; False if the message cannot be set.

        Parameters
        ----------
        message_id : int
            The message.
        interval_us : float
            µs; 0 or NaN: default; negative or +inf: off (param2 as received).
        now_s : float
            Sim time; the next message of the stream is due then.
        """
        name = STREAM_NAMES.get(message_id)
        if name is None or name in FIXED_RATE:
            return False
        stream = self._streams[name]
        if math.isnan(interval_us) or interval_us == 0:
            stream.interval_s = stream.default_interval_s
        elif interval_us < 0 or math.isinf(interval_us):
            stream.interval_s = math.inf
        else:
            stream.interval_s = max(interval_us * 1e-6, 1.0 / MAX_RATE_HZ)
        stream.next_due_s = now_s
        logger.info("stream %s interval %.6f s", name, stream.interval_s)
        return True

    def due(self, now_s: float, eps_s: float = 1e-9) -> list[str]:
        """Names of the streams due at ``now_s``; advances their slots."""
        out = []
        for name, stream in self._streams.items():
            if math.isinf(stream.interval_s) or now_s + eps_s < stream.next_due_s:
                continue
            out.append(name)
            stream.next_due_s += stream.interval_s
            if stream.next_due_s <= now_s:  # fell behind (or rate changed): no burst
                stream.next_due_s = now_s + stream.interval_s
        return out
