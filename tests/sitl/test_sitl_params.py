"""sitl.params: PX4's parameter protocol without I/O, driven by pymavlink's and MAVProxy's own code.

The ground station below sends with pymavlink's ``mavutil.mavfile`` request methods and
``mavparm.MAVParmDict.mavset`` (what MAVProxy and pymavlink scripts call), through real MAVLink 2
frames; answers are decoded with MAVProxy's ``ParamState`` (its PX4 bytewise decoding) or with
``struct``. MAVSDK's requests are the same messages (read by name with index −1, PARAM_SET with
the parameter's own type and bytewise INT32) and are built directly.
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from MAVProxy.modules.mavproxy_param import ParamState
from pymavlink import mavparm, mavutil
from pymavlink.dialects.v20 import common as mavlink2

from sitl.codec import MavlinkCodec
from sitl.config import LinkConfig, Px4Config
from sitl.link import LinkStats, UartTx
from sitl.params import (
    BURST,
    BURST_INTERVAL_S,
    HANDLED_MESSAGES,
    HASH_CHECK_NAME,
    PARAM_VALUE_FRAME_BYTES,
    PROTOCOL_CAPABILITIES,
    PX4_CONFIG_FIELDS,
    PX4_PARAMS,
    ParamChange,
    ParamServer,
    ParamSpec,
    ParamStats,
    ParamType,
    decode_bytewise,
    encode_bytewise,
)

INT32 = mavlink2.MAV_PARAM_TYPE_INT32
REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
UINT32 = mavlink2.MAV_PARAM_TYPE_UINT32

# What ground stations read at connect and what the SITL's behaviour and the daemon read.
REQUIRED = {
    "SYS_AUTOSTART": INT32, "SYS_AUTOCONFIG": INT32, "MAV_SYS_ID": INT32, "MAV_COMP_ID": INT32,
    "MAV_TYPE": INT32, "SYS_HITL": INT32, "CAL_ACC0_ID": INT32, "CAL_GYRO0_ID": INT32,
    "CAL_MAG0_ID": INT32, "SENS_BOARD_ROT": INT32, "BAT1_N_CELLS": INT32,
    "BAT1_V_CHARGED": REAL32, "BAT1_V_EMPTY": REAL32, "RC_MAP_ROLL": INT32,
    "RC_MAP_THROTTLE": INT32, "COM_RC_IN_MODE": INT32, "NAV_DLL_ACT": INT32, "NAV_RCL_ACT": INT32,
    "GF_ACTION": INT32, "MIS_TAKEOFF_ALT": REAL32, "RTL_RETURN_ALT": REAL32,
    "RTL_DESCEND_ALT": REAL32, "MPC_XY_VEL_MAX": REAL32, "MPC_Z_VEL_MAX_UP": REAL32,
    "MPC_Z_VEL_MAX_DN": REAL32, "MPC_LAND_SPEED": REAL32, "MPC_TKO_SPEED": REAL32,
    "COM_OF_LOSS_T": REAL32, "COM_OBL_ACT": INT32, "COM_OBL_RC_ACT": INT32,
    "COM_DISARM_LAND": REAL32, "COM_DISARM_PRFLT": REAL32, "COM_ARM_WO_GPS": INT32,
    "MAV_HASH_CHK_EN": INT32, "SER_TEL2_BAUD": INT32,
    # the ones PX4's mavlink_parameters.cpp keeps in the list because QGC needs them
    "BAT_CRIT_THR": REAL32, "BAT_EMERGEN_THR": REAL32, "BAT_LOW_THR": REAL32,
    "CAL_MAG0_ROT": INT32, "CAL_MAG1_ID": INT32, "CAL_MAG1_ROT": INT32, "CAL_MAG2_ID": INT32,
    "CAL_MAG2_ROT": INT32, "CAL_MAG3_ID": INT32, "CAL_MAG3_ROT": INT32,
    "SENS_BOARD_X_OFF": REAL32, "SENS_BOARD_Y_OFF": REAL32, "SENS_BOARD_Z_OFF": REAL32,
    "SENS_DPRES_OFF": REAL32, "TRIG_MODE": INT32, "UAVCAN_ENABLE": INT32, "SYS_PARAM_VER": INT32,
}  # fmt: skip


class _Wire:
    """The ground station's MAVLink "file": every frame it writes goes to the PX4."""

    def __init__(self, gcs: GroundStation) -> None:
        self._gcs = gcs

    def write(self, frame: bytes) -> None:
        self._gcs.deliver(bytes(frame))


class GroundStation:
    """pymavlink's own request code (``mavutil.mavfile`` methods) on an in-memory link.

    Frames to the PX4 are parsed by the SITL's codec and handed to the server; the server's
    answers are framed by the SITL's codec (system 1, component 1) and parsed by pymavlink into
    :attr:`inbox`.
    """

    param_fetch_all = mavutil.mavfile.param_fetch_all
    param_fetch_one = mavutil.mavfile.param_fetch_one
    param_set_send = mavutil.mavfile.param_set_send

    def __init__(self, server: ParamServer, target: tuple[int, int] = (1, 1)) -> None:
        self.server = server
        self.target_system, self.target_component = target
        self.param_fetch_start = 0.0
        self.mav = mavlink2.MAVLink(_Wire(self), srcSystem=255, srcComponent=190)
        self._px4 = MavlinkCodec(1, 1)
        self._rx = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
        self._rx.robust_parsing = True
        self.inbox: list[Any] = []

    def deliver(self, frame: bytes) -> None:
        for msg in self._px4.parse(frame):
            self.receive(self.server.handle(msg))

    def receive(self, msgs: list[mavlink2.MAVLink_message]) -> None:
        for msg in msgs:
            frame = self._px4.pack(msg)
            if msg.get_type() == "PARAM_VALUE":
                assert len(frame) == PARAM_VALUE_FRAME_BYTES
            self.inbox.extend(self._rx.parse_buffer(frame) or [])

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        self.mav.send(msg)

    def recv_match(self, type: str | None = None, blocking: bool = False) -> Any:
        """mavutil's signature, as ``MAVParmDict.mavset`` calls it (never blocks here)."""
        for k, msg in enumerate(self.inbox):
            if type is None or msg.get_type() == type:
                return self.inbox.pop(k)
        return None

    def take(self) -> list[Any]:
        out, self.inbox = self.inbox, []
        return out

    def download(self, server: ParamServer, period_s: float = 0.002) -> list[Any]:
        """Poll the server every ``period_s`` until its list transfer is over."""
        t = 0.0
        while server.listing:
            self.receive(server.poll(t))
            t += period_s
        return self.take()


def _px4_heartbeat() -> Any:
    """A HEARTBEAT from the emulated PX4 as a ground station parses it (MAVProxy keys its PX4
    decoding on the autopilot type of component 1)."""
    hb = mavlink2.MAVLink_heartbeat_message(
        mavlink2.MAV_TYPE_TRICOPTER, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 0, 3
    )
    rx = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    return rx.parse_buffer(MavlinkCodec(1, 1).pack(hb))[0]


def _mavproxy() -> ParamState:
    state = ParamState(mavparm.MAVParmDict(), None, None, None, None, 1)
    state.handle_mavlink_packet(None, _px4_heartbeat())
    return state


def _int_bits(value: float) -> int:
    return int(struct.unpack("<i", struct.pack("<f", value))[0])


# ---------------------------------------------------------------------------- the table


def test_table_names_unique_fit_param_id_and_cover_what_gcs_and_sitl_read() -> None:
    names = [p.name for p in PX4_PARAMS]
    assert len(set(names)) == len(names) >= 200
    assert all(0 < len(n) <= 16 and n.isascii() and n == n.upper() for n in names)
    assert all(p.description and len(p.description) <= 80 for p in PX4_PARAMS)
    types = {p.name: int(p.type) for p in PX4_PARAMS}
    assert {n: types.get(n) for n in REQUIRED} == REQUIRED
    server = ParamServer()
    assert server.names == tuple(sorted(names))  # PX4's order: binary search by strcmp
    assert [server.index_of(n) for n in server.names] == list(range(len(names)))
    assert PROTOCOL_CAPABILITIES == mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_defaults_are_px4_v1_13_and_the_emulated_vehicle() -> None:
    server = ParamServer()
    assert server.get_float("COM_OF_LOSS_T") == 1.0
    assert server.get_int("COM_OBL_ACT") == 0  # Land: what the SITL's failsafe does
    assert server.get_float("COM_DISARM_LAND") == 2.0
    assert server.get_int("NAV_RCL_ACT") == 2
    assert server.get_int("GF_ACTION") == 2
    assert server.get_float("MIS_TAKEOFF_ALT") == pytest.approx(2.5)
    assert server.get_float("MPC_Z_VEL_MAX_DN") == 1.5
    assert server.get_int("MAV_TYPE") == mavlink2.MAV_TYPE_TRICOPTER  # the HEARTBEAT's
    assert server.get_int("PWM_MAIN_DISARM") == 900  # ACTUATOR_OUTPUT_STATUS's
    assert server.get_int("MAV_HASH_CHK_EN") == 1


def test_bad_tables_are_refused() -> None:
    good = ParamSpec("A", ParamType.INT32, 0, "a")
    with pytest.raises(ValueError, match="duplicate"):
        ParamServer([good, good])
    with pytest.raises(ValueError, match="16"):
        ParamServer([ParamSpec("A" * 17, ParamType.INT32, 0, "long")])
    with pytest.raises(ValueError, match="not an integer"):
        ParamServer([ParamSpec("A", ParamType.INT32, 0.5, "half")])
    with pytest.raises(ValueError, match="not finite"):
        ParamServer([ParamSpec("A", ParamType.REAL32, math.nan, "nan")])
    with pytest.raises(KeyError):
        ParamServer([good], overrides={"B": 1})
    with pytest.raises(ValueError, match="identity"):
        ParamServer(system_id=1, overrides={"MAV_SYS_ID": 2})


def test_typed_getters_and_local_set() -> None:
    server = ParamServer()
    server.set("COM_OF_LOSS_T", 0.3)
    assert server.get_float("COM_OF_LOSS_T") == np.float32(0.3)  # stored as float32
    server.set("SYS_AUTOSTART", 4001)
    assert server.get_int("SYS_AUTOSTART") == 4001
    assert server.take_changes() == []  # local sets are the emulator's own
    with pytest.raises(TypeError):
        server.get_int("COM_OF_LOSS_T")
    with pytest.raises(TypeError):
        server.get_float("SYS_AUTOSTART")
    with pytest.raises(KeyError):
        server.get("NO_SUCH_PARAM")
    for name, bad in (("SYS_AUTOSTART", 2**31), ("SYS_AUTOSTART", 1.5), ("COM_OF_LOSS_T", math.inf),
                      ("COM_OF_LOSS_T", 1e39)):  # fmt: skip
        with pytest.raises(ValueError):
            server.set(name, bad)


# ---------------------------------------------------------------------------- encoding


@settings(max_examples=500, deadline=None)
@given(st.integers(-(2**31), 2**31 - 1))
def test_int32_bytewise_round_trip_and_matches_mavproxy(value: int) -> None:
    raw = struct.pack("<i", value)
    if (struct.unpack("<I", raw)[0] & 0x7FC00000) == 0x7F800000 and value & 0x7FFFFF:
        return  # signalling-NaN bit patterns: CPython < 3.14 quietens them (decode_bytewise)
    wire = encode_bytewise(value, INT32)
    assert struct.pack("<f", wire) == raw  # the int's bytes, as the float field
    assert decode_bytewise(wire, INT32) == value
    # MAVProxy's PX4 decoding and pymavlink's mavset encoding, both big-endian struct tricks
    assert struct.unpack(">i", struct.pack(">f", wire))[0] == value
    assert struct.unpack(">f", struct.pack(">i", value))[0] == wire or math.isnan(wire)


def test_real32_is_float32_and_uint32_for_the_hash() -> None:
    assert encode_bytewise(0.1, REAL32) == float(np.float32(0.1))
    assert decode_bytewise(encode_bytewise(0xDEADBEEF, UINT32), UINT32) == 0xDEADBEEF
    with pytest.raises(ValueError):
        encode_bytewise(2**31, INT32)
    with pytest.raises(ValueError):
        encode_bytewise(1, mavlink2.MAV_PARAM_TYPE_INT64)


# ---------------------------------------------------------------------------- list


def test_request_list_sends_the_hash_then_every_index_exactly_once() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_fetch_all()  # pymavlink: PARAM_REQUEST_LIST to (1, 1)
    got = gcs.download(server)
    assert got[0].param_id == HASH_CHECK_NAME
    assert (got[0].param_index, got[0].param_type) == (65535, UINT32)
    assert decode_bytewise(got[0].param_value, UINT32) == server.hash_check()
    values = got[1:]
    assert sorted(m.param_index for m in values) == list(range(server.count))
    assert all(m.param_count == server.count for m in got)
    assert [m.param_id for m in values] == list(server.names)
    for m in values:
        expected = server.get(m.param_id)
        assert m.param_type == server.spec(m.param_id).type
        assert decode_bytewise(m.param_value, m.param_type) == expected
    assert server.stats.list_values_sent == server.count + 1 and not server.listing


def test_mavproxy_param_state_receives_the_whole_list_decoded() -> None:
    server = ParamServer()
    gcs = GroundStation(server, target=(1, 0))  # MAV_COMP_ID_ALL, as QGC and MAVProxy may
    gcs.param_fetch_all()
    state = _mavproxy()
    for msg in gcs.download(server):
        state.handle_mavlink_packet(None, msg)
    assert state.mav_param_count == server.count
    assert state.mav_param_set == set(range(server.count))  # MAVProxy: "Received N parameters"
    for name in server.names:
        got = state.mav_param[name]
        if server.spec(name).type is ParamType.INT32:
            assert isinstance(got, int) and got == server.get_int(name)
        else:
            assert got == server.get_float(name)


def test_poll_sends_at_most_a_burst_and_waits_the_interval() -> None:
    server = ParamServer()
    server.handle(mavlink2.MAVLink_param_request_list_message(1, 1))
    assert len(server.poll(0.0)) == BURST
    assert server.poll(0.0) == []
    assert server.poll(BURST_INTERVAL_S * 0.99) == []
    assert len(server.poll(BURST_INTERVAL_S)) == BURST
    assert len(server.poll(1.0, tx_free_bytes=2 * PARAM_VALUE_FRAME_BYTES + 1)) == 2
    assert server.poll(2.0, tx_free_bytes=PARAM_VALUE_FRAME_BYTES - 1) == []
    assert len(server.poll(2.0, tx_free_bytes=4096)) == BURST  # a refused call did not delay it
    wide = ParamServer(burst=20, burst_interval_s=0.0)
    wide.handle(mavlink2.MAVLink_param_request_list_message(1, 1))
    assert len(wide.poll(0.0)) == 20
    assert ParamServer().poll(0.0) == []  # nothing requested


def test_whole_list_well_under_a_second_at_921600_baud_beside_100hz_odometry() -> None:
    """The SITL's physics step (2 ms) polls with the UART's free TX space: no frame dropped."""
    stats = LinkStats()
    tx = UartTx(bytes_per_s=92160.0, buffer_bytes=2048, latency_s=0.0, corrupt_rate=0.0,
                rng=np.random.default_rng(0), stats=stats)  # fmt: skip
    server = ParamServer()
    server.handle(mavlink2.MAVLink_param_request_list_message(1, 1))
    last_arrival_s, step = 0.0, 0
    while server.listing or tx.next_due_s() is not None:
        t = step * 0.002
        if step % 5 == 0:
            assert tx.submit(b"\xfd" * 242, t, "ODOMETRY")
        free = 2048 - math.ceil(tx.backlog_bytes(t))
        for _ in server.poll(t, tx_free_bytes=free):
            assert tx.submit(b"\xfd" * PARAM_VALUE_FRAME_BYTES, t, "PARAM_VALUE")
        if any(tag == "PARAM_VALUE" for tag, _ in tx.pop_due(t)):
            last_arrival_s = t
        step += 1
    assert stats.tx_dropped_frames == 0
    assert last_arrival_s < 0.25  # 227 frames, 8.4 kB: about 0.15 s


def test_a_second_request_restarts_the_list_without_the_hash() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_fetch_all()
    gcs.receive(server.poll(0.0) + server.poll(1.0))
    gcs.take()
    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    got = gcs.download(server)
    assert [m.param_index for m in got] == list(range(server.count))
    assert server.stats.list_requests == 2


def test_hash_check_is_px4_crc32_over_names_and_values_and_stops_the_list() -> None:
    def crc32part(data: bytes, crc: int) -> int:  # NuttX's, bit by bit
        for byte in data:
            crc ^= byte
            for _ in range(8):
                crc = (crc >> 1) ^ (0xEDB88320 if crc & 1 else 0)
        return crc

    server = ParamServer()
    crc = 0
    for name in server.names:  # QGC does the same over its cache, in QMap (sorted) order
        value = server.get(name)
        fmt = "<i" if isinstance(value, int) else "<f"
        crc = crc32part(struct.pack(fmt, value), crc32part(name.encode(), crc))
    assert server.hash_check() == crc
    gcs = GroundStation(server)
    gcs.param_fetch_one(HASH_CHECK_NAME)  # PARAM_REQUEST_READ by name answers the hash too
    (reply,) = gcs.take()
    assert decode_bytewise(reply.param_value, UINT32) == crc
    server.set("COM_OF_LOSS_T", 0.5)
    assert server.hash_check() != crc
    # a cache hit: QGC answers PARAM_SET _HASH_CHECK and PX4 stops sending
    gcs.param_fetch_all()
    gcs.receive(server.poll(0.0))
    gcs.param_set_send(HASH_CHECK_NAME, 0.0, UINT32)
    assert not server.listing and server.stats.hash_stops == 1 and gcs.take()[-1].param_index == 1
    server.set("MAV_HASH_CHK_EN", 0)  # ... unless the hash check is off
    gcs.send(gcs.mav.param_request_list_encode(1, 1))
    gcs.param_set_send(HASH_CHECK_NAME, 0.0, UINT32)
    assert server.listing and len(gcs.download(server)) == server.count + 1


# ---------------------------------------------------------------------------- read


def test_read_by_name_and_by_index() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_fetch_one("COM_OF_LOSS_T")  # by name, param_index -1
    gcs.param_fetch_one(str(server.index_of("SYS_AUTOSTART")))  # by index (MAVProxy's refetch)
    by_name, by_index = gcs.take()
    assert by_name.param_id == "COM_OF_LOSS_T" and by_name.param_value == 1.0
    assert by_name.param_index == server.index_of("COM_OF_LOSS_T")
    assert by_name.param_type == REAL32 and by_name.param_count == server.count
    assert by_index.param_id == "SYS_AUTOSTART" and by_index.param_type == INT32
    assert _int_bits(by_index.param_value) == 0
    # MAVSDK: by name with index -1 and the autopilot's component id
    gcs.send(mavlink2.MAVLink_param_request_read_message(1, 1, b"MAV_SYS_ID", -1))
    (sysid,) = gcs.take()
    assert _int_bits(sysid.param_value) == 1
    assert server.stats.reads == 3


def test_unknown_name_or_index_gets_no_answer() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_fetch_one("NO_SUCH_PARAM")
    gcs.param_fetch_one(str(server.count))  # one past the end
    gcs.param_fetch_one("com_of_loss_t")  # PX4's names are case-sensitive
    assert gcs.take() == []
    assert server.stats.unknown == 3


# ---------------------------------------------------------------------------- set


def test_set_real32_echoes_the_new_value_and_reports_the_change() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    assert mavparm.MAVParmDict().mavset(gcs, "COM_OF_LOSS_T", 0.3, retries=1, parm_type=REAL32)
    assert server.get_float("COM_OF_LOSS_T") == np.float32(0.3)
    assert server.take_changes() == [ParamChange("COM_OF_LOSS_T", 1.0, float(np.float32(0.3)))]
    assert server.take_changes() == []
    gcs.param_set_send("COM_OF_LOSS_T", 0.3, REAL32)  # the same again: echoed, no change
    (echo,) = gcs.take()
    assert echo.param_value == np.float32(0.3) and server.take_changes() == []


@pytest.mark.parametrize("value", [4001, 1310988, 2**31 - 1, -1, -(2**31)])
def test_set_int32_bytewise_as_mavproxy_sends_it_echo_decoded_with_struct(value: int) -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    # pymavlink/MAVProxy: struct.pack(">i") read back as ">f", PARAM_SET type INT32
    assert mavparm.MAVParmDict().mavset(gcs, "SYS_AUTOSTART", value, retries=1, parm_type=INT32)
    assert server.get_int("SYS_AUTOSTART") == value  # -1 is a NaN as a float: still accepted
    gcs.param_fetch_one("SYS_AUTOSTART")
    (echo,) = gcs.take()
    assert echo.param_type == INT32 and _int_bits(echo.param_value) == value
    state = _mavproxy()
    assert state.handle_px4_param_value(echo) == value  # MAVProxy's PX4 decoding


def test_mavproxy_param_set_is_satisfied_by_the_echo() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    state = _mavproxy()
    request = ParamState.ParamSet(gcs, "NAV_DLL_ACT", 2, param_type=INT32)
    request.send_set()
    (echo,) = gcs.take()
    assert request.handle_PARAM_VALUE(echo, state.handle_px4_param_value(echo))
    assert server.take_changes() == [ParamChange("NAV_DLL_ACT", 0, 2)]


def test_mavsdk_style_int32_set_to_component_all() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    bits = struct.unpack("<f", struct.pack("<i", 3))[0]
    gcs.send(mavlink2.MAVLink_param_set_message(1, 0, b"COM_OBL_RC_ACT", bits, INT32))
    (echo,) = gcs.take()
    assert (echo.param_id, _int_bits(echo.param_value)) == ("COM_OBL_RC_ACT", 3)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nonfinite_real32_set_is_refused_and_the_old_value_echoed(bad: float) -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_set_send("COM_OF_LOSS_T", bad, REAL32)
    (echo,) = gcs.take()
    assert echo.param_id == "COM_OF_LOSS_T" and echo.param_value == 1.0
    assert server.get_float("COM_OF_LOSS_T") == 1.0 and server.take_changes() == []
    assert server.stats.sets_nonfinite == 1


def test_wrong_type_set_is_ignored_without_an_answer_as_px4_does() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_set_send("SYS_AUTOSTART", 4001.0)  # pymavlink's default type: REAL32
    gcs.param_set_send("COM_OF_LOSS_T", encode_bytewise(2, INT32), INT32)
    assert gcs.take() == []
    assert server.get_int("SYS_AUTOSTART") == 0 and server.get_float("COM_OF_LOSS_T") == 1.0
    assert server.stats.type_mismatches == 2 and server.take_changes() == []


def test_unknown_name_set_is_ignored() -> None:
    server = ParamServer()
    gcs = GroundStation(server)
    gcs.param_set_send("NO_SUCH_PARAM", 1.0, REAL32)
    assert gcs.take() == [] and server.stats.unknown == 1 and server.take_changes() == []


# ---------------------------------------------------------------------------- targeting


@pytest.mark.parametrize(
    ("target", "served"),
    [((1, 1), True), ((1, 0), True), ((0, 1), False), ((0, 0), False), ((2, 1), False),
     ((1, 100), False), ((1, 191), False)],
)  # fmt: skip
def test_only_messages_for_our_system_and_component_or_all_are_served(
    target: tuple[int, int], served: bool
) -> None:
    server = ParamServer()
    gcs = GroundStation(server, target=target)
    gcs.param_fetch_one("COM_OF_LOSS_T")
    gcs.param_set_send("COM_OF_LOSS_T", 0.5, REAL32)
    gcs.param_fetch_all()
    gcs.receive(server.poll(0.0))
    assert len(gcs.take()) == (2 + BURST if served else 0)
    assert server.stats.not_for_us == (0 if served else 3)


def test_other_messages_are_not_handled() -> None:
    server = ParamServer()
    hb = mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert server.handle(hb) == [] and "HEARTBEAT" not in HANDLED_MESSAGES
    assert server.stats == ParamStats()  # nothing counted


def test_another_identity() -> None:
    server = ParamServer(system_id=42, component_id=1)
    assert server.get_int("MAV_SYS_ID") == 42
    gcs = GroundStation(server, target=(42, 1))
    gcs.param_fetch_one("MAV_SYS_ID")
    assert _int_bits(gcs.take()[0].param_value) == 42


# ---------------------------------------------------------------------------- Px4Config


def test_from_px4_config_sets_the_behaviour_parameters() -> None:
    default = ParamServer.from_px4_config(Px4Config())
    for field, name in PX4_CONFIG_FIELDS.items():
        assert default.get_float(name) == np.float32(getattr(Px4Config(), field))
    assert default.get_float("MPC_LAND_SPEED") == 0.5  # the SITL's descent, not PX4's 0.7
    cfg = Px4Config(com_of_loss_t_s=0.3, disarm_after_land_s=3.5, land_descent_m_s=0.4)
    server = ParamServer.from_px4_config(cfg, link=LinkConfig(baud=57600), system_id=3)
    assert server.get_float("COM_OF_LOSS_T") == np.float32(0.3)
    assert server.get_float("COM_DISARM_LAND") == 3.5
    assert server.get_float("MPC_LAND_SPEED") == np.float32(0.4)
    assert server.get_int("SER_TEL2_BAUD") == 57600 and server.get_int("MAV_SYS_ID") == 3
    back = server.to_px4_config(cfg)
    for field in PX4_CONFIG_FIELDS:
        assert getattr(back, field) == pytest.approx(getattr(cfg, field), rel=1e-7)
    assert back.stream_rates_hz == cfg.stream_rates_hz
    assert set(PX4_CONFIG_FIELDS) <= {f.name for f in dataclasses.fields(Px4Config)}


def test_a_ground_station_change_reaches_the_config() -> None:
    server = ParamServer.from_px4_config(Px4Config())
    gcs = GroundStation(server)
    gcs.param_set_send("COM_DISARM_LAND", 5.0, REAL32)
    assert server.take_changes() == [ParamChange("COM_DISARM_LAND", 2.0, 5.0)]
    assert server.to_px4_config(Px4Config()).disarm_after_land_s == 5.0


# ---------------------------------------------------------------------------- speed


def test_a_list_of_300_parameters_goes_out_whole_in_one_unpaced_poll() -> None:
    # (Its cost, ~1.5 ms here, ~5 µs a frame with packing, is docs/sitl.md's to state, not a
    # unit test's to assert.)
    specs = [ParamSpec(f"P{k:04d}", ParamType.INT32 if k % 2 else ParamType.REAL32, k, "p")
             for k in range(300)]  # fmt: skip
    server = ParamServer(specs, burst=301)
    codec = MavlinkCodec(1, 1)
    server.handle(mavlink2.MAVLink_param_request_list_message(1, 1))
    frames = [codec.pack(m) for m in server.poll(0.0)]
    assert len(frames) == 301 and not server.listing


# ============================================================================ wired in the SITL
def test_a_gcs_reads_the_whole_list_and_a_set_changes_the_failsafe_timing() -> None:
    """Through the Simulation and its UART model: a list arrives whole (paced, nothing dropped),
    and setting COM_OF_LOSS_T changes when the offboard-loss failsafe comes."""
    from mpc.models.flying_platform import FlyingPlatform
    from sitl.config import SitlConfig
    from sitl.scenarios import get_scenario
    from sitl.sim import Simulation, StartCondition

    sim = Simulation(
        model=FlyingPlatform(),
        config=SitlConfig(),
        scenario=get_scenario("hover"),
        seed=1,
        start=StartCondition(airborne=True),
        lockstep=True,
        log=None,
    )
    gcs, rx = MavlinkCodec(255, 190), MavlinkCodec(255, 190)
    got: list[mavlink2.MAVLink_message] = []

    def run(seconds: float) -> None:
        for _ in range(round(seconds / sim.dt_s)):
            sim.step_physics()
            data, _ = sim.pop_tx(sim.time_s)
            got.extend(m for m in rx.parse(data) if m.get_type() == "PARAM_VALUE")

    sim.receive(gcs.pack(mavlink2.MAVLink_param_request_list_message(1, 1)))
    sim.process()
    run(1.0)
    count = got[-1].param_count
    indices = sorted(m.param_index for m in got if m.param_index != 0xFFFF)
    assert indices == list(range(count)) and sim.link_stats.tx_dropped_frames == 0
    assert sim.px4.config.com_of_loss_t_s == pytest.approx(1.0)
    sim.receive(
        gcs.pack(mavlink2.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 0.25, ParamType.REAL32))
    )
    sim.process()
    run(0.05)
    echo = [m for m in got if m.param_id == "COM_OF_LOSS_T"][-1]
    assert echo.param_value == pytest.approx(0.25)
    assert sim.px4.config.com_of_loss_t_s == pytest.approx(0.25)


def test_pymavlink_param_fetch_over_the_real_pty(tmp_path: Path) -> None:
    """ihmpc-sitl as a process: pymavlink's own list download (as MAVProxy's ``param fetch``
    and MAVSDK's get_all_params do) gets every parameter; a set is echoed."""
    from pymavlink import mavutil
    from sitl_testkit import SitlProcess

    proc = SitlProcess(tmp_path / "ttySITL", "--start", "ground")
    try:
        conn = mavutil.mavlink_connection(
            str(proc.link), baud=921600, source_system=255, source_component=190
        )
        assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
        conn.target_system, conn.target_component = 1, 1
        conn.param_fetch_all()
        values: dict[int, str] = {}
        count = None
        deadline = time.monotonic() + 10
        while (count is None or len(values) < count) and time.monotonic() < deadline:
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if m is not None and m.param_index != 0xFFFF:
                values[m.param_index], count = m.param_id, m.param_count
        assert count is not None and len(values) == count and "COM_OF_LOSS_T" in values.values()
        conn.param_set_send("MIS_TAKEOFF_ALT", 3.5, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        while echo is not None and echo.param_id != "MIS_TAKEOFF_ALT":
            echo = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=5)
        assert echo is not None and echo.param_value == pytest.approx(3.5)
        assert proc.alive()
        conn.close()
    finally:
        proc.kill()
