"""The DroneCAN encoder against the ``dronecan`` package's transport layer (Transfer API only).

Every frame our encoder makes is fed to ``dronecan.transport.TransferManager.receive_frame`` and
``Transfer.from_frames`` (which check tail bytes, toggle, transfer id and the multi-frame CRC and
deserialise with the DSDL definitions); the decoded values must be the ones intended.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

dronecan = pytest.importorskip("dronecan")
from dronecan.transport import Frame, Transfer, TransferManager  # noqa: E402

from daemon.can.codec import (  # noqa: E402
    TransferDecoder,
    TransferEncoder,
    crc16_ccitt_false,
    message_can_id,
)
from daemon.can.dsdl import (  # noqa: E402
    SIGNATURES,
    ActuatorCommand,
    ActuatorStatus,
    ArrayCommand,
    EscStatus,
    NodeStatus,
    RawCommand,
)
from daemon.can.node import (  # noqa: E402
    CanNode,
    command_values,
    fan_raw_command,
    flap_position,
)
from mpc.models.actuator_controls import ActuatorLayout  # noqa: E402

LIMIT = math.radians(12.0)
LAYOUT = ActuatorLayout([40.0] * 3, [LIMIT] * 6)  # the Flying Platform


def _dronecan_decode(frames: list) -> Transfer:  # type: ignore[type-arg]
    """Feed frames one by one to a TransferManager; the completed transfer, decoded."""
    tm = TransferManager()
    done = None
    for f in frames:
        got = tm.receive_frame(Frame(f.can_id, f.data))
        if got is not None:
            assert done is None
            done = got
    assert done is not None, "dronecan saw no complete transfer"
    t = Transfer()
    t.from_frames(done)
    return t


def _node(**kw: object) -> CanNode:
    args: dict[str, object] = dict(
        node_id=100,
        priority=8,
        node_status_priority=24,
        esc_indices=(0, 1, 2),
        actuator_ids=(1, 2, 3, 4, 5, 6),
        layout=LAYOUT,
        status_timeout_s=0.5,
        start_s=0.0,
    )
    args.update(kw)
    return CanNode(**args)  # type: ignore[arg-type]


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1


def test_signatures_match_dronecan() -> None:
    from dronecan import uavcan

    types = {
        1030: uavcan.equipment.esc.RawCommand,
        1010: uavcan.equipment.actuator.ArrayCommand,
        341: uavcan.protocol.NodeStatus,
        1034: uavcan.equipment.esc.Status,
        1011: uavcan.equipment.actuator.Status,
    }
    for dtid, t in types.items():
        assert t.default_dtid == dtid
        assert SIGNATURES[dtid] == t.get_data_type_signature()


controls = st.lists(
    st.floats(-1.5, 1.5) | st.sampled_from([math.nan, math.inf, -math.inf]),
    min_size=16,
    max_size=16,
)


@settings(max_examples=60, deadline=None)
@given(
    c=controls,
    esc=st.permutations(list(range(6))).map(lambda p: tuple(p[:3])),
    ids=st.lists(st.integers(0, 255), min_size=6, max_size=6, unique=True),
    prio=st.integers(0, 31),
    node_id=st.integers(1, 127),
    ticks=st.integers(1, 40),
)
def test_random_commands_decode_with_dronecan(
    c: list[float], esc: tuple[int, ...], ids: list[int], prio: int, node_id: int, ticks: int
) -> None:
    node = _node(esc_indices=esc, actuator_ids=ids, priority=prio, node_id=node_id)
    arr = np.array(c)
    for _ in range(ticks - 1):  # advance the transfer ids
        node.command_frames(arr)
    frames = node.command_frames(arr)
    raw_frames = [f for f in frames if (f.can_id >> 8) & 0xFFFF == 1030]
    arr_frames = [f for f in frames if (f.can_id >> 8) & 0xFFFF == 1010]
    raw_bytes = -(-14 * (max(esc) + 1) // 8)
    n_raw = 1 if raw_bytes <= 7 else -(-(raw_bytes + 2) // 7)  # multi-frame: CRC + 7-byte chunks
    assert len(raw_frames) == n_raw and len(arr_frames) == 4 and frames[0] in raw_frames
    for f in frames:
        assert f.can_id >> 24 == prio and f.can_id & 0x7F == node_id and not f.can_id & 0x80
        assert 1 <= len(f.data) <= 8
    raw = _dronecan_decode(raw_frames)
    assert raw.transfer_id == (ticks - 1) % 32 and raw.source_node_id == node_id
    cmd = list(raw.payload.cmd)
    assert len(cmd) == max(esc) + 1
    for fan, index in enumerate(esc):
        want = fan_raw_command(c[fan])
        assert cmd[index] == want and 0 <= want <= 8191
        if math.isfinite(c[fan]):
            assert want == round((min(max(c[fan], -1), 1) + 1) / 2 * 8191)
        else:
            assert want == 0  # non-finite: motor stopped
    assert all(v == 0 for i, v in enumerate(cmd) if i not in esc)
    ac = _dronecan_decode(arr_frames)
    got = [(x.actuator_id, x.command_type, x.command_value) for x in ac.payload.commands]
    assert [g[0] for g in got] == ids and all(g[1] == 1 for g in got)
    for j, (_, _, value) in enumerate(got):
        v = c[8 + j]
        assert abs(value) <= LIMIT and math.isfinite(value)
        want = 0.0 if not math.isfinite(v) else min(max(v * LIMIT, -LIMIT), LIMIT)
        assert value == pytest.approx(want, abs=2e-4)  # float16 near 0.2 rad: ulp 1.2e-4


@settings(max_examples=40, deadline=None)
@given(
    err=st.integers(0, 2**32 - 1),
    volt=st.floats(0, 60),
    cur=st.floats(-100, 100),
    temp=st.floats(200, 400),
    rpm=st.integers(-(2**17), 2**17 - 1),
    pct=st.integers(0, 127),
    index=st.integers(0, 31),
    aid=st.integers(0, 255),
    pos=st.floats(-1, 1),
    up=st.integers(0, 2**32 - 1),
    health=st.integers(0, 3),
    mode=st.integers(0, 7),
    vendor=st.integers(0, 65535),
)
def test_status_messages_round_trip_both_ways(
    err: int,
    volt: float,
    cur: float,
    temp: float,
    rpm: int,
    pct: int,
    index: int,
    aid: int,
    pos: float,
    up: int,
    health: int,
    mode: int,
    vendor: int,
) -> None:
    enc = TransferEncoder(source_node_id=21)
    dec = TransferDecoder(SIGNATURES)
    msgs = [
        EscStatus(err, volt, cur, temp, rpm, pct, index),
        ActuatorStatus(aid, pos, -pos, 2 * pos, pct),
        NodeStatus(up, health, mode, 5, vendor),
    ]
    for m in msgs:
        frames = enc.encode(
            priority=16, data_type_id=m.DATA_TYPE_ID, signature=m.SIGNATURE, payload=m.encode()
        )
        assert len(frames) == {1034: 3, 1011: 2, 341: 1}[m.DATA_TYPE_ID]  # multi-frame too
        t = _dronecan_decode(frames)
        ours = None
        for f in frames:
            ours = dec.feed(f.can_id, f.data, 0.0) or ours
        assert ours is not None
        back = type(m).decode(ours.payload)  # type: ignore[attr-defined]
        for name in (f.name for f in dataclasses.fields(m)):
            theirs, mine, want = getattr(t.payload, name), getattr(back, name), getattr(m, name)
            assert theirs == pytest.approx(mine, rel=1e-3, abs=1e-3)
            assert mine == pytest.approx(want, rel=1e-3, abs=1e-3)
        # and dronecan's own encoding of the decoded message decodes with ours
        frames2 = Transfer(
            transfer_id=7, source_node_id=33, payload=t.payload, transfer_priority=3
        ).to_frames()
        d2 = TransferDecoder(SIGNATURES)
        out = None
        for f in frames2:
            out = d2.feed(f.message_id, bytes(f.bytes), 0.0) or out
        assert out is not None and out.transfer_id == 7 and out.source_node_id == 33
        assert type(m).decode(out.payload) == back  # type: ignore[attr-defined]


def test_tail_array_lengths() -> None:
    assert len(RawCommand((1, 2, 3)).encode()) == 6  # 3 x 14 bits, no length prefix
    cmds = tuple(ActuatorCommand(i, 1, 0.0) for i in range(6))
    assert len(ArrayCommand(cmds).encode()) == 24


def test_flap_float16_never_exceeds_the_limit() -> None:
    for a in np.linspace(-0.25, 0.25, 2001):
        assert abs(flap_position(float(a), LIMIT)) <= LIMIT
    assert flap_position(math.nan, LIMIT) == 0.0


def test_transfer_ids_wrap_per_data_type() -> None:
    node = _node()
    zero = np.zeros(16)
    for k in range(70):
        frames = node.command_frames(zero)
        assert frames[0].data[-1] & 0x1F == k % 32
        assert frames[-1].data[-1] & 0x1F == k % 32
    st_frames = node.node_status_frames(1.0, health=0, mode=0, sub_mode=2, vendor=0)
    assert st_frames[0].data[-1] & 0x1F == 0  # NodeStatus has its own counter


def test_malformed_and_foreign_frames_are_ignored_and_counted() -> None:
    node = _node()
    dec = node.decoder
    enc = TransferEncoder(source_node_id=21)
    good = enc.encode(
        priority=16,
        data_type_id=1034,
        signature=EscStatus.SIGNATURE,
        payload=EscStatus(0, 22.0, 1.0, 300.0, 100, 5, 1).encode(),
    )
    cid = good[0].can_id
    feed = node.on_frame
    feed(0x123, b"\x01\xc0", 0.0, extended=False)  # 11-bit id
    feed(cid | 0x80, good[0].data, 0.0)  # service frame
    feed(message_can_id(16, 4242, 21), b"\x00\xc0", 0.0)  # unknown data type
    feed(cid & ~0x7F, b"\x00\xc0", 0.0)  # anonymous (source 0)
    feed(message_can_id(8, 1030, 100), b"\x00\xc0", 0.0)  # our own echo
    assert dec.counters.foreign == 5
    feed(cid, b"", 0.0)  # no tail byte
    feed(cid, good[1].data, 0.0)  # continues nothing
    feed(cid, good[0].data, 0.0)
    feed(cid, good[0].data[:-1] + bytes((good[0].data[-1] ^ 0x20,)), 0.0)  # start with toggle 1
    feed(cid, good[0].data, 0.0)
    feed(cid, good[2].data, 0.0)  # toggle skipped (frame 1 missing)
    assert dec.counters.malformed == 4
    bad = bytearray(good[1].data)
    bad[0] ^= 0xFF
    for d in (good[0].data, bytes(bad), good[2].data):
        feed(cid, d, 0.0)
    assert dec.counters.crc_errors == 1
    assert 1 not in node.esc_status  # nothing of that got through
    for f in good:
        feed(f.can_id, f.data, 0.5)
    assert node.esc_status[1].message.rpm == 100 and dec.counters.transfers == 1
    # A partial transfer older than the timeout is dropped.
    feed(cid, good[0].data, 1.0)
    feed(cid, good[1].data, 3.0)
    assert dec.counters.timeouts == 1


def test_silent_nodes_are_reported_once() -> None:
    node = _node(status_timeout_s=0.5)
    assert node.silence_changes(0.2) == []  # grace period
    ch = node.silence_changes(0.6)
    assert {(c.kind, c.index) for c in ch} == {("esc", i) for i in range(3)} | {
        ("actuator", a) for a in range(1, 7)
    }
    assert node.silence_changes(0.7) == []
    enc = TransferEncoder(source_node_id=20)
    for f in enc.encode(
        priority=16,
        data_type_id=1034,
        signature=EscStatus.SIGNATURE,
        payload=EscStatus(0, 22.0, 1.0, 300.0, 100, 5, 0).encode(),
    ):
        node.on_frame(f.can_id, f.data, 0.8)
    back = node.silence_changes(0.9)
    assert [(c.kind, c.index, c.silent) for c in back] == [("esc", 0, False)]
    assert node.silent_mask(0.9) == 0b110 | (0b111111 << 8)
    again = node.silence_changes(1.4)
    assert [(c.kind, c.index, c.silent) for c in again] == [("esc", 0, True)]
    assert "ESC 0 silent" in again[0].describe()


def test_status_into_gives_the_latest_status_per_fan_and_flap() -> None:
    """What the daemon copies into each tick record (``esc_rpm`` … ``servo_age_s``)."""
    node = _node(status_timeout_s=0.5)
    rpm, cur, age, pos = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(6)
    kw = {"esc_rpm": rpm, "esc_current_a": cur, "esc_age_s": age, "servo_position_rad": pos}
    assert math.isnan(node.status_into(1.0, **kw))
    assert np.isnan(rpm).all() and np.isnan(cur).all() and np.isnan(age).all()
    assert np.isnan(pos).all()

    def send(source: int, msg: EscStatus | ActuatorStatus, t_s: float) -> None:
        enc = TransferEncoder(source_node_id=source)
        for f in enc.encode(
            priority=16, data_type_id=msg.DATA_TYPE_ID, signature=msg.SIGNATURE,
            payload=msg.encode(),
        ):  # fmt: skip
            node.on_frame(f.can_id, f.data, t_s)

    send(21, EscStatus(0, 22.0, 12.5, 300.0, 24000, 5, 1), 1.0)
    send(30, ActuatorStatus(3, 0.125, 0.0, 0.0, 127), 1.1)
    servo_age = node.status_into(1.5, **kw)
    assert rpm[1] == 24000 and cur[1] == pytest.approx(12.5) and age[1] == pytest.approx(0.5)
    assert np.isnan(rpm[[0, 2]]).all()
    assert pos[2] == pytest.approx(0.125) and np.isnan(pos[[0, 1, 3, 4, 5]]).all()
    assert servo_age == math.inf  # five flaps never heard
    for aid in (1, 2, 4, 5, 6):
        send(30, ActuatorStatus(aid, 0.0, 0.0, 0.0, 127), 1.2)
    assert node.status_into(1.5, **kw) == pytest.approx(0.4)  # the stalest: actuator 3


@settings(max_examples=60, deadline=None)
@given(
    data=st.data(),
    n_motors=st.integers(1, 8),
    n_servos=st.integers(0, 8),
    ticks=st.integers(1, 5),
)
def test_any_layout_decodes_with_dronecan(
    data: st.DataObject, n_motors: int, n_servos: int, ticks: int
) -> None:
    """M motors (each its own thrust at 8191) and S servos (each its own limit): one RawCommand
    element per motor, an ArrayCommand only with servos."""
    top = data.draw(st.lists(st.floats(1.0, 50.0), min_size=n_motors, max_size=n_motors))
    limits = data.draw(st.lists(st.floats(0.05, 1.0), min_size=n_servos, max_size=n_servos))
    esc = tuple(data.draw(st.permutations(list(range(20))))[:n_motors])
    ids = data.draw(
        st.lists(st.integers(0, 255), min_size=n_servos, max_size=n_servos, unique=True)
    )
    c = np.array(data.draw(controls))
    layout = ActuatorLayout(top, limits)
    node = _node(esc_indices=esc, actuator_ids=ids, layout=layout)
    for _ in range(ticks):
        frames = node.command_frames(c)
    raw_frames = [f for f in frames if (f.can_id >> 8) & 0xFFFF == 1030]
    arr_frames = [f for f in frames if (f.can_id >> 8) & 0xFFFF == 1010]
    assert len(raw_frames) + len(arr_frames) == len(frames)
    cmd = list(_dronecan_decode(raw_frames).payload.cmd)
    assert len(cmd) == max(esc) + 1
    want_raw, want_servo = command_values(c, layout)
    assert [cmd[i] for i in esc] == want_raw
    assert want_raw == [fan_raw_command(float(c[i])) for i in range(n_motors)]
    assert all(v == 0 for i, v in enumerate(cmd) if i not in esc)
    if not n_servos:
        assert arr_frames == []
        return
    got = _dronecan_decode(arr_frames).payload.commands
    assert [x.actuator_id for x in got] == ids and all(x.command_type == 1 for x in got)
    assert [x.command_value for x in got] == want_servo
    for value, limit in zip(want_servo, limits, strict=True):
        assert math.isfinite(value) and abs(value) <= limit


def test_a_quadrotor_node_has_four_escs_and_no_servo() -> None:
    layout = ActuatorLayout([8.54858] * 4)
    node = _node(esc_indices=(0, 1, 2, 3), actuator_ids=(), layout=layout)
    frames = node.physical_frames(np.array([0.0, 8.54858 / 2, 8.54858, 20.0]), np.zeros(0))
    assert len(frames) == 1  # 4 × 14 bits = 7 bytes: one frame, no ArrayCommand
    assert list(_dronecan_decode(frames).payload.cmd) == [0, 4096, 8191, 8191]
    ch = node.silence_changes(0.6)
    assert {(c.kind, c.index) for c in ch} == {("esc", i) for i in range(4)}
    assert node.silent_mask(0.6) == 0b1111
    rpm, cur, age, pos = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(0)
    servo_age = node.status_into(
        0.6, esc_rpm=rpm, esc_current_a=cur, esc_age_s=age, servo_position_rad=pos
    )
    assert math.isnan(servo_age) and np.isnan(rpm).all()
    with pytest.raises(ValueError, match="4 distinct indices"):
        _node(esc_indices=(0, 1, 2), actuator_ids=(), layout=layout)
    with pytest.raises(ValueError, match="0 distinct ids"):
        _node(esc_indices=(0, 1, 2, 3), actuator_ids=(1,), layout=layout)
