"""The daemon's configuration: TOML tables validated into frozen dataclasses.

One TOML file configures the whole stack. ``[vehicle]`` and ``[controller]`` belong to
:mod:`mpc` (validated by :mod:`configs.vehicle` when the controller is built) and are accepted
here as they are; every other table and key is the daemon's, checked here, and anything unknown
is refused. The checkers and docs are in the fields' metadata (:mod:`configs.schema`, the one
mechanism of every table of the project); rules between keys of a table are its
``cross_check`` method, rules between tables :func:`_cross_check_tables`. Every error reads
``file: table.key: what is wrong``. The reference of all tables and keys is in
``docs/daemon.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from configs import files
from configs.schema import (
    FieldError,
    boolean,
    choice,
    describe,
    field,
    from_table,
    from_tables,
    integer,
    integer_list,
    number,
    string,
    vector,
)
from daemon.errors import ConfigError

_FOREIGN_TABLES = ("vehicle", "controller")

_vector3 = vector(3)


def _cpus(v: Any) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(
        isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in v
    ):
        raise ValueError(f"expected a list of CPU numbers >= 0, got {v!r}")
    return tuple(int(c) for c in v)


_MESSAGE_IDS = {cls.msgname: mid for mid, cls in mavlink.mavlink_map.items()}
#: Never accepted unsigned when a signing key is set: what steers or reconfigures us.
MUST_BE_SIGNED = frozenset(
    (
        mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
        mavlink.MAVLINK_MSG_ID_COMMAND_INT,
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED,
        mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        mavlink.MAVLINK_MSG_ID_SET_MODE,
        mavlink.MAVLINK_MSG_ID_SETUP_SIGNING,
    )
)


def _message_names(v: Any) -> tuple[str, ...]:
    if not isinstance(v, list):
        raise ValueError(f"expected a list of message names or ids, got {v!r}")
    out = []
    for item in v:
        if isinstance(item, str) and item.upper() in _MESSAGE_IDS:
            name = item.upper()
        elif isinstance(item, int) and not isinstance(item, bool) and item in mavlink.mavlink_map:
            name = mavlink.mavlink_map[item].msgname
        else:
            raise ValueError(f"{item!r} is not a message of the common dialect")
        if _MESSAGE_IDS[name] in MUST_BE_SIGNED:
            raise ValueError(f"{name} carries commands or set-points: it must be signed")
        out.append(name)
    return tuple(dict.fromkeys(out))


def _sources(v: Any) -> tuple[tuple[int, int], ...]:
    ok = isinstance(v, list) and all(
        isinstance(p, list)
        and len(p) == 2
        and all(isinstance(i, int) and not isinstance(i, bool) for i in p)
        and 1 <= p[0] <= 255
        and 0 <= p[1] <= 255
        for p in v
    )
    if not ok:
        raise ValueError(f"expected [[sysid 1..255, compid 0..255], ...], got {v!r}")
    return tuple((int(p[0]), int(p[1])) for p in v)


# ----------------------------------------------------------------------- tables
@dataclass(frozen=True, slots=True)
class LinkConfig:
    """``[link]``: the serial device."""

    device: str = field("/dev/ttyS1", string, "serial device path")
    baud: int = field(921600, integer(1200, 12_000_000), "baud rate, symbols/s")
    reconnect_initial_s: float = field(0.05, number(0.001, 60.0), "first reconnect delay, s")
    reconnect_max_s: float = field(2.0, number(0.001, 600.0), "largest reconnect delay, s")
    write_queue_bytes: int = field(2048, integer(280, 1 << 20), "write queue bound, bytes")

    def cross_check(self) -> None:
        """The reconnect delays are ordered."""
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise FieldError("reconnect_max_s", "must be >= link.reconnect_initial_s")


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """``[mavlink]``: identities, streams, commands."""

    autopilot_system_id: int = field(1, integer(1, 255), "autopilot system id")
    autopilot_component_id: int = field(1, integer(1, 255), "autopilot component id")
    component_id: int = field(191, integer(1, 255), "own component id")
    state_source: str = field("odometry", choice("odometry", "composite"), "state messages")
    stream_rate_hz: float = field(100.0, number(1.0, 1000.0), "requested state rate, Hz")
    request_streams: bool = field(True, boolean, "send MAV_CMD_SET_MESSAGE_INTERVAL")
    command_timeout_s: float = field(0.5, number(0.01, 10.0), "COMMAND_ACK timeout, s")
    command_retries: int = field(3, integer(0, 20), "re-sends of an unacknowledged command")
    timesync_period_s: float = field(1.0, number(0.1, 60.0), "TIMESYNC request period, s")
    signing_key_file: str = field(
        "", string, "MAVLink 2 signing key (32 bytes raw or 64 hex, mode 0600); empty: off"
    )
    signing_link_id: int = field(0, integer(0, 255), "link id of our signatures")
    accept_unsigned: tuple[str, ...] = field(
        ("RADIO_STATUS",),
        _message_names,
        "with a key: messages (names or ids) accepted unsigned; never commands or set-points",
    )
    setpoint_sources: tuple[tuple[int, int], ...] = field(
        (),
        _sources,
        "[[sysid, compid], …] whose set-points are taken (compid 0: any); [] = the GCS"
        " 255/190 and the autopilot",
    )
    geometry_position_tolerance_m: float = field(
        0.01, number(0.0, 1.0), "a multirotor's CA_ROTORi_PX/PY/PZ vs the config: refuse beyond, m"
    )
    geometry_km_tolerance: float = field(
        0.002, number(0.0, 1.0), "CA_ROTORi_KM vs the config's km_m: refuse beyond, m"
    )

    def accept_unsigned_ids(self) -> frozenset[int]:
        """``accept_unsigned`` as message ids."""
        return frozenset(_MESSAGE_IDS[name] for name in self.accept_unsigned)

    def trusted_setpoint_sources(self) -> tuple[tuple[int, int], ...]:
        """``setpoint_sources``, or when empty: the GCS (255/190) and the autopilot."""
        if self.setpoint_sources:
            return self.setpoint_sources
        return ((255, 190), (self.autopilot_system_id, self.autopilot_component_id))


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """``[supervisor]``: staleness, plan and hold limits, the plausibility box."""

    state_stale_s: float = field(0.035, number(0.001, 1.0), "state older than this is stale, s")
    hold_max_s: float = field(0.3, number(0.0, 0.9), "longest HOLD before FAILSAFE, s")
    link_timeout_s: float = field(3.0, number(0.1, 60.0), "no autopilot HEARTBEAT: link down, s")
    plan_timeout_s: float = field(
        0.035, number(0.0, 1.0, open_lo=True), "no new certified plan this long: HOLD, s"
    )
    max_position_error_m: float = field(
        20.0, number(0.0, 1000.0, open_lo=True), "plausible: norm of position − set-point, m"
    )
    max_speed_m_s: float = field(5.0, number(0.0, 100.0, open_lo=True), "plausible: speed, m/s")
    max_tilt_rad: float = field(
        0.6, number(0.0, math.pi, open_lo=True), "plausible: largest roll or pitch magnitude, rad"
    )
    max_rate_rad_s: float = field(
        4.0, number(0.0, 100.0, open_lo=True), "plausible: norm of body rates, rad/s"
    )


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """``[reference]``: the set-point and the box that limits set-point updates."""

    position_ned_m: tuple[float, float, float] = field((0.0, 0.0, -1.5), _vector3, "NED, m")
    yaw_rad: float = field(0.0, number(-math.pi, math.pi), "reference yaw, rad")
    box_min_ned_m: tuple[float, float, float] = field((-5.0, -5.0, -5.0), _vector3, "NED, m")
    box_max_ned_m: tuple[float, float, float] = field((5.0, 5.0, 0.0), _vector3, "NED, m")
    accept_setpoints: bool = field(True, boolean, "accept SET_POSITION_TARGET_LOCAL_NED")

    def cross_check(self) -> None:
        """The box is not empty and holds the set-point."""
        lo, hi, p = self.box_min_ned_m, self.box_max_ned_m, self.position_ned_m
        for i, axis in enumerate("xyz"):
            if lo[i] > hi[i]:
                raise FieldError("box_min_ned_m", f"{axis} {lo[i]} > box_max_ned_m {hi[i]}")
            if not lo[i] <= p[i] <= hi[i]:
                raise FieldError(
                    "position_ned_m", f"{axis} = {p[i]} is outside the box [{lo[i]}, {hi[i]}]"
                )


@dataclass(frozen=True, slots=True)
class OffboardConfig:
    """``[offboard]``: the OFFBOARD/arm handshake (off by default: never arms)."""

    enable: bool = field(False, boolean, "request OFFBOARD after streaming")
    arm: bool = field(False, boolean, "then arm if not armed")
    stream_before_s: float = field(1.0, number(1.0, 30.0), "setpoints streamed first, s")
    retry_period_s: float = field(1.0, number(0.1, 30.0), "re-request period, s")

    def cross_check(self) -> None:
        """Arming needs the OFFBOARD request."""
        if self.arm and not self.enable:
            raise FieldError("arm", "needs offboard.enable = true")


@dataclass(frozen=True, slots=True)
class RealtimeConfig:
    """``[realtime]``: real-time hygiene, each switchable; failures are reported, not fatal."""

    gc_freeze: bool = field(True, boolean, "gc.freeze() and no automatic GC while running")
    sched_fifo_priority: int = field(0, integer(0, 99), "SCHED_FIFO priority, 0 = off")
    cpu_affinity: tuple[int, ...] = field((), _cpus, "CPUs to run on, [] = all")
    mlockall: bool = field(False, boolean, "mlockall(MCL_CURRENT | MCL_FUTURE)")


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    """``[recording]``: the tick log and the .tlog."""

    log_dir: str = field("", string, "directory for logs, '' = no recording")
    tick_log: bool = field(True, boolean, "write the tick log")
    tlog: bool = field(True, boolean, "write raw MAVLink traffic")
    flush_period_s: float = field(0.2, number(0.01, 10.0), "hand-off period to the writer, s")
    fsync_period_s: float = field(1.0, number(0.0, 60.0), "fsync period, s (0 = never)")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """``[loop]``: the tick."""

    lockstep: bool = field(False, boolean, "tick on each new state, not the clock")
    period_s: float = field(0.0, number(0.0, 1.0), "tick period, s (0 = the controller's)")
    status_period_s: float = field(1.0, number(0.1, 60.0), "STATUS/summary period, s")


@dataclass(frozen=True, slots=True)
class OutputConfig:
    """``[output]``: where the actuator commands go."""

    backend: str = field(
        "mavlink", choice("mavlink", "can"), "SET_ACTUATOR_CONTROL_TARGET or DroneCAN"
    )


@dataclass(frozen=True, slots=True)
class CanConfig:
    """``[can]``: the DroneCAN bus and node (used with ``[output] backend = "can"``)."""

    interface: str = field("socketcan", choice("socketcan", "slcan", "virtual"), "python-can bus")
    channel: str = field("can0", string, "socketcan interface, slcan serial device, virtual name")
    bitrate: int = field(1_000_000, integer(10_000, 1_000_000), "CAN bit rate, bit/s")
    serial_baud: int = field(921600, integer(9600, 12_000_000), "slcan serial baud, symbols/s")
    node_id: int = field(100, integer(1, 127), "own DroneCAN node id")
    priority: int = field(8, integer(0, 31), "command transfer priority (0 highest)")
    node_status_priority: int = field(24, integer(0, 31), "NodeStatus priority")
    esc_indices: tuple[int, ...] = field(
        (0, 1, 2),
        integer_list(0, 19, min_len=1, max_len=8, distinct=True),
        "RawCommand index of each motor, motor order (fans 1-3; a multirotor: 0..N-1)",
    )
    actuator_ids: tuple[int, ...] = field(
        (1, 2, 3, 4, 5, 6),
        integer_list(0, 255, max_len=8, distinct=True),
        "actuator id of each servo (fan 1 flap a, b, fan 2 a, b, ...; a multirotor: [])",
    )
    status_timeout_s: float = field(0.5, number(0.05, 10.0), "no esc/actuator Status: silent, s")
    failsafe_command_s: float = field(0.5, number(0.0, 5.0), "FAILSAFE: descent command for, s")
    failsafe_thrust_fraction: float = field(
        0.9, number(0.0, 1.0), "FAILSAFE: fan thrust, fraction of hover trim"
    )
    stop_command_s: float = field(0.1, number(0.0, 1.0), "then zero thrust for, s; then silence")
    max_queued_frames: int = field(64, integer(8, 4096), "send queue bound, frames")
    record: bool = field(True, boolean, "candump .log under the log directory")


_TABLES: dict[str, type[Any]] = {
    "link": LinkConfig,
    "mavlink": MavlinkConfig,
    "supervisor": SupervisorConfig,
    "reference": ReferenceConfig,
    "offboard": OffboardConfig,
    "realtime": RealtimeConfig,
    "recording": RecordingConfig,
    "loop": LoopConfig,
    "output": OutputConfig,
    "can": CanConfig,
}


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    """The whole configuration.

    Attributes
    ----------
    path : Path
        The TOML file (the source of every message).
    vehicle, controller : Mapping
        The raw ``[vehicle]`` and ``[controller]`` tables (owned by :mod:`mpc`; validated by
        :func:`configs.vehicle.parse_vehicle` when the controller is built).
    """

    path: Path
    vehicle: Mapping[str, Any]
    controller: Mapping[str, Any]
    link: LinkConfig = dataclasses.field(default_factory=LinkConfig)
    mavlink: MavlinkConfig = dataclasses.field(default_factory=MavlinkConfig)
    supervisor: SupervisorConfig = dataclasses.field(default_factory=SupervisorConfig)
    reference: ReferenceConfig = dataclasses.field(default_factory=ReferenceConfig)
    offboard: OffboardConfig = dataclasses.field(default_factory=OffboardConfig)
    realtime: RealtimeConfig = dataclasses.field(default_factory=RealtimeConfig)
    recording: RecordingConfig = dataclasses.field(default_factory=RecordingConfig)
    loop: LoopConfig = dataclasses.field(default_factory=LoopConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)
    can: CanConfig = dataclasses.field(default_factory=CanConfig)

    def with_overrides(self, **tables: Mapping[str, Any]) -> DaemonConfig:
        """Return a copy with some keys replaced (command-line flags), re-validated.

        Parameters
        ----------
        **tables : mapping
            ``table=name -> {key: value}``; ``None`` values are ignored.
        """
        changes: dict[str, Any] = {}
        for name, keys in tables.items():
            current = getattr(self, name)
            raw = {k: v for k, v in keys.items() if v is not None}
            changes[name] = from_table(
                _TABLES[name],
                raw,
                source=f"{self.path} (command line)",
                table_name=name,
                base=current,
                error=ConfigError,
            )
        cfg = dataclasses.replace(self, **changes)
        _cross_check_tables(f"{self.path} (command line)", cfg)
        return cfg


def _cross_check_tables(where: str, cfg: DaemonConfig) -> None:
    lo, hi = cfg.reference.box_min_ned_m, cfg.reference.box_max_ned_m
    diagonal_m = math.dist(lo, hi)
    if cfg.supervisor.max_position_error_m < diagonal_m:
        raise ConfigError(
            f"{where}: supervisor.max_position_error_m: {cfg.supervisor.max_position_error_m:g}"
            f" is less than the diagonal of the reference box ({diagonal_m:.2f} m):"
            " an accepted set-point would be an implausible state"
        )


def parse_config(text: str, path: Path | str = "<string>") -> DaemonConfig:
    """Validate TOML text.

    Parameters
    ----------
    text : str
        TOML document.
    path : Path or str
        Its file name, for messages and for the controller's loader.

    Raises
    ------
    ConfigError
        ``file: table.key: what is wrong``.
    """
    return _from_document(files.parse_toml(text, path, error=ConfigError), path)


def load_config(path: Path | str) -> DaemonConfig:
    """Read and validate a TOML file (see :func:`parse_config`)."""
    return _from_document(files.read_toml(path, error=ConfigError), path)


def _from_document(doc: Mapping[str, Any], path: Path | str) -> DaemonConfig:
    where = str(path)
    tables = from_tables(doc, _TABLES, source=where, foreign=_FOREIGN_TABLES, error=ConfigError)
    for name in _FOREIGN_TABLES:
        if name not in doc:
            raise ConfigError(f"{where}: {name}: missing table (the controller needs it)")
    cfg = DaemonConfig(
        path=Path(path), vehicle=doc["vehicle"], controller=doc["controller"], **tables
    )
    _cross_check_tables(where, cfg)
    return cfg


def describe_tables() -> dict[str, list[tuple[str, Any, str]]]:
    """Every daemon table's keys as ``(key, default, doc)`` (for docs and ``--help``)."""
    return {name: describe(cls) for name, cls in _TABLES.items()}
