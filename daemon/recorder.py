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

Records are fixed-size and self-checking. :func:`read_tick_log` reads every record whose CRC
holds: a file cut short (power loss, SIGKILL) reads up to its last complete record, and a
damaged region (a flipped bit, a partial write that left the rest of the file out of step) is
skipped — the reader scans it byte by byte for the next record that checks and reads on from
there, aligned or not. :class:`TickLog` reports the bytes skipped, the gaps and the tail.

Raw traffic (``mavlink.tlog``)
------------------------------
pymavlink's telemetry-log format, readable by ``mavlogdump.py``: each frame, in both
directions, preceded by an 8-byte big-endian timestamp in µs since the Unix epoch.

Threading
---------
The tick fills a row of a preallocated ring (no allocation); the event loop hands the
filled rows and the .tlog bytes to a writer thread every ``flush_period_s`` (``[recording]``,
the daemon's ``recorder`` task; :meth:`Recorder.flush`, also called when the ring is full); the
thread computes the CRCs, writes each hand-off at once with unbuffered ``write(2)`` calls and
fsyncs every ``fsync_period_s``. The thread puts itself back to SCHED_OTHER so a SCHED_FIFO
daemon's file I/O never competes with the tick.

What a crash loses
------------------
* ``kill -9`` (or any crash of the process, not of the machine): the rows committed since the
  last hand-off — at most ``flush_period_s`` of ticks, and at most ``ring_size`` rows — plus a
  hand-off the writer thread had not yet written (normally none: a hand-off is written within
  a millisecond of being queued). Everything the thread has written is in the kernel and
  survives; :attr:`RecorderHealth.records_written` counts it.
* Power loss or a kernel crash: in addition, what was written since the last fsync, at most
  ``fsync_period_s`` of data (0: no fsync, up to the kernel's writeback delay).

Write errors (a full disk)
--------------------------
The writer keeps each file a whole number of items: header + k · record_size for the tick
log, whole (timestamp, frame) pairs for the .tlog. A hand-off that cannot be written whole
(ENOSPC, EIO, a partial write) keeps the whole records that made it (a .tlog hand-off is kept
whole or not at all: its frames have no fixed size), and the file is truncated
back to the last whole item (``ftruncate``; if that fails the next write starts there anyway,
and if even ``lseek`` fails the next write is padded to the next record boundary — the
reader's resync is the backstop). What could not be written is dropped and counted, never
retried: memory stays bounded. Once writes succeed again the file goes on, aligned. Hand-offs
are also dropped (counted) while more than ``max_queued_bytes`` wait for a stalled writer.

The daemon polls the state from the event loop, cheaply:

* :meth:`Recorder.health` → :class:`RecorderHealth` (counters, ``failing``, ``last_error``);
* :meth:`Recorder.poll_events` → the :class:`RecorderEvent` s since the last call: one when
  recording starts failing, one when it recovers (edge-triggered: one STATUSTEXT each).

The module logs one ERROR on entering the failing state and one WARNING on recovering, never
one line per failed write.

Length: the record definition, the writer thread and the crash-safe reader belong to one file
format and change together.
"""

from __future__ import annotations

import collections
import contextlib
import enum
import errno
import json
import logging
import os
import queue
import struct
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from daemon.errors import DaemonError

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
        Bytes after the last good record: a tail cut short, or damage with no good record
        after it. 0 for a file closed cleanly.
    missing_fields : tuple of str
        Fields of :data:`TICK_DTYPE` the file does not have (an older log); they read as NaN
        (floats) or 0 (integers).
    skipped_bytes : int
        Bytes between good records that did not form one (corrupt records, the remains of a
        partial write), over all gaps.
    gaps : int
        Damaged regions skipped: places where ``records`` is not contiguous in the file. The
        ticks lost in them show as jumps of the ``tick`` field.
    """

    header: dict[str, Any]
    records: npt.NDArray[Any]
    ignored_bytes: int
    missing_fields: tuple[str, ...] = ()
    skipped_bytes: int = 0
    gaps: int = 0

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


#: Records whose CRCs are checked per step of the reader's aligned path (the first steps after
#: a resync are smaller, so that damage close behind costs little).
_RUN_BLOCK = 1024
#: Byte offsets tested per vectorised step of the reader's resync scan (growing from one record).
_SCAN_CHUNK = 1 << 16


def read_tick_log(path: str | os.PathLike[str]) -> TickLog:
    """Read every complete, CRC-valid record of a tick log, skipping damaged regions.

    Parameters
    ----------
    path : path-like
        The ``.ihtl`` file.

    The record layout comes from the file's header, so logs written with an older
    :data:`TICK_DTYPE` (e.g. before the CAN status fields) still read: ``records`` keeps the
    file's own dtype (byte for byte what was written), ``missing_fields`` names the fields of
    the current dtype it lacks and :meth:`TickLog.current_records` converts (NaN for those).

    Records are read at header + k · record_size while their CRCs hold. After a record that
    does not check, every byte offset from the next byte on is tried (so a stream a partial
    write put out of step is found again) until a record checks whose ``tick`` and ``t_s`` do
    not go back from the last good record's; reading goes on, aligned, from there. A CRC-32
    match by chance is negligible (2⁻³² per offset tried, and the plausibility filter first).
    The undamaged path costs one ``zlib.crc32`` per record; the byte-wise scan runs only
    over damaged bytes.

    Returns
    -------
    TickLog
        ``log.records["t_s"]``, ``log.records["state"][:, 2]`` etc. for plotting;
        ``log.gaps`` and ``log.skipped_bytes`` say what was skipped, ``log.ignored_bytes`` the
        tail after the last good record.

    Raises
    ------
    ValueError
        When the file is not a tick log or its header is cut short.
    """
    data = Path(path).read_bytes()
    header, hlen = _header(data, path)
    dtype = np.dtype(
        [tuple(f) if len(f) == 2 else (f[0], f[1], tuple(f[2])) for f in header["dtype"]]
    )
    size = dtype.itemsize
    body = memoryview(data)[12 + hlen :]
    runs: list[tuple[int, int]] = []  # (byte offset in body, records) of contiguous good runs
    pos = skipped = gaps = 0
    while True:
        k = _valid_run(body, pos, size)
        if k:
            runs.append((pos, k))
            pos += k * size
        if len(body) - pos < size:
            break
        after = _last_time(body, runs, dtype)
        found = _resync(body, pos + 1, dtype, after)
        if found is None:
            break
        skipped += found - pos
        gaps += 1
        pos = found
    good = bytearray().join(body[s : s + k * size] for s, k in runs)
    records = np.frombuffer(good, dtype=dtype)
    names = dtype.names or ()
    missing = tuple(n for n in TICK_DTYPE.names or () if n not in names)
    return TickLog(header, records, len(body) - pos, missing, skipped, gaps)


def read_tick_log_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Only the JSON header of a tick log (``period_s``, ``lockstep``, ``config``, …).

    Raises
    ------
    ValueError
        When the file is not a tick log or its header is cut short.
    """
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) == 12 and head[:8] == MAGIC:
            head += f.read(struct.unpack_from("<I", head, 8)[0])
    return _header(head, path)[0]


def _header(data: bytes, path: str | os.PathLike[str]) -> tuple[dict[str, Any], int]:
    if len(data) < 12 or data[:8] != MAGIC:
        raise ValueError(f"{path}: not an ihmpc tick log")
    (hlen,) = struct.unpack_from("<I", data, 8)
    if len(data) < 12 + hlen:
        raise ValueError(f"{path}: header cut short")
    return json.loads(data[12 : 12 + hlen].decode("utf-8")), hlen


def _valid_run(body: memoryview, pos: int, size: int) -> int:
    """How many consecutive records from byte ``pos`` of ``body`` have a valid CRC."""
    n = (len(body) - pos) // size
    good, block = 0, 64
    while good < n:
        m = min(block, n - good)
        block = min(4 * block, _RUN_BLOCK)
        base = pos + good * size
        stored = np.ndarray((m,), "<u4", buffer=body, offset=base + size - 4, strides=(size,))
        offsets = range(base, base + m * size, size)
        crc = np.fromiter((zlib.crc32(body[o : o + size - 4]) for o in offsets), np.uint32, m)
        bad = np.flatnonzero(crc != stored)
        if bad.size:
            return good + int(bad[0])
        good += m
    return good


def _last_time(
    body: memoryview, runs: list[tuple[int, int]], dtype: np.dtype[Any]
) -> tuple[float, int] | None:
    """``(t_s, tick)`` of the last good record, None before the first or without the fields."""
    fields: dict[str, Any] = dict(dtype.fields or {})
    if not runs or "t_s" not in fields or "tick" not in fields:
        return None
    start, k = runs[-1]
    last = np.frombuffer(body, dtype=dtype, count=1, offset=start + (k - 1) * dtype.itemsize)
    return float(last["t_s"][0]), int(last["tick"][0])


def _resync(
    body: memoryview, start: int, dtype: np.dtype[Any], after: tuple[float, int] | None
) -> int | None:
    """The first byte offset ≥ ``start`` of a record with a valid CRC that can follow
    ``after`` (its ``t_s`` and ``tick`` not smaller); None if there is none."""
    size = dtype.itemsize
    end = len(body) - size + 1  # offsets at which a whole record fits
    raw = np.frombuffer(body, dtype=np.uint8)
    fields: dict[str, Any] = dict(dtype.fields or {})
    lo, chunk = start, size
    while lo < end:
        offsets = np.arange(lo, min(lo + chunk, end))
        lo += chunk
        chunk = min(4 * chunk, _SCAN_CHUNK)
        if after is not None:  # vectorised pre-filter: most garbage fails it
            t_s = _gather(raw, offsets + fields["t_s"][1], fields["t_s"][0])
            tick = _gather(raw, offsets + fields["tick"][1], fields["tick"][0])
            offsets = offsets[~(t_s < after[0]) & (tick >= after[1])]
        for o in offsets.tolist():
            if zlib.crc32(body[o : o + size - 4]) == int.from_bytes(
                body[o + size - 4 : o + size], "little"
            ):
                return int(o)
    return None


def _gather(raw: npt.NDArray[np.uint8], at: npt.NDArray[np.intp], dtype: np.dtype[Any]) -> Any:
    """The scalar of ``dtype`` starting at each byte offset ``at`` of ``raw``."""
    return raw[at[:, None] + np.arange(dtype.itemsize)].view(dtype)[:, 0]


class RecorderError(DaemonError, OSError):
    """The log directory cannot be created, or a log file cannot be opened or started.

    The message is one line, ``recording: <path>: <reason>``; ``errno`` is the cause's.
    """


@dataclass(frozen=True, slots=True)
class RecorderHealth:
    """The recorder's write state, a snapshot (:meth:`Recorder.health`).

    Attributes
    ----------
    records_written : int
        Tick records written to the kernel (they survive a ``kill -9``).
    write_errors : int
        Failed writes and fsyncs, and hand-offs dropped for a stalled writer.
    records_lost : int
        Tick records dropped, never written.
    frames_lost : int
        .tlog frames dropped, never written.
    bytes_lost : int
        Bytes of either file dropped.
    failing : bool
        Recording is losing data now: the last write of a file failed, or the writer is
        stalled.
    last_error : str
        The last error, ``file: reason`` ('' before the first).
    recoveries : int
        Times the failing state ended.
    """

    records_written: int = 0
    write_errors: int = 0
    records_lost: int = 0
    frames_lost: int = 0
    bytes_lost: int = 0
    failing: bool = False
    last_error: str = ""
    recoveries: int = 0


@dataclass(frozen=True, slots=True)
class RecorderEvent:
    """Recording started failing or recovered (:meth:`Recorder.poll_events`).

    Attributes
    ----------
    failing : bool
        True: recording started failing; False: it recovered.
    text : str
        One STATUSTEXT's worth (≤ 42 characters, room for an ``ihmpcd: `` prefix), e.g.
        ``recording failing: ENOSPC``, ``recording recovered, 407 records lost``.
    health : RecorderHealth
        The state just after the change.
    """

    failing: bool
    text: str
    health: RecorderHealth


class _Health:
    """The counters behind :class:`RecorderHealth`, shared by the writer thread and the loop.

    A file ("source") is failing from a failed write until its next good write; recording is
    failing while any is. Only the edges log and make an event.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = RecorderHealth()
        self._failing: set[str] = set()
        self._events: collections.deque[RecorderEvent] = collections.deque(maxlen=64)

    def snapshot(self) -> RecorderHealth:
        return self._state

    def events(self) -> list[RecorderEvent]:
        with self._lock:
            out = list(self._events)
            self._events.clear()
        return out

    def written(self, source: str, records: int) -> None:
        if records:
            with self._lock:
                s = self._state
                self._state = replace(s, records_written=s.records_written + records)
        if source in self._failing:
            self.good(source)

    def error(
        self,
        source: str,
        reason: str,
        short: str,
        *,
        records: int = 0,
        frames: int = 0,
        nbytes: int = 0,
        written: int = 0,
    ) -> None:
        with self._lock:
            s = self._state
            entering = not self._failing
            self._failing.add(source)
            self._state = replace(
                s,
                records_written=s.records_written + written,
                write_errors=s.write_errors + 1,
                records_lost=s.records_lost + records,
                frames_lost=s.frames_lost + frames,
                bytes_lost=s.bytes_lost + nbytes,
                failing=True,
                last_error=f"{source}: {reason}",
            )
            if entering:
                self._events.append(
                    RecorderEvent(True, f"recording failing: {short}"[:42], self._state)
                )
        if entering:
            logger.error(
                "recording failing: %s: %s; data is dropped (counted) until writes succeed",
                source,
                reason,
            )

    def good(self, source: str) -> None:
        with self._lock:
            if source not in self._failing:
                return
            self._failing.discard(source)
            if self._failing:
                return
            s = self._state = replace(
                self._state, failing=False, recoveries=self._state.recoveries + 1
            )
            self._events.append(
                RecorderEvent(False, f"recording recovered, {s.records_lost} records lost", s)
            )
        logger.warning(
            "recording recovered: %d write errors, %d records, %d .tlog frames (%d bytes) lost"
            " so far; last error %s",
            s.write_errors,
            s.records_lost,
            s.frames_lost,
            s.bytes_lost,
            s.last_error,
        )


class LogFile(Protocol):
    """What the writer needs of a log file: an unbuffered binary file (``io.FileIO``), so
    that a failed write leaves nothing half-buffered in user space."""

    def write(self, data: bytes | memoryview, /) -> int | None: ...
    def truncate(self, size: int, /) -> int: ...
    def seek(self, offset: int, whence: int = 0, /) -> int: ...
    def fileno(self) -> int: ...
    def close(self) -> None: ...


def open_log_file(path: Path) -> LogFile:
    """Create (truncate) ``path`` for unbuffered binary writing (the default ``opener``)."""
    return open(path, "wb", buffering=0)


class _Stream:
    """One log file as the writer thread keeps it: a whole number of items long.

    ``record_size``: the tick log's record size (whole records of a hand-off are kept); None
    for the .tlog (items of any length: a hand-off is kept whole or dropped whole).
    """

    def __init__(self, f: LogFile, name: str, offset: int, record_size: int | None) -> None:
        self.f = f
        self.name = name
        self.offset = offset  # end of the last whole item, bytes from the file's start
        self.record_size = record_size
        self.stray = 0  # bytes past ``offset`` at the file position (truncate and seek failed)
        self.damaged = False  # a write failed once (truncate again at close)
        self.unsynced = False

    def write(self, data: bytes, items: int, health: _Health) -> None:
        """Write a hand-off of ``items`` items; on error keep whole items only and count."""
        done = 0
        try:
            if self.stray:
                self._pad()
            view = memoryview(data)
            while done < len(data):
                n = self.f.write(view[done:])
                if not n:
                    raise OSError(errno.EIO, "write wrote nothing")
                done += n
        except (OSError, ValueError) as exc:
            size = self.record_size
            keep = done - done % size if size else 0
            self.offset += keep
            self.stray += done - keep
            self.damaged = self.unsynced = True
            self._cut()
            lost = items - keep // size if size else items
            health.error(
                self.name,
                str(exc),
                _short(exc),
                records=lost if size else 0,
                frames=0 if size else lost,
                nbytes=len(data) - keep,
                written=keep // size if size else 0,
            )
            return
        self.offset += done
        self.unsynced = True
        health.written(self.name, items if self.record_size else 0)

    def _cut(self) -> None:
        """Remove the bytes past the last whole item (after a failed write)."""
        with contextlib.suppress(OSError, ValueError):
            self.f.truncate(self.offset)
        try:
            self.f.seek(self.offset)
        except (OSError, ValueError):
            return  # the position stays past ``offset``: :meth:`_pad` at the next write
        self.stray = 0  # anything not truncated is overwritten by the next write

    def _pad(self) -> None:
        """Pad the stray bytes to a record boundary (an unseekable file; the reader skips the
        padded slot), so the next records are aligned again."""
        need = (-self.stray) % self.record_size if self.record_size else 0
        while need:
            n = self.f.write(bytes(need))
            if not n:
                raise OSError(errno.EIO, "write wrote nothing")
            self.stray += n
            need -= n
        self.offset += self.stray
        self.stray = 0

    def close(self) -> None:
        if self.damaged:
            with contextlib.suppress(OSError, ValueError):
                self.f.truncate(self.offset)
        with contextlib.suppress(OSError, ValueError):
            self.f.close()


#: A hand-off: the file, the rows (sealed by the writer) or bytes, items in it, bytes in it.
_Item = tuple[_Stream, bytes | npt.NDArray[Any], int, int]


class _Writer(threading.Thread):
    """Background file writer of :data:`_Item` s; an Event is set when reached, None ends it."""

    def __init__(
        self,
        streams: list[_Stream],
        health: _Health,
        *,
        fsync_period_s: float,
        max_queued_bytes: int,
    ) -> None:
        super().__init__(name="ihmpcd-recorder", daemon=True)
        self.items: queue.SimpleQueue[_Item | threading.Event | None] = queue.SimpleQueue()
        self.streams = streams
        self.health = health
        self.fsync_period_s = fsync_period_s
        self.max_queued_bytes = max_queued_bytes
        self._lock = threading.Lock()
        self._queued = 0  # bytes handed and not yet written

    def offer(self, stream: _Stream, payload: bytes | npt.NDArray[Any], items: int) -> None:
        """Queue a hand-off (event loop), or drop it (counted) while the writer is stalled."""
        nbytes = len(payload) if isinstance(payload, bytes) else payload.nbytes
        with self._lock:
            stalled = self._queued + nbytes > self.max_queued_bytes
            if not stalled:
                self._queued += nbytes
        if stalled:
            tick = stream.record_size is not None
            self.health.error(
                "writer",
                f"stalled: more than {self.max_queued_bytes} bytes queued",
                "writer stalled",
                records=items if tick else 0,
                frames=0 if tick else items,
                nbytes=nbytes,
            )
            return
        self.items.put((stream, payload, items, nbytes))

    def run(self) -> None:
        with contextlib.suppress(OSError, AttributeError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        last_sync = time.monotonic()
        while (item := self.items.get()) is not None:
            if isinstance(item, threading.Event):  # Recorder.wait_written
                item.set()
                continue
            stream, payload, items, nbytes = item
            if isinstance(payload, np.ndarray):
                _seal(payload)
                payload = payload.tobytes()
            stream.write(payload, items, self.health)
            with self._lock:
                self._queued -= nbytes
                drained = self._queued <= self.max_queued_bytes // 2
            if drained:
                self.health.good("writer")
            now = time.monotonic()
            if self.fsync_period_s > 0 and now - last_sync >= self.fsync_period_s:
                self._sync()
                last_sync = now
        self._sync()

    def _sync(self) -> None:
        for s in self.streams:
            if not s.unsynced:
                continue
            try:
                os.fsync(s.f.fileno())
                s.unsynced = False
            except (OSError, ValueError) as exc:
                self.health.error(s.name, f"fsync: {exc}", f"fsync {_short(exc)}")


def _short(exc: BaseException) -> str:
    """A write error in a few characters: its errno name (``ENOSPC``), else its type."""
    code = getattr(exc, "errno", None)
    return (
        errno.errorcode.get(code, type(exc).__name__)
        if isinstance(code, int)
        else type(exc).__name__
    )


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
    max_queued_bytes : int
        Bytes handed to the writer and not yet written above which hand-offs are dropped
        (counted): the memory bound while the disk stalls, bytes.
    opener : callable
        ``(path) -> LogFile``, the file opener (:func:`open_log_file`; tests inject faults).

    Raises
    ------
    RecorderError
        The directory cannot be created or a file cannot be opened or its header written.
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
        max_queued_bytes: int = 32 << 20,
        opener: Callable[[Path], LogFile] = open_log_file,
    ) -> None:
        self.directory = None if directory is None else Path(directory)
        self._ring = np.zeros(ring_size, dtype=TICK_DTYPE)
        self._written = 0  # rows filled (monotone)
        self._handed = 0  # rows handed to the writer
        self._raw = bytearray()
        self._raw_frames = 0
        self._tick: _Stream | None = None
        self._tlog: _Stream | None = None
        self._writer: _Writer | None = None
        self._health = _Health()
        self.overruns = 0
        self.tick_path: Path | None = None
        self.tlog_path: Path | None = None
        if self.directory is None or not (tick_log or tlog):
            return
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _error(self.directory, "cannot create the log directory", exc) from exc
        stamp = time.strftime("%Y%m%d-%H%M%S")
        streams: list[_Stream] = []
        try:
            if tick_log:
                self.tick_path = self.directory / f"ihmpcd-{stamp}.ihtl"
                blob = json.dumps(
                    {
                        "format": FORMAT_VERSION,
                        "dtype": [
                            list(d) if len(d) == 2 else [d[0], d[1], list(d[2])]
                            for d in TICK_DTYPE.descr
                        ],
                        "record_size": RECORD_SIZE,
                        "started_unix_s": time.time(),
                        **(header or {}),
                    }
                ).encode("utf-8")
                start = MAGIC + struct.pack("<I", len(blob)) + blob
                self._tick = _open(opener, self.tick_path, RECORD_SIZE, start)
                streams.append(self._tick)
            if tlog:
                self.tlog_path = self.directory / f"ihmpcd-{stamp}.tlog"
                self._tlog = _open(opener, self.tlog_path, None, b"")
                streams.append(self._tlog)
        except RecorderError:
            for s in streams:
                s.close()
            raise
        self._writer = _Writer(
            streams, self._health, fsync_period_s=fsync_period_s, max_queued_bytes=max_queued_bytes
        )
        self._writer.start()

    @property
    def enabled(self) -> bool:
        """Whether anything is recorded."""
        return self._writer is not None

    def health(self) -> RecorderHealth:
        """The write state now (a snapshot; cheap enough for every status line)."""
        return self._health.snapshot()

    def poll_events(self) -> list[RecorderEvent]:
        """The failing/recovered changes since the last call, oldest first (usually none)."""
        return self._health.events()

    def next_row(self) -> Any:
        """The ring row to fill for this tick (a numpy void; assign fields in place).

        Call :meth:`commit` once it is filled.
        """
        return self._ring[self._written % len(self._ring)]

    def commit(self) -> None:
        """Mark the row from :meth:`next_row` as complete."""
        if self._tick is None:
            return
        self._written += 1
        if self._written - self._handed >= len(self._ring):
            self.overruns += 1
            self.flush()

    def raw(self, frame: bytes | bytearray, t_unix_s: float) -> None:
        """Append one MAVLink frame to the .tlog buffer (``t_unix_s``: wall time, s)."""
        if self._tlog is not None:
            self._raw += struct.pack(">Q", int(t_unix_s * 1e6))
            self._raw += frame
            self._raw_frames += 1

    def flush(self) -> None:
        """Hand buffered rows and frames to the writer thread (cheap; call from the loop)."""
        w = self._writer
        if w is None:
            return
        if self._tick is not None and self._written > self._handed:
            n = len(self._ring)
            a, b = self._handed % n, self._written % n
            rows = (
                self._ring[a:b].copy()
                if a < b
                else np.concatenate((self._ring[a:], self._ring[:b]))
            )
            w.offer(self._tick, rows, len(rows))
            self._handed = self._written
        if self._tlog is not None and self._raw:
            w.offer(self._tlog, bytes(self._raw), self._raw_frames)
            self._raw.clear()
            self._raw_frames = 0

    def wait_written(self, timeout_s: float = 5.0) -> bool:
        """Hand everything off and block until the writer has processed it (written or
        dropped); False on timeout. For tests and tools — never from the event loop."""
        w = self._writer
        if w is None:
            return True
        self.flush()
        done = threading.Event()
        w.items.put(done)
        return done.wait(timeout_s)

    def close(self) -> None:
        """Flush everything, stop the writer, close the files (blocks until written).

        :meth:`health` stays readable after it (the exit summary).
        """
        w = self._writer
        if w is None:
            return
        self.flush()
        w.items.put(None)
        w.join(timeout=10.0)
        if w.is_alive():
            logger.warning("recording: the writer did not finish within 10 s; closing anyway")
        for s in w.streams:
            s.close()
        self._writer = None


def _open(
    opener: Callable[[Path], LogFile], path: Path, record_size: int | None, start: bytes
) -> _Stream:
    """Open a log file and write its ``start`` (the tick log's header)."""
    try:
        f = opener(path)
    except OSError as exc:
        raise _error(path, "cannot open for writing", exc) from exc
    try:
        view, done = memoryview(start), 0
        while done < len(start):
            n = f.write(view[done:])
            if not n:
                raise OSError(errno.EIO, "write wrote nothing")
            done += n
    except OSError as exc:
        with contextlib.suppress(OSError):
            f.close()
        raise _error(path, "cannot write the header", exc) from exc
    return _Stream(f, path.name, len(start), record_size)


def _error(path: Path, what: str, exc: OSError) -> RecorderError:
    err = RecorderError(f"recording: {path}: {what}: {exc.strerror or exc}")
    err.errno = exc.errno
    return err
