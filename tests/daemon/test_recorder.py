"""The recorder's crash safety and the .tlog read by pymavlink."""

from __future__ import annotations

import math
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
    old = read_tick_log(_write_log(tmp_path / "old.ihtl", rows))
    assert len(old.records) == 20 and old.ignored_bytes == 0
    assert list(old.records["tick"]) == list(range(20))
    assert np.isnan(old.current_records()["esc_rpm"]).all()


def _write_log(path: Path, rows: np.ndarray) -> Path:
    """A tick log of ``rows`` in their own dtype (an older layout), CRCs made here."""
    import json
    import struct
    import zlib

    raw = bytearray(rows.tobytes())
    size = rows.dtype.itemsize
    for k in range(len(rows)):
        crc = zlib.crc32(raw[k * size : (k + 1) * size - 4])
        struct.pack_into("<I", raw, (k + 1) * size - 4, crc)
    header = json.dumps(
        {"format": 1, "dtype": [list(d) if len(d) == 2 else [d[0], d[1], list(d[2])]
                                for d in rows.dtype.descr], "record_size": size}
    ).encode()  # fmt: skip
    path.write_bytes(b"IHMPCTL1" + struct.pack("<I", len(header)) + header + bytes(raw))
    return path


def test_a_log_with_three_esc_slots_reads_them_first_and_nan_after(tmp_path: Path) -> None:
    """Logs before the multirotors had room for the Flying Platform's three ESCs."""
    from daemon.ticklog import ESC_SLOTS, TICK_DTYPE
    from mpc.models.multirotor import MAX_ROTORS

    assert ESC_SLOTS == MAX_ROTORS  # every rotor of any multirotor has its slot
    three = np.dtype([(n, t, (3,)) if n.startswith("esc_") else (n, t, *shape)
                      for n, t, *shape in TICK_DTYPE.descr])  # fmt: skip
    assert three.itemsize == TICK_DTYPE.itemsize - 3 * (ESC_SLOTS - 3) * 4
    rows = np.zeros(5, dtype=three)
    rows["tick"] = np.arange(5)
    rows["esc_rpm"] = [[1000.0, 2000.0, 3000.0]] * 5
    rows["esc_age_s"] = 0.05
    rows["u"] = 7.0
    log = read_tick_log(_write_log(tmp_path / "three.ihtl", rows))
    assert log.records.dtype == three and log.missing_fields == ()
    cur = log.current_records()
    assert cur.dtype == TICK_DTYPE and list(cur["tick"]) == list(range(5))
    assert cur["esc_rpm"][:, :3].tolist() == [[1000.0, 2000.0, 3000.0]] * 5
    assert np.isnan(cur["esc_rpm"][:, 3:]).all() and np.isnan(cur["esc_current_a"][:, 3:]).all()
    assert (cur["esc_age_s"][:, :3] == np.float32(0.05)).all()
    assert (cur["u"] == 7.0).all()


# ===================================================================== the packed row (issue 15)
def _random_row(rng: np.random.Generator) -> dict[str, object]:
    """Values for every field as the daemon gives them: floats, ints, bools, IntEnums' ints,
    arrays (float64 for float32 fields too), lists, NaN for an absent array."""
    from daemon.ticklog import TICK_DTYPE

    values: dict[str, object] = {}
    for name in TICK_DTYPE.names or ():
        if name == "crc":
            continue
        field = TICK_DTYPE[name]
        width = field.shape[0] if field.shape else 0
        kind = field.base.kind
        if not width:
            if kind == "u":
                values[name] = int(rng.integers(0, 2 ** (8 * field.base.itemsize)))
            else:
                magnitude = 10.0 ** int(rng.integers(-8, 8))
                values[name] = rng.choice([math.nan, float(rng.normal() * magnitude)])
            continue
        pick = int(rng.integers(4))
        if pick == 0:
            values[name] = math.nan
        elif pick == 1:
            values[name] = rng.normal(size=width) * 100.0
        elif pick == 2:
            values[name] = [float(v) for v in rng.normal(size=width)]
        else:
            values[name] = rng.normal(size=width).astype(np.float32)
    return values


def test_a_packed_row_is_numpys_assignment_byte_for_byte(tmp_path: Path) -> None:
    """TickRow (one struct.pack_into) against numpy's field-by-field assignment into a
    structured scalar, the tick log's readers unchanged."""
    from daemon.ticklog import TICK_DTYPE, TickRow

    rng = np.random.default_rng(7)
    rec = Recorder(tmp_path, header={"period_s": 0.01}, ring_size=8)
    row = TickRow()
    expected = np.zeros(60, dtype=TICK_DTYPE)
    for k in range(60):
        for name, value in _random_row(rng).items():
            row[name] = value
            expected[k][name] = value
        row["tick"] = k
        expected[k]["tick"] = k
        rec.commit_row(row)
        if k % 5 == 4:
            rec.flush()
    rec.close()
    assert rec.tick_path is not None
    log = read_tick_log(rec.tick_path)
    assert len(log.records) == 60 and log.gaps == 0
    got = log.records.view(np.uint8).reshape(60, RECORD_SIZE)[:, :-4]
    assert np.array_equal(got, expected.view(np.uint8).reshape(60, RECORD_SIZE)[:, :-4])


@pytest.mark.filterwarnings("ignore:overflow encountered in cast:RuntimeWarning")
def test_a_packed_row_refuses_unknown_fields_and_wrong_widths(tmp_path: Path) -> None:
    from daemon.ticklog import TickRow

    rec = Recorder(tmp_path, ring_size=8)
    row = TickRow()
    row["u"] = np.zeros(8)
    with pytest.raises(ValueError, match="u"):
        rec.commit_row(row)
    row["u"] = 0.0
    row["lateness"] = 1.0  # a typo of lateness_s
    with pytest.raises(ValueError, match="lateness"):
        rec.commit_row(row)
    del row["lateness"]
    # A float beyond float32's range: numpy stores inf, struct refuses; the row is stored.
    row["compute_s"] = 1e300
    rec.commit_row(row)
    rec.close()
    assert rec.tick_path is not None
    (record,) = read_tick_log(rec.tick_path).records
    assert record["compute_s"] == np.inf


def test_one_write_of_several_frames_is_one_tlog_item_per_frame(tmp_path: Path) -> None:
    """The tick's setpoints go out in one write and are recorded as written; the .tlog still
    holds one item per frame (what mavutil and ihmpc's readers expect)."""
    rec = Recorder(tmp_path, tick_log=False)
    mav = mavlink.MAVLink(None, 1, 191)
    now = time.time()
    frames = []
    for g in (0, 1, 0, 1):
        frames.append(mav.set_actuator_control_target_encode(7, g, 1, 1, [0.5] * 8).pack(mav))
        mav.seq += 1
    rec.raw(frames[0] + frames[1], now)
    rec.raw(frames[2], now + 0.01)
    rec.raw(frames[3], now + 0.01)
    rec.close()
    assert rec.tlog_path is not None
    mlog = mavutil.mavlink_connection(str(rec.tlog_path))
    msgs = []
    while (m := mlog.recv_match()) is not None:
        msgs.append(m)
    assert [m.group_mlx for m in msgs] == [0, 1, 0, 1]
    assert msgs[1]._timestamp == pytest.approx(now, abs=1e-3)
