"""The recorder's crash safety and the .tlog read by pymavlink."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from daemon.recorder import Recorder
from daemon.ticklog import RECORD_SIZE, read_tick_log


def _record(rec: Recorder, n: int) -> None:
    for k in range(n):
        row = rec.next_row()
        row["t_s"] = k * 0.01
        row["tick"] = k
        row["mode"] = 2
        row["state"] = np.arange(12) + k
        row["u"] = 10.0
        rec.commit()
        if k % 7 == 0:
            rec.flush()


def test_roundtrip_and_truncation(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, header={"period_s": 0.01}, ring_size=16)
    _record(rec, 100)
    rec.close()
    assert rec.tick_path is not None
    log = read_tick_log(rec.tick_path)
    assert log.header["period_s"] == 0.01 and log.ignored_bytes == 0
    assert len(log.records) == 100
    assert list(log.records["tick"]) == list(range(100))
    assert log.records["state"][42, 3] == 45.0
    data = rec.tick_path.read_bytes()
    for cut in (1, RECORD_SIZE // 2, RECORD_SIZE - 1, RECORD_SIZE + 5):
        p = tmp_path / f"cut{cut}.ihtl"
        p.write_bytes(data[:-cut])
        part = read_tick_log(p)
        full = 100 - -(-cut // RECORD_SIZE)
        assert len(part.records) == full
        assert np.array_equal(part.records, log.records[:full])
    # A corrupt record is skipped, the rest read (test_recorder_faults has the details).
    bad = bytearray(data)
    bad[len(data) - 50 * RECORD_SIZE + 3] ^= 0xFF
    p = tmp_path / "bad.ihtl"
    p.write_bytes(bytes(bad))
    damaged = read_tick_log(p)
    assert len(damaged.records) == 99 and 50 not in damaged.records["tick"]
    assert (damaged.gaps, damaged.skipped_bytes, damaged.ignored_bytes) == (1, RECORD_SIZE, 0)


def test_not_a_log(tmp_path: Path) -> None:
    p = tmp_path / "x.ihtl"
    p.write_bytes(b"hello world, not a log")
    with pytest.raises(ValueError, match="not an ihmpc tick log"):
        read_tick_log(p)


def test_tlog_readable_by_mavutil(tmp_path: Path) -> None:
    rec = Recorder(tmp_path, tick_log=False)
    mav = mavlink.MAVLink(None, 1, 191)
    now = time.time()
    for k in range(10):
        m = mav.heartbeat_encode(18, 8, 0, 0, 4)
        rec.raw(m.pack(mav), now + k * 0.1)
    rec.close()
    assert rec.tlog_path is not None and rec.tick_path is None
    mlog = mavutil.mavlink_connection(str(rec.tlog_path))
    msgs = []
    while (m := mlog.recv_match()) is not None:
        msgs.append(m)
    assert len(msgs) == 10 and msgs[0].get_type() == "HEARTBEAT"
    assert msgs[3]._timestamp == pytest.approx(now + 0.3, abs=1e-3)


def test_disabled_is_noop() -> None:
    rec = Recorder(None)
    assert not rec.enabled
    rec.next_row()["t_s"] = 1.0
    rec.commit()
    rec.raw(b"x", 0.0)
    rec.flush()
    rec.close()


def test_old_format_tick_logs_still_read(tmp_path: Path) -> None:
    """A log written before the CAN status fields reads, CRCs and all."""
    from daemon.ticklog import CAN_STATUS_FIELDS, GOVERNOR_FIELDS, TICK_DTYPE

    old_log = Path(__file__).parents[1] / "data" / "old_format" / "hover_before_can.ihtl"
    log = read_tick_log(old_log)
    assert log.ignored_bytes == 0 and len(log.records) > 200
    assert set(log.missing_fields) == {*CAN_STATUS_FIELDS, *GOVERNOR_FIELDS}
    assert log.records.dtype != TICK_DTYPE  # byte for byte what was written
    cur = log.current_records()
    assert cur.dtype == TICK_DTYPE
    assert np.array_equal(cur["u"], log.records["u"], equal_nan=True)
    for name in (*CAN_STATUS_FIELDS, *GOVERNOR_FIELDS):
        assert np.isnan(cur[name]).all()
    # The same with a file written here with the old layout.
    rec = Recorder(tmp_path, header={"period_s": 0.01}, ring_size=16)
    _record(rec, 20)
    rec.close()
    assert rec.tick_path is not None
    new = read_tick_log(rec.tick_path)
    assert new.missing_fields == () and new.current_records() is new.records
    old_dtype = np.dtype([d for d in TICK_DTYPE.descr if d[0] not in CAN_STATUS_FIELDS])
    rows = np.zeros(20, dtype=old_dtype)
    for n in old_dtype.names or ():
        rows[n] = new.records[n]
    import json
    import struct
    import zlib

    raw = bytearray(rows.tobytes())
    size = old_dtype.itemsize
    for k in range(20):
        crc = zlib.crc32(raw[k * size : (k + 1) * size - 4])
        struct.pack_into("<I", raw, (k + 1) * size - 4, crc)
    header = json.dumps(
        {"format": 1, "dtype": [list(d) if len(d) == 2 else [d[0], d[1], list(d[2])]
                                for d in old_dtype.descr], "record_size": size}
    ).encode()  # fmt: skip
    path = tmp_path / "old.ihtl"
    path.write_bytes(b"IHMPCTL1" + struct.pack("<I", len(header)) + header + bytes(raw))
    old = read_tick_log(path)
    assert len(old.records) == 20 and old.ignored_bytes == 0
    assert list(old.records["tick"]) == list(range(20))
    assert np.isnan(old.current_records()["esc_rpm"]).all()
