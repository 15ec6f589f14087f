"""One flight's logs read back together: the daemon's tick log and .tlog, the SITL's ground truth.

A *log folder* is what ``ihmpc fly --log-dir DIR`` leaves (any of these files may be missing):

=================  ==========================================================================
file               written by, content
=================  ==========================================================================
``*.ihtl``         ihmpcd: one record per tick (``daemon.ticklog.TICK_DTYPE``)
``*.tlog``         ihmpcd: every MAVLink frame, both directions, with a µs Unix time stamp
``ihmpcd-*.log``   ihmpcd with output = can: every CAN frame, both directions (candump)
``truth.csv``      ihmpc-sitl: true state, thrusts, actuators, set-point; one row per 10 ms
``events.csv``     ihmpc-sitl: mode changes, set-point changes, disturbances
``ihmpcd.toml``    ihmpc fly: the daemon configuration it flew with
``flight.json``    ihmpc fly: scenario, clock, duration, seed, commands and exit statuses
=================  ==========================================================================

Clocks
------
The tick log is stamped with the daemon's monotonic clock; the truth log with the SITL's sim
time (which in lockstep runs faster or slower than the wall clock). :func:`tick_sim_times` joins
them through the .tlog: every SET_ACTUATOR_CONTROL_TARGET carries its tick's monotonic time in
``time_usec`` and the ODOMETRY received just before it carries the sim time of the state the
tick used. Ticks without a setpoint are interpolated. With the DroneCAN output there is no
SET_ACTUATOR_CONTROL_TARGET: :func:`tick_sim_times_can` joins them through the candump log
instead (the k-th RawCommand sent is the k-th record with ``sent = 1``, its Unix time stamp
follows the ODOMETRY the tick used in the .tlog).

Length: the readers of the four log kinds of one flight, which every command here shares.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from daemon.ticklog import TickLog, read_tick_log

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "FlightLog",
    "TlogFrame",
    "Truth",
    "TruthEvent",
    "find_one",
    "iter_tlog",
    "load_flight",
    "read_events",
    "read_truth",
    "tick_sim_times",
    "tick_sim_times_can",
]

MSG_ODOMETRY = 331
MSG_SET_ACTUATOR_CONTROL_TARGET = 139
COMPANION_COMPONENT_ID = 191


@dataclass(frozen=True)
class Truth:
    """``truth.csv`` as columns.

    Attributes
    ----------
    columns : dict of str to ndarray
        Every numeric column as float64 (booleans 0/1, NaN where empty); ``mode`` is kept as
        strings in :attr:`mode`.
    mode : ndarray of str
        The PX4 flight mode of each row (``"OFFBOARD"``, ``"POSCTL"``, ...).
    """

    columns: dict[str, FloatArray]
    mode: npt.NDArray[np.str_]

    def __getitem__(self, name: str) -> FloatArray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.mode)

    def stack(self, names: list[str] | tuple[str, ...]) -> FloatArray:
        """Columns side by side, shape ``(rows, len(names))``."""
        return np.column_stack([self.columns[n] for n in names])


@dataclass(frozen=True)
class TruthEvent:
    """One row of ``events.csv``: sim time and scenario time (NaN before OFFBOARD), s."""

    t_s: float
    scenario_t_s: float
    event: str
    detail: str


def read_truth(path: str | Path) -> Truth:
    """Read ``truth.csv`` (columns in ``sitl.truthlog.TRUTH_COLUMNS``).

    Parameters
    ----------
    path : path-like
        The file. A last line cut short (a killed SITL) is ignored.
    """
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        rows = [r for r in reader if len(r) == len(header)]
    raw = list(zip(*rows, strict=True)) if rows else [() for _ in header]
    columns: dict[str, FloatArray] = {}
    mode = np.array([], dtype=np.str_)
    for name, values in zip(header, raw, strict=True):
        if name == "mode":
            mode = np.array(values, dtype=np.str_)
            continue
        columns[name] = np.array([_number(v) for v in values], dtype=np.float64)
    return Truth(columns, mode)


def _number(text: str) -> float:
    if text in ("True", "true"):
        return 1.0
    if text in ("False", "false"):
        return 0.0
    try:
        return float(text)
    except ValueError:
        return math.nan


def read_events(path: str | Path) -> list[TruthEvent]:
    """Read ``events.csv``."""
    with open(path, newline="") as fh:
        reader = csv.reader(fh)
        next(reader, None)
        return [
            TruthEvent(_number(r[0]), _number(r[1]), r[2], ",".join(r[3:]))
            for r in reader
            if len(r) >= 3
        ]


@dataclass(frozen=True)
class TlogFrame:
    """One decoded frame of a .tlog: Unix time stamp, s, and the pymavlink message."""

    t_unix_s: float
    msg: Any


def iter_tlog(path: str | Path) -> Iterator[TlogFrame]:
    """Decode a .tlog (8-byte big-endian µs Unix time, then one MAVLink frame, repeated).

    Frames that fail their CRC are skipped (the daemon records what it received, garbled
    frames included). Decoding uses the daemon's own sans-I/O codec.
    """
    from daemon.codec import MavlinkCodec

    codec = MavlinkCodec(system_id=255, component_id=190)  # ids only matter for encoding
    data = Path(path).read_bytes()
    i, n = 0, len(data)
    while i + 8 < n:
        (stamp_us,) = struct.unpack_from(">Q", data, i)
        i += 8
        stx = data[i]
        if stx == 0xFD and i + 3 <= n:
            size = 10 + data[i + 1] + 2 + (13 if data[i + 2] & 0x01 else 0)
        elif stx == 0xFE and i + 2 <= n:
            size = 6 + data[i + 1] + 2
        else:  # not a frame start: the file is out of step, nothing more can be trusted
            logger.warning("%s: no frame start at byte %d; stopping", path, i)
            return
        codec.reset()
        for msg in codec.feed(data[i : i + size]):
            yield TlogFrame(stamp_us * 1e-6, msg)
        i += size


def tick_sim_times(records: npt.NDArray[Any], tlog: str | Path) -> FloatArray:
    """Sim time (the SITL's clock, s) of each tick, through the .tlog.

    For every SET_ACTUATOR_CONTROL_TARGET group 0 the daemon sent, its ``time_usec`` is the
    tick's start (monotonic µs) and the last ODOMETRY from the autopilot before it in the
    .tlog gives the sim time of the state the tick used. Only the first tick that used a
    given ODOMETRY is a sample of the clock pair (a tick on a stale state — HOLD, or the SITL
    gone — says nothing about the sim clock); other ticks are interpolated linearly on the
    tick time, NaN more than 20 ms outside the samples.

    Parameters
    ----------
    records : structured array of ``TICK_DTYPE``
        The tick log's records.
    tlog : path-like
        The same run's .tlog.
    """
    tick_us: list[int] = []
    sim_s: list[float] = []
    odometry_us: int | None = None
    used_us: int | None = None
    for frame in iter_tlog(tlog):
        m = frame.msg
        mid = m.get_msgId()
        if mid == MSG_ODOMETRY and m.get_srcComponent() != COMPANION_COMPONENT_ID:
            odometry_us = int(m.time_usec)
        elif (
            mid == MSG_SET_ACTUATOR_CONTROL_TARGET
            and m.get_srcComponent() == COMPANION_COMPONENT_ID
            and m.group_mlx == 0
            and odometry_us is not None
            and odometry_us != used_us
        ):
            tick_us.append(int(m.time_usec))
            sim_s.append(odometry_us * 1e-6)
            used_us = odometry_us
    t = np.asarray(records["t_s"], dtype=np.float64)
    return _interpolate(t, np.asarray(tick_us, dtype=np.float64) * 1e-6, sim_s)


def tick_sim_times_can(
    records: npt.NDArray[Any], tlog: str | Path, can_log: str | Path, *, node_id: int = 100
) -> FloatArray:
    """Sim time (s) of each tick of a flight with ``[output] backend = "can"``.

    The k-th esc.RawCommand ``node_id`` sent (candump ``.log``) belongs to the k-th record with
    ``sent = 1``; its Unix time stamp (taken when the tick queued it) is matched with the last
    ODOMETRY from the autopilot received before it (.tlog, Unix time stamps of the same
    clock), whose ``time_usec`` is the state's sim time. As :func:`tick_sim_times`, only the
    first tick that used a given ODOMETRY is a sample; the rest is interpolated on the tick
    time.

    Parameters
    ----------
    records : structured array of ``TICK_DTYPE``
        The tick log's records.
    tlog : path-like
        The same run's .tlog.
    can_log : path-like
        The same run's candump log.
    node_id : int
        The daemon's node id (``[can] node_id``).
    """
    from daemon.can.log import read_commands

    t = np.asarray(records["t_s"], dtype=np.float64)
    sent = np.flatnonzero(records["sent"] == 1)
    cmds = read_commands(can_log, node_id=node_id)
    n = min(len(sent), len(cmds))
    if len(cmds) not in (len(sent), len(sent) + 3):  # + 3: the stop commands at the end
        logger.warning(
            "%s: %d RawCommands for %d sent ticks; the clocks are joined approximately",
            can_log, len(cmds), len(sent),
        )  # fmt: skip
    odo_unix: list[float] = []
    odo_sim: list[float] = []
    for frame in iter_tlog(tlog):
        m = frame.msg
        if m.get_msgId() == MSG_ODOMETRY and m.get_srcComponent() != COMPANION_COMPONENT_ID:
            odo_unix.append(frame.t_unix_s)
            odo_sim.append(int(m.time_usec) * 1e-6)
    if n < 2 or not odo_unix:
        return np.full(len(t), math.nan)
    which = np.searchsorted(np.asarray(odo_unix), cmds.t_s[:n], side="right") - 1
    tick_t: list[float] = []
    sim_s: list[float] = []
    used = -1
    for k in range(n):
        w = int(which[k])
        if w >= 0 and w != used:
            tick_t.append(float(t[sent[k]]))
            sim_s.append(odo_sim[w])
            used = w
    return _interpolate(t, np.asarray(tick_t, dtype=np.float64), sim_s)


def _interpolate(t: FloatArray, known_t: FloatArray, sim_s: list[float]) -> FloatArray:
    """Sim time at the tick times ``t`` from samples (tick time, sim time); NaN outside."""
    if len(known_t) < 2:
        return np.full(len(t), math.nan)
    order = np.argsort(known_t, kind="stable")
    known_t, known_sim = known_t[order], np.asarray(sim_s, dtype=np.float64)[order]
    out: FloatArray = np.asarray(np.interp(t, known_t, known_sim), dtype=np.float64)
    # No extrapolation: before the first and after the last setpoint the clocks are unknown.
    out[(t < known_t[0] - 0.02) | (t > known_t[-1] + 0.02)] = math.nan
    return out


def find_one(folder: Path, pattern: str) -> Path | None:
    """The newest file matching ``pattern`` in ``folder`` (None if none)."""
    found = sorted(folder.glob(pattern), key=lambda p: (p.stat().st_mtime, p.name))
    if len(found) > 1:
        logger.warning("%s: %d files match %s; using %s", folder, len(found), pattern, found[-1])
    return found[-1] if found else None


@dataclass(frozen=True)
class FlightLog:
    """Everything one log folder holds.

    Attributes
    ----------
    folder : Path
        The log folder.
    ticks : TickLog or None
        The daemon's tick log.
    tlog : Path or None
        The daemon's .tlog.
    truth : Truth or None
        The SITL's ground truth.
    events : list of TruthEvent
        The SITL's events (empty if none).
    tick_sim_s : ndarray or None
        Sim time of each tick, s (:func:`tick_sim_times`); None without a .tlog or tick log.
    engaged_sim_s : float
        Sim time at which OFFBOARD engaged (scenario time 0), s; NaN if it never did.
    meta : dict
        ``flight.json`` (empty if none).
    can_log : Path or None
        The daemon's candump log (``ihmpcd-*.log``; output = can).
    """

    folder: Path
    ticks: TickLog | None
    tlog: Path | None
    truth: Truth | None
    events: list[TruthEvent]
    tick_sim_s: FloatArray | None
    engaged_sim_s: float
    meta: dict[str, Any]
    can_log: Path | None = None

    @property
    def output(self) -> str:
        """``"can"`` or ``"mavlink"``: from ``flight.json``, else whether a candump log is here."""
        out = self.meta.get("output")
        if out is not None:
            return str(out)
        return "can" if self.can_log is not None else "mavlink"

    @property
    def tick_scenario_s(self) -> FloatArray | None:
        """Scenario time of each tick, s (NaN where unknown); None without alignment."""
        if self.tick_sim_s is None or math.isnan(self.engaged_sim_s):
            return None
        return self.tick_sim_s - self.engaged_sim_s

    @property
    def scenario(self) -> str:
        """The scenario's name from ``flight.json``, or the folder's name."""
        return str(self.meta.get("scenario", self.folder.name))


def load_flight(folder: str | Path) -> FlightLog:
    """Read a log folder (see the module docstring).

    Raises
    ------
    FileNotFoundError
        When the folder holds neither a tick log nor a truth log.
    """
    root = Path(folder)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: not a folder")
    tick_path = find_one(root, "*.ihtl")
    tlog = find_one(root, "*.tlog")
    truth_path = root / "truth.csv"
    events_path = root / "events.csv"
    if tick_path is None and not truth_path.exists():
        raise FileNotFoundError(f"{root}: no tick log (*.ihtl) and no truth.csv")
    ticks = read_tick_log(tick_path) if tick_path is not None else None
    truth = read_truth(truth_path) if truth_path.exists() else None
    events = read_events(events_path) if events_path.exists() else []
    can_log = find_one(root, "ihmpcd-*.log")
    sim = None
    if ticks is not None and tlog is not None and len(ticks.records):
        sim = tick_sim_times(ticks.records, tlog)
        if can_log is not None and not np.isfinite(sim).any():
            sim = tick_sim_times_can(ticks.records, tlog, can_log, node_id=_can_node_id(root))
    engaged = math.nan
    if truth is not None and len(truth):
        st = truth["scenario_t_s"]
        ok = np.flatnonzero(np.isfinite(st))
        if ok.size:
            engaged = float(truth["t_s"][ok[0]] - st[ok[0]])
    meta_path = root / "flight.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    return FlightLog(root, ticks, tlog, truth, events, sim, engaged, meta, can_log)


def _can_node_id(folder: Path) -> int:
    """``[can] node_id`` of the folder's ``ihmpcd.toml`` (default 100)."""
    import tomllib

    try:
        with (folder / "ihmpcd.toml").open("rb") as fh:
            return int(tomllib.load(fh).get("can", {}).get("node_id", 100))
    except (OSError, ValueError, tomllib.TOMLDecodeError):
        return 100
