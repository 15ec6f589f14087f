"""The daemon's configuration: TOML tables validated into frozen dataclasses.

One TOML file configures the whole stack. ``[vehicle]`` and ``[controller]`` belong to
:mod:`mpc` (validated by their owners' loaders) and are accepted here as they are; every
other table and key is the daemon's, checked here, and anything unknown is refused. Every
error reads ``file: table.key: what is wrong``. The reference of all tables and keys is in
``docs/daemon.md``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.errors import ConfigError

Check = Callable[[Any], Any]

_FOREIGN_TABLES = ("vehicle", "controller")


# ----------------------------------------------------------------------- checkers
def _number(lo: float | None = None, hi: float | None = None, *, open_lo: bool = False) -> Check:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"expected a number, got {v!r}")
        x = float(v)
        if not math.isfinite(x):
            raise ValueError(f"expected a finite number, got {v!r}")
        if lo is not None and (x <= lo if open_lo else x < lo):
            raise ValueError(f"must be {'>' if open_lo else '>='} {lo}, got {v!r}")
        if hi is not None and x > hi:
            raise ValueError(f"must be <= {hi}, got {v!r}")
        return x

    return check


def _integer(lo: int, hi: int) -> Check:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"expected an integer, got {v!r}")
        if not lo <= v <= hi:
            raise ValueError(f"must be in [{lo}, {hi}], got {v!r}")
        return int(v)

    return check


def _boolean(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {v!r}")
    return v


def _string(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"expected a string, got {v!r}")
    return v


def _choice(*options: str) -> Check:
    def check(v: Any) -> str:
        if v not in options:
            raise ValueError(f"expected one of {', '.join(map(repr, options))}, got {v!r}")
        return str(v)

    return check


def _vector3(v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise ValueError(f"expected a list of 3 numbers, got {v!r}")
    num = _number()
    a, b, c = (num(x) for x in v)
    return (a, b, c)


def _cpus(v: Any) -> tuple[int, ...]:
    if not isinstance(v, list) or not all(
        isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in v
    ):
        raise ValueError(f"expected a list of CPU numbers >= 0, got {v!r}")
    return tuple(int(c) for c in v)


def _ints(n: int, lo: int, hi: int) -> Check:
    def check(v: Any) -> tuple[int, ...]:
        if (
            not isinstance(v, list)
            or len(v) != n
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise ValueError(f"expected a list of {n} integers, got {v!r}")
        if not all(lo <= x <= hi for x in v):
            raise ValueError(f"each must be in [{lo}, {hi}], got {v!r}")
        if len(set(v)) != n:
            raise ValueError(f"must be distinct, got {v!r}")
        return tuple(int(x) for x in v)

    return check


def _f(default: Any, check: Check, doc: str) -> Any:
    return field(default=default, metadata={"check": check, "doc": doc})


# ----------------------------------------------------------------------- tables
@dataclass(frozen=True, slots=True)
class LinkConfig:
    """``[link]``: the serial device."""

    device: str = _f("/dev/ttyS1", _string, "serial device path")
    baud: int = _f(921600, _integer(1200, 12_000_000), "baud rate, symbols/s")
    reconnect_initial_s: float = _f(0.05, _number(0.001, 60.0), "first reconnect delay, s")
    reconnect_max_s: float = _f(2.0, _number(0.001, 600.0), "largest reconnect delay, s")
    write_queue_bytes: int = _f(2048, _integer(280, 1 << 20), "write queue bound, bytes")


@dataclass(frozen=True, slots=True)
class MavlinkConfig:
    """``[mavlink]``: identities, streams, commands."""

    autopilot_system_id: int = _f(1, _integer(1, 255), "autopilot system id")
    autopilot_component_id: int = _f(1, _integer(1, 255), "autopilot component id")
    component_id: int = _f(191, _integer(1, 255), "own component id")
    state_source: str = _f("odometry", _choice("odometry", "composite"), "state messages")
    stream_rate_hz: float = _f(100.0, _number(1.0, 1000.0), "requested state rate, Hz")
    request_streams: bool = _f(True, _boolean, "send MAV_CMD_SET_MESSAGE_INTERVAL")
    command_timeout_s: float = _f(0.5, _number(0.01, 10.0), "COMMAND_ACK timeout, s")
    command_retries: int = _f(3, _integer(0, 20), "re-sends of an unacknowledged command")
    timesync_period_s: float = _f(1.0, _number(0.1, 60.0), "TIMESYNC request period, s")


@dataclass(frozen=True, slots=True)
class SupervisorConfig:
    """``[supervisor]``: staleness, plan and hold limits, the plausibility box."""

    state_stale_s: float = _f(0.035, _number(0.001, 1.0), "state older than this is stale, s")
    hold_max_s: float = _f(0.3, _number(0.0, 0.9), "longest HOLD before FAILSAFE, s")
    link_timeout_s: float = _f(3.0, _number(0.1, 60.0), "no autopilot HEARTBEAT: link down, s")
    plan_timeout_s: float = _f(
        0.035, _number(0.0, 1.0, open_lo=True), "no new certified plan this long: HOLD, s"
    )
    max_position_error_m: float = _f(
        20.0, _number(0.0, 1000.0, open_lo=True), "plausible: norm of position − set-point, m"
    )
    max_speed_m_s: float = _f(5.0, _number(0.0, 100.0, open_lo=True), "plausible: speed, m/s")
    max_tilt_rad: float = _f(
        0.6, _number(0.0, math.pi, open_lo=True), "plausible: largest roll or pitch magnitude, rad"
    )
    max_rate_rad_s: float = _f(
        4.0, _number(0.0, 100.0, open_lo=True), "plausible: norm of body rates, rad/s"
    )


@dataclass(frozen=True, slots=True)
class ReferenceConfig:
    """``[reference]``: the set-point and the box that limits set-point updates."""

    position_ned_m: tuple[float, float, float] = _f((0.0, 0.0, -1.5), _vector3, "NED, m")
    yaw_rad: float = _f(0.0, _number(-math.pi, math.pi), "reference yaw, rad")
    box_min_ned_m: tuple[float, float, float] = _f((-5.0, -5.0, -5.0), _vector3, "NED, m")
    box_max_ned_m: tuple[float, float, float] = _f((5.0, 5.0, 0.0), _vector3, "NED, m")
    accept_setpoints: bool = _f(True, _boolean, "accept SET_POSITION_TARGET_LOCAL_NED")


@dataclass(frozen=True, slots=True)
class OffboardConfig:
    """``[offboard]``: the OFFBOARD/arm handshake (off by default: never arms)."""

    enable: bool = _f(False, _boolean, "request OFFBOARD after streaming")
    arm: bool = _f(False, _boolean, "then arm if not armed")
    stream_before_s: float = _f(1.0, _number(1.0, 30.0), "setpoints streamed first, s")
    retry_period_s: float = _f(1.0, _number(0.1, 30.0), "re-request period, s")


@dataclass(frozen=True, slots=True)
class RealtimeConfig:
    """``[realtime]``: real-time hygiene, each switchable; failures are reported, not fatal."""

    gc_freeze: bool = _f(True, _boolean, "gc.freeze() and no automatic GC while running")
    sched_fifo_priority: int = _f(0, _integer(0, 99), "SCHED_FIFO priority, 0 = off")
    cpu_affinity: tuple[int, ...] = _f((), _cpus, "CPUs to run on, [] = all")
    mlockall: bool = _f(False, _boolean, "mlockall(MCL_CURRENT | MCL_FUTURE)")


@dataclass(frozen=True, slots=True)
class RecordingConfig:
    """``[recording]``: the tick log and the .tlog."""

    log_dir: str = _f("", _string, "directory for logs, '' = no recording")
    tick_log: bool = _f(True, _boolean, "write the tick log")
    tlog: bool = _f(True, _boolean, "write raw MAVLink traffic")
    flush_period_s: float = _f(0.2, _number(0.01, 10.0), "hand-off period to the writer, s")
    fsync_period_s: float = _f(1.0, _number(0.0, 60.0), "fsync period, s (0 = never)")


@dataclass(frozen=True, slots=True)
class LoopConfig:
    """``[loop]``: the tick."""

    lockstep: bool = _f(False, _boolean, "tick on each new state, not the clock")
    period_s: float = _f(0.0, _number(0.0, 1.0), "tick period, s (0 = the controller's)")
    status_period_s: float = _f(1.0, _number(0.1, 60.0), "STATUS/summary period, s")


@dataclass(frozen=True, slots=True)
class OutputConfig:
    """``[output]``: where the actuator commands go."""

    backend: str = _f(
        "mavlink", _choice("mavlink", "can"), "SET_ACTUATOR_CONTROL_TARGET or DroneCAN"
    )


@dataclass(frozen=True, slots=True)
class CanConfig:
    """``[can]``: the DroneCAN bus and node (used with ``[output] backend = "can"``)."""

    interface: str = _f("socketcan", _choice("socketcan", "slcan", "virtual"), "python-can bus")
    channel: str = _f("can0", _string, "socketcan interface, slcan serial device, virtual name")
    bitrate: int = _f(1_000_000, _integer(10_000, 1_000_000), "CAN bit rate, bit/s")
    serial_baud: int = _f(921600, _integer(9600, 12_000_000), "slcan serial baud, symbols/s")
    node_id: int = _f(100, _integer(1, 127), "own DroneCAN node id")
    priority: int = _f(8, _integer(0, 31), "command transfer priority (0 highest)")
    node_status_priority: int = _f(24, _integer(0, 31), "NodeStatus priority")
    esc_indices: tuple[int, ...] = _f((0, 1, 2), _ints(3, 0, 19), "RawCommand index of fans 1-3")
    actuator_ids: tuple[int, ...] = _f(
        (1, 2, 3, 4, 5, 6), _ints(6, 0, 255), "actuator ids: fan 1 flap a, b, fan 2 a, b, ..."
    )
    status_timeout_s: float = _f(0.5, _number(0.05, 10.0), "no esc/actuator Status: silent, s")
    failsafe_command_s: float = _f(0.5, _number(0.0, 5.0), "FAILSAFE: descent command for, s")
    failsafe_thrust_fraction: float = _f(
        0.9, _number(0.0, 1.0), "FAILSAFE: fan thrust, fraction of hover trim"
    )
    stop_command_s: float = _f(0.1, _number(0.0, 1.0), "then zero thrust for, s; then silence")
    max_queued_frames: int = _f(64, _integer(8, 4096), "send queue bound, frames")
    record: bool = _f(True, _boolean, "candump .log under the log directory")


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
        The TOML file (the controller reads its own tables from it).
    vehicle, controller : Mapping
        The raw ``[vehicle]`` and ``[controller]`` tables (owned by :mod:`mpc`).
    """

    path: Path
    vehicle: Mapping[str, Any]
    controller: Mapping[str, Any]
    link: LinkConfig = field(default_factory=LinkConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    offboard: OffboardConfig = field(default_factory=OffboardConfig)
    realtime: RealtimeConfig = field(default_factory=RealtimeConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    can: CanConfig = field(default_factory=CanConfig)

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
            changes[name] = _build(f"{self.path} (command line)", name, _TABLES[name], raw, current)
        cfg = dataclasses.replace(self, **changes)
        _cross_check_tables(f"{self.path} (command line)", cfg)
        return cfg


def _build(where: str, name: str, cls: type[Any], raw: Mapping[str, Any], base: Any = None) -> Any:
    known = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in known:
            raise ConfigError(
                f"{where}: {name}.{key}: unknown key (known: {', '.join(sorted(known))})"
            )
        try:
            values[key] = known[key].metadata["check"](value)
        except ValueError as exc:
            raise ConfigError(f"{where}: {name}.{key}: {exc}") from None
    obj = cls(**values) if base is None else dataclasses.replace(base, **values)
    _cross_check(where, name, obj)
    return obj


def _cross_check(where: str, name: str, obj: Any) -> None:
    if isinstance(obj, LinkConfig) and obj.reconnect_max_s < obj.reconnect_initial_s:
        raise ConfigError(f"{where}: link.reconnect_max_s: must be >= link.reconnect_initial_s")
    if isinstance(obj, ReferenceConfig):
        lo, hi, p = obj.box_min_ned_m, obj.box_max_ned_m, obj.position_ned_m
        for i, axis in enumerate("xyz"):
            if lo[i] > hi[i]:
                raise ConfigError(
                    f"{where}: reference.box_min_ned_m: {axis} {lo[i]} > box_max_ned_m {hi[i]}"
                )
            if not lo[i] <= p[i] <= hi[i]:
                raise ConfigError(
                    f"{where}: reference.position_ned_m: {axis} = {p[i]} is outside the box"
                    f" [{lo[i]}, {hi[i]}]"
                )
    if isinstance(obj, OffboardConfig) and obj.arm and not obj.enable:
        raise ConfigError(f"{where}: offboard.arm: needs offboard.enable = true")
    del name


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
    where = str(path)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: invalid TOML: {exc}") from None
    tables: dict[str, Any] = {}
    for name, raw in doc.items():
        if name not in _TABLES and name not in _FOREIGN_TABLES:
            known = ", ".join(sorted((*_TABLES, *_FOREIGN_TABLES)))
            raise ConfigError(f"{where}: {name}: unknown table (known: {known})")
        if not isinstance(raw, dict):
            raise ConfigError(f"{where}: {name}: expected a table, got {raw!r}")
        if name in _TABLES:
            tables[name] = _build(where, name, _TABLES[name], raw)
    for name in _FOREIGN_TABLES:
        if name not in doc:
            raise ConfigError(f"{where}: {name}: missing table (the controller needs it)")
    cfg = DaemonConfig(
        path=Path(path), vehicle=doc["vehicle"], controller=doc["controller"], **tables
    )
    _cross_check_tables(where, cfg)
    return cfg


def load_config(path: Path | str) -> DaemonConfig:
    """Read and validate a TOML file (see :func:`parse_config`)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return parse_config(text, p)


def describe_tables() -> dict[str, list[tuple[str, Any, str]]]:
    """Every daemon table's keys as ``(key, default, doc)`` (for docs and ``--help``)."""
    return {
        name: [(f.name, f.default, f.metadata["doc"]) for f in dataclasses.fields(cls)]
        for name, cls in _TABLES.items()
    }
