"""``ihmpc export``: the tick log as ULog, read back by pyulog and its command-line tools (the
independent reader; our writer never uses it), and the ULog writer message by message."""

from __future__ import annotations

import importlib.metadata
import io
import json
import math
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pyulog import ULog

from daemon.recorder import Recorder
from daemon.ticklog import TICK_DTYPE, read_tick_log
from ihmpc.cli import main
from ihmpc.ulog_export import (
    TOPICS,
    build_ulog,
    export_ulog,
    flatten_config,
    format_summary,
    parse_events,
    records_from_columns,
    topic_dtype,
    topics_for,
    ulog_timestamps,
)
from ihmpc.ulog_writer import LogLevel, ULogError, ULogWriter, format_string, split_utf8

DATA = Path(__file__).resolve().parents[1] / "data"
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
BIN = Path(sys.executable).parent
MODE_NAMES = ["WAIT_LINK", "WAIT_STATE", "ACTIVE", "HOLD", "FAILSAFE"]
STATUS_NAMES = {"0": "certified", "1": "uncertified", "6": "hold", "7": "no_plan"}

CONFIG_TOML = (
    "# ihmpcd test config: ünïcödé and a drone 🚁 in a comment\n"
    "[controller]\n"
    "decay_per_s = 5.0\n"
    "basis_size = 5\n"
    'backend = "daqp"\n'
    "tolerance = 1e-5\n"
    "huge = 1e300\n"
    "[link]\n"
    "baud = 921600\n"
    "big = 5000000000\n"
    "[offboard]\n"
    "enable = true\n"
    "arm = false\n"
    "[reference]\n"
    "position_ned_m = [0.0, 0.0, -1.5]\n"
    "[vehicle.fan]\n"
    'names = ["fan 1", "fan 2"]\n'
    "[[scenario.steps]]\n"
    "t_s = 1.0\n"
    "[[scenario.steps]]\n"
    "t_s = 2.0\n"
    "[notes]\n"
    'text = """' + "Ééé🚁 — a long note that crosses the 255-byte pieces. " * 12 + '"""\n'
    "when = 1979-05-27T07:32:00Z\n"
)

#: Transitions of the mode pattern of :func:`_varied` (their record indices), with reasons.
TRANSITIONS = [
    (5, "WAIT_LINK", "WAIT_STATE", "link up"),
    (15, "WAIT_STATE", "ACTIVE", "state fresh"),
    (200, "ACTIVE", "HOLD", "state stale 40 ms"),
    (210, "HOLD", "ACTIVE", "state fresh"),
    (300, "ACTIVE", "HOLD", "no certified plan"),
    (330, "HOLD", "FAILSAFE", "hold longer than 0.3 s"),
    (360, "FAILSAFE", "WAIT_STATE", "state lost"),
]
N = 400
#: The ULog types and their sizes, bytes (the spec's table).
SIZES = {"int8_t": 1, "uint8_t": 1, "int16_t": 2, "uint16_t": 2, "int32_t": 4, "uint32_t": 4,
         "int64_t": 8, "uint64_t": 8, "float": 4, "double": 8, "bool": 1, "char": 1}  # fmt: skip
T0_S = 1000.0


# -- helpers ------------------------------------------------------------------------------------


def _bits(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """An array's raw bits, as unsigned integers of its item size (NaN payloads compare)."""
    a = np.ascontiguousarray(a)
    return a.view(f"<u{a.dtype.itemsize}") if a.dtype.kind in "fb" else a


def _modes(n: int) -> npt.NDArray[np.uint8]:
    mode = np.zeros(n, dtype=np.uint8)
    for k, _, new, _ in TRANSITIONS:
        mode[k:] = MODE_NAMES.index(new)
    return mode


def _varied(n: int = N, seed: int = 1) -> npt.NDArray[Any]:
    """Records with every kind of value: NaN (quiet, signalling, with payloads), ±inf, −0,
    subnormals, the largest floats, integers at their limits, several modes."""
    rng = np.random.default_rng(seed)
    r = np.zeros(n, dtype=TICK_DTYPE)
    r["t_s"] = T0_S + np.arange(n) * 0.01 + rng.uniform(0, 4e-7, n)  # sub-µs parts round
    r["tick"] = 2**32 - 1 - n + np.arange(n)  # up to the uint32 limit
    r["mode"] = _modes(n)
    r["status"] = rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 254, 255], n)
    r["certified"] = rng.integers(0, 2, n)
    r["sent"] = rng.integers(0, 2, n)
    r["iterations"] = rng.integers(0, 65536, n)
    r["iterations"][:2] = (0, 65535)
    r["missed"][7] = 65535  # with tick still + 1: not a dropout (lost < 0)
    f8 = np.array(
        [0x7FF8000000000000, 0xFFF8000000000000, 0x7FF4000000000123, 0x7FFFFFFFFFFFFFFF,
         0x7FF0000000000000, 0xFFF0000000000000, 0x8000000000000000, 1, 0x7FEFFFFFFFFFFFFF],
        dtype=np.uint64,
    ).view(np.float64)  # fmt: skip
    f4 = np.array(
        [0x7FC00000, 0xFFC00000, 0x7FA00001, 0x7F800000, 0xFF800000, 0x80000000, 1, 0x7F7FFFFF],
        dtype=np.uint32,
    ).view(np.float32)
    for name in TICK_DTYPE.names or ():
        base = TICK_DTYPE[name].base
        if base.kind != "f" or name == "t_s" or n < 100:
            continue
        values = r[name].reshape(n, -1)
        values[...] = rng.standard_normal(values.shape) * 10.0 ** rng.integers(-6, 6)
        special = f8 if base.itemsize == 8 else f4
        for j, v in enumerate(special):  # each special value in every element, rows 20…
            values[20 + j, :] = v
            values[60 + 3 * j, j % values.shape[1]] = v
    if n >= 100:
        assert (_bits(r["cost"]) == 0x7FF4000000000123).any()  # the specials are in
        assert (_bits(r["esc_rpm"]) == 0x7FA00001).any()
    return r


def _write_log(folder: Path, records: npt.NDArray[Any], **header: Any) -> Path:
    """A tick log written by the daemon's own recorder (no .events file beside it)."""
    base = {"period_s": 0.01, "lockstep": False, "mode_names": MODE_NAMES}
    rec = Recorder(folder, tlog=False, header={**base, **header})
    for k in range(len(records)):
        row = rec.next_row()
        for name in TICK_DTYPE.names or ():
            if name != "crc":
                row[name] = records[name][k]
        rec.commit()
    rec.close()
    assert rec.tick_path is not None
    rec.tick_path.with_suffix(".events").unlink(missing_ok=True)  # newer recorders make one
    back = read_tick_log(rec.tick_path).records
    for name in TICK_DTYPE.names or ():  # the precondition: the tick log has the exact bits
        if name != "crc":
            assert np.array_equal(_bits(back[name]), _bits(records[name])), name
    return rec.tick_path


def _flight(tmp_path: Path, **header: Any) -> Path:
    header.setdefault("config_text", CONFIG_TOML)
    header.setdefault("status_names", STATUS_NAMES)
    header.setdefault("device", "/dev/ttyS1")
    header.setdefault("output", "mavlink")
    return _write_log(tmp_path / "flight", _varied(), **header)


def _events_lines(records: npt.NDArray[Any]) -> list[str]:
    """A hand-written events file: the transitions, two other events, and bad lines."""
    t = records["t_s"]
    lines = [
        json.dumps({"t_s": t[k], "kind": "transition", "old": a, "new": b, "reason": why})
        for k, a, b, why in TRANSITIONS
    ]
    lines.insert(3, json.dumps({"t_s": t[100], "kind": "setpoint", "text": "(1; 0; -1.5) yaw 0"}))
    lines.insert(1, json.dumps({"t_s": t[12], "kind": "estimator_reset", "text": "position"}))
    lines[4], lines[5] = lines[5], lines[4]  # out of time order: sorted on export
    lines += [
        "",
        "{not json",
        '{"t_s": NaN, "kind": "transition", "old": "ACTIVE", "new": "HOLD"}',
        '["t_s", 1.0]',
        '{"t_s": 1001.0, "kind": "transition", "old": "ACTIVE"}',
        '{"t_s": 1001.0, "kind": "transition", "old": "ACT',  # cut short by a crash
    ]
    return lines


def _level(new: str) -> str:
    return "WARNING" if new in ("HOLD", "FAILSAFE") else "INFO"


def _expected_events(records: npt.NDArray[Any]) -> list[tuple[int, str, str]]:
    t = records["t_s"]
    out = [
        (round(t[k] * 1e6), _level(b), f"supervisor {a} -> {b}: {why}")
        for k, a, b, why in TRANSITIONS
    ]
    out += [
        (round(t[12] * 1e6), "INFO", "estimator_reset: position"),
        (round(t[100] * 1e6), "INFO", "setpoint: (1; 0; -1.5) yaw 0"),
    ]
    return sorted(out, key=lambda e: e[0])


def _messages(data: bytes, *, header: bool = True) -> list[tuple[str, bytes]]:
    """The raw messages of a ULog file (or of messages alone), read independently of the
    writer."""
    if header:
        assert data[:7] == b"ULog\x01\x12\x35" and data[7] == 1
    pos, out = 16 if header else 0, []
    while pos < len(data):
        size, kind = struct.unpack_from("<HB", data, pos)
        out.append((chr(kind), data[pos + 3 : pos + 3 + size]))
        pos += 3 + size
    assert pos == len(data)
    return out


def _tool(name: str, *args: str, cwd: Path) -> str:
    done = subprocess.run(
        [str(BIN / name), *args], cwd=cwd, capture_output=True, text=True, check=True, timeout=120
    )
    assert "Traceback" not in done.stderr
    return done.stdout


def _export(tmp_path: Path, tick_log: Path, events: list[str] | None = None) -> tuple[Path, Any]:
    if events is not None:
        tick_log.with_suffix(".events").write_text("\n".join(events) + "\n")
    out = tmp_path / "out.ulg"
    return out, export_ulog(tick_log, out)


# -- the export ---------------------------------------------------------------------------------


@pytest.mark.parametrize("motors", [None, *range(1, 10)])
def test_every_tick_field_is_in_one_topic_once(motors: int | None) -> None:
    topics = topics_for(motors)
    covered: dict[str, list[int]] = {}
    for topic in topics:
        for f in topic.fields:
            width = int(np.prod(TICK_DTYPE[f.source].shape))
            covered.setdefault(f.source, []).extend(range(f.start, f.start + (f.count or width)))
    for name in TICK_DTYPE.names or ():
        width = int(np.prod(TICK_DTYPE[name].shape))
        assert sorted(covered.pop(name)) == list(range(width)), name
    assert covered == {}
    names = [f.name for t in topics for f in t.fields]
    assert len(names) == len(set(names))
    assert [t.name for t in topics] == [t.name for t in TOPICS]


def test_a_multirotor_flight_names_its_rotor_thrusts(tmp_path: Path) -> None:
    """An x500's u is four rotor thrusts (then NaN), not three fans' vectors; every motor's
    ESC status has its slot."""
    config = (CONFIGS / "x500.toml").read_text()
    records = _varied()
    records["u"][:, 4:] = np.nan
    tick_log = _write_log(tmp_path / "x500", records, config_text=config, output="can")
    out, summary = _export(tmp_path, tick_log)
    ulog = ULog(str(out))
    columns = {d.name: d.data for d in ulog.data_list}
    inputs = columns["ihmpc_input"]
    assert sorted(k for k in inputs if k.startswith("u_")) == [
        *(f"u_motor_thrust_n[{i}]" for i in range(4)),
        *(f"u_unused[{i}]" for i in range(5)),
    ]
    expected = read_tick_log(tick_log).current_records()
    assert np.array_equal(_bits(inputs["u_motor_thrust_n[3]"]), _bits(expected["u"][:, 3]))
    assert np.array_equal(
        _bits(columns["ihmpc_can"]["esc_rpm[3]"]), _bits(expected["esc_rpm"][:, 3])
    )
    assert records_from_columns(columns).tobytes() == expected.tobytes()
    info = ulog.msg_info_dict
    assert info["export.vehicle"] == "multirotor, 4 motors"
    assert info["unit.ihmpc_input.u_motor_thrust_n"] == "N"
    assert summary.records == len(records)
    with pytest.raises(ValueError, match="room for 1 to 9"):
        topics_for(10)


def test_every_field_of_every_record_is_bit_exact(tmp_path: Path) -> None:
    tick_log = _flight(tmp_path)
    out, summary = _export(tmp_path, tick_log, _events_lines(_varied()))
    expected = read_tick_log(tick_log).current_records()
    ulog = ULog(str(out))
    assert not ulog.file_corruption
    assert sorted(d.name for d in ulog.data_list) == sorted(t.name for t in TOPICS)
    columns = {d.name: d.data for d in ulog.data_list}
    for topic in TOPICS:
        # One message per record, at round(t_s · 1e6) µs.
        ts = columns[topic.name]["timestamp"]
        assert ts.dtype == np.uint64
        assert ts.tolist() == [round(t * 1e6) for t in expected["t_s"].tolist()]
        # Each field keeps its type: float32 stays float, float64 double, uint8 uint8_t…
        kinds = {f.field_name: f.type_str for f in ulog.get_dataset(topic.name).field_data}
        for f in topic.fields:
            base = TICK_DTYPE[f.source].base
            want = {"f4": "float", "f8": "double"}.get(base.str[1:], f"{base.name}_t")
            first = f.name if f.name in kinds else f"{f.name}[0]"
            assert kinds[first] == want, f.name
            assert columns[topic.name][first].dtype == base
    # Every byte of every record (crc included) comes back: NaN payloads, -0, inf, limits.
    rebuilt = records_from_columns(columns)
    assert rebuilt.tobytes() == expected.tobytes()
    # The layout is the documented one (not just self-consistent).
    state, cols = expected["state"], columns["ihmpc_state"]
    assert np.array_equal(_bits(cols["state_velocity_ned_m_s[0]"]), _bits(state[:, 3]))
    assert np.array_equal(_bits(cols["state_rates_frd_rad_s[2]"]), _bits(state[:, 11]))
    assert np.array_equal(_bits(cols["x_attitude_rpy_rad[2]"]), _bits(expected["x"][:, 8]))
    eff = expected["effective_reference"][:, 0]
    assert np.array_equal(_bits(cols["effective_reference_position_ned_m[0]"]), _bits(eff))
    inputs = columns["ihmpc_input"]
    assert np.array_equal(_bits(inputs["u_fan2_thrust_n[2]"]), _bits(expected["u"][:, 5]))
    assert np.array_equal(_bits(inputs["actuators_group1[0]"]), _bits(expected["actuators"][:, 8]))
    can = columns["ihmpc_can"]
    servo = expected["servo_position_rad"][:, 5]
    assert np.array_equal(_bits(can["servo_position_rad[5]"]), _bits(servo))
    assert np.array_equal(_bits(columns["ihmpc_tick"]["t_s"]), _bits(expected["t_s"]))
    assert columns["ihmpc_tick"]["tick"][-1] == 2**32 - 2
    assert (summary.records, summary.dropouts, summary.held_timestamps) == (N, 0, 0)


def test_the_file_is_laid_out_as_plotjuggler_reads_it(tmp_path: Path) -> None:
    """PlotJuggler's ULog parser (plotjuggler_plugins/DataLoadULog/ulog_parser.cpp): a 40-byte
    'B' first, formats and parameters before the first 'A' (its definitions end there; an
    'L' before it would be skipped), int32_t/float parameters only (it throws on others), a
    top-level uint64_t timestamp, no _padding; plus the format's own timestamp rule."""
    tick_log = _flight(tmp_path)
    out, _ = _export(tmp_path, tick_log, _events_lines(_varied()))
    msgs = _messages(out.read_bytes())
    assert msgs[0][0] == "B" and len(msgs[0][1]) == 40 and msgs[0][1] == bytes(40)
    kinds = [k for k, _ in msgs]
    first_a = kinds.index("A")
    assert set(kinds[:first_a]) <= {"B", "F", "I", "M", "P"}
    assert "F" not in kinds[first_a:] and kinds.count("B") == 1
    known = set(SIZES)
    sizes = {}
    for kind, body in msgs:
        if kind == "F":
            name, fields = body.decode("ascii").split(":")
            parts = [f.split(" ") for f in fields.rstrip(";").split(";")]
            assert parts[0] == ["uint64_t", "timestamp"]
            size = 0
            for type_, field in parts:
                base = type_.split("[")[0]
                assert base in known and not field.startswith("_padding")
                width = int(type_.split("[")[1][:-1]) if "[" in type_ else 1
                size += width * SIZES[base]
            sizes[name] = size
        elif kind == "P":
            key = body[1 : 1 + body[0]].decode()
            assert key.split(" ")[0] in ("int32_t", "float")
    ids = {}
    last: dict[int, int] = {}
    previous_ts = 0
    for k, (kind, body) in enumerate(msgs):
        if kind == "A":
            ids[struct.unpack_from("<H", body, 1)[0]] = body[3:].decode()
        elif kind == "D":
            (msg_id,) = struct.unpack_from("<H", body)
            assert len(body) - 2 == sizes[ids[msg_id]]
            (ts,) = struct.unpack_from("<Q", body, 2)
            assert ts >= last.get(msg_id, 0)
            last[msg_id] = previous_ts = ts
        elif kind == "L":  # between the ticks it falls between
            (ts,) = struct.unpack_from("<Q", body, 1)
            assert previous_ts <= ts
            after = next((b for kk, b in msgs[k:] if kk == "D"), None)
            assert after is None or struct.unpack_from("<Q", after, 2)[0] > ts
    assert len(ids) == len(TOPICS)


def test_params_and_info_match_the_config(tmp_path: Path) -> None:
    tick_log = _flight(tmp_path, config="/nowhere/ihmpcd.toml")
    out, summary = _export(tmp_path, tick_log)
    ulog = ULog(str(out))
    p = ulog.initial_parameters
    assert p["controller.decay_per_s"] == 5.0 and isinstance(p["controller.decay_per_s"], float)
    assert p["controller.basis_size"] == 5 and isinstance(p["controller.basis_size"], int)
    assert p["controller.tolerance"] == float(np.float32(1e-5))  # ULog parameters are 32-bit
    assert p["link.baud"] == 921600
    assert (p["offboard.enable"], p["offboard.arm"]) == (1, 0)
    assert len(p) == summary.parameters == 6
    info = ulog.msg_info_dict
    assert info["cfg.controller.backend"] == "daqp"
    assert info["cfg.controller.huge"] == "1e+300"  # beyond float32: a string, not inf
    assert info["cfg.link.big"] == "5000000000"  # beyond int32
    assert json.loads(info["cfg.reference.position_ned_m"]) == [0.0, 0.0, -1.5]
    assert json.loads(info["cfg.vehicle.fan.names"]) == ["fan 1", "fan 2"]
    assert json.loads(info["cfg.scenario.steps"]) == [{"t_s": 1.0}, {"t_s": 2.0}]
    assert info["cfg.notes.text"].startswith("Ééé🚁 — a long note")
    assert info["cfg.notes.when"] == "1979-05-27 07:32:00+00:00"
    # The TOML text, exactly, from its pieces (each within PX4's 255-byte key + value).
    [pieces] = ulog.msg_info_multiple_dict["config_toml"]
    assert "".join(pieces) == CONFIG_TOML
    assert len(pieces) == summary.config_messages > 3
    continued = []
    for kind, body in _messages(out.read_bytes()):
        if kind == "M" and body[2 : 2 + body[1]].endswith(b" config_toml"):
            continued.append(body[0])
            assert len(body) - 2 <= 255  # key and value
    assert continued == [0] + [1] * (len(pieces) - 1)
    # The header and the units.
    assert info["sys_name"] == "ihmpcd"
    assert info["ver_sw"] == importlib.metadata.version("ihmpc")
    assert info["time_ref_utc"] == 0
    assert info["tick_log.period_s"] == 0.01 and info["tick_log.lockstep"] is False
    assert info["tick_log.device"] == "/dev/ttyS1" and info["tick_log.output"] == "mavlink"
    assert info["tick_log.config"] == "/nowhere/ihmpcd.toml"
    assert json.loads(info["tick_log.mode_names"]) == MODE_NAMES
    assert info["tick_log.started_utc"].endswith("+00:00")
    assert info["enum.ihmpc_tick.mode"] == "0 WAIT_LINK, 1 WAIT_STATE, 2 ACTIVE, 3 HOLD, 4 FAILSAFE"
    assert info["enum.ihmpc_tick.status"] == "0 certified, 1 uncertified, 6 hold, 7 no_plan"
    assert info["unit.ihmpc_tick.compute_s"] == "s"
    assert info["unit.ihmpc_state.state_velocity_ned_m_s"] == "m/s"
    assert info["unit.ihmpc_input.u_fan1_thrust_n"] == "N"
    assert info["unit.ihmpc_can.esc_rpm"] == "rev/min"
    for topic in TOPICS:
        assert info[f"unit.{topic.name}.timestamp"] == "us"
        for f in topic.fields:
            assert info[f"unit.{topic.name}.{f.name}"] == f.unit


def test_logged_messages_are_the_events_in_order(tmp_path: Path) -> None:
    records = _varied()
    tick_log = _flight(tmp_path)
    out, summary = _export(tmp_path, tick_log, _events_lines(records))
    ulog = ULog(str(out))
    got = [(m.timestamp, m.log_level_str(), m.message) for m in ulog.logged_messages]
    assert got == _expected_events(records)
    assert summary.malformed_events == 5 and summary.transitions == len(TRANSITIONS)
    assert not summary.events_derived and summary.logged == len(got)
    assert ulog.msg_info_dict["export.transitions"].startswith(f"from {tick_log.stem}.events")


def test_transitions_from_the_mode_column_without_events(tmp_path: Path) -> None:
    records = _varied()
    tick_log = _flight(tmp_path)
    out, summary = _export(tmp_path, tick_log)  # no .events file
    got = [(m.timestamp, m.log_level_str(), m.message) for m in ULog(str(out)).logged_messages]
    t = records["t_s"]
    assert got == [
        (round(t[k] * 1e6), _level(b), f"supervisor {a} -> {b}") for k, a, b, _ in TRANSITIONS
    ]
    assert summary.events_derived and summary.events_source == ""
    # An events file without transitions (a daemon before they were written): derived too,
    # its other events kept.
    other = json.dumps({"t_s": t[100], "kind": "setpoint", "text": "(1; 0; -1.5)"})
    out, summary = _export(tmp_path, tick_log, [other])
    texts = [m.message for m in ULog(str(out)).logged_messages]
    assert len(texts) == len(TRANSITIONS) + 1 and "setpoint: (1; 0; -1.5)" in texts
    assert summary.events_derived and summary.events_source == f"{tick_log.stem}.events"


def test_pyulog_command_line_tools(tmp_path: Path) -> None:
    records = _varied()
    tick_log = _flight(tmp_path)
    out, _ = _export(tmp_path, tick_log, _events_lines(records))
    info = _tool("ulog_info", str(out), cwd=tmp_path)
    assert "sys_name: ihmpcd" in info and "No Dropouts" in info
    assert f"SW Version: v{importlib.metadata.version('ihmpc')}" in info
    for topic in TOPICS:
        size = topic_dtype(topic).itemsize
        assert f" {topic.name} (0, {size})".ljust(41) + f" {N:7d} {N * size:10d}" in info
    text = _tool("ulog_info", "-m", "config_toml", str(out), cwd=tmp_path)
    assert text == f"# config_toml 0:\n{CONFIG_TOML}\n"
    csv_dir = tmp_path / "csv"
    _tool("ulog2csv", "-o", str(csv_dir), "-m", "ihmpc_tick,ihmpc_can", str(out), cwd=tmp_path)
    lines = (csv_dir / "out_ihmpc_tick_0.csv").read_text().splitlines()
    head = lines[0].split(",")
    assert head[:3] == ["timestamp", "t_s", "tick"] and len(lines) == N + 1
    rows = [line.split(",") for line in lines[1:]]
    t_s = np.array([float(r[head.index("t_s")]) for r in rows])
    assert np.array_equal(_bits(t_s), _bits(records["t_s"]))  # the shortest repr is exact
    lateness = np.array([np.float32(r[head.index("lateness_s")]) for r in rows], np.float32)
    mask = ~np.isnan(records["lateness_s"])
    assert np.array_equal(_bits(lateness[mask]), _bits(records["lateness_s"][mask]))
    assert [int(r[head.index("mode")]) for r in rows] == records["mode"].tolist()
    can = (csv_dir / "out_ihmpc_can_0.csv").read_text().splitlines()
    assert len(can) == N + 1 and "servo_position_rad[5]" in can[0].split(",")
    messages = _tool("ulog_messages", str(out), cwd=tmp_path).splitlines()
    want = []
    for t_us, level, text in _expected_events(records):
        ms = t_us // 1000
        want.append(
            f"0:{ms // 60000 % 60:02d}:{ms // 1000 % 60:02d}.{ms % 1000:03d} {level}: {text}"
        )
    assert messages == want
    params = _tool("ulog_params", str(out), cwd=tmp_path).splitlines()
    assert "controller.decay_per_s,5.0" in params and "offboard.enable,1" in params
    assert "link.baud,921600" in params and len(params) == 6


def test_cli_export_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tick_log = _flight(tmp_path)
    tick_log.with_suffix(".events").write_text("\n".join(_events_lines(_varied())) + "\n")
    out = tmp_path / "new" / "flight.ulg"  # its folder is created
    assert main(["export", str(tick_log.parent), "--ulog", str(out)]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert text.startswith(f"ihmpc export: {N} records of {tick_log.name} as 4 topics")
    assert "6 parameters" in text and "5 malformed lines skipped" in text
    assert text.endswith(f"{out.stat().st_size} bytes in {out}.")
    assert len(ULog(str(out)).get_dataset("ihmpc_state").data["timestamp"]) == N
    assert [p.name for p in out.parent.iterdir()] == ["flight.ulg"]  # no temporary left


def test_config_from_the_flag_then_the_header_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    config = tmp_path / "ihmpcd.toml"
    config.write_text(CONFIG_TOML)
    tick_log = _write_log(tmp_path / "old", _varied(50), config=str(tmp_path / "gone.toml"))
    out = tmp_path / "a.ulg"
    # No config_text, no --config, the header's path is gone: exported, without parameters.
    assert main(["export", str(tick_log), "--ulog", str(out)]) == 0
    assert "no parameters (no config found)" in " ".join(capsys.readouterr().out.split())
    assert "no config" in caplog.text and ULog(str(out)).initial_parameters == {}
    assert "config_toml" not in ULog(str(out)).msg_info_multiple_dict
    assert main(["export", str(tick_log), "--ulog", str(out), "--config", str(config)]) == 0
    ulog = ULog(str(out))
    assert ulog.initial_parameters["link.baud"] == 921600
    assert "".join(ulog.msg_info_multiple_dict["config_toml"][0]) == CONFIG_TOML
    assert ulog.msg_info_dict["export.config_source"] == str(config)
    # The file the header names, moved beside the tick log (a copied log folder).
    (tick_log.parent / "gone.toml").write_text(CONFIG_TOML)
    summary = export_ulog(tick_log, out)
    assert summary.parameters == 6 and summary.config_source == str(tick_log.parent / "gone.toml")
    # A config that is not TOML: its text only, said so.
    bad = tmp_path / "bad.toml"
    bad.write_text("[controller\n")
    summary = export_ulog(tick_log, out, config=bad)
    assert summary.parameters == 0 and summary.config_messages == 1
    assert "invalid TOML" in ULog(str(out)).msg_info_dict["export.config_problem"]


def _err_line(argv: list[str], capsys: pytest.CaptureFixture[str], status: int = 2) -> str:
    try:
        rc = main(argv)
    except SystemExit as exc:
        rc = int(exc.code or 0)
    err = capsys.readouterr().err
    assert rc == status, err
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err.splitlines()[0]


def test_cli_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out" / "x.ulg"
    missing = tmp_path / "missing.ihtl"
    line = _err_line(["export", str(missing), "--ulog", str(out)], capsys)
    assert line == f"ihmpc export: {missing}: no such file or folder"
    assert not out.parent.exists()  # the input is checked before the output is made
    empty = tmp_path / "empty"
    empty.mkdir()
    line = _err_line(["export", str(empty), "--ulog", str(out)], capsys)
    assert line == f"ihmpc export: {empty}: no tick log (*.ihtl) in this folder"
    two = tmp_path / "two"
    two.mkdir()
    for name in ("a.ihtl", "b.ihtl"):
        (two / name).write_bytes((DATA / "golden" / "hover" / "ticks.ihtl").read_bytes())
    line = _err_line(["export", str(two), "--ulog", str(out)], capsys)
    assert line == f"ihmpc export: {two}: 2 tick logs (a.ihtl, b.ihtl); name the one to export"
    not_log = tmp_path / "notes.txt"
    not_log.write_text("hello")
    line = _err_line(["export", str(not_log), "--ulog", str(out)], capsys)
    assert line == f"ihmpc export: {not_log}: not an ihmpc tick log"
    good = two / "a.ihtl"
    line = _err_line(["export", str(good), "--ulog", str(not_log / "x.ulg")], capsys)
    assert line == f"ihmpc export: --ulog {not_log / 'x.ulg'}: cannot write: Not a directory"
    line = _err_line(["export", str(good), "--ulog", str(tmp_path)], capsys)
    assert line == f"ihmpc export: --ulog {tmp_path}: cannot write: Is a directory"
    line = _err_line(["export", str(good), "--ulog", str(out), "--config", str(missing)], capsys)
    assert line == f"ihmpc export: {missing}: cannot read: No such file or directory"
    line = _err_line(["export", str(good)], capsys)
    assert "the following arguments are required: --ulog" in line

    def full(self: Path, data: bytes) -> int:
        raise OSError(28, "No space left on device", str(self))

    monkeypatch.setattr(Path, "write_bytes", full)
    line = _err_line(["export", str(good), "--ulog", str(out)], capsys, status=1)
    assert line.startswith("ihmpc export: ") and line.endswith(": No space left on device")
    assert list(out.parent.iterdir()) == []  # nothing half-written


def test_held_timestamps_where_t_s_goes_back(tmp_path: Path) -> None:
    records = _varied(12)
    t = [1.0, 1.01, 1.02, 0.5, 0.51, 1.05, math.nan, 1.07, 1.08, -1.0, 1.10, 1.11]
    records["t_s"] = t
    records["tick"] = np.arange(12)
    tick_log = _write_log(tmp_path / "back", records)
    out, summary = _export(tmp_path, tick_log)
    ulog = ULog(str(out))
    tick = ulog.get_dataset("ihmpc_tick").data
    held = [1.0, 1.01, 1.02, 1.02, 1.02, 1.05, 1.05, 1.07, 1.08, 1.08, 1.10, 1.11]
    assert tick["timestamp"].tolist() == [round(x * 1e6) for x in held]
    assert np.array_equal(_bits(tick["t_s"]), _bits(records["t_s"]))  # the field keeps t_s
    assert summary.held_timestamps == 4
    warnings = [m.message for m in ulog.logged_messages if m.log_level_str() == "WARNING"]
    assert warnings == [
        "t_s goes back to 0.500000 s at tick 3: the ULog timestamps of 2 records are held at"
        " 1.020000 s (their t_s field keeps the recorded value)",
        "t_s is nan at tick 6: the ULog timestamps of 1 record are held at 1.050000 s (their"
        " t_s field keeps the recorded value)",
        "t_s is -1.0 at tick 9: the ULog timestamps of 1 record are held at 1.080000 s (their"
        " t_s field keeps the recorded value)",
    ]


def test_ulog_timestamps() -> None:
    ts, held = ulog_timestamps(np.array([math.nan, 2.0000004, 2.0000006, 1.0, math.inf]))
    assert ts.tolist() == [2_000_000, 2_000_000, 2_000_001, 2_000_001, 2_000_001]
    assert held.tolist() == [True, False, False, True, True]
    ts, held = ulog_timestamps(np.array([math.nan]))
    assert ts.tolist() == [0] and held.tolist() == [True]
    assert ulog_timestamps(np.array([]))[0].tolist() == []


def test_lost_records_are_dropouts(tmp_path: Path) -> None:
    records = _varied(10)
    records["t_s"] = 5.0 + np.array([0, 1, 2, 5, 6, 9, 10, 11, 12, 13]) * 0.01
    records["tick"] = [0, 1, 2, 5, 6, 9, 10, 11, 12, 13]
    records["missed"] = [0, 0, 0, 0, 0, 2, 0, 0, 0, 0]  # tick 9 follows 6 after 2 missed
    tick_log = _write_log(tmp_path / "lost", records)
    out, summary = _export(tmp_path, tick_log)
    ulog = ULog(str(out))
    assert [(d.timestamp, d.duration) for d in ulog.dropouts] == [(5_020_000, 20)]
    assert summary.dropouts == 1
    assert "Dropouts: count: 1" in _tool("ulog_info", str(out), cwd=tmp_path)


def test_an_older_log_and_a_real_flight(tmp_path: Path) -> None:
    old = read_tick_log(DATA / "old_format" / "hover_before_can.ihtl")
    data, summary = build_ulog(old, source="hover_before_can.ihtl")
    ulog = ULog(io.BytesIO(data))
    rebuilt = records_from_columns({d.name: d.data for d in ulog.data_list})
    for name in old.records.dtype.names or ():
        assert np.array_equal(_bits(rebuilt[name]), _bits(old.records[name])), name
    assert np.isnan(rebuilt["esc_rpm"]).all() and np.isnan(rebuilt["effective_reference"]).all()
    assert summary.missing_fields == old.missing_fields
    assert ulog.msg_info_dict["export.missing_fields"] == ",".join(old.missing_fields)
    assert summary.config_source == "" and summary.parameters == 0
    # A golden lockstep flight: WAIT_LINK -> WAIT_STATE -> ACTIVE.
    out = tmp_path / "hover.ulg"
    export_ulog(DATA / "golden" / "hover", out)
    messages = [m.message for m in ULog(str(out)).logged_messages]
    assert messages == ["supervisor WAIT_LINK -> WAIT_STATE", "supervisor WAIT_STATE -> ACTIVE"]


# -- pure parts -------------------------------------------------------------------------------


def test_parse_events_skips_and_counts_bad_lines() -> None:
    log = parse_events(
        [
            b'{"t_s": 2.0, "kind": "transition", "old": "ACTIVE", "new": "FAILSAFE", "reason": ""}',
            b'{"t_s": 1.0, "kind": "setpoint_refused", "text": "outside the box"}',
            b'{"t_s": 1.5, "kind": "estimator_reset"}',
            b"\xff\xfe not utf-8",
            b'{"t_s": true, "kind": "x"}',
            b'{"t_s": -1, "kind": "x"}',
            b'{"t_s": 1, "kind": ""}',
            b"   ",
        ],
        "x.events",
    )
    assert [(e.t_s, e.level, e.text) for e in log.events] == [
        (1.0, LogLevel.INFO, "setpoint_refused: outside the box"),
        (1.5, LogLevel.INFO, "estimator_reset"),
        (2.0, LogLevel.WARNING, "supervisor ACTIVE -> FAILSAFE"),
    ]
    assert log.malformed == 4 and log.source == "x.events"


def test_flatten_config() -> None:
    table = {"a": {"b c": 1, "t": True, "f": 0.5, "big": 2**40, "s": "x", "inf": math.inf}}
    entries = flatten_config({**table, "1st": 2})
    params = dict(entries.parameters)
    assert params == {"a.b_c": 1, "a.t": 1, "a.f": 0.5, "a.inf": math.inf, "_1st": 2}
    assert isinstance(params["a.t"], int) and not isinstance(params["a.t"], bool)
    assert dict(entries.strings) == {"a.big": str(2**40), "a.s": "x"}
    clash = flatten_config({"a": {"b c": 1, "b_c": 2}})
    assert clash.parameters == (("a.b_c", 1),) and clash.skipped == ("a.b_c",)


# -- the writer, message by message, against pyulog -------------------------------------------

ALL_TYPES = np.dtype(
    [
        ("timestamp", "<u8"),
        ("u8", "u1"),
        ("i8", "i1"),
        ("u16", "<u2"),
        ("i16", "<i2"),
        ("u32", "<u4"),
        ("i32", "<i4"),
        ("u64", "<u8"),
        ("i64", "<i8"),
        ("f32", "<f4"),
        ("f64", "<f8"),
        ("flag", "?"),
        ("name", "S5"),
        ("m", "<f4", (9,)),
        ("v", "<f8", (3,)),
    ]
)


def _read(data: bytes) -> ULog:
    ulog = ULog(io.BytesIO(data))
    assert not ulog.file_corruption
    return ulog


def test_writer_header_and_flags() -> None:
    w = ULogWriter()
    data = w.header(123_456_789)
    assert data[:16] == b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 123_456_789)
    assert data[16:19] == struct.pack("<HB", 40, ord("B")) and len(data) == 16 + 3 + 40
    dt = np.dtype([("timestamp", "<u8")])
    data += w.format("t", dt) + w.add_logged("t")[1]
    ulog = _read(data)
    assert ulog.start_timestamp == 123_456_789
    assert not ulog.has_data_appended and ulog._incompat_flags == [0] * 8
    with pytest.raises(ULogError, match="once"):
        w.header(0)
    with pytest.raises(ULogError, match="header comes first"):
        ULogWriter().info("a", 1)


def test_writer_formats_and_data_of_every_type() -> None:
    assert format_string("all", ALL_TYPES) == (
        "all:uint64_t timestamp;uint8_t u8;int8_t i8;uint16_t u16;int16_t i16;uint32_t u32;"
        "int32_t i32;uint64_t u64;int64_t i64;float f32;double f64;bool flag;char[5] name;"
        "float[9] m;double[3] v;"
    )
    rec = np.zeros(3, ALL_TYPES)
    rec["timestamp"] = [10, 10, 20]  # equal timestamps are allowed
    for name in ("u8", "i8", "u16", "i16", "u32", "i32", "u64", "i64"):
        info = np.iinfo(rec[name].dtype)
        rec[name] = [info.min, info.max, 1]
    rec["f32"] = np.array([0x7FA00001, 0xFF800000, 0x80000000], np.uint32).view(np.float32)
    rec["f64"] = np.array([0x7FF4000000000123, 1, 0x7FEFFFFFFFFFFFFF], np.uint64).view(np.float64)
    rec["flag"] = [True, False, True]
    rec["name"] = [b"abcde", b"x", b""]
    rec["m"] = np.arange(27).reshape(3, 9)
    rec["v"] = -np.arange(9).reshape(3, 3)
    w = ULogWriter()
    data = w.header(0) + w.format("all", ALL_TYPES)
    msg_id, message = w.add_logged("all")
    assert msg_id == 0
    data += message + w.data(msg_id, rec[:1]) + w.data(msg_id, rec[1:])
    d = _read(data).get_dataset("all").data
    for name in ALL_TYPES.names or ():
        if name in ("m", "v", "name"):
            continue
        assert np.array_equal(_bits(d[name]), _bits(rec[name])), name
    assert np.array_equal(_bits(d["m[4]"]), _bits(rec["m"][:, 4]))
    assert d["v[2]"].tolist() == [-2.0, -5.0, -8.0]
    assert bytes(d[f"name[{i}]"][0] for i in range(5)) == b"abcde"


def test_writer_repacks_other_layouts_byte_for_byte() -> None:
    """Big-endian, aligned and S<n> inputs are written as the packed little-endian format."""
    big = np.dtype(
        [("timestamp", ">u8"), ("x", ">f8"), ("y", ">f4", (2,)), ("c", "S3")], align=True
    )
    rec = np.zeros(2, big)
    rec["timestamp"] = [1, 2]
    rec["x"] = np.array([0x7FF4000000000123, 5], ">u8").view(">f8")
    rec["y"] = [[1.5, -0.0], [np.inf, 2.0]]
    rec["c"] = [b"ab", b"xyz"]
    w = ULogWriter()
    data = w.header(0) + w.format("big", big) + w.add_logged("big")[1]
    data += w.data(0, rec)
    d = _read(data).get_dataset("big").data
    assert d["x"].view("<u8").tolist() == [0x7FF4000000000123, 5]  # a payload, a subnormal
    assert d["y[1]"].tolist() == [-0.0, 2.0] and math.copysign(1, d["y[1]"][0]) == -1
    assert bytes(d[f"c[{i}]"][1] for i in range(3)) == b"xyz"


@settings(max_examples=40, deadline=None)
@given(st.lists(st.binary(min_size=ALL_TYPES.itemsize - 8, max_size=ALL_TYPES.itemsize - 8)))
def test_writer_data_round_trip_of_any_bytes(payloads: list[bytes]) -> None:
    raw = b"".join(struct.pack("<Q", k) + p for k, p in enumerate(payloads))
    rec = np.frombuffer(raw, dtype=ALL_TYPES)
    w = ULogWriter()
    data = w.header(0) + w.format("all", ALL_TYPES) + w.add_logged("all")[1] + w.data(0, rec)
    datasets = _read(data).data_list
    if not payloads:
        assert datasets == []  # pyulog keeps only topics with data
        return
    d = datasets[0].data
    back = np.zeros((len(rec), ALL_TYPES.itemsize), dtype=np.uint8)
    for f in datasets[0].field_data:  # each column's bytes where the record has them
        name, _, index = f.field_name.partition("[")
        sub, offset = ALL_TYPES.fields[name][:2] if ALL_TYPES.fields else (None, 0)
        assert sub is not None
        size = 1 if sub.base.kind == "S" else sub.base.itemsize  # char[n]: n columns
        offset += int(index[:-1]) * size if index else 0
        values = np.ascontiguousarray(d[f.field_name])
        assert values.dtype.itemsize == size
        back[:, offset : offset + size] = values.view(np.uint8).reshape(len(rec), size)
    assert back.tobytes() == raw


def test_writer_info_messages() -> None:
    w = ULogWriter()
    data = w.header(0)
    data += w.info("sys_name", "ihmpcd") + w.info("text", "ünï 🚁") + w.info("n", 7)
    data += w.info("big", 2**40) + w.info("x", 0.1) + w.info("yes", True)
    data += w.info("ver_sw_release", np.uint32(0x010402FF)) + w.info("raw", b"\x00\x01")
    data += w.info("unit.topic.field", "m/s")
    ulog = _read(data)
    info, kinds = ulog.msg_info_dict, ulog._msg_info_dict_types
    assert info["sys_name"] == "ihmpcd" and info["text"] == "ünï 🚁"
    assert (info["n"], kinds["n"]) == (7, "int32_t")
    assert (info["big"], kinds["big"]) == (2**40, "int64_t")
    assert (info["x"], kinds["x"]) == (0.1, "double")
    assert (info["yes"], kinds["yes"]) == (True, "bool")
    assert ulog.get_version_info_str() == "v1.4.2"
    assert info["raw"] == b"\x00\x01" and info["unit.topic.field"] == "m/s"
    with pytest.raises(ULogError, match="once per log"):
        w.info("n", 8)
    with pytest.raises(ULogError, match="identifier"):
        w.info("has space", 1)
    with pytest.raises(ULogError, match="at most 255"):
        w.info("k" * 250, "v")


def test_writer_multi_info_messages() -> None:
    w = ULogWriter()
    data = w.header(0)
    data += w.info_multiple("perf", "a") + w.info_multiple("perf", "b", continued=True)
    data += w.info_multiple("perf", "c")
    text = "x" * 230 + "🚁" * 100 + "é"
    chunks = w.info_multiple_text("config_toml", text)
    data += chunks + w.info_multiple_text("empty", "")
    multi = _read(data).msg_info_multiple_dict
    assert multi["perf"] == [["a", "b"], ["c"]]
    [pieces] = multi["config_toml"]
    assert "".join(pieces) == text and len(pieces) > 1
    assert multi["empty"] == [[""]]
    for kind, body in _messages(chunks, header=False):
        assert kind == "M" and len(body) - 2 <= 255  # key and value within PX4's buffer


def test_split_utf8_never_cuts_a_character() -> None:
    text = "a🚁éb" * 50
    for size in range(4, 20):
        pieces = list(split_utf8(text, size))
        assert all(len(p) <= size for p in pieces)
        assert "".join(p.decode("utf-8") for p in pieces) == text
    with pytest.raises(ULogError):
        list(split_utf8(text, 3))


def test_writer_parameters() -> None:
    w = ULogWriter()
    data = w.header(0)
    data += w.parameter("controller.decay_per_s", 5.0) + w.parameter("link.baud", 921600)
    data += w.parameter("offboard.enable", True) + w.parameter("f32", np.float32(0.1))
    dt = np.dtype([("timestamp", "<u8")])
    data += w.format("t", dt) + w.add_logged("t")[1]
    data += w.data(0, np.array([(5,)], dt)) + w.parameter("link.baud", 115200)
    ulog = _read(data)
    assert ulog.initial_parameters == {
        "controller.decay_per_s": 5.0,
        "link.baud": 921600,
        "offboard.enable": 1,
        "f32": float(np.float32(0.1)),
    }
    assert ulog.changed_parameters == [(5, "link.baud", 115200)]
    with pytest.raises(ULogError, match="int32"):
        w.parameter("x", 2**31)
    with pytest.raises(ULogError, match="float32"):
        w.parameter("x", 1e300)
    with pytest.raises(ULogError, match="not int or float"):
        w.parameter("x", "5")  # type: ignore[arg-type]


def test_writer_logging_and_dropouts() -> None:
    w = ULogWriter()
    dt = np.dtype([("timestamp", "<u8")])
    data = w.header(0) + w.format("t", dt)
    with pytest.raises(ULogError, match="data section"):
        w.logging(LogLevel.INFO, 0, "too early")  # PlotJuggler would skip it
    with pytest.raises(ULogError, match="data section"):
        w.dropout(5)
    data += w.add_logged("t")[1] + w.data(0, np.array([(100,)], dt))
    for level in LogLevel:
        data += w.logging(level, 1000 + level, f"level {level.name} ünï")
    data += w.dropout(250) + w.data(0, np.array([(300,)], dt)) + w.dropout(65535)
    ulog = _read(data)
    names = ["EMERGENCY", "ALERT", "CRITICAL", "ERROR", "WARNING", "NOTICE", "INFO", "DEBUG"]
    got = [(m.timestamp, m.log_level, m.log_level_str(), m.message) for m in ulog.logged_messages]
    assert got == [
        (1000 + lv, ord("0") + lv, name, f"level {lv.name} ünï")
        for lv, name in zip(LogLevel, names, strict=True)
    ]
    assert [(d.timestamp, d.duration) for d in ulog.dropouts] == [(100, 250), (300, 65535)]
    with pytest.raises(ULogError, match="uint16"):
        w.dropout(65536)


def test_writer_refuses_what_readers_cannot_take() -> None:
    w = ULogWriter()
    w.header(0)
    for dtype, match in (
        (np.dtype([("timestamp", "<u8"), ("_padding0", "u1")]), "_padding"),
        (np.dtype([("timestamp", "<u8"), ("m", "<f8", (3, 3))]), "1-D"),
        (np.dtype([("timestamp", "<u8"), ("z", "<c16")]), "no ULog type"),
        (np.dtype([("timestamp", "<u8"), ("n", [("a", "u1")])]), "nested"),
        (np.dtype("<f8"), "structured"),
    ):
        with pytest.raises(ULogError, match=match):
            w.format("bad", dtype)
    with pytest.raises(ULogError, match="identifier"):
        w.format("bad name", np.dtype([("timestamp", "<u8")]))
    w.format("nots", np.dtype([("x", "<f8"), ("timestamp", "<u8")]))
    w.format("t", np.dtype([("timestamp", "<u8"), ("x", "<f4")]))
    with pytest.raises(ULogError, match="first field is uint64_t timestamp"):
        w.add_logged("nots")
    with pytest.raises(ULogError, match="no format"):
        w.add_logged("nope")
    msg_id, _ = w.add_logged("t")
    with pytest.raises(ULogError, match="subscribed twice"):
        w.add_logged("t")
    assert w.add_logged("t", multi_id=1)[0] == 1
    with pytest.raises(ULogError, match="before the first add_logged"):
        w.format("late", np.dtype([("timestamp", "<u8")]))
    good = np.zeros(2, np.dtype([("timestamp", "<u8"), ("x", "<f4")]))
    good["timestamp"] = [5, 6]
    w.data(msg_id, good)
    with pytest.raises(ULogError, match="go back"):
        w.data(msg_id, good[:1])
    with pytest.raises(ULogError, match="differ"):
        w.data(msg_id, np.zeros(1, np.dtype([("timestamp", "<u8"), ("x", "<f8")])))
    with pytest.raises(ULogError, match="not subscribed"):
        w.data(7, good)


def test_writer_rows_interleave() -> None:
    """data_rows gives one message a row, so topics interleave tick by tick with hstack."""
    a_dt = np.dtype([("timestamp", "<u8"), ("a", "<f4")])
    b_dt = np.dtype([("timestamp", "<u8"), ("b", "<u2", (2,))])
    w = ULogWriter()
    data = w.header(0) + w.format("a", a_dt) + w.format("b", b_dt)
    data += w.add_logged("a")[1] + w.add_logged("b")[1]
    a = np.array([(1, 0.5), (2, 1.5)], a_dt)
    b = np.array([(1, (1, 2)), (2, (3, 4))], b_dt)
    rows = np.hstack([w.data_rows(0, a), w.data_rows(1, b)])
    assert rows.shape == (2, (5 + 12) + (5 + 12))
    data += rows.tobytes()
    kinds = [(k, struct.unpack_from("<H", body)[0]) for k, body in _messages(data) if k == "D"]
    assert kinds == [("D", 0), ("D", 1), ("D", 0), ("D", 1)]
    ulog = _read(data)
    assert ulog.get_dataset("a").data["a"].tolist() == [0.5, 1.5]
    assert ulog.get_dataset("b").data["b[1]"].tolist() == [2, 4]


def test_a_newer_log_and_an_empty_one() -> None:
    """Fields TICK_DTYPE does not know go to ihmpc_extra as they are; no records is a file
    with the definitions only."""
    newer = np.dtype([*TICK_DTYPE.descr, ("wind_ned_m_s", "<f4", (3,))])
    records = np.zeros(3, newer)
    records["t_s"] = [1.0, 1.01, 1.02]
    records["wind_ned_m_s"] = np.arange(9).reshape(3, 3)
    log = read_tick_log(DATA / "golden" / "hover" / "ticks.ihtl")
    data, summary = build_ulog(type(log)(log.header, records, 0), version="1.2.3rc1")
    ulog = ULog(io.BytesIO(data))
    assert summary.topics[-1] == "ihmpc_extra"
    assert ulog.get_dataset("ihmpc_extra").data["wind_ned_m_s[2]"].tolist() == [2.0, 5.0, 8.0]
    assert ulog.msg_info_dict["ver_sw"] == "1.2.3rc1" and "ver_sw_release" not in ulog.msg_info_dict
    data, summary = build_ulog(type(log)(log.header, log.records[:0], 0))
    ulog = ULog(io.BytesIO(data))
    assert summary.records == 0 and ulog.data_list == [] and not ulog.file_corruption
    assert format_summary(summary).startswith("ihmpc export: 0 records of tick log as 4 topics")
