"""SITL configuration: frozen dataclasses read from ``configs/sitl.toml``.

Only SITL-specific parameters live here (actuator lag, sensor noise, link, PX4 emulation,
lockstep); the vehicle comes from ``configs/flying_platform.toml`` through the model. Every
key has a type and range check and a one-line doc in its field's metadata
(:mod:`configs.schema`, the mechanism of every table of the project); errors read
``file: table.key: what is wrong``; unknown tables and keys are refused; missing ones keep
their defaults (those of the shipped file; a test checks it). ``docs/sitl.md`` explains every
value.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from configs import files
from configs.schema import (
    ConfigError,
    FieldError,
    choice,
    describe,
    field,
    from_table,
    from_tables,
    integer,
    number,
    table_of,
    vector,
)

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_SITL_CONFIG",
    "ActuatorConfig",
    "LinkConfig",
    "LockstepConfig",
    "PhysicsConfig",
    "Px4Config",
    "SensorConfig",
    "SitlConfig",
    "SitlConfigError",
    "describe_tables",
]


def __getattr__(name: str) -> Any:
    # The shipped file, looked up (importlib.resources) only when a caller asks for it.
    if name == "DEFAULT_SITL_CONFIG":
        return files.sitl_config_path()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


DEFAULT_SITL_CONFIG: Path
"""The shipped ``sitl.toml`` (package data of :mod:`configs`); provided by ``__getattr__``."""


class SitlConfigError(ConfigError):
    """A SITL configuration file is missing a value or has a wrong one."""


_POSITIVE = number(0.0, open_lo=True)
_NON_NEGATIVE = number(0.0)
_DELAY_S = number(0.0, 1.0)


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: integrator and start pose."""

    rate_hz: float = field(500.0, number(1.0, 100_000.0), "RK4 rate, Hz")
    control_period_s: float = field(
        0.01, number(0.0, 1.0, open_lo=True), "log row / lockstep step, s"
    )
    ground_z_ned_m: float = field(0.0, number(), "ground plane, NED z, m")
    start_position_ned_m: tuple[float, float, float] = field(
        (0.0, 0.0, -1.5), vector(3), "--start hover: initial position, NED, m"
    )

    @property
    def dt_s(self) -> float:
        """Physics step, s."""
        return 1.0 / self.rate_hz

    @property
    def substeps(self) -> int:
        """Physics steps per control period."""
        return round(self.control_period_s * self.rate_hz)

    def cross_check(self) -> None:
        """The control period is a whole number (≥ 1) of physics steps."""
        steps = self.control_period_s * self.rate_hz
        if self.substeps < 1 or abs(self.substeps - steps) > 1e-9:
            raise FieldError(
                "control_period_s",
                f"must be a whole number of physics steps (1 / rate_hz), got {steps:g} steps",
            )


@dataclass(frozen=True)
class ActuatorConfig:
    """``[actuators]``: first-order lag and rate limit of fans and flaps."""

    fan_time_constant_s: float = field(0.05, _POSITIVE, "EDF spool-up lag, s")
    fan_rate_limit_n_s: float = field(400.0, _POSITIVE, "largest thrust rate per fan, N/s")
    flap_time_constant_s: float = field(0.02, _POSITIVE, "flap servo lag, s")
    flap_rate_limit_rad_s: float = field(10.5, _POSITIVE, "largest angle rate per flap, rad/s")


@dataclass(frozen=True)
class SensorConfig:
    """``[sensors]``: noise (1 σ) and delays of the state estimate PX4 sends."""

    position_noise_m: float = field(0.001, _NON_NEGATIVE, "motion capture, per axis, m")
    attitude_noise_rad: float = field(0.005, _NON_NEGATIVE, "per Euler angle, rad")
    velocity_noise_m_s: float = field(0.01, _NON_NEGATIVE, "estimator, per axis, m/s")
    gyro_noise_rad_s: float = field(0.003, _NON_NEGATIVE, "gyro white noise, rad/s")
    gyro_bias_rad_s: float = field(0.002, _NON_NEGATIVE, "per-run gyro bias, rad/s")
    accel_noise_m_s2: float = field(0.05, _NON_NEGATIVE, "accelerometer, m/s²")
    pose_delay_s: float = field(0.010, _DELAY_S, "motion-capture pose latency, s")
    velocity_delay_s: float = field(0.010, _DELAY_S, "estimator velocity latency, s")
    gyro_delay_s: float = field(0.002, _DELAY_S, "gyro latency, s")


@dataclass(frozen=True)
class LinkConfig:
    """``[link]``: UART emulation."""

    baud: int = field(921600, integer(300, 12_000_000), "UART baud, symbols/s (8N1)")
    tx_buffer_bytes: int = field(2048, integer(280, 1 << 24), "PX4-side TX buffer, bytes")
    latency_ms: float = field(0.0, number(0.0, 10_000.0), "added one-way latency, ms")
    corrupt_rate: float = field(0.0, number(0.0, 1.0), "probability a byte is corrupted")

    @property
    def bytes_per_s(self) -> float:
        """UART throughput, bytes/s (8N1: 10 bits a byte)."""
        return self.baud / 10.0


DEFAULT_STREAM_RATES_HZ: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "HIGHRES_IMU": 50.0,
    "ODOMETRY": 30.0,
    "LOCAL_POSITION_NED": 30.0,
    "TIMESYNC": 10.0,
    "ACTUATOR_OUTPUT_STATUS": 10.0,
    "EXTENDED_SYS_STATE": 1.0,
    "SYSTEM_TIME": 1.0,
    "BATTERY_STATUS": 1.0,
    "ESTIMATOR_STATUS": 1.0,
    "VFR_HUD": 4.0,
    "GLOBAL_POSITION_INT": 5.0,
    "HOME_POSITION": 0.5,
    "AUTOPILOT_VERSION": 0.0,
}


@dataclass(frozen=True)
class Px4Config:
    """``[px4]``: PX4 parameters the emulation honours."""

    com_of_loss_t_s: float = field(1.0, _POSITIVE, "COM_OF_LOSS_T: offboard loss timeout, s")
    offboard_min_stream_s: float = field(1.0, _NON_NEGATIVE, "setpoints before OFFBOARD, s")
    offboard_min_rate_hz: float = field(2.0, _POSITIVE, "... with no longer gap than 1 / this")
    land_descent_m_s: float = field(0.5, _POSITIVE, "failsafe / AUTO_LAND descent, m/s")
    disarm_after_land_s: float = field(2.0, _NON_NEGATIVE, "COM_DISARM_LAND, s")
    takeoff_alt_m: float = field(
        2.5, number(0.0, 100.0, open_lo=True), "MIS_TAKEOFF_ALT: takeoff height above home, m"
    )
    takeoff_speed_m_s: float = field(
        1.5, number(0.0, 3.0, open_lo=True), "MPC_TKO_SPEED: takeoff climb rate, m/s"
    )
    xy_cruise_m_s: float = field(
        0.5, number(0.0, 1.0, open_lo=True), "horizontal speed of repositions and returns, m/s"
    )
    z_vel_max_up_m_s: float = field(
        3.0, number(0.0, 3.0, open_lo=True), "MPC_Z_VEL_MAX_UP: climb rate of repositions, m/s"
    )
    z_vel_max_dn_m_s: float = field(
        1.0, number(0.0, 3.0, open_lo=True), "MPC_Z_VEL_MAX_DN: descent rate of repositions, m/s"
    )
    origin_lat_deg: float = field(
        47.397742, number(-89.0, 89.0), "latitude of the local frame's origin, degrees"
    )
    origin_lon_deg: float = field(
        8.545594, number(-180.0, 180.0), "longitude of the local frame's origin, degrees"
    )
    origin_alt_m: float = field(
        488.0, number(-500.0, 9000.0), "altitude AMSL of the local frame's origin, m"
    )
    stream_rates_hz: dict[str, float] = field(
        check=table_of(
            number(0.0, 10_000.0), keys=DEFAULT_STREAM_RATES_HZ, defaults=DEFAULT_STREAM_RATES_HZ
        ),
        doc="message rates, Hz (0 disables); streams not listed keep PX4's defaults",
        default_factory=lambda: dict(DEFAULT_STREAM_RATES_HZ),
    )


@dataclass(frozen=True)
class LockstepConfig:
    """``[lockstep]``: the lockstep clock."""

    timeout_s: float = field(0.5, _POSITIVE, "wall wait for a setpoint, then advance, s")
    start_timeout_s: float = field(60.0, _POSITIVE, "wall wait for the first setpoint, s")
    trigger_message: str = field(
        "ODOMETRY", choice(*DEFAULT_STREAM_RATES_HZ), "a period that sent this waits"
    )


_TABLES: dict[str, type[Any]] = {
    "physics": PhysicsConfig,
    "actuators": ActuatorConfig,
    "sensors": SensorConfig,
    "link": LinkConfig,
    "px4": Px4Config,
    "lockstep": LockstepConfig,
}


@dataclass(frozen=True)
class SitlConfig:
    """Everything ``configs/sitl.toml`` holds."""

    physics: PhysicsConfig = dataclasses.field(default_factory=PhysicsConfig)
    actuators: ActuatorConfig = dataclasses.field(default_factory=ActuatorConfig)
    sensors: SensorConfig = dataclasses.field(default_factory=SensorConfig)
    link: LinkConfig = dataclasses.field(default_factory=LinkConfig)
    px4: Px4Config = dataclasses.field(default_factory=Px4Config)
    lockstep: LockstepConfig = dataclasses.field(default_factory=LockstepConfig)

    @classmethod
    def from_toml(cls, path: str | os.PathLike[str] | None = None) -> SitlConfig:
        """Read a SITL configuration (default: the shipped ``sitl.toml``); missing tables or
        keys keep their defaults.

        Raises
        ------
        SitlConfigError
            ``file: table.key: what is wrong``: an unreadable or invalid file, an unknown
            table or key, a value of the wrong type or out of range.
        """
        file = files.sitl_config_path() if path is None else path
        return cls.from_dict(files.read_toml(file, error=SitlConfigError), source=file)

    @classmethod
    def from_dict(
        cls, raw: Mapping[str, Any], *, source: str | os.PathLike[str] = "<sitl config>"
    ) -> SitlConfig:
        """Build from a nested dict with the layout of ``configs/sitl.toml``."""
        tables = from_tables(raw, _TABLES, source=os.fspath(source), error=SitlConfigError)
        return cls(**tables)

    def with_overrides(
        self, source: str | os.PathLike[str], **tables: Mapping[str, Any]
    ) -> SitlConfig:
        """A copy with some keys replaced (command-line flags), re-validated.

        ``table=name -> {key: value}``; ``None`` values are ignored. Errors read
        ``source (command line): table.key: what``.
        """
        changes: dict[str, Any] = {}
        for name, keys in tables.items():
            changes[name] = from_table(
                _TABLES[name],
                {k: v for k, v in keys.items() if v is not None},
                source=f"{os.fspath(source)} (command line)",
                table_name=name,
                base=getattr(self, name),
                error=SitlConfigError,
            )
        return dataclasses.replace(self, **changes)


def describe_tables() -> dict[str, list[tuple[str, Any, str]]]:
    """Every SITL table's keys as ``(key, default, doc)`` (for docs and tests)."""
    return {name: describe(cls) for name, cls in _TABLES.items()}
