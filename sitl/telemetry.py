"""MAVLink messages the emulated PX4 streams, built from its state estimate and its own state.

Field conventions follow PX4 v1.13's streams: ODOMETRY has ``frame_id`` MAV_FRAME_LOCAL_NED and
``child_frame_id`` MAV_FRAME_BODY_FRD, so its linear velocity is in body FRD (PX4 rotates it);
LOCAL_POSITION_NED carries the NED velocity. Timestamps are sim time since boot; SYSTEM_TIME's
Unix time is :data:`SITL_EPOCH_UNIX_US` plus sim time, so a lockstep run sends the same bytes
every time. ACTUATOR_OUTPUT_STATUS reports the outputs PX4 commands in PWM µs (fans 1000–2000,
900 when disarmed; flaps 1000–2000 centred on 1500), actuator[0..2] = fans 1..3, [3..8] = flaps
in the order of mpc.models.actuator_controls group 1. Global positions (GLOBAL_POSITION_INT,
HOME_POSITION, VFR_HUD's altitude) come from the local ones through the configured origin
(:class:`sitl.hold.GeoOrigin`). Integer fields are clamped to their wire types, so no state —
however far a client sent the vehicle — can make a message fail to pack.

The battery (:class:`BatteryModel`) is a 12S 10 Ah LiPo drained by the fans' power
(momentum theory, P ∝ T^1.5, 870 W a fan at hover thrust) plus 0.5 A of avionics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from sitl.config import SensorConfig
from sitl.geometry import rotation_ned_from_frd
from sitl.hold import GeoOrigin
from sitl.modes import FlightMode, heartbeat_base_mode
from sitl.sensors import StateEstimate

PWM_DISARMED_US = 900.0
PWM_MIN_US = 1000.0
PWM_MAX_US = 2000.0

SITL_EPOCH_UNIX_US = 1_704_067_200_000_000
"""SYSTEM_TIME.time_unix_usec at sim time 0: 2024-01-01T00:00:00Z (fixed, for repeatable runs)."""

PX4_VERSION = (1, 13, 3)
"""The PX4 release the SITL answers as (AUTOPILOT_VERSION.flight_sw_version)."""

FLIGHT_SW_VERSION = (
    (PX4_VERSION[0] << 24)
    | (PX4_VERSION[1] << 16)
    | (PX4_VERSION[2] << 8)
    | mavlink2.FIRMWARE_VERSION_TYPE_OFFICIAL
)
"""major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL, as PX4's
``px4_firmware_version()`` encodes a release tag."""

CAP_SET_ACTUATOR_TARGET = 1024
"""MAV_PROTOCOL_CAPABILITY_SET_ACTUATOR_TARGET (reserved in pymavlink's current dialect)."""

CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | CAP_SET_ACTUATOR_TARGET
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""AUTOPILOT_VERSION.capabilities: PX4 v1.13's set without FTP (the SITL's FTP answers NAK),
MISSION_FLOAT, MISSION_FENCE/RALLY (no mission storage), SET_ATTITUDE_TARGET and
FLIGHT_TERMINATION (not emulated)."""

FLIGHT_CUSTOM_VERSION = (0, 0, 0, *b"ihmpc")
"""AUTOPILOT_VERSION.flight_custom_version, laid out as PX4's: the vendor version (0.0.0) in
bytes 0–2, the first five bytes of the git hash (here "ihmpc") in bytes 3–7."""

SITL_UID = 0x4948_4D50_4353_0001
"""AUTOPILOT_VERSION.uid (fixed: one SITL, one vehicle)."""

SITL_UID2 = tuple(b"IHMPC-SITL-PX4-EMU")
"""AUTOPILOT_VERSION.uid2 (18 bytes)."""

_UPPER_TRIANGLE_DIAGONAL = (0, 6, 11, 15, 18, 20)  # diagonal of a 6x6 in row-major upper triangle

ESTIMATOR_HEALTHY_FLAGS = (
    mavlink2.ESTIMATOR_ATTITUDE
    | mavlink2.ESTIMATOR_VELOCITY_HORIZ
    | mavlink2.ESTIMATOR_VELOCITY_VERT
    | mavlink2.ESTIMATOR_POS_HORIZ_REL
    | mavlink2.ESTIMATOR_POS_HORIZ_ABS
    | mavlink2.ESTIMATOR_POS_VERT_ABS
    | mavlink2.ESTIMATOR_PRED_POS_HORIZ_REL
    | mavlink2.ESTIMATOR_PRED_POS_HORIZ_ABS
)
"""ESTIMATOR_STATUS.flags of a healthy EKF2 fusing motion capture with a set global origin."""

SYS_STATUS_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mavlink2.MAV_SYS_STATUS_AHRS
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_PREARM_CHECK
)
"""SYS_STATUS present and enabled bits (no GPS, magnetometer or RC: motion capture indoors)."""

SYS_STATUS_HEALTH = SYS_STATUS_SENSORS | mavlink2.MAV_SYS_STATUS_GEOFENCE
"""SYS_STATUS health bits: the sensors, and GEOFENCE (no fence, so no breach; MAVProxy announces
"fence breach" when that bit is clear)."""


def _int(value: float, lo: int, hi: int, invalid: int) -> int:
    """``round(value)`` clamped to [lo, hi]; ``invalid`` for NaN."""
    if math.isnan(value):
        return invalid
    if value <= lo:
        return lo
    if value >= hi:
        return hi
    return round(value)


# ----------------------------------------------------------------------- battery
@dataclass(frozen=True)
class BatteryState:
    """What BATTERY_STATUS and SYS_STATUS report."""

    voltage_v: float
    current_a: float
    consumed_mah: float
    remaining: float  # 0..1
    cells: int

    @property
    def charge_state(self) -> int:
        """MAV_BATTERY_CHARGE_STATE by PX4's BAT_LOW_THR / BAT_CRIT_THR / BAT_EMERGEN_THR."""
        if self.remaining < 0.05:
            return int(mavlink2.MAV_BATTERY_CHARGE_STATE_EMERGENCY)
        if self.remaining < 0.07:
            return int(mavlink2.MAV_BATTERY_CHARGE_STATE_CRITICAL)
        if self.remaining < 0.15:
            return int(mavlink2.MAV_BATTERY_CHARGE_STATE_LOW)
        return int(mavlink2.MAV_BATTERY_CHARGE_STATE_OK)


class BatteryModel:
    """A LiPo drained by the fans: deterministic, integrated once per physics step.

    Open-circuit voltage is linear in charge from 3.6 V (empty) to 4.2 V (full) a cell, less the
    internal resistance's drop; the current is the fans' power over that voltage plus the
    avionics. Fan power follows momentum theory, :math:`P = k T^{3/2}` per fan, with :math:`k`
    such that a fan at ``hover_thrust_n`` draws ``hover_power_w``.

    Parameters
    ----------
    hover_thrust_n : float
        A fan's thrust at hover, N (the model's).
    cells : int
        Cells in series.
    capacity_mah : float
        Capacity, mAh.
    """

    def __init__(
        self,
        *,
        hover_thrust_n: float,
        cells: int = 12,
        capacity_mah: float = 10_000.0,
        hover_power_w: float = 870.0,
        avionics_a: float = 0.5,
        resistance_ohm: float = 0.02,
    ) -> None:
        self.cells = cells
        self.capacity_mah = capacity_mah
        self._k = hover_power_w / hover_thrust_n**1.5
        self._avionics_a = avionics_a
        self._resistance_ohm = resistance_ohm
        self.consumed_mah = 0.0
        self.current_a = avionics_a

    @property
    def remaining(self) -> float:
        """State of charge, 0..1."""
        return max(0.0, 1.0 - self.consumed_mah / self.capacity_mah)

    def step(self, dt_s: float, fan_thrust_n: NDArray[np.float64], armed: bool) -> None:
        """Drain for ``dt_s`` at fan thrusts ``fan_thrust_n`` (3,), N."""
        open_circuit = self.cells * (3.6 + 0.6 * self.remaining)
        power = self._k * float(np.sum(np.maximum(fan_thrust_n, 0.0) ** 1.5)) if armed else 0.0
        self.current_a = self._avionics_a + power / open_circuit
        self.consumed_mah += self.current_a * dt_s / 3.6

    def state(self) -> BatteryState:
        """The reported state now."""
        open_circuit = self.cells * (3.6 + 0.6 * self.remaining)
        voltage = open_circuit - self._resistance_ohm * self.current_a
        return BatteryState(voltage, self.current_a, self.consumed_mah, self.remaining, self.cells)


# ----------------------------------------------------------------------- messages
@dataclass(frozen=True)
class TelemetryContext:
    """Everything besides the estimate that a streamed message may report."""

    time_s: float
    mode: FlightMode
    armed: bool
    system_status: int
    controls_group0: NDArray[np.float64]  # applied outputs, −1..1 (fans)
    controls_group1: NDArray[np.float64]  # applied outputs, −1..1 (flaps)
    errors_comm: int
    drop_rate_comm_pct: float
    landed_state: int  # MAV_LANDED_STATE
    prearm_ok: bool
    home_position_ned_m: NDArray[np.float64]
    home_yaw_rad: float
    origin: GeoOrigin
    battery: BatteryState
    mav_type: int = mavlink2.MAV_TYPE_TRICOPTER  # HEARTBEAT.type: the Flying Platform's 3 fans


def _covariance(diag: tuple[float, ...]) -> list[float]:
    cov = [0.0] * 21
    for index, variance in zip(_UPPER_TRIANGLE_DIAGONAL, diag, strict=True):
        cov[index] = variance
    return cov


def pwm_outputs(ctx: TelemetryContext) -> list[float]:
    """The 9 applied outputs in PWM µs, padded to ACTUATOR_OUTPUT_STATUS's 32."""
    span = 0.5 * (PWM_MAX_US - PWM_MIN_US)
    fans = [
        PWM_MIN_US + span * (float(c) + 1.0) if ctx.armed else PWM_DISARMED_US
        for c in ctx.controls_group0[:3]
    ]
    flaps = [PWM_MIN_US + span * (float(c) + 1.0) for c in ctx.controls_group1[:6]]
    return fans + flaps + [0.0] * (32 - 9)


def autopilot_version() -> mavlink2.MAVLink_autopilot_version_message:
    """AUTOPILOT_VERSION as PX4 v1.13's ``send_autopilot_capabilities`` fills it."""
    return mavlink2.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0,
        list(FLIGHT_CUSTOM_VERSION), list(FLIGHT_CUSTOM_VERSION), [0] * 8,
        0, 0, SITL_UID, list(SITL_UID2),
    )  # fmt: skip


def _global(
    ctx: TelemetryContext, position_ned_m: NDArray[np.float64]
) -> tuple[int, int, int, float]:
    """(lat 1e7 deg, lon 1e7 deg, alt mm AMSL, alt m AMSL) of a local position, clamped."""
    lat, lon, alt_m = ctx.origin.global_from_ned(position_ned_m)
    int32 = (-(2**31), 2**31 - 1)
    return (
        _int(lat * 1e7, -900_000_000, 900_000_000, 0),
        _int(lon * 1e7, -1_800_000_000, 1_800_000_000, 0),
        _int(alt_m * 1e3, *int32, 0),
        alt_m,
    )


def _heading_deg(yaw_rad: float) -> float:
    return math.degrees(yaw_rad) % 360.0


def build_message(
    name: str, est: StateEstimate, ctx: TelemetryContext, sensors: SensorConfig
) -> mavlink2.MAVLink_message:
    """Build the stream message ``name`` (a key of :data:`sitl.streams.STREAM_IDS`)."""
    time_us = round(ctx.time_s * 1e6)
    time_ms = round(ctx.time_s * 1e3)
    rates = [float(v) for v in est.rates_frd_rad_s]
    q = [float(v) for v in est.quaternion_wxyz]
    pos = [float(v) for v in est.position_ned_m]
    vel = [float(v) for v in est.velocity_ned_m_s]
    if name == "HEARTBEAT":
        return mavlink2.MAVLink_heartbeat_message(
            ctx.mav_type,
            mavlink2.MAV_AUTOPILOT_PX4,
            heartbeat_base_mode(ctx.mode, ctx.armed),
            ctx.mode.custom_mode,
            ctx.system_status,
            3,
        )
    if name == "ATTITUDE":
        roll, pitch, yaw = (float(v) for v in est.euler_rad)
        return mavlink2.MAVLink_attitude_message(time_ms, roll, pitch, yaw, *rates)
    if name == "ATTITUDE_QUATERNION":
        return mavlink2.MAVLink_attitude_quaternion_message(time_ms, *q, *rates)
    if name == "LOCAL_POSITION_NED":
        return mavlink2.MAVLink_local_position_ned_message(time_ms, *pos, *vel)
    if name == "ODOMETRY":
        roll, pitch, yaw = (float(v) for v in est.euler_rad)
        vel_frd = rotation_ned_from_frd(roll, pitch, yaw).T @ est.velocity_ned_m_s
        pos_var = sensors.position_noise_m**2
        att_var = sensors.attitude_noise_rad**2
        vel_var = sensors.velocity_noise_m_s**2
        gyro_var = sensors.gyro_noise_rad_s**2
        return mavlink2.MAVLink_odometry_message(
            time_us,
            mavlink2.MAV_FRAME_LOCAL_NED,
            mavlink2.MAV_FRAME_BODY_FRD,
            *pos,
            q,
            *(float(v) for v in vel_frd),
            *rates,
            _covariance((pos_var,) * 3 + (att_var,) * 3),
            _covariance((vel_var,) * 3 + (gyro_var,) * 3),
            0,
            mavlink2.MAV_ESTIMATOR_TYPE_VISION,
            100,
        )
    if name == "HIGHRES_IMU":
        acc = [float(v) for v in est.specific_force_frd_m_s2]
        return mavlink2.MAVLink_highres_imu_message(
            time_us, *acc, *rates, 0.0, 0.0, 0.0, 1013.25, 0.0, float(-pos[2]), 25.0, 0b111111
        )
    if name == "TIMESYNC":
        return mavlink2.MAVLink_timesync_message(0, round(ctx.time_s * 1e9))
    if name == "SYS_STATUS":
        health = SYS_STATUS_HEALTH
        if not ctx.prearm_ok:
            health &= ~mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        drop = min(10000, round(ctx.drop_rate_comm_pct * 100))
        bat = ctx.battery
        return mavlink2.MAVLink_sys_status_message(
            SYS_STATUS_SENSORS, SYS_STATUS_SENSORS, health, 200,
            _int(bat.voltage_v * 1e3, 0, 65534, 65535), _int(bat.current_a * 100, -1, 32767, -1),
            _int(bat.remaining * 100, 0, 100, -1),
            drop, min(65535, ctx.errors_comm), 0, 0, 0, 0,
        )  # fmt: skip
    if name == "ACTUATOR_OUTPUT_STATUS":
        return mavlink2.MAVLink_actuator_output_status_message(time_us, 0x1FF, pwm_outputs(ctx))
    if name == "EXTENDED_SYS_STATE":
        return mavlink2.MAVLink_extended_sys_state_message(
            mavlink2.MAV_VTOL_STATE_UNDEFINED, ctx.landed_state
        )
    if name == "SYSTEM_TIME":
        return mavlink2.MAVLink_system_time_message(SITL_EPOCH_UNIX_US + time_us, time_ms)
    if name == "BATTERY_STATUS":
        return _battery_status(ctx.battery)
    if name == "ESTIMATOR_STATUS":
        accuracy = sensors.position_noise_m
        return mavlink2.MAVLink_estimator_status_message(
            time_us, ESTIMATOR_HEALTHY_FLAGS, 0.05, 0.05, 0.05, 0.0, 0.0, 0.0, accuracy, accuracy
        )
    if name == "VFR_HUD":
        groundspeed = math.hypot(vel[0], vel[1])
        fans = [0.5 * (float(c) + 1.0) for c in ctx.controls_group0[:3]]
        throttle = 100.0 * sum(fans) / 3.0 if ctx.armed else 0.0
        _, _, _, alt_m = _global(ctx, est.position_ned_m)
        return mavlink2.MAVLink_vfr_hud_message(
            groundspeed, groundspeed, _int(_heading_deg(float(est.euler_rad[2])), 0, 359, 0),
            _int(throttle, 0, 100, 0), alt_m, -vel[2],
        )  # fmt: skip
    if name == "GLOBAL_POSITION_INT":
        lat, lon, alt_mm, _ = _global(ctx, est.position_ned_m)
        relative_mm = (ctx.home_position_ned_m[2] - pos[2]) * 1e3
        int16 = (-(2**15), 2**15 - 1)
        return mavlink2.MAVLink_global_position_int_message(
            time_ms, lat, lon, alt_mm, _int(relative_mm, -(2**31), 2**31 - 1, 0),
            *(_int(v * 100, *int16, 0) for v in vel),
            _int(_heading_deg(float(est.euler_rad[2])) * 100, 0, 35999, 65535),
        )  # fmt: skip
    if name == "HOME_POSITION":
        home = ctx.home_position_ned_m
        lat, lon, alt_mm, _ = _global(ctx, home)
        half = 0.5 * ctx.home_yaw_rad
        return mavlink2.MAVLink_home_position_message(
            lat, lon, alt_mm, *(float(v) for v in home),
            [math.cos(half), 0.0, 0.0, math.sin(half)], 0.0, 0.0, 0.0, time_us,
        )  # fmt: skip
    if name == "AUTOPILOT_VERSION":
        return autopilot_version()
    raise ValueError(f"unknown stream {name}")


def _battery_status(bat: BatteryState) -> mavlink2.MAVLink_battery_status_message:
    """BATTERY_STATUS as PX4 sends it: one cell voltage a slot, cells 11 to 14 in voltages_ext
    (0 = no cell there), UINT16_MAX in the slots of cells that do not exist."""
    cell_mv = _int(bat.voltage_v / bat.cells * 1e3, 0, 65534, 65535)
    cells = [cell_mv] * bat.cells
    voltages = (cells + [65535] * 10)[:10]
    voltages_ext = (cells[10:] + [0] * 4)[:4]
    return mavlink2.MAVLink_battery_status_message(
        0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, 2**15 - 1,
        voltages, _int(bat.current_a * 100, -1, 32767, -1),
        _int(bat.consumed_mah, -1, 2**31 - 1, -1), -1, _int(bat.remaining * 100, 0, 100, -1),
        0, bat.charge_state, voltages_ext, 0, 0,
    )  # fmt: skip
