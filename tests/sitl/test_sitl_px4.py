"""sitl.px4 and sitl.streams: the emulated PX4 without I/O (messages in, state and replies out)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl.codec import MavlinkCodec
from sitl.config import Px4Config
from sitl.modes import FlightMode, heartbeat_base_mode
from sitl.px4 import Px4Emulator
from sitl.streams import StreamScheduler

COMPANION = MavlinkCodec(1, 191)
OFFBOARD = (176, 1.0, 6.0)


def _px4(**kw: float) -> Px4Emulator:
    return Px4Emulator(
        config=Px4Config(**kw),  # type: ignore[arg-type]
        max_thrust_n=40.0,
        max_flap_rad=math.radians(12),
        armed=True,
        mode=FlightMode.AUTO_LOITER,
        hold_position_ned_m=np.array([0.0, 0.0, -1.5]),
    )


def _send(px4: Px4Emulator, msg: mavlink2.MAVLink_message, now_s: float) -> None:
    """Through the wire format, so headers (source ids) are real."""
    for parsed in MavlinkCodec(1, 1).parse(COMPANION.pack(msg)):
        px4.handle(parsed, now_s)


def _setpoints(px4: Px4Emulator, now_s: float, g0: list[float] | None = None) -> None:
    g0 = g0 if g0 is not None else [0.3, 0.3, 0.3, 0, 0, 0, 0, 0]
    for group, controls in ((0, g0), (1, [0.0] * 8)):
        _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(0, group, 1, 1, controls),
              now_s)  # fmt: skip


def _command(px4: Px4Emulator, now_s: float, cmd: int, *params: float) -> int:
    p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
    _send(px4, mavlink2.MAVLink_command_long_message(1, 1, cmd, 0, *p), now_s)
    acks = [m for m in px4.take_replies() if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0].command == cmd
    assert (acks[0].target_system, acks[0].target_component) == (1, 191)
    return int(acks[0].result)


def test_offboard_refused_before_one_second_of_setpoints_then_accepted() -> None:
    px4 = _px4()
    assert _command(px4, 0.0, *OFFBOARD) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    t = 0.0
    while t < 0.95:  # 20 Hz stream, not yet 1 s long
        _setpoints(px4, t)
        t = round(t + 0.05, 6)
    assert _command(px4, t, *OFFBOARD) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    assert px4.mode is FlightMode.AUTO_LOITER
    _setpoints(px4, 1.0)
    assert _command(px4, 1.0, *OFFBOARD) == mavlink2.MAV_RESULT_ACCEPTED
    assert px4.mode is FlightMode.OFFBOARD and px4.offboard_engaged_s == 1.0


def test_slow_stream_does_not_count() -> None:
    px4 = _px4()
    for k in range(10):  # 1 Hz for 10 s: below 2 Hz, restarts every time
        _setpoints(px4, float(k))
    assert _command(px4, 9.0, *OFFBOARD) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED


def test_failsafe_after_offboard_loss() -> None:
    px4 = _px4(com_of_loss_t_s=1.0)
    for k in range(31):
        _setpoints(px4, k * 0.05)
    assert _command(px4, 1.5, *OFFBOARD) == mavlink2.MAV_RESULT_ACCEPTED
    px4.update(2.4, landed=False)  # last setpoint at 1.5 s: 0.9 s of silence
    assert px4.mode is FlightMode.OFFBOARD and not px4.failsafe
    px4.update(2.51, landed=False)
    assert px4.mode is FlightMode.AUTO_LAND and px4.failsafe
    assert px4.system_status == mavlink2.MAV_STATE_CRITICAL
    texts = [m.text for m in px4.take_replies() if m.get_type() == "STATUSTEXT"]
    assert any("no offboard" in t for t in texts)
    px4.update(3.0, landed=True)
    px4.update(5.01, landed=True)  # COM_DISARM_LAND = 2 s
    assert not px4.armed


def test_nan_controls_dropped_whole_out_of_range_clamped() -> None:
    px4 = _px4()
    _setpoints(px4, 0.0, g0=[0.0, 0.0, 0.0, 0, 0, 0, 0, 0])
    _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(
        0, 0, 1, 1, [1.0, math.nan, 1.0, 0, 0, 0, 0, 0]), 0.01)  # fmt: skip
    assert px4.stats.setpoints_nonfinite == 1
    np.testing.assert_allclose(px4.offboard_actuators()[0], 20.0)  # the NaN message had no effect
    _setpoints(px4, 0.02, g0=[5.0, -7.0, 0.5, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(px4.offboard_actuators()[0], [40.0, 0.0, 30.0])
    _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(0, 3, 1, 1, [0.0] * 8), 0.03)
    assert px4.stats.setpoints_bad_group == 1
    _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(0, 0, 7, 1, [0.0] * 8), 0.03)
    assert px4.stats.ignored_messages == 1  # addressed to another system


def test_complete_setpoint_needs_both_groups() -> None:
    px4 = _px4()
    _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(0, 0, 1, 1, [0.0] * 8), 0.0)
    assert not px4.complete_setpoint()
    _send(px4, mavlink2.MAVLink_set_actuator_control_target_message(0, 1, 1, 1, [0.0] * 8), 0.0)
    assert px4.complete_setpoint()
    px4.clear_step()
    assert not px4.complete_setpoint()


def test_arm_disarm_rules() -> None:
    px4 = _px4()
    assert _command(px4, 0.0, 400, 0.0) == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED  # in the air
    assert px4.armed
    assert _command(px4, 0.0, 400, 0.0, 21196.0) == mavlink2.MAV_RESULT_ACCEPTED  # forced
    assert not px4.armed
    assert _command(px4, 0.1, 400, 1.0) == mavlink2.MAV_RESULT_ACCEPTED
    assert px4.armed


def test_other_commands() -> None:
    px4 = _px4()
    assert _command(px4, 0.0, 511, 331.0, 10_000.0) == mavlink2.MAV_RESULT_ACCEPTED
    assert px4.streams.interval_s("ODOMETRY") == pytest.approx(0.01)
    # PX4's set_message_interval fails for a message it does not have: MAV_RESULT_FAILED
    assert _command(px4, 0.0, 511, 12345.0, 10_000.0) == mavlink2.MAV_RESULT_FAILED
    assert _command(px4, 0.0, 511, 0.0, 10_000.0) == mavlink2.MAV_RESULT_FAILED  # HEARTBEAT
    assert _command(px4, 0.0, 512, 0.0) == mavlink2.MAV_RESULT_ACCEPTED
    assert px4.take_requested() == ["HEARTBEAT"]
    assert _command(px4, 0.0, 246, 1.0) == mavlink2.MAV_RESULT_UNSUPPORTED
    assert _command(px4, 0.0, 176, 1.0, 4.0, 6.0) == mavlink2.MAV_RESULT_ACCEPTED
    assert px4.mode is FlightMode.AUTO_LAND
    assert _command(px4, 0.0, 176, 1.0, 1.0) == mavlink2.MAV_RESULT_DENIED  # MANUAL: not flown


def test_timesync_answered() -> None:
    px4 = _px4()
    _send(px4, mavlink2.MAVLink_timesync_message(0, 123456789), 2.5)
    (reply,) = px4.take_replies()
    assert (reply.tc1, reply.ts1) == (2_500_000_000, 123456789)


def test_heartbeat_custom_mode_bits() -> None:
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16
    assert FlightMode.AUTO_LOITER.custom_mode == (4 << 16) | (3 << 24)
    assert FlightMode.AUTO_LAND.custom_mode == (4 << 16) | (6 << 24)
    assert FlightMode.AUTO_TAKEOFF.custom_mode == (4 << 16) | (2 << 24)
    assert FlightMode.AUTO_RTL.custom_mode == (4 << 16) | (5 << 24)
    assert FlightMode.POSCTL.custom_mode == 3 << 16
    assert FlightMode.from_main_sub(4, 4) is None  # AUTO_MISSION: not flown
    assert FlightMode.from_main_sub(6, 17) is FlightMode.OFFBOARD  # sub mode only counts in AUTO
    posctl = heartbeat_base_mode(FlightMode.POSCTL, armed=True)
    assert posctl & mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    assert posctl & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    assert not posctl & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
    assert (
        heartbeat_base_mode(FlightMode.OFFBOARD, armed=False) & mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
    )


def test_stream_scheduler_rates() -> None:
    streams = StreamScheduler({"ODOMETRY": 30.0, "ATTITUDE": 100.0, "HEARTBEAT": 1.0})
    counts: dict[str, int] = {}
    for step in range(1000):  # 2 s at 500 Hz
        for name in streams.due(step * 0.002):
            counts[name] = counts.get(name, 0) + 1
    assert counts == {"ODOMETRY": 60, "ATTITUDE": 200, "HEARTBEAT": 2}
    assert streams.set_interval(331, -1, 2.0)
    assert all(n != "ODOMETRY" for k in range(100) for n in streams.due(2.0 + k * 0.002))
