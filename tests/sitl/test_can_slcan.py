"""The SITL's CAN side: the Lawicel adapter, the emulated nodes, and python-can's slcan interface
over a real pty talking to them.

The SITL's DroneCAN is pydronecan's (sitl/can/transfers.py) and the daemon's is its own codec:
these tests put the daemon's codec on the other end, so the two independent ends must agree.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.can.backend import CanBackend, zero_command
from daemon.can.codec import CanFrame, TransferDecoder, TransferEncoder, message_can_id
from daemon.can.dsdl import (
    SIGNATURES,
    ActuatorCommand,
    ActuatorStatus,
    ArrayCommand,
    EscStatus,
    NodeStatus,
    RawCommand,
    float16_value,
)
from daemon.config import CanConfig
from mpc.models.actuator_controls import ActuatorLayout
from sitl.can import transfers as dc
from sitl.can.nodes import CanBusEmulator, CanSitlConfig
from sitl.can.slcan import BusFrame, SlcanAdapter
from sitl.link import LinkStats, PtyLink

LIMIT = math.radians(12.0)
LAYOUT = ActuatorLayout([40.0] * 3, [LIMIT] * 6)  # the Flying Platform


def test_adapter_protocol() -> None:
    a = SlcanAdapter()
    assert a.feed(b"S8\rV\rO\r") == [] and a.take_replies() == b"\rV1013\r\r"
    assert a.bitrate == 1_000_000 and a.is_open
    frames = a.feed(b"T1004064030102C0\rt1232AB")
    assert frames == [BusFrame(0x10040640, bytes((1, 2, 0xC0)), True)]
    assert a.feed(b"CD\r") == [BusFrame(0x123, b"\xab\xcd", False)]
    assert a.take_replies() == b""
    a.feed(b"T1004064039\rX\rS8\r")  # bad dlc, unknown command, bitrate while open
    assert a.take_replies() == b"\a\a\a" and a.counters.bad_commands == 3
    a.feed(b"C\r")
    assert a.take_replies() == b"\r" and not a.is_open
    assert a.feed(b"T10040640100\r") == [] and a.take_replies() == b"\a"  # closed
    assert a.encode_to_host(BusFrame(0x1, b"\x00", True)) == b""


def _emulator() -> CanBusEmulator:
    return CanBusEmulator(CanSitlConfig(), max_thrust_n=40.0, max_flap_rad=LIMIT)


def test_the_flying_platforms_nodes_by_default() -> None:
    for bus in (_emulator(), CanBusEmulator(CanSitlConfig(), layout=LAYOUT)):
        assert bus.config.esc_node_ids == (20, 21, 22) and bus.config.esc_indices == (0, 1, 2)
        assert bus.config.actuator_ids == (1, 2, 3, 4, 5, 6) and bus.config.servo_node_id == 30
    with pytest.raises(ValueError, match="esc_indices: 4 distinct values"):
        CanBusEmulator(CanSitlConfig(esc_indices=(0, 1, 2)), layout=ActuatorLayout([8.0] * 4))
    with pytest.raises(ValueError, match="without a layout"):
        CanBusEmulator(CanSitlConfig())


def _frames_to_slcan(frames) -> bytes:  # type: ignore[no-untyped-def]
    return b"".join(
        f"T{f.can_id:08X}{len(f.data)}{f.data.hex().upper()}\r".encode() for f in frames
    )


def test_nodes_follow_commands_and_time_out() -> None:
    bus = _emulator()
    bus.receive(b"S8\rO\r", 0.0)
    be = CanBackend(
        CanConfig(interface="virtual"), layout=LAYOUT, failsafe_command=zero_command(3, 6),
        start_s=0.0,
    )  # fmt: skip
    controls = np.zeros(16)
    controls[:3] = (-1.0, 0.0, 1.0)
    controls[8:14] = (-1, -0.5, 0, 0.5, 1, 0.25)
    bus.receive(_frames_to_slcan(be.node.command_frames(controls)), 0.0)
    assert not bus.engaged
    assert bus.process(0.0, stop_at_complete_setpoint=True)
    assert bus.engaged and bus.engaged_s == 0.0
    fan, flap = bus.actuator_commands(0.1)
    assert fan == pytest.approx([0.0, 20.0 * 8192 / 8191 * 8191 / 8192, 40.0], abs=0.01)
    assert flap == pytest.approx(np.array(controls[8:14]) * LIMIT, abs=2e-4)
    fan, flap = bus.actuator_commands(0.51)  # command timeout: motors stop, flaps to 0
    assert (fan == 0).all() and (flap == 0).all()
    assert bus.stats.esc_timeouts == 3 and bus.stats.servo_timeouts == 6
    # status out, decodable
    bus.pop_tx()
    bus.emit(1.0, np.array([10.0, 20.0, 30.0, 0.1, 0, 0, 0, 0, -0.1]), np.zeros(9))
    out = bus.pop_tx().split(b"\r")
    dec = TransferDecoder(SIGNATURES)
    kinds = []
    for line in out:
        if line:
            tr = dec.feed(int(line[1:9], 16), bytes.fromhex(line[10:].decode()), 1.0)
            if tr is not None:
                kinds.append(tr.data_type_id)
    assert kinds.count(1034) == 3 and kinds.count(1011) == 6 and kinds.count(341) == 4


def _daemon_frames(msg: RawCommand | ArrayCommand, enc: TransferEncoder) -> list[CanFrame]:
    return enc.encode(
        priority=8, data_type_id=msg.DATA_TYPE_ID, signature=msg.SIGNATURE, payload=msg.encode()
    )


def _sitl_decode(dec: dc.MessageDecoder, frames: list[CanFrame], t_s: float = 0.0) -> dc.Received:
    out = [dec.feed(f.can_id, f.data, t_s) for f in frames]
    assert all(r is None for r in out[:-1]) and out[-1] is not None
    return out[-1]


_F16 = st.integers(0, 0xFFFF).map(float16_value).filter(math.isfinite)


@settings(max_examples=60, deadline=None)
@given(
    cmd=st.lists(st.integers(-8192, 8191), max_size=20),
    commands=st.lists(st.tuples(st.integers(0, 255), st.integers(0, 255), _F16), max_size=15),
    tid=st.integers(0, 40),
)
def test_the_daemons_commands_decode_in_the_sitl(
    cmd: list[int], commands: list[tuple[int, int, float]], tid: int
) -> None:
    """Any RawCommand and ArrayCommand the daemon's codec makes, read by pydronecan's."""
    enc = TransferEncoder(source_node_id=100)
    for _ in range(tid):  # advance the transfer ids
        enc.encode(priority=8, data_type_id=1030, signature=RawCommand.SIGNATURE, payload=b"")
    dec = dc.MessageDecoder()
    raw = _sitl_decode(dec, _daemon_frames(RawCommand(tuple(cmd)), enc))
    assert raw.data_type_id == 1030 and raw.source_node_id == 100 and raw.priority == 8
    assert raw.transfer_id == tid % 32 and list(raw.message.cmd) == cmd
    msg = ArrayCommand(tuple(ActuatorCommand(*c) for c in commands))
    arr = _sitl_decode(dec, _daemon_frames(msg, enc))
    got = [(c.actuator_id, c.command_type, c.command_value) for c in arr.message.commands]
    assert got == commands and arr.transfer_id == 0  # a counter per data type
    assert dec.counters.transfers == 2 and dec.counters.malformed == dec.counters.crc_errors == 0


def test_the_sitls_status_frames_are_the_daemons_codecs() -> None:
    """Frame for frame (ids, tail bytes, transfer ids per type, CRC) as the daemon's encoder
    would make them, for values that float16 holds exactly."""
    ours = dc.MessageEncoder(source_node_id=21)
    theirs = TransferEncoder(source_node_id=21)
    for k in range(35):  # transfer ids wrap at 32
        pairs: list[tuple[dc.Message, EscStatus | ActuatorStatus | NodeStatus]] = [
            (
                dc.ESC_STATUS(error_count=k, voltage=22.25, current=-3.5, temperature=300.0,
                              rpm=-1000 * k, power_rating_pct=k, esc_index=k % 32),
                EscStatus(k, 22.25, -3.5, 300.0, -1000 * k, k, k % 32),
            ),
            (
                dc.ACTUATOR_STATUS(actuator_id=k, position=0.125, force=0.0, speed=-2.0,
                                   power_rating_pct=127),
                ActuatorStatus(k, 0.125, 0.0, -2.0, 127),
            ),
        ]  # fmt: skip
        if k % 3 == 0:
            pairs.append(
                (dc.NODE_STATUS(uptime_sec=k, health=1, mode=0), NodeStatus(k, 1, 0)),
            )
        for mine, want in pairs:
            frames = ours.encode(mine, priority=16)
            expect = theirs.encode(
                priority=16,
                data_type_id=want.DATA_TYPE_ID,
                signature=want.SIGNATURE,
                payload=want.encode(),
            )
            assert frames == [(f.can_id, f.data) for f in expect]
    with pytest.raises(ValueError, match="priority"):
        ours.encode(dc.NODE_STATUS(), priority=32)
    with pytest.raises(ValueError, match="non-finite"):
        dc.finite("position", math.nan)


def test_the_sitls_decoder_counts_what_it_drops() -> None:
    dec = dc.MessageDecoder()
    c = dec.counters
    enc = TransferEncoder(source_node_id=100)
    cmds = tuple(ActuatorCommand(i, 1, 0.25) for i in range(1, 7))
    good = _daemon_frames(ArrayCommand(cmds), enc)  # 4 frames
    cid = good[0].can_id
    feed = dec.feed
    assert feed(0x123, b"\x01\xc0", 0.0, extended=False) is None  # 11-bit id
    assert feed(cid | 0x80, good[0].data, 0.0) is None  # service frame
    assert feed(message_can_id(8, 4242, 100), b"\x00\xc0", 0.0) is None  # unknown data type
    assert feed(cid & ~0x7F, b"\x00\xc0", 0.0) is None  # anonymous (source 0)
    assert c.foreign == 4 and c.malformed == 0
    feed(cid, b"", 0.0)  # no tail byte
    feed(cid, good[1].data, 0.0)  # continues nothing
    feed(cid, good[0].data[:-1] + bytes((good[0].data[-1] ^ 0x20,)), 0.0)  # start, toggle 1
    feed(cid, good[0].data, 0.0)
    feed(cid, good[2].data, 0.0)  # toggle skipped (frame 1 missing)
    assert c.malformed == 4 and c.transfers == 0
    bad = bytearray(good[2].data)
    bad[0] ^= 0xFF
    out = [feed(cid, d, 0.0) for d in (good[0].data, good[1].data, bytes(bad), good[3].data)]
    assert out == [None] * 4 and c.crc_errors == 1
    feed(cid, good[0].data, 1.0)  # a partial transfer older than the timeout is dropped
    assert feed(cid, good[1].data, 2.5) is None and c.timeouts == 1 and c.malformed == 5
    tr = _sitl_decode(dec, good, 3.0)
    assert [x.command_value for x in tr.message.commands] == [0.25] * 6 and c.transfers == 1
    # A whole transfer whose payload is too short for its type: the emulator's decode_errors.
    with pytest.raises(dc.PayloadError, match="1030"):
        feed(message_can_id(8, 1030, 100), b"\x01\xc0", 3.0)  # 8 bits: not one int14
    assert c.transfers == 2 and c.frames == 4 + 5 + 4 + 2 + 4 + 1
    bus = _emulator()
    bus.receive(b"O\r", 0.0)
    bus.receive(b"T08040664201C0\r", 0.0)
    assert not bus.process(0.0) and bus.stats.decode_errors == 1 and not bus.engaged


def _pump(link: PtyLink, bus: CanBusEmulator, stop: threading.Event, t0: float) -> None:
    """The SITL's I/O for the test: pty ↔ emulator, status at 100 Hz of sim = wall time."""
    import select

    next_emit = 0.0
    while not stop.is_set():
        select.select([link.fileno()], [], [], 0.002)
        now = time.monotonic() - t0
        data = link.read(65536)
        if data:
            bus.receive(data, now)
        bus.process(now)
        if now >= next_emit:
            next_emit = now + 0.01
            bus.emit(now, np.full(9, 0.0), np.zeros(9))
        out = bus.pop_tx()
        if out:
            link.write(out)


def test_python_can_slcan_round_trip_over_a_pty(tmp_path: Path) -> None:
    link = PtyLink(tmp_path / "can", stats=LinkStats())
    emu = _emulator()
    stop = threading.Event()
    th = threading.Thread(target=_pump, args=(link, emu, stop, time.monotonic()), daemon=True)
    th.start()
    bus = can.Bus(
        interface="slcan", channel=f"{tmp_path / 'can'}@921600", bitrate=1_000_000,
        sleep_after_open=0,
    )  # fmt: skip
    try:
        enc = TransferEncoder(source_node_id=100)
        msg = RawCommand((8191, 100, 0))
        for f in enc.encode(
            priority=8, data_type_id=1030, signature=msg.SIGNATURE, payload=msg.encode()
        ):
            bus.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=True))
        dec = TransferDecoder(SIGNATURES)
        seen: set[int] = set()
        t0 = time.monotonic()
        while seen != {341, 1034, 1011} and time.monotonic() - t0 < 3.0:
            m = bus.recv(0.1)
            if m is not None and m.is_extended_id:
                tr = dec.feed(m.arbitration_id, bytes(m.data), 0.0)
                if tr is not None:
                    seen.add(tr.data_type_id)
                    if tr.data_type_id == 1034:
                        assert EscStatus.decode(tr.payload).esc_index in (0, 1, 2)
                    if tr.data_type_id == 1011:
                        assert ActuatorStatus.decode(tr.payload).actuator_id in range(1, 7)
        assert seen == {341, 1034, 1011}
        t0 = time.monotonic()
        while emu.stats.raw_commands == 0 and time.monotonic() - t0 < 2.0:
            time.sleep(0.01)
        assert emu.adapter.bitrate == 1_000_000 and emu.adapter.is_open
        assert emu.stats.raw_commands == 1 and emu.esc_cmd.tolist() == [8191, 100, 0]
        assert dec.counters.malformed == 0 and dec.counters.crc_errors == 0
    finally:
        bus.shutdown()
        stop.set()
        th.join(2)
        link.close()
    assert not emu.adapter.is_open  # python-can sent "C" at shutdown


def test_daemon_reader_on_slcan_keeps_up_with_a_flood_while_ticking(tmp_path: Path) -> None:
    """The daemon's transport on a real slcan pty while the bus floods it: a 10 ms asyncio
    ticker's lateness with 2000 frames arriving is compared with the same ticker idle."""
    link = PtyLink(tmp_path / "can", stats=LinkStats())
    emu = _emulator()
    emu.receive(b"O\r", 0.0)
    emu.pop_tx()
    enc = TransferEncoder(source_node_id=20)
    st = NodeStatus(1, 0, 0)
    flood = b"".join(
        emu.adapter.encode_to_host(BusFrame(f.can_id, f.data, True))
        for _ in range(2000)
        for f in enc.encode(
            priority=16, data_type_id=341, signature=st.SIGNATURE, payload=st.encode()
        )
    )

    async def ticker(n: int) -> list[float]:
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        late = []
        for _ in range(n):
            nxt += 0.01
            await asyncio.sleep(max(0.0, nxt - loop.time()))
            late.append(loop.time() - nxt)
        return late

    async def main() -> tuple[list[float], list[float], int]:
        be = CanBackend(
            CanConfig(interface="slcan", channel=str(tmp_path / "can")),
            layout=LAYOUT, failsafe_command=zero_command(3, 6),
            start_s=time.monotonic(),
        )  # fmt: skip
        task = asyncio.create_task(be.maintain())
        t0 = time.monotonic()
        while not be.transport.connected:
            assert time.monotonic() - t0 < 3
            await asyncio.sleep(0.01)
        assert be.transport.uses_fd_reader
        idle = await ticker(50)
        writer = threading.Thread(
            target=lambda: [link.write(flood[i : i + 1024]) or time.sleep(0.01)
                            for i in range(0, len(flood), 1024)]
        )  # fmt: skip
        writer.start()
        busy = await ticker(80)
        writer.join()
        t0 = time.monotonic()
        # Every frame arrives; how soon is the load's business (CI's 2 cores are shared).
        while be.node.decoder.counters.transfers < 2000 and time.monotonic() - t0 < 60:
            await asyncio.sleep(0.01)
        n = be.node.decoder.counters.transfers
        task.cancel()
        be.close()
        return idle, busy, n

    try:
        idle, busy, n = asyncio.run(main())
    finally:
        link.close()
    p = np.percentile
    print(
        f"slcan reader: 2000 frames in; tick lateness idle p50 {p(idle, 50) * 1e3:.2f} "
        f"max {max(idle) * 1e3:.2f} ms, flooded p50 {p(busy, 50) * 1e3:.2f} "
        f"p99 {p(busy, 99) * 1e3:.2f} max {max(busy) * 1e3:.2f} ms"
    )
    # Every frame decoded and every tick ran while they arrived (the lateness printed above is
    # a timing figure, not asserted on a shared machine).
    assert n == 2000 and len(busy) == 80 and len(idle) == 50


def _status_kinds(data: bytes, t_s: float) -> list[tuple[int, int, object]]:
    """(data type, source node, decoded message) of each transfer in slcan bytes to the host."""
    dec = TransferDecoder(SIGNATURES)
    decoders = {1034: EscStatus.decode, 1011: ActuatorStatus.decode, 341: NodeStatus.decode}
    out = []
    for line in data.split(b"\r"):
        if line:
            tr = dec.feed(int(line[1:9], 16), bytes.fromhex(line[10:].decode()), t_s)
            if tr is not None:
                out.append(
                    (tr.data_type_id, tr.source_node_id, decoders[tr.data_type_id](tr.payload))
                )
    return out


def test_six_esc_nodes_for_a_hexarotor() -> None:
    """A hexarotor: ESC nodes 20–25 (indices 0–5), no servo node; a RawCommand alone is a
    complete setpoint; status and timeouts per motor."""
    top = 19.2343
    layout = ActuatorLayout([top] * 6)
    bus = CanBusEmulator(CanSitlConfig(), layout=layout)
    assert bus.config.esc_node_ids == (20, 21, 22, 23, 24, 25)
    assert bus.config.esc_indices == (0, 1, 2, 3, 4, 5) and bus.config.actuator_ids == ()
    bus.receive(b"S8\rO\r", 0.0)
    bus.pop_tx()
    enc = TransferEncoder(source_node_id=100)
    raw = RawCommand((0, 1638, 3276, 4915, 6553, 8191))
    bus.receive(_frames_to_slcan(_daemon_frames(raw, enc)), 0.0)
    assert bus.process(0.0, stop_at_complete_setpoint=True) and bus.engaged
    motors, servos = bus.actuator_commands(0.1)
    assert servos.shape == (0,)
    np.testing.assert_allclose(motors, np.array(raw.cmd) / 8191 * top)
    thrust = np.linspace(0.0, top, 6)
    bus.emit(1.0, thrust, thrust)
    got = _status_kinds(bus.pop_tx(), 1.0)
    esc = [(src, m) for kind, src, m in got if kind == 1034]
    assert [src for src, _ in esc] == [20, 21, 22, 23, 24, 25]
    assert [m.esc_index for _, m in esc] == [0, 1, 2, 3, 4, 5]  # type: ignore[attr-defined]
    assert [m.power_rating_pct for _, m in esc] == [0, 20, 40, 60, 80, 100]  # type: ignore[attr-defined]
    assert not any(kind == 1011 for kind, _, _ in got)
    assert sorted(src for kind, src, _ in got if kind == 341) == [20, 21, 22, 23, 24, 25]
    motors, _ = bus.actuator_commands(0.51)  # command timeout: every motor stops
    assert (motors == 0).all() and bus.stats.esc_timeouts == 6 and bus.stats.servo_timeouts == 0


def test_the_daemons_quadrotor_node_drives_the_sitls_four_escs() -> None:
    """The daemon's backend for a 4-rotor layout, frame for frame into the SITL's emulator:
    one RawCommand, no ArrayCommand, each rotor its thrust; the SITL's status back into the
    daemon's node."""
    top = 8.54858
    layout = ActuatorLayout([top] * 4)
    be = CanBackend(
        CanConfig(interface="virtual", esc_indices=(0, 1, 2, 3), actuator_ids=()),
        layout=layout, failsafe_command=zero_command(4, 0), start_s=0.0,
    )  # fmt: skip
    bus = CanBusEmulator(CanSitlConfig(), layout=layout)
    bus.receive(b"S8\rO\r", 0.0)
    bus.pop_tx()
    thrust = np.array([1.0, 2.0, 4.0, top])
    frames = be.node.physical_frames(thrust, np.zeros(0))
    assert {(f.can_id >> 8) & 0xFFFF for f in frames} == {1030}
    bus.receive(_frames_to_slcan(frames), 0.0)
    assert bus.process(0.0, stop_at_complete_setpoint=True)
    assert bus.stats.raw_commands == 1 and bus.stats.array_commands == 0
    motors, servos = bus.actuator_commands(0.01)
    np.testing.assert_allclose(motors, thrust, atol=top / 8191)
    assert servos.shape == (0,)
    bus.emit(0.02, motors, motors)
    for line in bus.pop_tx().split(b"\r"):
        if line:
            be.node.on_frame(int(line[1:9], 16), bytes.fromhex(line[10:].decode()), 0.02)
    assert sorted(be.node.esc_status) == [0, 1, 2, 3] and be.node.silent_mask(0.03) == 0
    assert sorted(be.node.nodes_seen) == [20, 21, 22, 23]
    rpm = [be.node.esc_status[i].message.rpm for i in range(4)]  # type: ignore[union-attr]
    assert rpm == sorted(rpm) and rpm[3] == 30000  # rpm ∝ √thrust, full at the top
