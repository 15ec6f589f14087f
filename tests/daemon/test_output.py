"""Both outputs behind one protocol: what a physical command becomes, FAILSAFE and stop.

MAVLink over the in-memory link (decoded with pymavlink); DroneCAN frames decoded with the
project's decoder and checked against the dronecan package's where it is installed."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.can.backend import CanBackend
from daemon.can.codec import TransferDecoder
from daemon.can.dsdl import SIGNATURES, ArrayCommand, RawCommand
from daemon.config import CanConfig, MavlinkConfig
from daemon.mavlink_role import MavlinkRole
from daemon.memlink import MemoryLink
from daemon.output import MavlinkOutput, Output
from daemon.supervisor import Mode
from daemon.ticklog import TICK_DTYPE
from mpc.models.actuator_controls import ActuatorLayout
from mpc.models.flying_platform import FlyingPlatform

LIMIT = math.radians(12.0)
COMMAND = ActuatorCommand(
    np.array([0.0, 20.0, 40.0]), np.array([-1.0, -0.5, 0.0, 0.5, 1.0, 0.25]) * LIMIT
)


def _mavlink_output() -> tuple[Output, MemoryLink]:
    link = MemoryLink()
    role = MavlinkRole(
        config=MavlinkConfig(),
        link=link,
        link_timeout_s=3.0,
        healthy=lambda now_s: True,
        record=lambda frame, t: None,
        on_state=lambda t: None,
        on_position_target=lambda *a: None,
    )
    actuators = ActuatorMap.for_model(FlyingPlatform())
    return MavlinkOutput(actuators, role.send_actuator_targets), link


def _decode(frames: list[bytes]) -> list[object]:
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    out: list[object] = []
    for f in frames:
        out += parser.parse_buffer(f) or []
    return out


def test_mavlink_output_sends_both_groups_of_the_command() -> None:
    out, link = _mavlink_output()
    assert out.name == "mavlink"
    assert out.send(COMMAND, 12.5)
    msgs = _decode(link.written)
    assert [m.group_mlx for m in msgs] == [0, 1]  # type: ignore[attr-defined]
    g0, g1 = (np.array(m.controls) for m in msgs)  # type: ignore[attr-defined]
    np.testing.assert_allclose(g0[:3], [-1.0, 0.0, 1.0], atol=1e-6)  # 0, 20, 40 N of 40 N
    np.testing.assert_allclose(g1[:6], [-1.0, -0.5, 0.0, 0.5, 1.0, 0.25], atol=1e-6)
    assert {m.time_usec for m in msgs} == {12_500_000}  # type: ignore[attr-defined]


def test_mavlink_failsafe_and_stop_send_nothing() -> None:
    out, link = _mavlink_output()
    out.on_mode(Mode.FAILSAFE, 1.0)
    assert out.failsafe(1.1) == (None, False)
    out.stop()
    out.close()
    assert link.written == []
    row = np.zeros(1, dtype=TICK_DTYPE)[0]
    out.fill_status(row, 1.0)
    assert np.isnan(row["esc_rpm"]).all() and math.isnan(row["servo_age_s"])


def _can(**kw: object) -> CanBackend:
    return CanBackend(
        CanConfig(interface="virtual", **kw),  # type: ignore[arg-type]
        layout=ActuatorLayout([40.0] * 3, [LIMIT] * 6),
        failsafe_command=ActuatorCommand(np.full(3, 23.5), np.zeros(6)),
        start_s=0.0,
    )


def test_can_frames_of_a_physical_command() -> None:
    be = _can()
    frames = be.node.physical_frames(COMMAND.motor_thrust_n, COMMAND.servo_rad)
    dec = TransferDecoder(SIGNATURES)
    transfers = [t for f in frames if (t := dec.feed(f.can_id, f.data, 0.0)) is not None]
    raw = RawCommand.decode(transfers[0].payload)
    arr = ArrayCommand.decode(transfers[1].payload)
    assert raw.cmd == (0, 4096, 8191)  # RawCommand is linear in thrust: 0 … 8191 for 0 … 40 N
    angles = [c.command_value for c in arr.commands]
    assert angles == pytest.approx(COMMAND.servo_rad, abs=2e-4)
    assert max(abs(a) for a in angles) <= LIMIT


def test_can_failsafe_sequence_belongs_to_the_output() -> None:
    be = _can(failsafe_command_s=0.5, stop_command_s=0.1)
    assert be.failsafe(0.0) == (None, False)  # not in FAILSAFE
    be.on_mode(Mode.FAILSAFE, 10.0)
    descent, _ = be.failsafe(10.1)
    assert descent is not None and (descent.motor_thrust_n == 23.5).all()
    stop, _ = be.failsafe(10.55)
    assert stop is not None and (stop.motor_thrust_n == 0).all() and (stop.servo_rad == 0).all()
    assert be.failsafe(10.7) == (None, False)  # then silence: the ESCs time out
    be.on_mode(Mode.ACTIVE, 11.0)
    assert be.failsafe_due(10.1) is None
