"""A log that survives: the reader's resync, the writer's realignment after write errors (a
full disk, simulated by a file whose free space the test sets), the failing/recovered state,
construction errors and ``kill -9``."""

from __future__ import annotations

import errno
import json
import logging
import os
import signal
import struct
import subprocess
import sys
import threading
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from daemon.errors import DaemonError
from daemon.recorder import Recorder, RecorderError
from daemon.ticklog import MAGIC, RECORD_SIZE, TICK_DTYPE, read_tick_log

ROOT = Path(__file__).resolve().parents[2]


# ---------------------------------------------------------------------------- helpers
def _rows(ticks: range | list[int]) -> npt.NDArray[Any]:
    """Sealed records with ``tick`` k, ``t_s`` 100 + 0.01 k and ``state`` k + 0…11."""
    rows = np.zeros(len(ticks), dtype=TICK_DTYPE)
    k = np.asarray(ticks)
    rows["t_s"] = 100.0 + 0.01 * k
    rows["tick"] = k
    rows["state"] = k[:, None] + np.arange(12)
    raw = rows.view(np.uint8).reshape(len(rows), RECORD_SIZE)
    for j in range(len(rows)):
        rows["crc"][j] = zlib.crc32(raw[j, :-4].tobytes())
    return rows


def _header() -> bytes:
    descr = [list(d) if len(d) == 2 else [d[0], d[1], list(d[2])] for d in TICK_DTYPE.descr]
    blob = json.dumps({"format": 1, "dtype": descr, "record_size": RECORD_SIZE}).encode()
    return MAGIC + struct.pack("<I", len(blob)) + blob


def _fill(rec: Recorder, ticks: range, mav: mavlink.MAVLink | None = None) -> None:
    """One hand-off: a row per tick (and a HEARTBEAT carrying the tick), written at once."""
    for k in ticks:
        row = rec.next_row()
        row["t_s"] = 100.0 + 0.01 * k
        row["tick"] = k
        row["state"] = np.arange(12) + k
        rec.commit()
        if mav is not None:
            rec.raw(mav.heartbeat_encode(18, 8, 0, k, 4).pack(mav), 1.7e9 + k)
    assert rec.wait_written()


class FaultyFile:
    """A real unbuffered file on a disk that can fill up.

    ``space``: bytes that may still be written (None: unlimited). A write larger than that
    writes what fits and the next raises ENOSPC, as write(2) does; truncating frees space.
    ``truncate_errno`` / ``seek_errno`` make those calls fail (a pipe, an odd filesystem).
    """

    def __init__(self, path: Path) -> None:
        self.f = open(path, "wb", buffering=0)  # noqa: SIM115 (closed by the recorder)
        self.space: int | None = None
        self.truncate_errno: int | None = None
        self.seek_errno: int | None = None

    def write(self, data: bytes | memoryview, /) -> int | None:
        n = len(data) if self.space is None else min(len(data), self.space)
        if n == 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        k = self.f.write(data[:n])
        if self.space is not None and k:
            self.space -= k
        return k

    def truncate(self, size: int, /) -> int:
        if self.truncate_errno is not None:
            raise OSError(self.truncate_errno, os.strerror(self.truncate_errno))
        freed = os.fstat(self.f.fileno()).st_size - size
        if self.space is not None and freed > 0:
            self.space += freed
        return self.f.truncate(size)

    def seek(self, offset: int, whence: int = 0, /) -> int:
        if self.seek_errno is not None:
            raise OSError(self.seek_errno, os.strerror(self.seek_errno))
        return self.f.seek(offset, whence)

    def fileno(self) -> int:
        return self.f.fileno()

    def close(self) -> None:
        self.f.close()

    @property
    def closed(self) -> bool:
        return self.f.closed


def _faulty(files: dict[str, FaultyFile]) -> Callable[[Path], FaultyFile]:
    def opener(path: Path) -> FaultyFile:
        files[path.suffix] = f = FaultyFile(path)
        return f

    return opener


# ---------------------------------------------------------------------------- reader
def test_flipped_bit_in_record_10_of_663(tmp_path: Path) -> None:
    """The issue's measurement: one flipped bit used to end the log at record 10."""
    rows = _rows(range(663))
    data = bytearray(_header() + rows.tobytes())
    data[len(_header()) + 10 * RECORD_SIZE + 100] ^= 0x04
    p = tmp_path / "flip.ihtl"
    p.write_bytes(bytes(data))
    log = read_tick_log(p)
    assert list(log.records["tick"]) == [k for k in range(663) if k != 10]
    assert np.array_equal(log.records, np.delete(rows, 10))
    assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (1, RECORD_SIZE, 0)
    assert log.records.flags.writeable


def test_misaligned_stream_after_a_partial_write(tmp_path: Path) -> None:
    """What the old writer left on a full disk: 217 bytes of a record, then whole records
    out of step with the header + k · size grid; and a corrupt first record, a cut tail."""
    rows = _rows(range(300))
    b = rows.tobytes()
    body = (
        b"\x55" * 40  # garbage before the first record
        + b[: 100 * RECORD_SIZE]
        + b[100 * RECORD_SIZE : 100 * RECORD_SIZE + 217]  # partial record 100
        + b[101 * RECORD_SIZE : 200 * RECORD_SIZE]  # 101…199, misaligned by 217 + 40
        + bytes(3 * RECORD_SIZE)  # a zero-filled hole
        + b[203 * RECORD_SIZE : 300 * RECORD_SIZE - 50]  # 203…298 and a cut tail
    )
    p = tmp_path / "misaligned.ihtl"
    p.write_bytes(_header() + body)
    log = read_tick_log(p)
    expected = [*range(100), *range(101, 200), *range(203, 299)]
    assert list(log.records["tick"]) == expected
    assert np.array_equal(log.records, rows[expected])
    assert log.gaps == 3
    assert log.skipped_bytes == 40 + 217 + 3 * RECORD_SIZE
    assert log.ignored_bytes == RECORD_SIZE - 50


def test_nothing_good_after_damage_is_the_ignored_tail(tmp_path: Path) -> None:
    rows = _rows(range(20))
    data = bytearray(_header() + rows.tobytes())
    data[len(_header()) + 15 * RECORD_SIZE + 7 :] = bytes(
        len(data) - len(_header()) - 15 * RECORD_SIZE - 7
    )
    p = tmp_path / "tail.ihtl"
    p.write_bytes(bytes(data))
    log = read_tick_log(p)
    assert list(log.records["tick"]) == list(range(15))
    assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (0, 0, 5 * RECORD_SIZE)


def test_no_record_at_all(tmp_path: Path) -> None:
    p = tmp_path / "empty.ihtl"
    for body, ignored in (
        (b"", 0),
        (b"\x00" * 100, 100),
        (bytes(3 * RECORD_SIZE), 3 * RECORD_SIZE),
    ):
        p.write_bytes(_header() + body)
        log = read_tick_log(p)
        assert len(log.records) == 0 and log.records.dtype == TICK_DTYPE
        assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (0, 0, ignored)


@settings(max_examples=60, deadline=None)
@given(
    damage=st.lists(
        st.tuples(
            st.integers(0, 40 * RECORD_SIZE),  # where
            st.integers(1, 2 * RECORD_SIZE),  # how many bytes
            st.sampled_from(["flip", "garbage", "cut", "insert"]),
        ),
        max_size=4,
    ),
    seed=st.integers(0, 2**32 - 1),
)
def test_every_untouched_record_is_read(
    tmp_path_factory: pytest.TempPathFactory, damage: list[tuple[int, int, str]], seed: int
) -> None:
    """Flipped bits, overwritten, cut and inserted bytes anywhere: each record none of them
    touched is read, and nothing but original records is."""
    rng = np.random.default_rng(seed)
    rows = _rows(range(40))
    body = bytearray(rows.tobytes())
    owner = np.repeat(np.arange(40), RECORD_SIZE)  # record of each body byte, -1: foreign
    for at, n, kind in sorted(damage, reverse=True):  # from the end: earlier offsets hold
        at = min(at, len(body))
        if kind == "flip" and at < len(body):
            body[at] ^= 1 << int(rng.integers(8))
            owner[at] = -1
        elif kind == "garbage":
            end = min(at + n, len(body))
            body[at:end] = rng.integers(0, 256, end - at, dtype=np.uint8).tobytes()
            owner[at:end] = -1
        elif kind == "cut":
            del body[at : at + n]
            owner = np.delete(owner, np.s_[at : at + n])
        elif kind == "insert":
            body[at:at] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            owner = np.insert(owner, at, np.full(n, -1))
    where = [np.flatnonzero(owner == k) for k in range(40)]
    intact = [
        k for k, w in enumerate(where) if len(w) == RECORD_SIZE and w[-1] - w[0] == RECORD_SIZE - 1
    ]
    p = tmp_path_factory.mktemp("damage") / "d.ihtl"
    p.write_bytes(_header() + bytes(body))
    log = read_tick_log(p)
    ticks = log.records["tick"].tolist()
    assert set(intact) <= set(ticks)
    assert ticks == sorted(ticks)
    assert np.array_equal(log.records, rows[ticks])
    accounted = len(ticks) * RECORD_SIZE + log.skipped_bytes + log.ignored_bytes
    assert accounted == len(body)


# ---------------------------------------------------------------------------- writer
def test_disk_full_window(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """The disk fills mid-hand-off and comes back: whole records before and after, in
    step; what could not be written dropped and counted; one event and one log line each
    way."""
    caplog.set_level(logging.INFO, logger="daemon.recorder")
    files: dict[str, FaultyFile] = {}
    rec = Recorder(tmp_path, ring_size=64, fsync_period_s=0, opener=_faulty(files))
    mav = mavlink.MAVLink(None, 1, 191)
    for a in range(0, 50, 10):
        _fill(rec, range(a, a + 10), mav)
    assert rec.poll_events() == [] and not rec.health().failing
    # Room for 4 records and 100 bytes of the fifth; none for the .tlog.
    files[".ihtl"].space = 4 * RECORD_SIZE + 100
    files[".tlog"].space = 0
    _fill(rec, range(50, 60), mav)
    h = rec.health()
    assert h.failing and h.records_lost == 6 and h.frames_lost == 10 and h.write_errors == 2
    assert h.records_written == 54 and "No space left on device" in h.last_error
    (event,) = rec.poll_events()
    assert event.failing and event.text == "recording failing: ENOSPC"
    for a in (60, 70, 80):  # still full: a write of 100 bytes, then ENOSPC, each time
        _fill(rec, range(a, a + 10), mav)
    assert rec.poll_events() == []
    files[".ihtl"].space = files[".tlog"].space = None  # space freed
    _fill(rec, range(90, 100), mav)
    _fill(rec, range(100, 110), mav)
    h = rec.health()
    assert not h.failing and h.recoveries == 1 and h.write_errors == 8
    assert (h.records_lost, h.frames_lost, h.records_written) == (36, 40, 74)
    frame_size = 8 + len(mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav))
    assert h.bytes_lost == 36 * RECORD_SIZE + 40 * frame_size
    (event,) = rec.poll_events()
    assert not event.failing and event.text == "recording recovered, 36 records lost"
    rec.close()
    assert rec.tick_path is not None and rec.tlog_path is not None
    log = read_tick_log(rec.tick_path)
    assert list(log.records["tick"]) == [*range(54), *range(90, 110)]
    assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (0, 0, 0)
    assert np.array_equal(log.records["state"][:, 0], log.records["tick"])
    mlog = mavutil.mavlink_connection(str(rec.tlog_path))
    beats = []
    while (m := mlog.recv_match()) is not None:
        beats.append(m.custom_mode)
    assert beats == [*range(50), *range(90, 110)]
    ours = [r for r in caplog.records if r.name == "daemon.recorder"]
    assert [r.levelno for r in ours] == [logging.ERROR, logging.WARNING]


def test_truncate_fails_the_next_write_overwrites(tmp_path: Path) -> None:
    files: dict[str, FaultyFile] = {}
    rec = Recorder(tmp_path, tlog=False, ring_size=64, fsync_period_s=0, opener=_faulty(files))
    f = files[".ihtl"]
    _fill(rec, range(20))
    f.truncate_errno = errno.EPERM
    f.space = 3 * RECORD_SIZE + 217
    _fill(rec, range(20, 30))
    f.space = None
    _fill(rec, range(30, 40))
    rec.close()
    assert rec.tick_path is not None
    log = read_tick_log(rec.tick_path)
    assert list(log.records["tick"]) == [*range(23), *range(30, 40)]
    assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (0, 0, 0)


def test_no_truncate_no_seek_pads_to_the_record_grid(tmp_path: Path) -> None:
    """An unseekable file: the stray bytes of the partial record are padded to a whole
    record slot, so what follows is aligned; the reader skips the slot."""
    files: dict[str, FaultyFile] = {}
    rec = Recorder(tmp_path, tlog=False, ring_size=64, fsync_period_s=0, opener=_faulty(files))
    f = files[".ihtl"]
    _fill(rec, range(20))
    f.truncate_errno = f.seek_errno = errno.ESPIPE
    f.space = 3 * RECORD_SIZE + 217
    _fill(rec, range(20, 30))
    f.space = None
    _fill(rec, range(30, 40))
    rec.close()
    assert rec.tick_path is not None
    log = read_tick_log(rec.tick_path)
    assert list(log.records["tick"]) == [*range(23), *range(30, 40)]
    assert (log.gaps, log.skipped_bytes, log.ignored_bytes) == (1, RECORD_SIZE, 0)
    data = rec.tick_path.read_bytes()
    (hlen,) = struct.unpack_from("<I", data, 8)
    assert len(data) == 12 + hlen + 34 * RECORD_SIZE  # 23 records, the padded slot, 10
    assert rec.health().records_lost == 7


def test_a_stalled_writer_drops_hand_offs_within_the_memory_bound(tmp_path: Path) -> None:
    release = threading.Event()

    class Stalling(FaultyFile):
        stall = False

        def write(self, data: bytes | memoryview, /) -> int | None:
            if self.stall:
                release.wait(30.0)
            return super().write(data)

    files: dict[str, Stalling] = {}

    def opener(path: Path) -> Stalling:
        files[path.suffix] = f = Stalling(path)
        return f

    hand_off = 10 * RECORD_SIZE
    rec = Recorder(tmp_path, tlog=False, ring_size=64, opener=opener, max_queued_bytes=3 * hand_off)
    files[".ihtl"].stall = True
    for a in range(0, 50, 10):
        for k in range(a, a + 10):
            row = rec.next_row()
            row["tick"] = k
            row["t_s"] = 100.0 + 0.01 * k
            rec.commit()
        rec.flush()
    h = rec.health()  # three hand-offs queued (the first stuck in write), two dropped
    assert h.failing and h.records_lost == 20 and h.bytes_lost == 2 * hand_off
    assert "stalled" in h.last_error
    (event,) = rec.poll_events()
    assert event.failing and event.text == "recording failing: writer stalled"
    files[".ihtl"].stall = False
    release.set()
    assert rec.wait_written()
    h = rec.health()
    assert not h.failing and h.recoveries == 1 and h.records_written == 30
    assert [e.failing for e in rec.poll_events()] == [False]
    rec.close()
    assert rec.tick_path is not None
    assert list(read_tick_log(rec.tick_path).records["tick"]) == list(range(30))


# ---------------------------------------------------------------------------- construction
def test_log_directory_cannot_be_created(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("not a directory")
    where = tmp_path / "file" / "logs"
    with pytest.raises(RecorderError) as info:
        Recorder(where)
    msg = str(info.value)
    assert msg == f"recording: {where}: cannot create the log directory: Not a directory"
    assert isinstance(info.value, OSError) and isinstance(info.value, DaemonError)
    assert info.value.errno == errno.ENOTDIR


def test_log_file_cannot_be_opened(tmp_path: Path) -> None:
    opened: list[FaultyFile] = []

    def opener(path: Path) -> FaultyFile:
        if path.suffix == ".tlog":
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(path))
        opened.append(f := FaultyFile(path))
        return f

    with pytest.raises(
        RecorderError, match=r"^recording: .*\.tlog: cannot open for writing: Permission denied$"
    ):
        Recorder(tmp_path, opener=opener)
    assert opened and opened[0].closed  # the tick log opened first is closed again


def test_header_cannot_be_written(tmp_path: Path) -> None:
    def opener(path: Path) -> FaultyFile:
        f = FaultyFile(path)
        f.space = 10
        return f

    with pytest.raises(RecorderError) as info:
        Recorder(tmp_path, opener=opener)
    assert str(info.value).endswith(".ihtl: cannot write the header: No space left on device")
    assert info.value.errno == errno.ENOSPC and "\n" not in str(info.value)


# ---------------------------------------------------------------------------- kill -9
CHILD = r"""
import sys, time
from daemon.recorder import Recorder

rec = Recorder(sys.argv[1], tlog=False, ring_size=64, fsync_period_s=0)
k = 0
while True:
    for _ in range(5):
        row = rec.next_row()
        row["t_s"] = 100.0 + 0.01 * k
        row["tick"] = k
        row["state"] = k
        rec.commit()
        k += 1
    rec.flush()
    print(k, rec.health().records_written, flush=True)
    time.sleep(0.002)  # the loop's idle time between hand-offs
"""


def test_kill_9_keeps_everything_the_writer_wrote(tmp_path: Path) -> None:
    """Records are written with write(2) as each hand-off arrives: what the writer had
    written when SIGKILL came is all in the file, contiguous, and the loss is what was not yet
    handed off or written."""
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE
    )
    try:
        assert child.stdout is not None
        while True:
            line = child.stdout.readline()
            assert line, "the child ended"
            committed, written = map(int, line.split())
            if written >= 300:
                break
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert child.returncode == -signal.SIGKILL
    (path,) = tmp_path.glob("*.ihtl")
    log = read_tick_log(path)
    n = len(log.records)
    assert n >= written  # and ≤ what was committed: the loss is the hand-offs in flight
    assert committed >= written
    assert list(log.records["tick"]) == list(range(n))
    assert np.array_equal(log.records["state"][:, 0], np.arange(n))
    assert log.gaps == 0 and log.skipped_bytes == 0
    assert log.ignored_bytes < 5 * RECORD_SIZE  # at most a hand-off cut mid-write
