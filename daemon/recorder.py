"""Recording: the tick log and the raw MAVLink .tlog, written off the hot path.

The tick log's format, its record (:data:`~daemon.ticklog.TICK_DTYPE`) and its crash-safe
reader are :mod:`daemon.ticklog`; this module writes it.

Raw traffic (``mavlink.tlog``)
------------------------------
pymavlink's telemetry-log format, readable by ``mavlogdump.py``: each frame, in both
directions, preceded by an 8-byte big-endian timestamp in µs since the Unix epoch (a write of
several frames, the tick's two setpoints, is one item per frame, all with its timestamp).

Threading
---------
The tick's :class:`daemon.ticklog.TickRow` is packed into a preallocated ring with one
``struct.pack_into`` (:meth:`Recorder.commit_row`; :meth:`Recorder.next_row` fills a ring row
field by field, for tools and tests); the event loop hands the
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
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import logging
import math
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
from daemon.ticklog import EVENTS_SUFFIX, FORMAT_VERSION, MAGIC, RECORD_SIZE, TICK_DTYPE, TickRow

logger = logging.getLogger(__name__)

_STAMP = struct.Struct(">Q").pack
"""A .tlog item's time stamp: µs since the Unix epoch, big-endian."""


def _frame_size(data: bytes | bytearray, i: int) -> int:
    """Length of the MAVLink frame at ``data[i]``, from its header (v2 with its signature, or
    v1); the rest of ``data`` when the header is cut short."""
    if i + 3 > len(data):
        return len(data) - i
    if data[i] == 0xFD:
        return 12 + data[i + 1] + (13 if data[i + 2] & 0x01 else 0)
    return 8 + data[i + 1]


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
        # The ring's bytes are a bytearray (struct.pack_into's cheapest buffer); the records
        # a structured view of them.
        self._ring_bytes = bytearray(ring_size * RECORD_SIZE)
        self._ring = np.frombuffer(self._ring_bytes, dtype=TICK_DTYPE)
        self._ring_size = ring_size
        self._written = 0  # rows filled (monotone)
        self._handed = 0  # rows handed to the writer
        self._raw = bytearray()
        self._raw_frames = 0
        self._stamp_s = math.nan  # the last stamp's time (NaN: none yet) and its bytes
        self._stamp = b""
        self._tick: _Stream | None = None
        self._tlog: _Stream | None = None
        self._events: _Stream | None = None
        self._event_lines = bytearray()
        self._event_count = 0
        self.events_path: Path | None = None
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
                # The events beside it: what the fixed-size records cannot hold (reasons).
                self.events_path = self.tick_path.with_suffix(EVENTS_SUFFIX)
                self._events = _open(opener, self.events_path, None, b"")
                streams.append(self._events)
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

    def last_row(self) -> Any:
        """A copy of the row last committed (tools and tests; not for the hot path)."""
        return self._ring[(self._written - 1) % len(self._ring)].copy()

    def commit_row(self, row: TickRow) -> None:
        """Pack ``row`` into the ring as the next record and commit it: the daemon's tick
        (one ``struct.pack_into``, instead of a numpy field assignment per value)."""
        if self._tick is None:
            return
        n = self._ring_size
        k = self._written % n
        try:
            row.pack_into(self._ring_bytes, k * RECORD_SIZE)
        except (struct.error, OverflowError):
            # A value numpy converts and struct refuses (a float beyond float32's range: inf
            # in the record, as before): field by field.
            ring_row = self._ring[k]
            for name, value in row.items():
                ring_row[name] = value
        self._written += 1  # commit(), written out
        if self._written - self._handed >= n:
            self.overruns += 1
            self.flush()

    def commit(self) -> None:
        """Mark the row from :meth:`next_row` as complete."""
        if self._tick is None:
            return
        self._written += 1
        if self._written - self._handed >= len(self._ring):
            self.overruns += 1
            self.flush()

    def event(self, t_s: float, kind: str, **fields: Any) -> None:
        """Append one event to the events file (a JSON line ``{"t_s", "kind", ...}``).

        ``t_s`` is on the tick log's clock. Kinds: ``transition`` (``old``, ``new``,
        ``reason``: every supervisor transition), ``estimator_reset``, ``setpoint``,
        ``setpoint_refused`` (``text``). Not for the hot path: a few a second at most.
        """
        if self._events is not None:
            line = json.dumps({"t_s": t_s, "kind": kind, **fields}, allow_nan=True)
            self._event_lines += line.encode("utf-8", "replace") + b"\n"
            self._event_count += 1

    def raw(self, frame: bytes | bytearray, t_unix_s: float) -> None:
        """Append a MAVLink frame, or several back to back (one write of the link), to the
        .tlog buffer, each frame its own item with the time stamp ``t_unix_s`` (wall, s)."""
        if self._tlog is None:
            return
        raw = self._raw
        if t_unix_s == self._stamp_s:  # the frames of one read share the read's time
            stamp = self._stamp
        else:
            self._stamp = stamp = _STAMP(int(t_unix_s * 1e6))
            self._stamp_s = t_unix_s
        n = len(frame)
        # _frame_size(frame, 0), written out (three calls a tick).
        if frame[0] == 0xFD and n > 2:
            size = 12 + frame[1] + (13 if frame[2] & 0x01 else 0)
        else:
            size = _frame_size(frame, 0)
        if size >= n:  # one frame (the usual)
            raw += stamp
            raw += frame
            self._raw_frames += 1
            return
        i = 0
        while i < n:
            raw += stamp
            raw += frame[i : i + size]
            self._raw_frames += 1
            i += size
            size = _frame_size(frame, i)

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
        if self._events is not None and self._event_lines:
            w.offer(self._events, bytes(self._event_lines), self._event_count)
            self._event_lines.clear()
            self._event_count = 0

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
