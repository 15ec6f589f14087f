"""Recording: the tick log and the raw MAVLink .tlog, written off the hot path.

Tick log (``ticks.ihtl``)
-------------------------
A streaming, crash-safe binary format::

    magic     8 bytes   b"IHMPCTL1"
    hlen      4 bytes   little-endian uint32, length of the JSON header
    header    hlen      UTF-8 JSON: {"format": 1, "dtype": numpy descr, "record_size",
                        "mode_names", "status_names", "period_s", "lockstep", ...}
    records   N × record_size bytes, each a little-endian packed row of :data:`TICK_DTYPE`
                        whose last field ``crc`` is the CRC-32 (zlib) of the row's other bytes

Records are fixed-size and self-checking, so a file cut short (power loss, SIGKILL)
reads up to its last complete record with a valid CRC; :func:`read_tick_log` stops there
and reports how many bytes it ignored.

Raw traffic (``mavlink.tlog``)
------------------------------
pymavlink's telemetry-log format, readable by ``mavlogdump.py``: each frame, in both
directions, preceded by an 8-byte big-endian timestamp in µs since the Unix epoch.

Threading
---------
The tick fills a row of a preallocated ring (no allocation); the event loop hands the
filled rows and the .tlog bytes to a writer thread every ``flush_period_s``; the thread
computes the CRCs, writes and fsyncs. The thread puts itself back to SCHED_OTHER so a
SCHED_FIFO daemon's file I/O never competes with the tick.

Length: the record definition, the writer thread and the crash-safe reader belong to one file
format and change together.
"""

from __future__ import annotations

import contextlib
import enum
import json
import logging
import os
import queue
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

MAGIC = b"IHMPCTL1"
FORMAT_VERSION = 1


#: One tick. Times are monotonic seconds; NaN where a value does not exist that tick.
class TickStatus(enum.IntEnum):
    """The tick log's ``status`` code: the controller's solution status, or what the tick did
    without one. One definition for the daemon, the readers and replay."""

    CERTIFIED = 0
    UNCERTIFIED = 1
    TIME_BUDGET = 2
    INFEASIBLE = 3
    SOLVER_ERROR = 4
    FALLBACK = 5
    HOLD = 6
    """The supervisor applied the last plan's predicted input (no solve this tick)."""
    NO_PLAN = 7
    UNKNOWN = 254
    """A solution status this table does not know."""
    NONE = 255
    """No solve and no output."""

    @classmethod
    def of(cls, status: object) -> TickStatus:
        """The code of an ``mpc.Status`` (by its value, e.g. ``"fallback"``); 254 unknown."""
        return _BY_VALUE.get(str(getattr(status, "value", status)), cls.UNKNOWN)

    @property
    def solved(self) -> bool:
        """The controller ran this tick (a solution status, not HOLD or none)."""
        return self.value < 6 or self is TickStatus.NO_PLAN


_BY_VALUE = {s.name.lower(): s for s in TickStatus if s.value < 254}

#: Status name → code, as in the tick log's header ``status_names`` (255: no solve).
STATUS_CODES = {s.name.lower(): int(s) for s in TickStatus if s.value < 254}


TICK_DTYPE = np.dtype(
    [
        ("t_s", "<f8"),  # tick start, monotonic, s
        ("tick", "<u4"),  # tick index (missed ticks included)
        ("mode", "u1"),  # supervisor Mode code
        ("status", "u1"),  # TickStatus code (header "status_names"), 255 = no solve
        ("certified", "u1"),  # 1 when the solution's constraint certificate holds
        ("sent", "u1"),  # 1 when a setpoint was written this tick
        ("iterations", "<u2"),  # Algorithm 1 iterations
        ("missed", "<u2"),  # deadlines skipped just before this tick
        ("lateness_s", "<f4"),  # start − deadline, s (lockstep: start − state receive)
        ("compute_s", "<f4"),  # tick start → setpoint written, s
        ("solve_time_s", "<f4"),  # controller's own solve time, s
        ("state_age_s", "<f4"),  # age of the state used, s
        ("latency_s", "<f4"),  # state received → setpoint written, s
        ("cost", "<f8"),  # QP cost
        ("state", "<f8", (12,)),  # absolute: NED pos m, NED vel m/s, roll pitch yaw rad, FRD rates
        ("x", "<f8", (12,)),  # deviation fed to the controller, yaw-fixed frame
        ("reference", "<f8", (12,)),  # requested reference, absolute, same layout as state
        ("effective_reference", "<f8", (12,)),  # the governor's reference of the plan applied
        ("u", "<f8", (9,)),  # thrust vectors T1, T2, T3 (body), N, after the clamp
        ("actuators", "<f4", (16,)),  # SET_ACTUATOR_CONTROL_TARGET groups 0 and 1, −1..1
        # DroneCAN status (output = can; NaN with MAVLink output or before the first status).
        ("esc_rpm", "<f4", (3,)),  # esc.Status rpm of fans 1–3, rev/min
        ("esc_current_a", "<f4", (3,)),  # esc.Status current of fans 1–3, A
        ("esc_age_s", "<f4", (3,)),  # age of each fan's last esc.Status, s
        ("servo_position_rad", "<f4", (6,)),  # actuator.Status position, group-1 order, rad
        ("servo_age_s", "<f4"),  # age of the stalest flap's last actuator.Status, s
        ("crc", "<u4"),  # CRC-32 of the bytes before it
    ],
    align=False,
)
RECORD_SIZE = TICK_DTYPE.itemsize

#: Fields added after format 1's first dtype (the CAN status, issue 6): a log written before
#: them reads with these set to NaN (:func:`read_tick_log`).
CAN_STATUS_FIELDS = ("esc_rpm", "esc_current_a", "esc_age_s", "servo_position_rad", "servo_age_s")

#: Added with the reference governor (issue 9); NaN in older logs.
GOVERNOR_FIELDS = ("effective_reference",)


@dataclass(frozen=True, slots=True)
class TickLog:
    """A tick log read back.

    Attributes
    ----------
    header : dict
        The JSON header.
    records : numpy structured array of TICK_DTYPE
        Every complete, CRC-valid record, in order.
    ignored_bytes : int
        Bytes after the last good record (a cut-short tail or a corrupt record onwards).
    missing_fields : tuple of str
        Fields of :data:`TICK_DTYPE` the file does not have (an older log); they read as NaN
        (floats) or 0 (integers).
    """

    header: dict[str, Any]
    records: npt.NDArray[Any]
    ignored_bytes: int
    missing_fields: tuple[str, ...] = ()

    def current_records(self) -> npt.NDArray[Any]:
        """The records as :data:`TICK_DTYPE` (a copy when the file's dtype differs).

        Fields the file lacks are NaN (floats) or 0 (integers). A file with fields that
        :data:`TICK_DTYPE` does not know (a newer writer) is returned as it is.
        """
        return _upgrade(self.records)[0]


def _upgrade(records: npt.NDArray[Any]) -> tuple[npt.NDArray[Any], tuple[str, ...]]:
    """Records of another dtype as :data:`TICK_DTYPE`: common fields copied, new ones NaN/0.

    Fields the file has and :data:`TICK_DTYPE` does not (a newer writer) are kept as they
    are: then the records are returned unchanged.
    """
    names = records.dtype.names or ()
    current = TICK_DTYPE.names or ()
    if records.dtype == TICK_DTYPE or any(n not in current for n in names):
        return records, ()
    out = np.zeros(len(records), dtype=TICK_DTYPE)
    missing = tuple(n for n in current if n not in names)
    for n in missing:
        if out.dtype[n].base.kind == "f":
            out[n] = np.nan
    for n in names:
        out[n] = records[n]
    return out, missing


def read_tick_log(path: str | os.PathLike[str]) -> TickLog:
    """Read a tick log up to its last complete, valid record.

    Parameters
    ----------
    path : path-like
        The ``.ihtl`` file.

    The record layout comes from the file's header, so logs written with an older
    :data:`TICK_DTYPE` (e.g. before the CAN status fields) still read: ``records`` keeps the
    file's own dtype (byte for byte what was written), ``missing_fields`` names the fields of
    the current dtype it lacks and :meth:`TickLog.current_records` converts (NaN for those).

    Returns
    -------
    TickLog
        ``log.records["t_s"]``, ``log.records["state"][:, 2]`` etc. for plotting.

    Raises
    ------
    ValueError
        When the file is not a tick log or its header is cut short.
    """
    data = Path(path).read_bytes()
    if len(data) < 12 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not an ihmpc tick log")
    (hlen,) = struct.unpack_from("<I", data, 8)
    if len(data) < 12 + hlen:
        raise ValueError(f"{path}: header cut short")
    header = json.loads(data[12 : 12 + hlen].decode("utf-8"))
    dtype = np.dtype(
        [tuple(f) if len(f) == 2 else (f[0], f[1], tuple(f[2])) for f in header["dtype"]]
    )
    size = dtype.itemsize
    body = memoryview(data)[12 + hlen :]
    n = len(body) // size
    good = 0
    for k in range(n):
        rec = body[k * size : (k + 1) * size]
        (crc,) = struct.unpack_from("<I", rec, size - 4)
        if zlib.crc32(rec[: size - 4]) != crc:
            break
        good += 1
    records = np.frombuffer(bytes(body[: good * size]), dtype=dtype).copy()
    names = dtype.names or ()
    missing = tuple(n for n in TICK_DTYPE.names or () if n not in names)
    return TickLog(header, records, len(body) - good * size, missing)


class _Writer(threading.Thread):
    """Background file writer: (file, payload) items; payload None → flush marker."""

    def __init__(self, fsync_period_s: float) -> None:
        super().__init__(name="ihmpcd-recorder", daemon=True)
        self.items: queue.SimpleQueue[tuple[BinaryIO, Any] | None] = queue.SimpleQueue()
        self.fsync_period_s = fsync_period_s
        self.errors = 0
        self.bytes_written = 0

    def run(self) -> None:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        last_sync = time.monotonic()
        files: set[BinaryIO] = set()
        while True:
            item = self.items.get()
            if item is None:
                break
            f, payload = item
            try:
                if isinstance(payload, np.ndarray):
                    _seal(payload)
                    payload = payload.tobytes()
                f.write(payload)
                f.flush()
                self.bytes_written += len(payload)
                files.add(f)
                now = time.monotonic()
                if self.fsync_period_s > 0 and now - last_sync >= self.fsync_period_s:
                    for g in files:
                        os.fsync(g.fileno())
                    last_sync = now
            except (OSError, ValueError) as exc:
                self.errors += 1
                if self.errors == 1:
                    logger.error("recording write failed: %s", exc)
        for g in files:
            with contextlib.suppress(OSError, ValueError):
                g.flush()
                os.fsync(g.fileno())


def _seal(rows: npt.NDArray[Any]) -> None:
    raw = rows.view(np.uint8).reshape(len(rows), RECORD_SIZE)
    crc = rows["crc"]
    for k in range(len(rows)):
        crc[k] = zlib.crc32(raw[k, : RECORD_SIZE - 4].tobytes())


class Recorder:
    """Tick log and .tlog under one directory.

    Parameters
    ----------
    directory : path-like or None
        Log directory (created); None disables recording (every call is a no-op).
    tick_log, tlog : bool
        Which files to write.
    header : dict
        Extra fields for the tick log's JSON header.
    fsync_period_s : float
        fsync period of the writer thread, s (0: never).
    ring_size : int
        Rows buffered between hand-offs.
    """

    def __init__(
        self,
        directory: str | os.PathLike[str] | None,
        *,
        tick_log: bool = True,
        tlog: bool = True,
        header: dict[str, Any] | None = None,
        fsync_period_s: float = 1.0,
        ring_size: int = 1024,
    ) -> None:
        self.directory = None if directory is None else Path(directory)
        self._ring = np.zeros(ring_size, dtype=TICK_DTYPE)
        self._written = 0  # rows filled (monotone)
        self._handed = 0  # rows handed to the writer
        self._raw = bytearray()
        self._tick_file: BinaryIO | None = None
        self._tlog_file: BinaryIO | None = None
        self._writer: _Writer | None = None
        self.overruns = 0
        self.tick_path: Path | None = None
        self.tlog_path: Path | None = None
        if self.directory is None or not (tick_log or tlog):
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%d-%H%M%S")
        if tick_log:
            self.tick_path = self.directory / f"ihmpcd-{stamp}.ihtl"
            self._tick_file = open(self.tick_path, "wb")  # noqa: SIM115 (closed in close())
            meta = {
                "format": FORMAT_VERSION,
                "dtype": [
                    list(d) if len(d) == 2 else [d[0], d[1], list(d[2])] for d in TICK_DTYPE.descr
                ],
                "record_size": RECORD_SIZE,
                "started_unix_s": time.time(),
                **(header or {}),
            }
            blob = json.dumps(meta).encode("utf-8")
            self._tick_file.write(MAGIC + struct.pack("<I", len(blob)) + blob)
            self._tick_file.flush()
        if tlog:
            self.tlog_path = self.directory / f"ihmpcd-{stamp}.tlog"
            self._tlog_file = open(self.tlog_path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = _Writer(fsync_period_s)
        self._writer.start()

    @property
    def enabled(self) -> bool:
        """Whether anything is recorded."""
        return self._writer is not None

    def next_row(self) -> Any:
        """The ring row to fill for this tick (a numpy void; assign fields in place).

        Call :meth:`commit` once it is filled.
        """
        return self._ring[self._written % len(self._ring)]

    def commit(self) -> None:
        """Mark the row from :meth:`next_row` as complete."""
        if self._tick_file is None:
            return
        self._written += 1
        if self._written - self._handed >= len(self._ring):
            self.overruns += 1
            self.flush()

    def raw(self, frame: bytes | bytearray, t_unix_s: float) -> None:
        """Append one MAVLink frame to the .tlog buffer (``t_unix_s``: wall time, s)."""
        if self._tlog_file is not None:
            self._raw += struct.pack(">Q", int(t_unix_s * 1e6))
            self._raw += frame

    def flush(self) -> None:
        """Hand buffered rows and frames to the writer thread (cheap; call from the loop)."""
        w = self._writer
        if w is None:
            return
        if self._tick_file is not None and self._written > self._handed:
            n = len(self._ring)
            a, b = self._handed % n, self._written % n
            rows = (
                self._ring[a:b].copy()
                if a < b
                else np.concatenate((self._ring[a:], self._ring[:b]))
            )
            w.items.put((self._tick_file, rows))
            self._handed = self._written
        if self._tlog_file is not None and self._raw:
            w.items.put((self._tlog_file, bytes(self._raw)))
            self._raw.clear()

    def close(self) -> None:
        """Flush everything, stop the writer, close the files (blocks until written)."""
        if self._writer is None:
            return
        self.flush()
        self._writer.items.put(None)
        self._writer.join(timeout=10.0)
        for f in (self._tick_file, self._tlog_file):
            if f is not None:
                f.close()
        self._writer = None
