"""The CAN backend on python-can's virtual bus: commands out, status in, recording, FAILSAFE;
the Flying Platform (3 ESCs, 6 servos) and a quadrotor (4 ESCs, no servo)."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path

import can
import numpy as np
import pytest

from configs import files
from configs.vehicle import load_model
from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.can.backend import CanBackend, check_can_layout
from daemon.can.codec import TransferDecoder, TransferEncoder
from daemon.can.dsdl import SIGNATURES, ArrayCommand, EscStatus, RawCommand
from daemon.can.log import read_commands, read_statuses
from daemon.config import CanConfig
from daemon.errors import ConfigError
from daemon.supervisor import Mode
from daemon.ticklog import TICK_DTYPE
from mpc.models.actuator_controls import ActuatorLayout

LIMIT = math.radians(12.0)
LAYOUT = ActuatorLayout([40.0] * 3, [LIMIT] * 6)  # the Flying Platform
CONFIGS = files.vehicle_config_path().parent


def _backend(channel: str, **kw: object) -> CanBackend:
    cfg = CanConfig(interface="virtual", channel=channel, **kw)  # type: ignore[arg-type]
    fs = ActuatorCommand(np.full(3, 0.9 * 26.16), np.zeros(6))
    return CanBackend(cfg, layout=LAYOUT, failsafe_command=fs, start_s=time.monotonic())


async def _until(pred, timeout_s: float = 2.0) -> None:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while not pred():
        assert time.monotonic() - t0 < timeout_s, "timed out"
        await asyncio.sleep(0.005)


def test_commands_out_status_in_foreign_counted_and_recorded(tmp_path: Path) -> None:
    async def main() -> None:
        be = _backend("t1")
        be.start_recording(tmp_path, "run")
        task = asyncio.create_task(be.maintain())
        peer = can.Bus(interface="virtual", channel="t1")
        try:
            await _until(lambda: be.transport.connected)
            command = ActuatorCommand(np.array([0.0, 20.0, 40.0]), np.linspace(-1, 1, 6) * LIMIT)
            for _ in range(3):
                assert be.send(command, 0.0)
            dec = TransferDecoder(SIGNATURES)
            got = []
            t0 = time.monotonic()
            while len(got) < 6 and time.monotonic() - t0 < 2:
                msg = await asyncio.to_thread(peer.recv, 0.2)
                if msg is not None:
                    tr = dec.feed(msg.arbitration_id, bytes(msg.data), 0.0)
                    if tr is not None:
                        got.append(tr)
            kinds = [t.data_type_id for t in got]
            assert kinds == [1030, 1010] * 3
            assert RawCommand.decode(got[0].payload).cmd == (0, 4096, 8191)
            flaps = [c.command_value for c in ArrayCommand.decode(got[1].payload).commands]
            assert flaps == pytest.approx(np.linspace(-LIMIT, LIMIT, 6), abs=2e-4)
            # status in, and garbage: an 11-bit frame, an unknown type, a broken transfer
            enc = TransferEncoder(source_node_id=20)
            st = EscStatus(0, 22.2, 3.0, 300.0, 12000, 40, 1)
            for f in enc.encode(
                priority=16, data_type_id=1034, signature=st.SIGNATURE, payload=st.encode()
            ):
                peer.send(can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=True))
            peer.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
            peer.send(can.Message(arbitration_id=(16 << 24) | (999 << 8) | 20, data=b"\xc0"))
            peer.send(can.Message(arbitration_id=(16 << 24) | (1034 << 8) | 20, data=b"\x01\x00"))
            await _until(lambda: 1 in be.node.esc_status)
            await _until(lambda: be.transport.counters.frames_received >= 6)
            assert be.node.esc_status[1].message.rpm == 12000
            c = be.node.decoder.counters
            assert c.foreign == 2 and c.malformed == 1
            assert be.node_status(time.monotonic(), health=0, mode=0, sub_mode=2)
            assert be.transport.counters.send_errors == 0
        finally:
            task.cancel()
            be.close()
            peer.shutdown()

    asyncio.run(main())
    log = tmp_path / "run.log"
    lines = log.read_text().splitlines()
    assert any(line.endswith(" T") for line in lines) and any(line.endswith(" R") for line in lines)
    cmds = read_commands(log, node_id=100)
    assert len(cmds) == 3
    assert (cmds.motor_raw == [0, 4096, 8191]).all()
    assert cmds.motor_control[0] == pytest.approx([-1, 0, 1], abs=1e-3)
    assert cmds.servo_rad[2] == pytest.approx(np.linspace(-LIMIT, LIMIT, 6), abs=2e-4)
    statuses = read_statuses(log)
    assert [s.esc_index for _, _, s in statuses.esc] == [1]


def test_stop_sends_zero_thrust_three_times() -> None:
    async def main() -> list[can.Message]:
        be = _backend("t4")
        peer = can.Bus(interface="virtual", channel="t4")
        task = asyncio.create_task(be.maintain())
        await _until(lambda: be.transport.connected)
        be.stop()
        be.close()
        task.cancel()
        got = []
        while (m := peer.recv(0.2)) is not None:
            got.append(m)
        peer.shutdown()
        return got

    dec = TransferDecoder(SIGNATURES)
    trs = [t for m in asyncio.run(main()) if (t := dec.feed(m.arbitration_id, bytes(m.data), 0))]
    raws = [RawCommand.decode(t.payload).cmd for t in trs if t.data_type_id == 1030]
    arrays = [ArrayCommand.decode(t.payload) for t in trs if t.data_type_id == 1010]
    assert raws == [(0, 0, 0)] * 3
    assert all(c.command_value == 0.0 for a in arrays for c in a.commands) and len(arrays) == 3


def test_failsafe_sequence_then_silence() -> None:
    be = _backend("t2", failsafe_command_s=0.5, stop_command_s=0.1)
    assert be.failsafe_due(0.0) is None and be.failsafe(0.0) == (None, False)
    be.on_mode(Mode.FAILSAFE, 10.0)
    descent = be.failsafe_due(10.2)
    assert descent is not None and (descent.servo_rad == 0).all()
    np.testing.assert_allclose(descent.motor_thrust_n, 0.9 * 26.16)
    command, sent = be.failsafe(10.2)  # no bus open: due, but not written
    assert command is descent and not sent
    stop = be.failsafe_due(10.55)
    assert stop is not None and (stop.motor_thrust_n == 0).all() and (stop.servo_rad == 0).all()
    assert be.failsafe_due(10.61) is None
    be.on_mode(Mode.ACTIVE, 10.7)
    assert be.failsafe_due(10.2) is None


def _x500_backend(channel: str) -> tuple[CanBackend, ActuatorMap]:
    actuators = ActuatorMap.for_model(load_model(CONFIGS / "x500.toml"))
    cfg = CanConfig(interface="virtual", channel=channel, esc_indices=(0, 1, 2, 3), actuator_ids=())
    return CanBackend.for_actuators(cfg, actuators, start_s=time.monotonic()), actuators


def test_x500_four_escs_no_array_command_on_the_virtual_bus(tmp_path: Path) -> None:
    """A quadrotor: one RawCommand of 4 elements a tick and no ArrayCommand; esc.Status of the
    four ESCs in; the tick record's status, the candump log's commands, the stop sequence."""
    be, actuators = _x500_backend("q1")
    top = float(actuators.motor_max_thrust_n[0])
    trim = actuators.trim_u
    np.testing.assert_allclose(be.failsafe_command.motor_thrust_n, 0.9 * trim)
    assert be.failsafe_command.servo_rad.shape == (0,)

    async def main() -> list[can.Message]:
        be.start_recording(tmp_path, "quad")
        task = asyncio.create_task(be.maintain())
        peer = can.Bus(interface="virtual", channel="q1")
        try:
            await _until(lambda: be.transport.connected)
            _, command = actuators.command(np.array([0.0, 0.5, 1.0, 2.0]) * top)  # 2: clamped
            for _ in range(3):
                assert be.send(command, 0.0)
            enc = {i: TransferEncoder(source_node_id=20 + i) for i in range(4)}
            for i in range(4):
                st = EscStatus(0, 16.0, 1.0 + i, 300.0, 1000 * (i + 1), 30, i)
                for f in enc[i].encode(
                    priority=16, data_type_id=1034, signature=st.SIGNATURE, payload=st.encode()
                ):
                    peer.send(
                        can.Message(arbitration_id=f.can_id, data=f.data, is_extended_id=True)
                    )
            await _until(lambda: len(be.node.esc_status) == 4)
            got = []
            while (m := await asyncio.to_thread(peer.recv, 0.2)) is not None:
                got.append(m)
            be.stop()
            while (m := await asyncio.to_thread(peer.recv, 0.2)) is not None:
                got.append(m)
            return got
        finally:
            task.cancel()
            be.close()
            peer.shutdown()

    frames = asyncio.run(main())
    dec = TransferDecoder(SIGNATURES)
    trs = [t for m in frames if (t := dec.feed(m.arbitration_id, bytes(m.data), 0.0))]
    assert [t.data_type_id for t in trs] == [1030] * 6  # 3 ticks, 3 stop commands
    raws = [RawCommand.decode(t.payload).cmd for t in trs]
    assert raws == [(0, 4096, 8191, 8191)] * 3 + [(0, 0, 0, 0)] * 3
    row = np.zeros(1, dtype=TICK_DTYPE)[0]
    be.fill_status(row, time.monotonic())
    # Every motor's status in the tick log, the slots past the fourth NaN; no servo: NaN.
    assert row["esc_rpm"][:4].tolist() == [1000, 2000, 3000, 4000]
    assert np.isnan(row["esc_rpm"][4:]).all() and np.isnan(row["esc_age_s"][4:]).all()
    assert np.isnan(row["servo_position_rad"]).all() and math.isnan(row["servo_age_s"])
    cmds = read_commands(tmp_path / "quad.log", esc_indices=(0, 1, 2, 3), actuator_ids=())
    assert cmds.motor_raw.shape == (6, 4) and cmds.servo_rad.shape == (6, 0)
    assert cmds.motor_raw[0].tolist() == [0, 4096, 8191, 8191]
    assert cmds.motor_control[0] == pytest.approx([-1.0, 0.0, 1.0, 1.0], abs=1e-3)
    assert [s.esc_index for _, _, s in read_statuses(tmp_path / "quad.log").esc] == [0, 1, 2, 3]


def test_can_config_must_match_the_vehicle() -> None:
    actuators = ActuatorMap.for_model(load_model(CONFIGS / "x500.toml"))
    with pytest.raises(ConfigError, match=r"can\.esc_indices: 3 indices for the vehicle's 4"):
        CanBackend.for_actuators(CanConfig(interface="virtual"), actuators, start_s=0.0)
    cfg = CanConfig(interface="virtual", esc_indices=(0, 1, 2, 3))  # the flaps' default ids
    with pytest.raises(ConfigError, match=r"can\.actuator_ids: 6 ids for the vehicle's 0"):
        CanBackend.for_actuators(cfg, actuators, start_s=0.0)
    with pytest.raises(ConfigError, match=r"^x500\.toml: can\.esc_indices"):
        check_can_layout(CanConfig(), actuators.layout, source="x500.toml")
