"""The daemon's tick log as a ULog file (``ihmpc export LOG --ulog OUT.ulg``), for PX4's tools.

What goes where (docs/ulog.md has the tables):

- every tick record is one message in each of four topics (:data:`TOPICS`): ``ihmpc_tick``
  (timing and status scalars, ``t_s`` itself as a double), ``ihmpc_state`` (state, x,
  reference, effective reference), ``ihmpc_input`` (u, actuator controls) and ``ihmpc_can``
  (the DroneCAN status). Every field of :data:`daemon.ticklog.TICK_DTYPE` is in exactly one
  of them, byte for byte in its own type (float32 stays ``float``, NaN payloads kept); the
  12-vectors and ``u`` are cut into 3-vectors that each have one unit and frame
  (``state_position_ned_m[3]``, …), in the record's order;
- the ULog ``timestamp`` is ``round(t_s · 1e6)`` µs. Where ``t_s`` goes back (or is not a
  time) the timestamp is held at the last one, since ULog requires a topic's timestamps not
  to go back; ``t_s`` keeps the recorded value, each such run is a logged WARNING and the
  summary counts the records;
- units: ULog has no unit field, so each field's unit is an info message
  ``unit.<topic>.<field>`` (``"s"``, ``"m/s"``, ``"1"`` for dimensionless); the codes of
  ``mode`` and ``status`` are ``enum.ihmpc_tick.mode`` / ``.status``;
- the tick log's JSON header is info ``tick_log.<key>``; ``sys_name`` is ``ihmpcd``,
  ``ver_sw`` this package's version, ``time_ref_utc`` 0 (PX4's meaning: the offset of local
  time from UTC, s — the times here are not local);
- the daemon's TOML config (the header's ``config_text``, else ``--config``, else the file the
  header's ``config`` names) is the multi info ``config_toml`` (its exact text, in pieces) and,
  flattened, parameters (numbers as ``float`` / ``int32``, booleans 0/1, named
  ``controller.decay_per_s``) and info ``cfg.<table>.<key>`` (strings, lists, dates);
- supervisor transitions and the other events of the ``.events`` file beside the tick log are
  logged strings at their times (HOLD and FAILSAFE WARNING, the rest INFO); without that file
  (or with one that has no transitions, as before the daemon wrote them) the transitions
  are derived from the ``mode`` column, without their reasons;
- records lost inside the tick log (``tick`` jumps by more than ``1 + missed``) are dropouts.

:func:`build_ulog` is the whole conversion, bytes out (no I/O); :func:`export_ulog` finds and
reads the files and writes the result.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import logging
import math
import os
import re
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from daemon.ticklog import EVENTS_SUFFIX, STATUS_CODES, TICK_DTYPE, TickLog, read_tick_log

from .ulog_writer import LogLevel, ULogError, ULogWriter, packed_dtype

logger = logging.getLogger(__name__)

__all__ = [
    "TOPICS",
    "ConfigEntries",
    "EventLog",
    "ExportError",
    "ExportSummary",
    "LoggedEvent",
    "Topic",
    "TopicField",
    "build_ulog",
    "derived_transitions",
    "export_ulog",
    "find_tick_log",
    "flatten_config",
    "format_summary",
    "parse_events",
    "records_from_columns",
    "topic_dtype",
    "ulog_timestamps",
]

SYS_NAME = "ihmpcd"
#: The multi info message with the config's TOML text.
CONFIG_KEY = "config_toml"
#: Supervisor states whose entry is logged as a WARNING.
WARNING_MODES = frozenset({"HOLD", "FAILSAFE"})
#: Held-timestamp runs reported one by one as logged messages; the rest in one more.
MAX_HELD_MESSAGES = 20


class ExportError(ValueError):
    """The log cannot be exported: no tick log, two of them, an unreadable file."""


@dataclass(frozen=True, slots=True)
class TopicField:
    """One field of a ULog topic: elements ``start`` … ``start + count`` of the tick field
    ``source`` (``count`` 0: the whole field, scalar or array), in ``unit``."""

    name: str
    source: str
    unit: str
    start: int = 0
    count: int = 0


@dataclass(frozen=True, slots=True)
class Topic:
    """A ULog topic made of tick fields; every record gives one message."""

    name: str
    fields: tuple[TopicField, ...]


def _twelve(source: str, position: str, velocity: str) -> tuple[TopicField, ...]:
    """A 12-vector (docs/conventions.md order) as four 3-vectors, one unit each."""
    return (
        TopicField(f"{source}_{position}", source, "m", 0, 3),
        TopicField(f"{source}_{velocity}", source, "m/s", 3, 3),
        TopicField(f"{source}_attitude_rpy_rad", source, "rad", 6, 3),
        TopicField(f"{source}_rates_frd_rad_s", source, "rad/s", 9, 3),
    )


#: The topics, in the order of their messages each tick. Names keep the tick field's name as
#: prefix; "1" is the unit of dimensionless values (counts, flags, codes, normalised controls).
TOPICS: tuple[Topic, ...] = (
    Topic(
        "ihmpc_tick",
        (
            TopicField("t_s", "t_s", "s"),
            TopicField("tick", "tick", "1"),
            TopicField("mode", "mode", "1"),
            TopicField("status", "status", "1"),
            TopicField("certified", "certified", "1"),
            TopicField("sent", "sent", "1"),
            TopicField("iterations", "iterations", "1"),
            TopicField("missed", "missed", "1"),
            TopicField("lateness_s", "lateness_s", "s"),
            TopicField("compute_s", "compute_s", "s"),
            TopicField("solve_time_s", "solve_time_s", "s"),
            TopicField("state_age_s", "state_age_s", "s"),
            TopicField("latency_s", "latency_s", "s"),
            TopicField("cost", "cost", "1"),
            TopicField("crc", "crc", "1"),
        ),
    ),
    Topic(
        "ihmpc_state",
        _twelve("state", "position_ned_m", "velocity_ned_m_s")
        + _twelve("x", "position_heading_m", "velocity_heading_m_s")
        + _twelve("reference", "position_ned_m", "velocity_ned_m_s")
        + _twelve("effective_reference", "position_ned_m", "velocity_ned_m_s"),
    ),
    Topic(
        "ihmpc_input",
        (
            TopicField("u_fan1_thrust_n", "u", "N", 0, 3),
            TopicField("u_fan2_thrust_n", "u", "N", 3, 3),
            TopicField("u_fan3_thrust_n", "u", "N", 6, 3),
            TopicField("actuators_group0", "actuators", "1", 0, 8),
            TopicField("actuators_group1", "actuators", "1", 8, 8),
        ),
    ),
    Topic(
        "ihmpc_can",
        (
            TopicField("esc_rpm", "esc_rpm", "rev/min"),
            TopicField("esc_current_a", "esc_current_a", "A"),
            TopicField("esc_age_s", "esc_age_s", "s"),
            TopicField("servo_position_rad", "servo_position_rad", "rad"),
            TopicField("servo_age_s", "servo_age_s", "s"),
        ),
    ),
)
#: Fields of a newer tick log that :data:`TICK_DTYPE` does not know go here, as they are.
EXTRA_TOPIC = "ihmpc_extra"
_INPUT = 2  # ihmpc_input's place in TOPICS


def topics_for(motors: int | None) -> tuple[Topic, ...]:
    """:data:`TOPICS` for the vehicle that flew: the Flying Platform's (``motors`` None), or
    a multirotor's, whose ``u`` holds ``motors`` rotor thrusts (``u_motor_thrust_n``, PX4's
    motor order) and NaN after them (``u_unused``, kept so that every byte goes back)."""
    if motors is None:
        return TOPICS
    width = TICK_DTYPE["u"].shape[0]
    if not 0 < motors <= width:
        raise ValueError(f"{motors} motors: the tick log's u has room for 1 to {width}")
    fields = [TopicField("u_motor_thrust_n", "u", "N", 0, motors)]
    if motors < width:
        fields.append(TopicField("u_unused", "u", "N", motors, width - motors))
    actuators = [f for f in TOPICS[_INPUT].fields if f.source == "actuators"]
    inputs = Topic(TOPICS[_INPUT].name, (*fields, *actuators))
    return (*TOPICS[:_INPUT], inputs, *TOPICS[_INPUT + 1 :])


def topic_dtype(topic: Topic, source: np.dtype[Any] = TICK_DTYPE) -> np.dtype[Any]:
    """The ULog layout of ``topic``: ``timestamp`` (uint64, µs), then its fields."""
    fields: list[tuple[Any, ...]] = [("timestamp", "<u8")]
    for f in topic.fields:
        sub = source[f.source]
        if f.count:
            fields.append((f.name, sub.base, (f.count,)))
        else:
            fields.append((f.name, sub.base, sub.shape) if sub.shape else (f.name, sub.base))
    return packed_dtype(fields)


def records_from_columns(columns: Mapping[str, Mapping[str, npt.NDArray[Any]]]) -> Any:
    """Tick records (:data:`TICK_DTYPE`) from the columns of the topics, as pyulog gives them
    (``{topic: {"t_s": …, "state_position_ned_m[0]": …}}``): the inverse of the export.

    Raises
    ------
    KeyError
        A topic or a column is missing.
    ValueError
        The topics do not have the same number of messages.
    """
    n = len(columns[TOPICS[0].name]["timestamp"])
    out = np.zeros(n, dtype=TICK_DTYPE)
    inputs = columns[TOPICS[_INPUT].name]
    motors = sum(1 for name in inputs if name.startswith("u_motor_thrust_n["))
    for topic in topics_for(motors or None):
        cols = columns[topic.name]
        if len(cols["timestamp"]) != n:
            raise ValueError(f"{topic.name}: {len(cols['timestamp'])} messages, not {n}")
        for f in topic.fields:
            target = out[f.source]
            if target.ndim == 1:
                target[...] = cols[f.name]
                continue
            width = f.count or target.shape[1]
            for i in range(width):
                target[:, f.start + i] = cols[f"{f.name}[{i}]"]
    return out


def ulog_timestamps(t_s: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.uint64], Any]:
    """ULog timestamps of the ticks: ``round(t_s · 1e6)`` µs (ties to even), held at the
    previous one where ``t_s`` goes back or is not a time (NaN, negative).

    Returns
    -------
    timestamps_us : ndarray of uint64
        Non-decreasing, as ULog requires; leading records without a time take the first
        valid timestamp (0 when none is).
    held : ndarray of bool
        The records whose timestamp is not their own ``t_s``.
    """
    t = np.asarray(t_s, dtype=np.float64)
    raw = np.full(len(t), -1, dtype=np.int64)
    ok = np.isfinite(t) & (t >= 0) & (t < 9e12)  # 9e12 s in µs still fits an int64
    raw[ok] = np.rint(t[ok] * 1e6).astype(np.int64)
    held_at = np.maximum.accumulate(raw) if len(raw) else raw
    first = int(raw[ok][0]) if ok.any() else 0
    held_at = np.where(held_at < 0, first, held_at)
    return held_at.astype(np.uint64), held_at != raw


@dataclass(frozen=True, slots=True)
class LoggedEvent:
    """A logged string: when (the tick log's clock, s), how important, what."""

    t_s: float
    level: LogLevel
    text: str
    transition: bool = False


@dataclass(frozen=True, slots=True)
class EventLog:
    """What an events file gave: the events in time order, the lines skipped, its name."""

    events: tuple[LoggedEvent, ...]
    malformed: int
    source: str


def parse_events(lines: Iterable[bytes | str], source: str = "events") -> EventLog:
    """The events of a ``.events`` file (JSON lines, ``daemon.ticklog.EVENTS_SUFFIX``).

    A transition (``{"t_s", "kind": "transition", "old", "new", "reason"}``) reads
    ``supervisor OLD -> NEW: REASON``, WARNING when it enters HOLD or FAILSAFE; any other kind
    ``KIND: TEXT``, INFO. A line that is not such an object (bad JSON or UTF-8, no finite
    ``t_s`` ≥ 0, no kind, a transition without ``old``/``new``, a line cut short) is skipped
    and counted; blank lines are ignored. Sorted by time (stable).
    """
    events: list[LoggedEvent] = []
    malformed = 0
    for line in lines:
        try:
            text = line.decode("utf-8") if isinstance(line, bytes) else line
            if not text.strip():
                continue
            obj = json.loads(text)
            event = _event(obj)
        except (UnicodeDecodeError, ValueError, TypeError):
            malformed += 1
            continue
        events.append(event)
    events.sort(key=lambda e: e.t_s)
    return EventLog(tuple(events), malformed, source)


def _event(obj: object) -> LoggedEvent:
    """One events-file object as a logged event; ValueError if it is not one."""
    if not isinstance(obj, dict):
        raise ValueError("not an object")
    t = obj.get("t_s")
    if isinstance(t, bool) or not isinstance(t, int | float) or not 0 <= t < 9e12:
        raise ValueError("no time")  # NaN fails the comparison too
    kind = obj.get("kind")
    if not isinstance(kind, str) or not kind:
        raise ValueError("no kind")
    if kind == "transition":
        old, new, reason = obj.get("old"), obj.get("new"), obj.get("reason")
        if not isinstance(old, str) or not isinstance(new, str):
            raise ValueError("a transition without old and new")
        text = f"supervisor {old} -> {new}"
        if reason:
            text += f": {reason}"
        level = LogLevel.WARNING if new in WARNING_MODES else LogLevel.INFO
        return LoggedEvent(float(t), level, text, transition=True)
    detail = obj.get("text")
    text = kind if detail in (None, "") else f"{kind}: {detail}"
    return LoggedEvent(float(t), LogLevel.INFO, text)


def _mode_names(header: Mapping[str, Any]) -> list[str]:
    names = header.get("mode_names")
    if isinstance(names, list) and all(isinstance(n, str) for n in names):
        return names
    from daemon.supervisor import Mode  # an older log: the codes are the daemon's Mode

    return [m.name for m in sorted(Mode)]


def _status_names(header: Mapping[str, Any]) -> dict[int, str]:
    names = header.get("status_names")
    if isinstance(names, dict):
        try:
            return {int(k): str(v) for k, v in names.items()}
        except ValueError:
            pass
    return {v: k for k, v in STATUS_CODES.items()}


def derived_transitions(
    records: npt.NDArray[Any], mode_names: Sequence[str], timestamps_us: npt.NDArray[np.uint64]
) -> EventLog:
    """Supervisor transitions from the changes of the ``mode`` column (no reasons), at the
    ULog timestamps of the first record in each new mode."""

    def name(code: int) -> str:
        return mode_names[code] if 0 <= code < len(mode_names) else f"mode {code}"

    mode = records["mode"].astype(np.int64)
    events = []
    for k in (np.flatnonzero(mode[1:] != mode[:-1]) + 1).tolist():
        new = name(int(mode[k]))
        level = LogLevel.WARNING if new in WARNING_MODES else LogLevel.INFO
        text = f"supervisor {name(int(mode[k - 1]))} -> {new}"
        t_s = int(timestamps_us[k]) / 1e6
        events.append(LoggedEvent(t_s, level, text, transition=True))
    return EventLog(tuple(events), 0, "the mode column")


@dataclass(frozen=True, slots=True)
class ConfigEntries:
    """A config flattened: parameters (``int`` for int32 and booleans, ``float``), strings
    (for info ``cfg.<name>``), keys left out (a name used twice or too long)."""

    parameters: tuple[tuple[str, int | float], ...]
    strings: tuple[tuple[str, str], ...]
    skipped: tuple[str, ...] = ()


_NOT_IN_NAME = re.compile(r"[^A-Za-z0-9_\-]")


def flatten_config(table: Mapping[str, Any]) -> ConfigEntries:
    """A TOML table flattened to dotted names (``controller.decay_per_s``).

    Integers that fit int32, booleans (0/1) and floats that fit float32 are parameters; the
    rest (strings, lists and arrays of tables as JSON, dates, larger numbers) are strings.
    Characters a ULog key cannot hold become ``_``.
    """
    params: list[tuple[str, int | float]] = []
    strings: list[tuple[str, str]] = []
    skipped: list[str] = []
    seen: set[str] = set()
    f32_max = float(np.finfo(np.float32).max)

    def walk(t: Mapping[str, Any], prefix: str) -> None:
        for key, value in t.items():
            part = _NOT_IN_NAME.sub("_", str(key)) or "_"
            name = f"{prefix}{part}"
            if isinstance(value, Mapping):
                walk(value, name + ".")
                continue
            if not re.match(r"[A-Za-z_]", name):
                name = "_" + name
            if name in seen:
                skipped.append(name)
                continue
            seen.add(name)
            fits = (isinstance(value, int) and -(2**31) <= value < 2**31) or (
                isinstance(value, float) and not (math.isfinite(value) and abs(value) > f32_max)
            )
            if isinstance(value, bool):
                params.append((name, int(value)))
            elif fits:
                params.append((name, value))
            elif isinstance(value, str):
                strings.append((name, value))
            elif isinstance(value, list):
                strings.append((name, json.dumps(value, default=str, ensure_ascii=False)))
            else:  # a large number, a date or time
                strings.append((name, str(value)))

    walk(table, "")
    return ConfigEntries(tuple(params), tuple(strings), tuple(skipped))


@dataclass(frozen=True, slots=True)
class ExportSummary:
    """What an export wrote (:func:`format_summary` words it)."""

    source: str
    records: int
    topics: tuple[str, ...]
    parameters: int
    config_strings: int
    config_source: str
    config_messages: int
    info: int
    logged: int
    events: int
    transitions: int
    events_source: str
    events_derived: bool
    malformed_events: int
    dropouts: int
    held_timestamps: int
    skipped_config_keys: int
    missing_fields: tuple[str, ...]
    size_bytes: int
    output: str = ""


def build_ulog(
    log: TickLog,
    *,
    source: str = "tick log",
    events: EventLog | None = None,
    config_text: str | None = None,
    config_source: str = "",
    version: str | None = None,
) -> tuple[bytes, ExportSummary]:
    """The ULog file of a tick log (the module docstring says what goes where).

    Parameters
    ----------
    log : TickLog
        From :func:`daemon.ticklog.read_tick_log`.
    source : str
        The tick log's name, for the info messages and the summary.
    events : EventLog or None
        The ``.events`` file's events (:func:`parse_events`); None (no file), or a file
        without transitions: the transitions are derived from the ``mode`` column.
    config_text : str or None
        The daemon's TOML config; None: no parameters.
    config_source : str
        Where ``config_text`` comes from, for the summary.
    version : str or None
        ``ver_sw``; None: this package's installed version.

    Returns
    -------
    bytes, ExportSummary
        The file and what it holds.
    """
    header = log.header
    recs, extra = _records(log)
    n = len(recs)
    ts_us, held = ulog_timestamps(recs["t_s"])
    sidecar = "" if events is None else events.source
    events, derived = _transitions(events, derived_transitions(recs, _mode_names(header), ts_us))
    table, problem = _parse_config(config_text, config_source)
    motors = _motors(table)
    topics, dtypes = _topics(extra, motors)

    w = ULogWriter()
    starts = [int(ts_us[0])] if n else []
    starts += [_us(e.t_s) for e in events.events[:1]]  # sorted: the first is the earliest
    out = bytearray(w.header(min(starts, default=0)))
    for topic, dt in zip(topics, dtypes, strict=True):
        out += w.format(topic.name, dt)
    infos = _info_items(header, log, source, events, sidecar, derived, config_source, version)
    infos.append(
        ("export.vehicle", "flying_platform" if motors is None else f"multirotor, {motors} motors")
    )
    infos += [(f"unit.{t.name}.timestamp", "us") for t in topics]
    infos += [(f"unit.{t.name}.{f.name}", f.unit) for t in topics for f in t.fields if f.unit]
    config = _config_messages(w, config_text, table, problem, infos)
    out += config.data

    ids = []
    for topic in topics:
        msg_id, message = w.add_logged(topic.name)
        ids.append(msg_id)
        out += message
    # Between the ticks' messages: (before record k, order at k, the message).
    dropouts = _dropouts(recs, header)
    inserts = [(k, 0, w.dropout(ms)) for k, ms in dropouts]
    held_texts = _held_messages(recs, ts_us, held)
    inserts += [(k, 1, w.logging(LogLevel.WARNING, int(ts_us[k]), t)) for k, t in held_texts]
    event_us = np.array([_us(e.t_s) for e in events.events], dtype=np.uint64)
    positions = np.searchsorted(ts_us, event_us, side="right").tolist()  # after ticks ≤ it
    for k, event, t_us in zip(positions, events.events, event_us.tolist(), strict=True):
        inserts.append((k, 2, w.logging(event.level, t_us, _fit(event.text))))
    inserts.sort(key=lambda item: (item[0], item[1]))  # stable: events keep their order
    # Each tick's messages side by side (one row a record), so the topics interleave.
    rows = [w.data_rows(msg_id, _topic_records(topic, dt, recs, extra, ts_us))
            for topic, dt, msg_id in zip(topics, dtypes, ids, strict=True)]  # fmt: skip
    block = np.hstack(rows) if n else np.zeros((0, 0), dtype=np.uint8)
    done = 0
    for k, _, message in inserts:
        if k > done:
            out += block[done:k].tobytes()
            done = k
        out += message
    out += block[done:].tobytes()

    summary = ExportSummary(
        source=source,
        records=n,
        topics=tuple(t.name for t in topics),
        parameters=config.parameters,
        config_strings=config.strings,
        config_source=config_source if config_text is not None else "",
        config_messages=config.multi_info,
        info=config.info,
        logged=len(held_texts) + len(events.events),
        events=len(events.events),
        transitions=sum(e.transition for e in events.events),
        events_source=sidecar,
        events_derived=derived,
        malformed_events=events.malformed,
        dropouts=len(dropouts),
        held_timestamps=int(held.sum()),
        skipped_config_keys=config.skipped,
        missing_fields=log.missing_fields,
        size_bytes=len(out),
    )
    return bytes(out), summary


def _transitions(events: EventLog | None, column: EventLog) -> tuple[EventLog, bool]:
    """The events to log and whether their transitions come from the mode column: those of
    the events file, else (no file, or one without transitions) the column's."""
    if events is None:
        return column, True
    if column.events and not any(e.transition for e in events.events):
        merged = sorted(events.events + column.events, key=lambda e: e.t_s)
        return EventLog(tuple(merged), events.malformed, events.source), True
    logged = sum(e.transition for e in events.events)
    if logged < len(column.events):  # a transition and its way back within a tick: never fewer
        logger.warning(
            "%s: %d transitions, fewer than the %d changes of the mode column",
            events.source,
            logged,
            len(column.events),
        )
    return events, False


def _motors(table: Mapping[str, Any] | None) -> int | None:
    """The rotor count of the config's multirotor; None for the Flying Platform, or without a
    config (logs from before the multirotors)."""
    vehicle = (table or {}).get("vehicle")
    if not isinstance(vehicle, dict) or vehicle.get("kind") != "multirotor":
        return None
    rotors = vehicle.get("rotors")
    width = TICK_DTYPE["u"].shape[0]
    if not isinstance(rotors, list) or not 0 < len(rotors) <= width:
        logger.warning("the config's multirotor has no usable rotor table: u exported as fans")
        return None
    return len(rotors)


def _topics(extra: Any, motors: int | None) -> tuple[list[Topic], list[np.dtype[Any]]]:
    """The vehicle's topics (:func:`topics_for`) and their layouts, plus :data:`EXTRA_TOPIC`
    for a newer log's fields."""
    topics = list(topics_for(motors))
    dtypes = [topic_dtype(t) for t in topics]
    if extra is not None:
        topic = Topic(EXTRA_TOPIC, tuple(TopicField(n, n, "") for n in extra.dtype.names))
        try:
            dtypes.append(topic_dtype(topic, extra.dtype))
            topics.append(topic)
        except ULogError as exc:
            logger.warning("fields of a newer tick log left out: %s", exc)
    return topics, dtypes


@dataclass(frozen=True, slots=True)
class _Definitions:
    data: bytes
    info: int
    strings: int
    multi_info: int
    parameters: int
    skipped: int


def _config_messages(
    w: ULogWriter,
    text: str | None,
    table: dict[str, Any] | None,
    problem: str | None,
    infos: list[tuple[str, Any]],
) -> _Definitions:
    """The info messages (``infos``, the enums and the config's strings), the config text
    (multi info) and the parameters, with their counts."""
    entries = flatten_config(table) if table is not None else ConfigEntries((), ())
    if problem:
        infos = [*infos, ("export.config_problem", problem)]
    out = bytearray()
    skipped = list(entries.skipped)
    strings = info = 0
    for name, value in entries.strings:
        try:
            out += w.info(f"cfg.{name}", value)
            strings += 1
        except ULogError:
            skipped.append(name)
    for key, value in infos:
        try:
            out += w.info(key, value)
            info += 1
        except ULogError as exc:  # a header key too long, a number beyond int64
            logger.warning("info %s left out: %s", key, exc)
    multi_info = 0
    if text is not None:
        chunks = w.info_multiple_text(CONFIG_KEY, text)
        multi_info = _count_messages(chunks)
        out += chunks
    parameters = 0
    for name, number in entries.parameters:
        try:
            out += w.parameter(name, number)
            parameters += 1
        except ULogError:
            skipped.append(name)
    if skipped:
        logger.warning("config keys left out (a name used twice or too long): %s", skipped)
    return _Definitions(bytes(out), info + strings, strings, multi_info, parameters, len(skipped))


def _records(log: TickLog) -> tuple[Any, Any]:
    """The records as :data:`TICK_DTYPE` (absent fields NaN / 0) and, for a newer log,
    its fields TICK_DTYPE does not know (None: there are none)."""
    recs = log.current_records()
    if recs.dtype == TICK_DTYPE:
        return recs, None
    names = recs.dtype.names or ()
    known = TICK_DTYPE.names or ()
    full = np.zeros(len(recs), dtype=TICK_DTYPE)
    for name in known:
        if name in names:
            full[name] = recs[name]
        elif full.dtype[name].base.kind == "f":
            full[name] = np.nan
    unknown = [n for n in names if n not in known]
    return full, recs[unknown] if unknown else None


def _topic_records(
    topic: Topic, dtype: np.dtype[Any], recs: Any, extra: Any, ts_us: npt.NDArray[np.uint64]
) -> Any:
    source = extra if topic.name == EXTRA_TOPIC else recs
    out = np.empty(len(recs), dtype=dtype)
    out["timestamp"] = ts_us
    for f in topic.fields:
        values = source[f.source]
        out[f.name] = values[:, f.start : f.start + f.count] if f.count else values
    return out


def _dropouts(recs: Any, header: Mapping[str, Any]) -> list[tuple[int, int]]:
    """``(k, ms)``: records lost before record k (its ``tick`` jumps by more than
    ``1 + missed``), for about ``ms`` milliseconds (the time between the records around the
    gap less one period; clipped to 1 … 65535)."""
    if len(recs) < 2:
        return []
    tick = recs["tick"].astype(np.int64)
    lost = tick[1:] - tick[:-1] - 1 - recs["missed"][1:].astype(np.int64)
    period = header.get("period_s")
    period_s = float(period) if isinstance(period, int | float) else 0.0
    out = []
    for k in (np.flatnonzero(lost > 0) + 1).tolist():
        gap_s = float(recs["t_s"][k] - recs["t_s"][k - 1]) - period_s
        if not math.isfinite(gap_s) or gap_s <= 0:
            gap_s = int(lost[k - 1]) * period_s
        out.append((k, min(max(round(gap_s * 1e3), 1), 0xFFFF)))
    return out


def _held_messages(
    recs: Any, ts_us: npt.NDArray[np.uint64], held: npt.NDArray[np.bool_]
) -> list[tuple[int, str]]:
    """A WARNING text at the first record of each run of held timestamps."""
    starts = np.flatnonzero(held & ~np.concatenate(([False], held[:-1])))
    ends = np.flatnonzero(held & ~np.concatenate((held[1:], [False]))) + 1
    out = []
    for k, end in zip(starts.tolist(), ends.tolist(), strict=True):
        t = float(recs["t_s"][k])
        what = f"goes back to {t:.6f} s" if math.isfinite(t) and t >= 0 else f"is {t}"
        out.append(
            (
                k,
                f"t_s {what} at tick {int(recs['tick'][k])}: the ULog timestamps of"
                f" {_n(end - k, 'record')} are held at {int(ts_us[k]) / 1e6:.6f} s"
                " (their t_s field keeps the recorded value)",
            )
        )
    if len(out) > MAX_HELD_MESSAGES:
        more = len(out) - MAX_HELD_MESSAGES
        k = out[MAX_HELD_MESSAGES][0]
        out = out[:MAX_HELD_MESSAGES]
        out.append((k, f"t_s goes back {more} more times; timestamps held as before"))
    return out


def _info_items(
    header: Mapping[str, Any],
    log: TickLog,
    source: str,
    events: EventLog,
    sidecar: str,
    derived: bool,
    config_source: str,
    version: str | None,
) -> list[tuple[str, Any]]:
    """The info messages from the header and about the export (PX4's keys first)."""
    ver = version if version is not None else _package_version()
    items: list[tuple[str, Any]] = [("sys_name", SYS_NAME), ("ver_sw", ver)]
    release = re.fullmatch(r"(\d+)\.(\d+)\.(\d+)", ver)
    if release and all(int(p) < 256 for p in release.groups()):
        major, minor, patch = (int(p) for p in release.groups())
        items.append(("ver_sw_release", np.uint32(major << 24 | minor << 16 | patch << 8 | 255)))
    items.append(("time_ref_utc", np.int32(0)))
    for key, value in header.items():
        if key in ("dtype", "config_text") or value is None:
            continue  # the formats describe the records; the config text is config_toml
        name = f"tick_log.{_NOT_IN_NAME.sub('_', str(key))}"
        if isinstance(value, str | bool | int | float):
            items.append((name, value))
        else:
            items.append((name, json.dumps(value, ensure_ascii=False)))
    started = header.get("started_unix_s")
    if isinstance(started, int | float) and math.isfinite(started):
        utc = datetime.datetime.fromtimestamp(started, tz=datetime.UTC)
        items.append(("tick_log.started_utc", utc.isoformat(timespec="milliseconds")))
    items.append(("export.source", source))
    if derived:
        how = "derived from the mode column (no reasons): "
        how += f"{sidecar} has none" if sidecar else "no .events file beside the tick log"
    else:
        how = f"from {sidecar}"
    if sidecar:
        how += f" ({events.malformed} malformed lines skipped)"
    items.append(("export.transitions", how))
    items.append(("export.config_source", config_source or "none"))
    if log.missing_fields:
        items.append(("export.missing_fields", ",".join(log.missing_fields)))
    modes = _mode_names(header)
    items.append(("enum.ihmpc_tick.mode", ", ".join(f"{k} {m}" for k, m in enumerate(modes))))
    status = sorted(_status_names(header).items())
    items.append(("enum.ihmpc_tick.status", ", ".join(f"{k} {s}" for k, s in status)))
    items.append(("export.read_gaps", int(log.gaps)))
    items.append(("export.read_skipped_bytes", int(log.skipped_bytes)))
    items.append(("export.read_ignored_bytes", int(log.ignored_bytes)))
    return items


def _parse_config(text: str | None, source: str) -> tuple[dict[str, Any] | None, str | None]:
    """The config's tables, or None and why (no text, or not valid TOML: then only the text
    is exported)."""
    if text is None:
        return None, None
    from configs.files import parse_toml

    try:
        return parse_toml(text, source or "config", error=ExportError), None
    except ExportError as exc:
        logger.warning("%s; exported as text only, no parameters", exc)
        return None, str(exc)


def _package_version() -> str:
    try:
        return importlib.metadata.version("ihmpc")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _us(t_s: float) -> int:
    return round(t_s * 1e6)


def _fit(text: str) -> str:
    """A logged string short enough for one message (64 KiB)."""
    raw = text.encode("utf-8")
    return raw[: 0xFFFF - 9].decode("utf-8", "ignore") if len(raw) > 0xFFFF - 9 else text


def _count_messages(data: bytes) -> int:
    count = pos = 0
    while pos < len(data):
        pos += 3 + int.from_bytes(data[pos : pos + 2], "little")
        count += 1
    return count


# -- files -------------------------------------------------------------------------------------


def find_tick_log(path: str | os.PathLike[str]) -> Path:
    """The tick log ``path`` names: the file itself, or the one ``*.ihtl`` in a log folder.

    Unlike :func:`ihmpc.flightlog.find_one` (the newest of several, with a warning), a folder
    with two tick logs is an error: exporting the wrong flight without a word is worse.

    Raises
    ------
    ExportError
        No such file, or a folder with no tick log or more than one.
    """
    p = Path(path)
    if p.is_dir():
        found = sorted(p.glob("*.ihtl"))
        if not found:
            raise ExportError(f"{p}: no tick log (*.ihtl) in this folder")
        if len(found) > 1:
            names = ", ".join(f.name for f in found)
            raise ExportError(f"{p}: {len(found)} tick logs ({names}); name the one to export")
        return found[0]
    if not p.exists():
        raise ExportError(f"{p}: no such file or folder")
    return p


def export_ulog(
    log: str | os.PathLike[str],
    output: str | os.PathLike[str],
    *,
    config: str | os.PathLike[str] | None = None,
) -> ExportSummary:
    """Export the tick log ``log`` (a file or a log folder) to the ULog file ``output``.

    The config: the tick log header's ``config_text``, else the file ``config``, else the
    file the header's ``config`` names (or one of that name beside the tick log), else none
    (a warning; no parameters). The events: ``<stem>.events`` beside the tick log, else the
    ``mode`` column. ``output`` is written whole or not at all (a temporary file renamed).

    Raises
    ------
    ExportError
        The tick log or the config cannot be found or read.
    OSError
        ``output`` cannot be written.
    """
    from configs.files import os_error_text, read_text

    path = find_tick_log(log)
    try:
        ticks = read_tick_log(path)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    except OSError as exc:
        raise ExportError(os_error_text(exc)) from None
    header = ticks.header
    text, where = header.get("config_text"), "the tick log's config_text"
    if isinstance(text, str):
        if config is not None:
            logger.warning("--config %s ignored: the tick log has the daemon's config", config)
    elif config is not None:
        text, where = read_text(config, error=ExportError), os.fspath(config)
    else:
        text, where = None, ""
        named = header.get("config")
        if isinstance(named, str) and named:
            for candidate in (Path(named), path.parent / Path(named).name):
                if candidate.is_file():
                    text, where = read_text(candidate, error=ExportError), str(candidate)
                    break
        if text is None:
            logger.warning(
                "%s: no config (no config_text in the header, no --config, config %r not"
                " found): no parameters",
                path,
                named,
            )
    events_path = path.with_suffix(EVENTS_SUFFIX)
    events = None
    try:
        events = parse_events(events_path.read_bytes().split(b"\n"), events_path.name)
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise ExportError(os_error_text(exc)) from None
    if events is not None and events.malformed:
        logger.warning("%s: %d malformed lines skipped", events_path, events.malformed)
    data, summary = build_ulog(
        ticks, source=path.name, events=events, config_text=text, config_source=where
    )
    if summary.held_timestamps:
        logger.warning("%s: t_s goes back: %d ULog timestamps held", path, summary.held_timestamps)
    out = Path(output)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return dataclasses.replace(summary, output=str(out))


def format_summary(s: ExportSummary) -> str:
    """One paragraph: records, topics, parameters, messages, bytes."""
    if s.config_source:
        config = (
            f"{_n(s.parameters, 'parameter')} and {_n(s.config_strings, 'config string')} from"
            f" {s.config_source} (its text in {_n(s.config_messages, CONFIG_KEY + ' message')})"
        )
    else:
        config = "no parameters (no config found)"
    transitions = _n(s.transitions, "supervisor transition")
    others = _n(s.events - s.transitions, "other event")
    if s.events_derived and s.events_source:
        events = f"{transitions} derived from the mode column, without reasons (none in"
        events += f" {s.events_source}), and {others} from it"
    elif s.events_derived:
        events = f"{transitions} derived from the mode column, without reasons (no .events file)"
    else:
        events = f"{transitions} and {others} from {s.events_source}"
    if s.malformed_events:
        events += f", {_n(s.malformed_events, 'malformed line')} skipped"
    if s.logged > s.events:
        events += f", {_n(s.logged - s.events, 'held-timestamp warning')}"
    extra = ""
    if s.held_timestamps:
        extra += f", {_n(s.held_timestamps, 'record')} with held timestamps (t_s goes back)"
    if s.missing_fields:
        extra += f", fields absent in this older log (NaN): {', '.join(s.missing_fields)}"
    text = (
        f"ihmpc export: {_n(s.records, 'record')} of {s.source} as {_n(len(s.topics), 'topic')}"
        f" ({', '.join(s.topics)}); {config}; {_n(s.logged, 'logged message')} ({events});"
        f" {_n(s.info, 'info message')}; {_n(s.dropouts, 'dropout')}{extra};"
        f" {s.size_bytes} bytes{' in ' + s.output if s.output else ''}."
    )
    return textwrap.fill(text, width=100)


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}{'' if count == 1 else 's'}"
