"""PX4's MAVLink parameter protocol over a PX4 v1.13-like parameter set, without I/O.

:class:`ParamServer` holds the table (:data:`PX4_PARAMS`: name, MAVLink type, default, unit and a
one-line description each) and answers the three requests of the parameter protocol the way PX4
v1.13's ``mavlink_parameters.cpp`` does. Messages go in through :meth:`ParamServer.handle`, which
returns the immediate answers; a list transfer is paced by :meth:`ParamServer.poll`, which is
given the time (and, optionally, the free TX buffer space) and returns the next few PARAM_VALUEs.
Nothing here reads a clock or does I/O.

What PX4 does, and so what this does:

* **Order and indices.** PX4's parameter table is sorted by name (``param_find`` is a binary
  search with ``strcmp``); ``param_index`` is the position in that order and ``param_count`` the
  number of parameters. Here too: indices follow :func:`sorted` of the names (ASCII).
* **PARAM_REQUEST_LIST.** PX4 first sends ``_HASH_CHECK`` (``param_index`` −1, i.e. 65535 in the
  uint16 field; type UINT32; the value's bits are a CRC32 over every name and 4-byte value in
  index order, :meth:`ParamServer.hash_check`), then every parameter once. A ground station that
  has the parameters cached with that hash (QGroundControl) answers PARAM_SET ``_HASH_CHECK`` and
  PX4 stops sending, if ``MAV_HASH_CHK_EN`` is 1. A new request while a transfer runs restarts it
  at index 0 without the hash.
* **Pacing.** On a serial link PX4 sends at most 3 PARAM_VALUEs per pass of its MAVLink loop, and
  only while the TX buffer has room for one more; the loop runs at most every 1.5 ms
  (``MAVLINK_MIN_INTERVAL``). :meth:`ParamServer.poll` emits at most ``burst`` (3) messages per
  call, none if the previous burst was less than ``burst_interval_s`` (1.5 ms) ago, and stops
  when ``tx_free_bytes`` (if given) is below one frame (:data:`PARAM_VALUE_FRAME_BYTES`, 37 bytes
  unsigned). A burst is 111 bytes, 1.2 ms of wire time at 921 600 baud (92 160 B/s): polled
  every 2 ms (the SITL's physics step) with the UART's free space, the whole table
  (:data:`PX4_PARAMS`, 226 parameters and the hash, 8.4 kB) arrives in 0.15 s beside a 100 Hz
  ODOMETRY stream, nothing dropped (``tests/sitl/test_sitl_params.py``).
* **PARAM_REQUEST_READ.** ``param_index`` < 0: by ``param_id`` (case-sensitive; ``_HASH_CHECK``
  gives the hash); otherwise by index. One PARAM_VALUE; an unknown name or an index out of range
  gets no answer (PX4 v1.13 only logs it; newer PX4 answers with PARAM_ERROR, v1.13 does not).
* **PARAM_SET.** Set if the name is known and ``param_type`` is the parameter's own (INT32 for an
  INT32 parameter, REAL32 for a float one: PX4 converts nothing), then one PARAM_VALUE with the
  value now held. An unknown name or a type mismatch gets no answer at all (PX4 logs an error).
  PX4 checks no range (QGroundControl does, from the metadata). One refusal is the SITL's own: a
  REAL32 value that is NaN or infinite is not stored (PX4 v1.13 would store it) and the unchanged
  value is sent back, as the MAVLink spec asks for a failed write.
* **Targeting.** Only messages with ``target_system`` equal to ours and ``target_component`` ours
  or 0 (MAV_COMP_ID_ALL) are served. ``target_system`` 0 is *not* accepted for parameters (PX4
  compares it with its own id only).
* **Bytewise encoding.** An INT32 value travels as its 4 bytes reinterpreted as the float
  ``param_value`` (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE, :data:`PROTOCOL_CAPABILITIES`),
  in PARAM_VALUE and in PARAM_SET: :func:`encode_bytewise`, :func:`decode_bytewise`. MAVProxy's
  param module and pymavlink's ``mavparm`` do the same with ``struct``.

The values the SITL's own behaviour reads come from :class:`sitl.config.Px4Config`
(:meth:`ParamServer.from_px4_config`, :data:`PX4_CONFIG_FIELDS`); a ground station that changes
one is seen in :meth:`ParamServer.take_changes`, and :meth:`ParamServer.to_px4_config` gives the
configuration the parameters now describe.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
import operator
import struct
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl.config import LinkConfig, Px4Config

logger = logging.getLogger(__name__)

__all__ = [
    "BURST",
    "BURST_INTERVAL_S",
    "HANDLED_MESSAGES",
    "HASH_CHECK_NAME",
    "PARAM_ID_LEN",
    "PARAM_VALUE_FRAME_BYTES",
    "PROTOCOL_CAPABILITIES",
    "PX4_CONFIG_FIELDS",
    "PX4_PARAMS",
    "ParamChange",
    "ParamServer",
    "ParamSpec",
    "ParamStats",
    "ParamType",
    "decode_bytewise",
    "encode_bytewise",
]

PARAM_ID_LEN = 16
"""Longest parameter name (``param_id`` is char[16], NUL-terminated only when shorter)."""

PARAM_VALUE_FRAME_BYTES = 37
"""One PARAM_VALUE frame, unsigned MAVLink 2: 10 header + 25 payload + 2 CRC bytes (a signed
frame is 13 bytes longer; give ``frame_bytes=50`` then)."""

BURST = 3
"""PARAM_VALUEs per pass of PX4's MAVLink loop on a serial (non-USB) link."""

BURST_INTERVAL_S = 0.0015
"""Shortest period of PX4's MAVLink loop (``MAVLINK_MIN_INTERVAL``, 1500 µs), s."""

HASH_CHECK_NAME = "_HASH_CHECK"
"""The pseudo-parameter carrying PX4's parameter hash."""

HANDLED_MESSAGES = frozenset({"PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"})
"""Message types :meth:`ParamServer.handle` acts on (route these to it)."""

PROTOCOL_CAPABILITIES = int(mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
"""The AUTOPILOT_VERSION capability bit that tells ground stations how values are encoded."""

_PARAM_INDEX_NONE = 0xFFFF  # PX4 puts −1 in PARAM_VALUE's uint16 param_index
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class ParamType(enum.IntEnum):
    """The MAV_PARAM_TYPE values PX4 uses (it has no other parameter types)."""

    INT32 = int(mavlink2.MAV_PARAM_TYPE_INT32)  # 6; PX4's booleans and enums too
    REAL32 = int(mavlink2.MAV_PARAM_TYPE_REAL32)  # 9


@dataclass(frozen=True, slots=True)
class ParamSpec:
    """One parameter of the table."""

    name: str
    type: ParamType
    default: int | float
    description: str
    """One line."""
    unit: str = ""
    """PX4's unit (``s``, ``m/s``, ``deg``, ``norm`` …); empty for none."""


def geometry_specs(geometry: dict[str, int | float]) -> list[ParamSpec]:
    """Table entries for a multirotor's ``CA_ROTOR*`` parameters (values as defaults)."""
    out = []
    for name, value in geometry.items():
        if name == "CA_ROTOR_COUNT":
            out.append(ParamSpec(name, ParamType.INT32, int(value), "Total number of rotors"))
        else:
            unit = "m" if name[-2:] in ("PX", "PY", "PZ") else ""
            out.append(ParamSpec(name, ParamType.REAL32, float(value), "Rotor geometry", unit))
    return out


@dataclass(frozen=True, slots=True)
class ParamChange:
    """A value a PARAM_SET changed (:meth:`ParamServer.take_changes`)."""

    name: str
    old: int | float
    new: int | float


@dataclass
class ParamStats:
    """What the server did, for the exit line and the tests."""

    list_requests: int = 0
    list_values_sent: int = 0  # PARAM_VALUEs of list transfers, the hash included
    reads: int = 0
    sets: int = 0
    sets_applied: int = 0  # accepted (the value may be the same as before)
    sets_nonfinite: int = 0  # REAL32 NaN/inf: refused, current value echoed
    type_mismatches: int = 0  # refused without an answer, as PX4
    unknown: int = 0  # unknown name or index (read or set): no answer, as PX4
    not_for_us: int = 0  # another target system or component
    hash_stops: int = 0  # PARAM_SET _HASH_CHECK that stopped a list transfer


def _float32(value: float) -> float:
    """``value`` rounded to the nearest float32; OverflowError beyond float32's range."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def encode_bytewise(value: int | float, param_type: int) -> float:
    """The float to put in ``param_value`` for ``value`` of ``param_type`` (PX4's encoding).

    INT32: the int32's 4 bytes read as a float32 (little-endian both, as on the wire). REAL32: the
    value rounded to float32. UINT32 (the hash): like INT32, unsigned.

    Raises
    ------
    ValueError
        An integer out of its type's range, or an unknown type.
    """
    try:
        if param_type == ParamType.REAL32:
            return _float32(float(value))
        if param_type == ParamType.INT32:
            raw = struct.pack("<i", operator.index(value))  # type: ignore[arg-type]
        elif param_type == mavlink2.MAV_PARAM_TYPE_UINT32:
            raw = struct.pack("<I", operator.index(value))  # type: ignore[arg-type]
        else:
            raise ValueError(f"PX4 has no parameters of MAV_PARAM_TYPE {param_type}")
    except (struct.error, OverflowError) as exc:
        raise ValueError(f"{value!r} does not fit MAV_PARAM_TYPE {param_type}") from exc
    return float(struct.unpack("<f", raw)[0])


def decode_bytewise(param_value: float, param_type: int) -> int | float:
    """The value a ``param_value`` float carries for ``param_type`` (inverse of
    :func:`encode_bytewise`).

    Note: a float32 whose bits are a *signalling* NaN (ints 0x7F800001–0x7FBFFFFF and
    −8 388 607…−4 194 305) is quietened when CPython < 3.14 turns it into a Python float, so such
    int32 values do not survive pymavlink; none of PX4's parameters take them.
    """
    if param_type == ParamType.REAL32:
        return float(param_value)
    raw = struct.pack("<f", param_value)
    if param_type == ParamType.INT32:
        return int(struct.unpack("<i", raw)[0])
    return int(struct.unpack("<I", raw)[0])


def _crc32_part(data: bytes, crc: int) -> int:
    """NuttX/PX4 ``crc32part``: the reflected CRC-32 (0xEDB88320) with no pre/post inversion."""
    return ~zlib.crc32(data, ~crc & 0xFFFFFFFF) & 0xFFFFFFFF


def _i(name: str, default: int, unit: str, description: str) -> ParamSpec:
    return ParamSpec(name, ParamType.INT32, default, description, unit)


def _f(name: str, default: float, unit: str, description: str) -> ParamSpec:
    return ParamSpec(name, ParamType.REAL32, default, description, unit)


# The table. Names, types, defaults and units are PX4 v1.13's (commander_params.c,
# mc_pos_control_params.c, navigator/*_params.c, mavlink module.yaml and mavlink_params.c,
# battery module.yaml). Where a value differs from PX4's firmware default, the comment says why:
# it is what the emulated vehicle's setup (airframe, startup script, calibration) makes it.
PX4_PARAMS: tuple[ParamSpec, ...] = (
    # -- System
    _i("SYS_AUTOSTART", 0, "", "airframe id (0: none; the Flying Platform has no PX4 airframe)"),
    _i("SYS_AUTOCONFIG", 0, "", "on boot: 0 keep, 1 reset to airframe defaults, 2 reset all"),
    _i("SYS_HITL", 0, "", "hardware-in-the-loop simulation (0 off, 1 HITL, 2 SIH)"),
    _i("SYS_MC_EST_GROUP", 2, "", "multicopter estimator (2: EKF2)"),
    _i("SYS_PARAM_VER", 1, "", "parameter version of the airframe's defaults"),
    _i("SYS_HAS_MAG", 1, "", "number of magnetometers expected"),
    _i("SYS_HAS_BARO", 1, "", "a barometer is expected"),
    _i("SYS_CTRL_ALLOC", 0, "", "dynamic control allocation (0: mixer files, as v1.13's default)"),
    # -- MAVLink
    _i("MAV_SYS_ID", 1, "", "our MAVLink system id"),
    _i("MAV_COMP_ID", 1, "", "our MAVLink component id"),
    _i("MAV_TYPE", 15, "", "HEARTBEAT vehicle type (15 tricopter, as the SITL sends; PX4: 0)"),
    _i("MAV_PROTO_VER", 2, "", "MAVLink protocol version (2: MAVLink 2 only, as the SITL speaks)"),
    _i("MAV_USEHILGPS", 0, "", "accept HIL_GPS outside HIL"),
    _i("MAV_FWDEXTSP", 1, "", "forward external setpoints to the controllers in offboard"),
    _i("MAV_HASH_CHK_EN", 1, "", "a PARAM_SET _HASH_CHECK stops a parameter list transfer"),
    _i("MAV_HB_FORW_EN", 1, "", "forward HEARTBEATs between links"),
    _i("MAV_ODOM_LP", 0, "", "send received ODOMETRY back (loopback)"),
    _i("MAV_RADIO_TOUT", 5, "s", "RADIO_STATUS timeout"),
    _i("MAV_0_CONFIG", 101, "", "serial port of MAVLink instance 0 (101: TELEM1)"),
    _i("MAV_0_MODE", 0, "", "stream set of instance 0 (0: Normal)"),
    _i("MAV_0_RATE", 1200, "B/s", "data rate of instance 0 (0: baud / 20)"),
    _i("MAV_0_FORWARD", 1, "", "instance 0 forwards messages to other links"),
    _i("MAV_1_CONFIG", 102, "", "port of instance 1 (102: TELEM2, the companion; PX4: 0)"),
    _i("MAV_1_MODE", 2, "", "stream set of instance 1 (2: Onboard)"),
    _i("MAV_1_RATE", 0, "B/s", "data rate of instance 1 (0: baud / 20; the SITL does not scale)"),
    _i("MAV_1_FORWARD", 0, "", "instance 1 forwards messages to other links"),
    _i("MAV_2_CONFIG", 0, "", "serial port of MAVLink instance 2 (0: disabled)"),
    _i("MAV_2_MODE", 0, "", "stream set of instance 2 (0: Normal)"),
    _i("MAV_2_RATE", 0, "B/s", "data rate of instance 2 (0: baud / 20)"),
    _i("MAV_2_FORWARD", 0, "", "instance 2 forwards messages to other links"),
    _i("SER_TEL1_BAUD", 57600, "", "TELEM1 baud rate"),
    _i("SER_TEL2_BAUD", 921600, "", "TELEM2 baud rate (the companion link, [link] baud)"),
    # -- Commander: arming, disarming, failsafes
    _i("COM_ARM_WO_GPS", 1, "", "allow arming without a GPS fix"),
    _f("COM_DISARM_LAND", 2.0, "s", "disarm this long after landing (<= 0: never)"),
    _f("COM_DISARM_PRFLT", 10.0, "s", "disarm if not taken off this long after arming (<0: never)"),
    _i("COM_ARM_SWISBTN", 0, "", "the arm switch is a momentary button"),
    _i("COM_ARM_MIS_REQ", 0, "", "require a valid mission to arm"),
    _i("COM_ARM_CHK_ESCS", 0, "", "check ESC telemetry before arming"),
    _i("COM_ARM_SDCARD", 1, "", "SD card check (0 off, 1 warn, 2 required)"),
    _i("COM_ARM_AUTH_REQ", 0, "", "require arm authorization"),
    _i("COM_ARM_MAG_ANG", 45, "deg", "largest magnetometer disagreement allowing arming"),
    _i("COM_ARM_MAG_STR", 1, "", "deny arming on a magnetic disturbance"),
    _f("COM_ARM_EKF_POS", 0.5, "", "largest EKF position test ratio allowing arming"),
    _f("COM_ARM_EKF_VEL", 0.5, "", "largest EKF velocity test ratio allowing arming"),
    _f("COM_ARM_EKF_HGT", 1.0, "", "largest EKF height test ratio allowing arming"),
    _f("COM_ARM_EKF_YAW", 0.5, "", "largest EKF yaw test ratio allowing arming"),
    _f("COM_ARM_IMU_ACC", 0.7, "m/s^2", "largest accelerometer disagreement allowing arming"),
    _f("COM_ARM_IMU_GYR", 0.25, "rad/s", "largest gyro disagreement allowing arming"),
    _i("COM_REARM_GRACE", 1, "", "re-arm within 5 s of disarming without preflight checks"),
    _i("COM_PREARM_MODE", 0, "", "prearmed state (0 off, 1 safety button, 2 always)"),
    _i("COM_MOT_TEST_EN", 1, "", "allow MAV_CMD_DO_MOTOR_TEST"),
    _f("COM_KILL_DISARM", 5.0, "s", "disarm this long after the kill switch"),
    _f("COM_CPU_MAX", 90.0, "%", "largest CPU load allowing arming (< 0: no check)"),
    _i("COM_POWER_COUNT", 1, "", "power modules expected"),
    _f("COM_LKDOWN_TKO", 3.0, "s", "failure detector may lock down this long after takeoff"),
    _f("COM_OF_LOSS_T", 1.0, "s", "offboard setpoints missing this long: offboard lost"),
    _i("COM_OBL_ACT", 0, "", "offboard lost, no RC: 0 Land, 1 Hold, 2 Return, 3 Terminate"),
    _i("COM_OBL_RC_ACT", 0, "", "offboard lost with RC: 0 Position, 1 Altitude, 2 Manual, 4 Land"),
    _f("COM_OBC_LOSS_T", 5.0, "s", "onboard computer heartbeat missing this long: warn"),
    _i("COM_DL_LOSS_T", 10, "s", "GCS heartbeat missing this long: data link lost"),
    _i("COM_HLDL_LOSS_T", 120, "s", "high-latency link missing this long: lost"),
    _i("COM_HLDL_REG_T", 0, "s", "high-latency link back this long: regained"),
    _f("COM_RC_LOSS_T", 0.5, "s", "RC missing this long: RC lost"),
    _f("COM_RCL_ACT_T", 15.0, "s", "wait between RC loss and its failsafe action"),
    _i("COM_RCL_EXCEPT", 0, "", "modes without the RC loss failsafe (bits: Mission, Hold, Offb.)"),
    _i("COM_RC_IN_MODE", 0, "", "manual control source (0: RC transmitter)"),
    _i("COM_RC_ARM_HYST", 1000, "ms", "stick arming gesture duration"),
    _i("COM_RC_OVERRIDE", 1, "", "sticks take over (bit 0 auto modes, bit 1 offboard)"),
    _f("COM_RC_STICK_OV", 30.0, "%", "stick deflection that counts as an override"),
    _i("COM_LOW_BAT_ACT", 0, "", "critical battery action (0 Warn, 2 Land, 3 Return then Land)"),
    _f("COM_HOME_H_T", 5.0, "m", "horizontal accuracy needed to set home"),
    _f("COM_HOME_V_T", 10.0, "m", "vertical accuracy needed to set home"),
    _i("COM_HOME_IN_AIR", 0, "", "allow setting home in the air"),
    _i("COM_POSCTL_NAVL", 0, "", "position loss: 0 Altitude/Manual, 1 Land/Terminate"),
    _i("COM_POS_FS_DELAY", 1, "s", "position checks failing this long: position lost"),
    _f("COM_POS_FS_EPH", 5.0, "m", "horizontal position error that counts as lost"),
    _f("COM_POS_FS_EPV", 10.0, "m", "vertical position error that counts as lost"),
    _f("COM_VEL_FS_EVH", 1.0, "m/s", "horizontal velocity error that counts as lost"),
    _i("COM_TAKEOFF_ACT", 0, "", "after takeoff: 0 Hold, 1 Mission"),
    _i("COM_OBS_AVOID", 0, "", "obstacle avoidance"),
    _i("COM_FLT_PROFILE", 0, "", "user flight profile (information for ground stations)"),
    _i("COM_FLTMODE1", -1, "", "flight mode of RC switch slot 1 (-1: unassigned)"),
    _i("COM_FLTMODE2", -1, "", "flight mode of RC switch slot 2 (-1: unassigned)"),
    _i("COM_FLTMODE3", -1, "", "flight mode of RC switch slot 3 (-1: unassigned)"),
    _i("COM_FLTMODE4", -1, "", "flight mode of RC switch slot 4 (-1: unassigned)"),
    _i("COM_FLTMODE5", -1, "", "flight mode of RC switch slot 5 (-1: unassigned)"),
    _i("COM_FLTMODE6", -1, "", "flight mode of RC switch slot 6 (-1: unassigned)"),
    # -- Navigator: failsafe actions, mission, geofence, return
    _i("NAV_DLL_ACT", 0, "", "data link lost: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate"),
    _i("NAV_RCL_ACT", 2, "", "RC lost: 0 off, 1 Hold, 2 Return, 3 Land, 5 Terminate"),
    _f("NAV_ACC_RAD", 10.0, "m", "waypoint acceptance radius"),
    _f("NAV_LOITER_RAD", 80.0, "m", "loiter radius (fixed wing)"),
    _f("NAV_MC_ALT_RAD", 0.8, "m", "waypoint altitude acceptance (multicopter)"),
    _f("MIS_TAKEOFF_ALT", 2.5, "m", "takeoff altitude above home"),
    _i("MIS_TAKEOFF_REQ", 0, "", "a mission must start with a takeoff"),
    _f("MIS_DIST_1WP", 900.0, "m", "largest distance from home to the first waypoint"),
    _f("MIS_YAW_TMT", -1.0, "s", "yaw timeout at a waypoint (< 0: none)"),
    _f("MIS_YAW_ERR", 12.0, "deg", "yaw error accepted at a waypoint"),
    _i("GF_ACTION", 2, "", "geofence breach: 0 none, 1 Warn, 2 Hold, 3 Return, 4 Term., 5 Land"),
    _i("GF_ALTMODE", 0, "", "geofence altitude source (0 estimator, 1 barometer)"),
    _i("GF_SOURCE", 0, "", "geofence position source (0 estimator, 1 GPS)"),
    _i("GF_COUNT", -1, "", "breaches confirmed after this many samples (-1: default)"),
    _f("GF_MAX_HOR_DIST", 0.0, "m", "largest horizontal distance from home (0: no limit)"),
    _f("GF_MAX_VER_DIST", 0.0, "m", "largest height above home (0: no limit)"),
    _f("RTL_RETURN_ALT", 60.0, "m", "return altitude above home"),
    _f("RTL_DESCEND_ALT", 30.0, "m", "loiter altitude above home before landing"),
    _f("RTL_LAND_DELAY", 0.0, "s", "wait at RTL_DESCEND_ALT before landing (-1: never land)"),
    _i("RTL_TYPE", 0, "", "return destination (0: home or the closest safe point)"),
    _i("RTL_CONE_ANG", 45, "deg", "half-angle of the cone that lowers the return altitude"),
    # -- Multicopter position control
    _f("MPC_XY_VEL_MAX", 12.0, "m/s", "largest horizontal velocity"),
    _f("MPC_XY_CRUISE", 5.0, "m/s", "horizontal velocity in missions"),
    _f("MPC_VEL_MANUAL", 10.0, "m/s", "largest horizontal velocity in Position mode"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, "m/s", "largest climb rate (manual modes and offboard)"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, "m/s", "largest descent rate (manual modes and offboard)"),
    _f("MPC_Z_V_AUTO_UP", 3.0, "m/s", "climb rate in auto modes"),
    _f("MPC_Z_V_AUTO_DN", 1.5, "m/s", "descent rate in auto modes"),
    _f("MPC_LAND_SPEED", 0.7, "m/s", "landing descent rate (AUTO_LAND, failsafe landing)"),
    _f("MPC_LAND_ALT1", 10.0, "m", "below this height the descent slows down"),
    _f("MPC_LAND_ALT2", 5.0, "m", "below this height the descent is MPC_LAND_SPEED"),
    _f("MPC_TKO_SPEED", 1.5, "m/s", "takeoff climb rate"),
    _f("MPC_TKO_RAMP_T", 3.0, "s", "takeoff thrust ramp time"),
    _f("MPC_TILTMAX_AIR", 45.0, "deg", "largest tilt in flight"),
    _f("MPC_TILTMAX_LND", 12.0, "deg", "largest tilt while landing"),
    _f("MPC_MAN_TILT_MAX", 35.0, "deg", "largest tilt in manual and Altitude mode"),
    _f("MPC_MAN_Y_MAX", 150.0, "deg/s", "largest manual yaw rate"),
    _f("MPC_THR_HOVER", 0.5, "norm", "hover thrust"),
    _f("MPC_THR_MIN", 0.12, "norm", "least collective thrust in auto modes"),
    _f("MPC_THR_MAX", 1.0, "norm", "largest collective thrust in auto modes"),
    _i("MPC_USE_HTE", 1, "", "use the hover thrust estimate instead of MPC_THR_HOVER"),
    _i("MPC_POS_MODE", 4, "", "Position mode input shaping (4: acceleration based)"),
    _f("MPC_ACC_HOR", 3.0, "m/s^2", "horizontal acceleration in auto modes"),
    _f("MPC_ACC_HOR_MAX", 5.0, "m/s^2", "largest horizontal acceleration"),
    _f("MPC_ACC_UP_MAX", 4.0, "m/s^2", "largest upward acceleration"),
    _f("MPC_ACC_DOWN_MAX", 3.0, "m/s^2", "largest downward acceleration"),
    _f("MPC_JERK_AUTO", 4.0, "m/s^3", "jerk limit in auto modes"),
    _f("MPC_JERK_MAX", 8.0, "m/s^3", "largest jerk"),
    _f("MPC_XY_P", 0.95, "", "horizontal position gain"),
    _f("MPC_Z_P", 1.0, "", "vertical position gain"),
    _f("MPC_XY_VEL_P_ACC", 1.8, "", "horizontal velocity P gain, m/s^2 per m/s"),
    _f("MPC_XY_VEL_I_ACC", 0.4, "", "horizontal velocity I gain, m/s^2 per m"),
    _f("MPC_XY_VEL_D_ACC", 0.2, "", "horizontal velocity D gain, m/s^2 per m/s^2"),
    _f("MPC_Z_VEL_P_ACC", 4.0, "", "vertical velocity P gain, m/s^2 per m/s"),
    _f("MPC_Z_VEL_I_ACC", 2.0, "", "vertical velocity I gain, m/s^2 per m"),
    _f("MPC_Z_VEL_D_ACC", 0.0, "", "vertical velocity D gain, m/s^2 per m/s^2"),
    _f("MPC_XY_ERR_MAX", 2.0, "m", "trajectory waits when the horizontal error exceeds this"),
    _f("MPC_HOLD_MAX_XY", 0.8, "m/s", "largest horizontal speed at which position is held"),
    _f("MPC_HOLD_MAX_Z", 0.6, "m/s", "largest vertical speed at which altitude is held"),
    # -- Multicopter attitude and rate control (PX4's; the SITL's own hold is an LQR)
    _f("MC_ROLL_P", 6.5, "", "roll angle gain, 1/s"),
    _f("MC_PITCH_P", 6.5, "", "pitch angle gain, 1/s"),
    _f("MC_YAW_P", 2.8, "", "yaw angle gain, 1/s"),
    _f("MC_YAW_WEIGHT", 0.4, "", "yaw weight against roll and pitch"),
    _f("MC_ROLLRATE_P", 0.15, "", "roll rate P gain"),
    _f("MC_ROLLRATE_I", 0.2, "", "roll rate I gain"),
    _f("MC_ROLLRATE_D", 0.003, "", "roll rate D gain"),
    _f("MC_PITCHRATE_P", 0.15, "", "pitch rate P gain"),
    _f("MC_PITCHRATE_I", 0.2, "", "pitch rate I gain"),
    _f("MC_PITCHRATE_D", 0.003, "", "pitch rate D gain"),
    _f("MC_YAWRATE_P", 0.2, "", "yaw rate P gain"),
    _f("MC_YAWRATE_I", 0.1, "", "yaw rate I gain"),
    _f("MC_YAWRATE_D", 0.0, "", "yaw rate D gain"),
    _f("MC_ROLLRATE_MAX", 220.0, "deg/s", "largest roll rate"),
    _f("MC_PITCHRATE_MAX", 220.0, "deg/s", "largest pitch rate"),
    _f("MC_YAWRATE_MAX", 200.0, "deg/s", "largest yaw rate"),
    _i("MC_AIRMODE", 0, "", "airmode (0 off, 1 roll/pitch, 2 roll/pitch/yaw)"),
    # -- Land detector
    _f("LNDMC_Z_VEL_MAX", 0.5, "m/s", "largest vertical speed when landed"),
    _f("LNDMC_XY_VEL_MAX", 1.5, "m/s", "largest horizontal speed when landed"),
    _f("LNDMC_ROT_MAX", 20.0, "deg/s", "largest rotation rate when landed"),
    _f("LNDMC_ALT_MAX", -1.0, "m", "highest flight altitude (< 0: no limit)"),
    # -- Estimator (set up for motion capture, as the SITL's estimate is)
    _i("EKF2_AID_MASK", 24, "", "EKF2 aiding (24: vision position and yaw; PX4: 1, GPS)"),
    _i("EKF2_HGT_MODE", 3, "", "EKF2 height source (3: vision; PX4: 0, barometer)"),
    # -- Sensors and calibration (the device ids PX4's simulated sensors report)
    _i("CAL_ACC0_ID", 1310988, "", "device id of the calibrated accelerometer 0 (0: none)"),
    _i("CAL_GYRO0_ID", 1310988, "", "device id of the calibrated gyro 0 (0: none)"),
    _i("CAL_MAG0_ID", 197388, "", "device id of the calibrated magnetometer 0 (0: none)"),
    _i("CAL_MAG0_ROT", -1, "", "rotation of magnetometer 0 (-1: internal, board rotation)"),
    _i("CAL_MAG1_ID", 0, "", "device id of the calibrated magnetometer 1 (0: none)"),
    _i("CAL_MAG1_ROT", -1, "", "rotation of magnetometer 1 (-1: internal)"),
    _i("CAL_MAG2_ID", 0, "", "device id of the calibrated magnetometer 2 (0: none)"),
    _i("CAL_MAG2_ROT", -1, "", "rotation of magnetometer 2 (-1: internal)"),
    _i("CAL_MAG3_ID", 0, "", "device id of the calibrated magnetometer 3 (0: none)"),
    _i("CAL_MAG3_ROT", -1, "", "rotation of magnetometer 3 (-1: internal)"),
    _i("SENS_BOARD_ROT", 0, "", "autopilot board rotation (0: none)"),
    _f("SENS_BOARD_X_OFF", 0.0, "deg", "board roll trim"),
    _f("SENS_BOARD_Y_OFF", 0.0, "deg", "board pitch trim"),
    _f("SENS_BOARD_Z_OFF", 0.0, "deg", "board yaw trim"),
    _f("SENS_DPRES_OFF", 0.0, "Pa", "differential pressure offset"),
    _i("TRIG_MODE", 0, "", "camera trigger mode (0: off)"),
    _i("UAVCAN_ENABLE", 0, "", "PX4's own UAVCAN (0: off; the SITL's DroneCAN is the companion's)"),
    # -- Battery
    _i("BAT1_N_CELLS", 4, "", "cells in series (4S, as PX4's SITL startup sets; PX4: 0)"),
    _f("BAT1_V_CHARGED", 4.05, "V", "full cell voltage"),
    _f("BAT1_V_EMPTY", 3.5, "V", "empty cell voltage"),
    _f("BAT1_V_LOAD_DROP", 0.3, "V", "cell voltage drop at full throttle"),
    _f("BAT1_R_INTERNAL", -1.0, "Ohm", "cell internal resistance (< 0: use BAT1_V_LOAD_DROP)"),
    _f("BAT1_CAPACITY", -1.0, "mAh", "battery capacity (< 0: unknown)"),
    _i("BAT1_SOURCE", 0, "", "battery data source (0 power module, 1 MAVLink, 2 ESCs)"),
    _f("BAT_LOW_THR", 0.15, "norm", "low battery level"),
    _f("BAT_CRIT_THR", 0.07, "norm", "critical battery level"),
    _f("BAT_EMERGEN_THR", 0.05, "norm", "emergency battery level"),
    # -- Outputs (v1.13 mixer outputs; the SITL's ACTUATOR_OUTPUT_STATUS uses these)
    _i("PWM_MAIN_MIN", 1000, "us", "PWM of the lowest output"),
    _i("PWM_MAIN_MAX", 2000, "us", "PWM of the highest output"),
    _i("PWM_MAIN_DISARM", 900, "us", "PWM when disarmed"),
    _i("PWM_MAIN_RATE", 400, "Hz", "PWM update rate"),
    # -- RC (no RC on the emulated vehicle: nothing mapped, PX4's defaults)
    _i("RC_MAP_ROLL", 0, "", "RC channel of roll (0: none)"),
    _i("RC_MAP_PITCH", 0, "", "RC channel of pitch (0: none)"),
    _i("RC_MAP_YAW", 0, "", "RC channel of yaw (0: none)"),
    _i("RC_MAP_THROTTLE", 0, "", "RC channel of throttle (0: none)"),
    _i("RC_MAP_FLTMODE", 0, "", "RC channel of the flight mode switch (0: none)"),
    _i("RC_MAP_KILL_SW", 0, "", "RC channel of the kill switch (0: none)"),
    _i("RC_MAP_ARM_SW", 0, "", "RC channel of the arm switch (0: none)"),
    _i("RC_MAP_OFFB_SW", 0, "", "RC channel of the offboard switch (0: none)"),
    _i("RC_MAP_RETURN_SW", 0, "", "RC channel of the return switch (0: none)"),
    _i("RC_FAILS_THR", 0, "us", "PWM below which a channel means RC failsafe (0: off)"),
    _f("RC1_MIN", 1000.0, "us", "RC channel 1 minimum"),
    _f("RC1_TRIM", 1500.0, "us", "RC channel 1 centre"),
    _f("RC1_MAX", 2000.0, "us", "RC channel 1 maximum"),
    _f("RC1_REV", 1.0, "", "RC channel 1 direction (-1 reversed)"),
    _f("RC2_MIN", 1000.0, "us", "RC channel 2 minimum"),
    _f("RC2_TRIM", 1500.0, "us", "RC channel 2 centre"),
    _f("RC2_MAX", 2000.0, "us", "RC channel 2 maximum"),
    _f("RC2_REV", 1.0, "", "RC channel 2 direction (-1 reversed)"),
    _f("RC3_MIN", 1000.0, "us", "RC channel 3 minimum"),
    _f("RC3_TRIM", 1500.0, "us", "RC channel 3 centre"),
    _f("RC3_MAX", 2000.0, "us", "RC channel 3 maximum"),
    _f("RC3_REV", 1.0, "", "RC channel 3 direction (-1 reversed)"),
    _f("RC4_MIN", 1000.0, "us", "RC channel 4 minimum"),
    _f("RC4_TRIM", 1500.0, "us", "RC channel 4 centre"),
    _f("RC4_MAX", 2000.0, "us", "RC channel 4 maximum"),
    _f("RC4_REV", 1.0, "", "RC channel 4 direction (-1 reversed)"),
)
"""PX4 v1.13-like parameters (in source order; the server sorts them by name)."""

PX4_CONFIG_FIELDS: dict[str, str] = {
    "com_of_loss_t_s": "COM_OF_LOSS_T",  # s
    "disarm_after_land_s": "COM_DISARM_LAND",  # s
    "land_descent_m_s": "MPC_LAND_SPEED",  # m/s
    "takeoff_alt_m": "MIS_TAKEOFF_ALT",  # m
    "takeoff_speed_m_s": "MPC_TKO_SPEED",  # m/s
    "xy_cruise_m_s": "MPC_XY_CRUISE",  # m/s
    "z_vel_max_up_m_s": "MPC_Z_VEL_MAX_UP",  # m/s
    "z_vel_max_dn_m_s": "MPC_Z_VEL_MAX_DN",  # m/s
}
""":class:`~sitl.config.Px4Config` field → the REAL32 PX4 parameter holding it (same units).

Fields without a parameter: ``offboard_min_stream_s`` and ``offboard_min_rate_hz`` (PX4's
commander hard-codes the offboard signal rules), ``stream_rates_hz`` (PX4 sets stream rates with
``mavlink stream`` in its startup script and scales them to ``MAV_x_RATE``, not with parameters)
and ``origin_*`` (PX4's SITL takes its home from the environment, ``PX4_HOME_LAT`` …).
``[link] baud`` is ``SER_TEL2_BAUD`` (:meth:`ParamServer.from_px4_config`)."""


class ParamServer:
    """A PX4 parameter table behind the MAVLink parameter protocol (module docstring).

    Parameters
    ----------
    specs : iterable of ParamSpec
        The table (default :data:`PX4_PARAMS`); indices are the names' sorted order.
    system_id, component_id : int
        Our MAVLink identity: the targets served, and ``MAV_SYS_ID`` / ``MAV_COMP_ID`` if the
        table has them.
    overrides : mapping, optional
        ``name -> value`` replacing defaults (checked as :meth:`set` checks).
    burst : int
        Largest number of list PARAM_VALUEs per :meth:`poll`.
    burst_interval_s : float
        Least time between two bursts, s.
    frame_bytes : int
        Size of one PARAM_VALUE frame on the wire, for the ``tx_free_bytes`` check, bytes.

    Raises
    ------
    ValueError
        A duplicate, empty, non-ASCII or longer than 16 characters name, a default of the wrong
        type, an unknown override, or an override of the identity that disagrees with it.
    """

    def __init__(
        self,
        specs: Iterable[ParamSpec] = PX4_PARAMS,
        *,
        system_id: int = 1,
        component_id: int = 1,
        overrides: Mapping[str, int | float] | None = None,
        burst: int = BURST,
        burst_interval_s: float = BURST_INTERVAL_S,
        frame_bytes: int = PARAM_VALUE_FRAME_BYTES,
    ) -> None:
        if burst < 1 or not burst_interval_s >= 0.0 or frame_bytes < 1:
            raise ValueError("burst >= 1, burst_interval_s >= 0 and frame_bytes >= 1 are needed")
        ordered = sorted(specs, key=lambda s: s.name)
        names = [s.name for s in ordered]
        for spec in ordered:
            _check_spec(spec)
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"duplicate parameter names: {', '.join(dup)}")
        if len(ordered) >= _PARAM_INDEX_NONE:
            raise ValueError(f"{len(ordered)} parameters: param_count is 16 bits")
        self.system_id = system_id
        self.component_id = component_id
        self.stats = ParamStats()
        self._specs = tuple(ordered)
        self._names = tuple(names)
        self._index = {name: i for i, name in enumerate(names)}
        self._ids = [name.encode("ascii") for name in names]
        self._values: list[int | float] = []
        self._wire: list[float] = []  # param_value floats, kept in step with _values
        for spec in ordered:
            value = _coerce(spec, spec.default)
            self._values.append(value)
            self._wire.append(encode_bytewise(value, spec.type))
        self._hash: int | None = None
        self._changes: list[ParamChange] = []
        self._burst = burst
        self._burst_interval_s = burst_interval_s
        self._frame_bytes = frame_bytes
        self._list_next: int | None = None  # None idle, -1 hash next, else the next index
        self._next_burst_s = -math.inf
        identity = {"MAV_SYS_ID": system_id, "MAV_COMP_ID": component_id}
        for name, value in identity.items():
            if name in self._index:
                self.set(name, value)
        for name, value in (overrides or {}).items():
            if name in identity and value != identity[name]:
                raise ValueError(f"{name} = {value} disagrees with the identity {identity[name]}")
            self.set(name, value)

    @classmethod
    def from_px4_config(
        cls,
        px4: Px4Config,
        *,
        link: LinkConfig | None = None,
        system_id: int = 1,
        component_id: int = 1,
        specs: Iterable[ParamSpec] = PX4_PARAMS,
        burst: int = BURST,
        burst_interval_s: float = BURST_INTERVAL_S,
        frame_bytes: int = PARAM_VALUE_FRAME_BYTES,
        geometry: dict[str, int | float] | None = None,
    ) -> ParamServer:
        """A server whose parameters say what the emulation does (:data:`PX4_CONFIG_FIELDS`;
        ``link.baud`` → ``SER_TEL2_BAUD``); everything else keeps the table's defaults.

        ``geometry``: a multirotor's ``CA_ROTOR_COUNT`` and ``CA_ROTORi_*`` (the model's
        ``px4_geometry_params()``), added as PX4 ≥ 1.14 declares them (the count INT32, the
        rest REAL32), so that a companion can check them against its own configuration."""
        if geometry:
            specs = (*specs, *geometry_specs(geometry))
        overrides: dict[str, int | float] = {
            param: float(getattr(px4, field)) for field, param in PX4_CONFIG_FIELDS.items()
        }
        if link is not None:
            overrides["SER_TEL2_BAUD"] = link.baud
        return cls(
            specs,
            system_id=system_id,
            component_id=component_id,
            overrides={**overrides, **(geometry or {})},
            burst=burst,
            burst_interval_s=burst_interval_s,
            frame_bytes=frame_bytes,
        )

    def to_px4_config(self, base: Px4Config) -> Px4Config:
        """``base`` with the :data:`PX4_CONFIG_FIELDS` fields read from the parameters (float32
        values, unchecked: PX4 checks no range either)."""
        changes: dict[str, Any] = {
            field: self.get_float(param) for field, param in PX4_CONFIG_FIELDS.items()
        }
        return dataclasses.replace(base, **changes)

    # ------------------------------------------------------------------ the table
    @property
    def names(self) -> tuple[str, ...]:
        """Parameter names in index order."""
        return self._names

    @property
    def count(self) -> int:
        """Number of parameters (PARAM_VALUE.param_count)."""
        return len(self._names)

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def index_of(self, name: str) -> int:
        """``param_index`` of ``name``; KeyError if unknown."""
        return self._index[self._known(name)]

    def spec(self, name: str) -> ParamSpec:
        """The table entry of ``name``; KeyError if unknown."""
        return self._specs[self.index_of(name)]

    def get(self, name: str) -> int | float:
        """Current value (int for INT32, float32-exact float for REAL32)."""
        return self._values[self.index_of(name)]

    def get_float(self, name: str) -> float:
        """Current value of a REAL32 parameter; TypeError for an INT32 one."""
        i = self.index_of(name)
        if self._specs[i].type is not ParamType.REAL32:
            raise TypeError(f"{name} is INT32: use get_int")
        return float(self._values[i])

    def get_int(self, name: str) -> int:
        """Current value of an INT32 parameter; TypeError for a REAL32 one."""
        i = self.index_of(name)
        if self._specs[i].type is not ParamType.INT32:
            raise TypeError(f"{name} is REAL32: use get_float")
        return int(self._values[i])

    def set(self, name: str, value: int | float) -> None:
        """Set a value locally (the emulator's own change; not in :meth:`take_changes`).

        Raises
        ------
        KeyError
            Unknown name.
        ValueError
            INT32: not an integer or out of int32's range; REAL32: not finite or beyond float32.
        """
        i = self.index_of(name)
        self._store(i, _coerce(self._specs[i], value), record=False)

    def take_changes(self) -> list[ParamChange]:
        """Values changed by PARAM_SET since the last call, in order (unchanged sets omitted)."""
        out, self._changes = self._changes, []
        return out

    def hash_check(self) -> int:
        """PX4's parameter hash: CRC32 (PX4's ``crc32part``) over each name's bytes and its
        value's 4 little-endian bytes, in index order. A ground station with a cache computes the
        same over its cache to decide whether to skip the download."""
        if self._hash is None:
            crc = 0
            for name_bytes, spec, value in zip(self._ids, self._specs, self._values, strict=True):
                fmt = "<i" if spec.type is ParamType.INT32 else "<f"
                crc = _crc32_part(name_bytes, crc)
                crc = _crc32_part(struct.pack(fmt, value), crc)
            self._hash = crc
        return self._hash

    def value_message(self, name: str) -> mavlink2.MAVLink_param_value_message:
        """The PARAM_VALUE of ``name`` now (e.g. to announce a local :meth:`set`)."""
        return self._value_message(self.index_of(name))

    # ------------------------------------------------------------------ the protocol
    @property
    def listing(self) -> bool:
        """True while a PARAM_REQUEST_LIST transfer is not finished."""
        return self._list_next is not None

    def handle(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        """Act on one received message; returns the PARAM_VALUEs to send now (read and set
        answers). A list request only starts the transfer: :meth:`poll` sends it. Messages not in
        :data:`HANDLED_MESSAGES` are ignored (empty list)."""
        kind = msg.get_type()
        if kind not in HANDLED_MESSAGES:
            return []
        if msg.target_system != self.system_id or msg.target_component not in (
            0,
            self.component_id,
        ):
            self.stats.not_for_us += 1
            return []
        if kind == "PARAM_REQUEST_LIST":
            self._start_list()
            return []
        if kind == "PARAM_REQUEST_READ":
            return self._on_read(msg)
        return self._on_set(msg)

    def poll(
        self, now_s: float, *, tx_free_bytes: int | None = None
    ) -> list[mavlink2.MAVLink_message]:
        """The next PARAM_VALUEs of a list transfer at time ``now_s`` (s, any monotonic clock).

        At most ``burst`` messages; none if the last burst was less than ``burst_interval_s``
        ago; no more than fit in ``tx_free_bytes`` (``frame_bytes`` each) when it is given. A call
        that sends nothing does not delay the next one.
        """
        if self._list_next is None or now_s < self._next_burst_s:
            return []
        out: list[mavlink2.MAVLink_message] = []
        free = tx_free_bytes
        while len(out) < self._burst and self._list_next is not None:
            if free is not None:
                if free < self._frame_bytes:
                    break
                free -= self._frame_bytes
            if self._list_next < 0:
                out.append(self._hash_message())
                self._list_next = 0
            else:
                out.append(self._value_message(self._list_next))
                self._list_next += 1
            if self._list_next >= len(self._names):
                self._list_next = None
        if out:
            self._next_burst_s = now_s + self._burst_interval_s
            self.stats.list_values_sent += len(out)
        return out

    # ------------------------------------------------------------------ internals
    def _known(self, name: str) -> str:
        if name not in self._index:
            raise KeyError(f"no parameter {name!r}")
        return name

    def _value_message(self, i: int) -> mavlink2.MAVLink_param_value_message:
        return mavlink2.MAVLink_param_value_message(
            self._ids[i], self._wire[i], int(self._specs[i].type), len(self._names), i
        )

    def _hash_message(self) -> mavlink2.MAVLink_param_value_message:
        return mavlink2.MAVLink_param_value_message(
            HASH_CHECK_NAME.encode("ascii"),
            encode_bytewise(self.hash_check(), mavlink2.MAV_PARAM_TYPE_UINT32),
            int(mavlink2.MAV_PARAM_TYPE_UINT32),
            len(self._names),
            _PARAM_INDEX_NONE,
        )

    def _store(self, i: int, value: int | float, *, record: bool) -> None:
        old = self._values[i]
        if value == old:
            return
        self._values[i] = value
        self._wire[i] = encode_bytewise(value, self._specs[i].type)
        self._hash = None
        if record:
            self._changes.append(ParamChange(self._names[i], old, value))

    def _start_list(self) -> None:
        self.stats.list_requests += 1
        self._list_next = -1 if self._list_next is None else 0  # a restart skips the hash
        logger.debug("parameter list requested (%d parameters)", len(self._names))

    def _on_read(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        self.stats.reads += 1
        if msg.param_index < 0:
            if msg.param_id == HASH_CHECK_NAME:
                return [self._hash_message()]
            i = self._index.get(msg.param_id)
        else:
            i = msg.param_index if msg.param_index < len(self._names) else None
        if i is None:
            self.stats.unknown += 1
            logger.debug("PARAM_REQUEST_READ %r / %d: unknown", msg.param_id, msg.param_index)
            return []
        return [self._value_message(i)]

    def _on_set(self, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        self.stats.sets += 1
        name = msg.param_id
        if name == HASH_CHECK_NAME:  # "stop sending", whatever the value
            if self._index.get("MAV_HASH_CHK_EN") is None or self.get_int("MAV_HASH_CHK_EN"):
                if self._list_next is not None:
                    self.stats.hash_stops += 1
                self._list_next = None
            return []
        i = self._index.get(name)
        if i is None:
            self.stats.unknown += 1
            logger.warning("PARAM_SET %r: unknown parameter", name)
            return []
        spec = self._specs[i]
        if msg.param_type != spec.type:
            self.stats.type_mismatches += 1
            logger.warning(
                "PARAM_SET %s: type %d, the parameter is %s", name, msg.param_type, spec.type.name
            )
            return []
        value = decode_bytewise(msg.param_value, spec.type)
        if isinstance(value, float) and not math.isfinite(value):
            self.stats.sets_nonfinite += 1
            logger.warning("PARAM_SET %s = %r refused: not finite", name, value)
            return [self._value_message(i)]
        self.stats.sets_applied += 1
        if value != self._values[i]:
            logger.info("parameter %s: %r -> %r", name, self._values[i], value)
        self._store(i, value, record=True)
        return [self._value_message(i)]


def _check_spec(spec: ParamSpec) -> None:
    name = spec.name
    if not name or len(name) > PARAM_ID_LEN or not (name.isascii() and name.isprintable()):
        raise ValueError(f"parameter name {name!r}: 1 to 16 printable ASCII characters")
    if not isinstance(spec.type, ParamType):
        raise ValueError(f"{name}: type must be a ParamType, got {spec.type!r}")
    _coerce(spec, spec.default)


def _coerce(spec: ParamSpec, value: int | float) -> int | float:
    """``value`` as the parameter stores it; ValueError if it cannot be."""
    if spec.type is ParamType.INT32:
        if isinstance(value, float):
            if not value.is_integer():
                raise ValueError(f"{spec.name} is INT32: {value!r} is not an integer")
            value = int(value)
        try:
            number = operator.index(value)
        except TypeError as exc:
            raise ValueError(f"{spec.name} is INT32: {value!r} is not an integer") from exc
        if not _INT32_MIN <= number <= _INT32_MAX:
            raise ValueError(f"{spec.name} is INT32: {number} is out of range")
        return number
    real = float(value)
    if not math.isfinite(real):
        raise ValueError(f"{spec.name}: {real!r} is not finite")
    try:
        return _float32(real)
    except OverflowError as exc:
        raise ValueError(f"{spec.name}: {real!r} is beyond float32's range") from exc
