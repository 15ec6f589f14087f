"""State mapping: quaternions, velocity frames, the yaw-fixed deviation, rejection, and the
autopilot clock rules (frozen, backward, jumps, reboots)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from daemon.state import (
    CLOCK_JUMP_STATES,
    REJECTION_REASONS,
    StateEstimator,
    VehicleState,
    deviation_yaw_fixed,
    state_vector,
    wrap_pi,
    yaw_fixed_frame,
)

mav = mavlink.MAVLink(None, 1, 1)
angles = st.floats(-3.1, 3.1)


def _q(roll: float, pitch: float, yaw: float) -> list[float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ]


def _odom(q: list[float], v: tuple[float, float, float], child: int = 12, **kw: float) -> object:
    return mav.odometry_encode(
        int(kw.get("t_us", 1_000_000)),
        1,
        child,
        kw.get("x", 1.0),
        kw.get("y", 2.0),
        kw.get("z", -1.5),
        q,
        *v,
        0.1,
        0.2,
        0.3,
        [math.nan] * 21,
        [math.nan] * 21,
    )


@given(angles, st.floats(-1.4, 1.4), angles)
def test_euler_roundtrip(roll: float, pitch: float, yaw: float) -> None:
    est = StateEstimator("odometry")
    s = est.update(_odom(_q(roll, pitch, yaw), (0, 0, 0)), 0.0)
    assert s is not None
    assert s.euler_rad == pytest.approx((roll, pitch, yaw), abs=1e-9)


def test_body_velocity_rotated_to_ned_and_yaw_fixed_deviation() -> None:
    est = StateEstimator("odometry")
    yaw = math.pi / 2  # facing east
    s = est.update(_odom(_q(0, 0, yaw), (1.0, 0.0, 0.0)), 5.0)  # 1 m/s forward (body)
    assert s is not None and s.velocity_ned_m_s == pytest.approx((0.0, 1.0, 0.0), abs=1e-12)
    assert s.rates_frd_rad_s == pytest.approx((0.1, 0.2, 0.3))
    x = deviation_yaw_fixed(s, (1.0, 1.0, -1.0), 3.0)
    # Position error (0, 1, -0.5) NED is straight ahead of an east-facing vehicle.
    assert x[:3] == pytest.approx((1.0, 0.0, -0.5), abs=1e-12)
    assert x[3:6] == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)
    assert x[8] == pytest.approx(wrap_pi(yaw - 3.0))
    assert est.age(5.02) == pytest.approx(0.02)


def test_ned_velocity_taken_as_is_and_yaw_wrap() -> None:
    est = StateEstimator("odometry")
    s = est.update(_odom(_q(0, 0, 3.1), (0.5, 0.0, 0.0), child=1), 0.0)
    assert s is not None and s.velocity_ned_m_s == pytest.approx((0.5, 0, 0))
    x = deviation_yaw_fixed(s, s.position_ned_m, -3.1)
    assert x[8] == pytest.approx(6.2 - 2 * math.pi)
    assert np.all(np.abs([wrap_pi(a) for a in np.linspace(-20, 20, 101)]) <= math.pi)


def test_rejections_keep_previous_state() -> None:
    est = StateEstimator("odometry")
    good = est.update(_odom(_q(0, 0, 0), (0, 0, 0)), 0.0)
    assert good is not None
    assert est.update(_odom([0.5, 0, 0, 0], (0, 0, 0)), 1.0) is None  # not a unit quaternion
    assert est.update(_odom(_q(0, 0, 0), (math.nan, 0, 0)), 1.0) is None
    assert est.update(_odom(_q(0, 0, 0), (0, 0, 0), child=8), 1.0) is None  # BODY_NED
    assert est.rejected == 3 and est.latest is good
    assert est.take_rejections() == {"bad_quaternion": 1, "nonfinite": 1, "bad_frame": 1}


def test_composite_source() -> None:
    est = StateEstimator("composite")
    assert est.update(mav.local_position_ned_encode(10, 1, 2, 3, 0, 0, 0), 0.0) is None
    est.update(mav.attitude_quaternion_encode(4_990, *_q(0, 0, 1.0), 0.1, 0.2, 0.3), 0.001)
    est.update(mav.highres_imu_encode(4_995_000, 0, 0, 0, 1, 2, 3, *[0] * 7, 0b111000), 0.002)
    s = est.update(mav.local_position_ned_encode(5_000, 1, 2, 3, 0.1, 0, 0), 0.012)
    assert s is not None and s.t_rx_s == 0.001  # the oldest part
    assert s.time_boot_us == 5_000_000
    assert s.rates_frd_rad_s == (1, 2, 3) and s.euler_rad[2] == pytest.approx(1.0)


# ===================================================================== the autopilot clock
PERIOD_US = 10_000  # 100 Hz


def _at(t_us: int, x: float = 1.0) -> object:
    """An ODOMETRY stamped ``t_us`` on the autopilot's clock."""
    return _odom(_q(0, 0, 0), (0, 0, 0), t_us=t_us, x=x)


def _flow(est: StateEstimator, t0_us: int, t0_rx_s: float, n: int) -> list[VehicleState | None]:
    """``n`` states at 100 Hz on both clocks from (t0_us, t0_rx_s)."""
    return [est.update(_at(t0_us + k * PERIOD_US), t0_rx_s + k * 0.01) for k in range(n)]


def test_a_frozen_clock_makes_no_new_state_and_the_last_one_ages() -> None:
    est = StateEstimator("odometry")
    first = est.update(_at(1_000_000), 10.0)
    assert first is not None
    for k in range(1, 6):  # the same state sent again, each on a fresh receive time
        assert est.update(_at(1_000_000, x=2.0), 10.0 + k * 0.01) is None
    assert est.latest is first
    assert est.age(10.05) == pytest.approx(0.05)  # > state_stale_s: the supervisor sees it
    assert est.rejected == 5 and est.rejected_by_reason["frozen_clock"] == 5
    assert est.clock_jumps == 0 and est.reboots == 0
    assert est.update(_at(1_060_000), 10.06) is not None  # the clock moves on: fresh again


def test_a_clock_half_a_second_back_is_stale() -> None:
    est = StateEstimator("odometry")
    good = _flow(est, 10_000_000, 100.0, 10)
    assert all(good) and est.latest is good[-1]
    # The state from 0.5 s ago, sent again and again: never fresh.
    for k in range(1, 20):
        assert est.update(_at(10_090_000 - 500_000), 100.09 + k * 0.01) is None
    assert est.latest is good[-1] and est.age(100.28) == pytest.approx(0.19)
    assert est.rejected_by_reason["backward_clock"] == 19
    # A stale state slipped into a good stream is rejected; the stream is not disturbed.
    assert est.update(_at(10_100_000), 100.10) is not None
    assert est.update(_at(9_600_000), 100.105) is None
    assert est.update(_at(10_110_000), 100.11) is not None
    assert est.rejected_by_reason["backward_clock"] == 20
    assert est.clock_jumps == 0 and est.reboots == 0


def test_a_clock_stepped_back_that_runs_on_is_a_new_base_after_k_states() -> None:
    est = StateEstimator("odometry")
    _flow(est, 10_000_000, 100.0, 10)
    got = _flow(est, 10_100_000 - 500_000, 100.10, 10)
    k = CLOCK_JUMP_STATES
    assert got[: k - 1] == [None] * (k - 1) and all(got[k - 1 :])
    assert est.clock_jumps == 1 and est.reboots == 0
    assert est.rejected_by_reason["backward_clock"] == k - 1


def test_an_hour_forward_and_back_is_two_clock_jumps_and_no_reboot() -> None:
    est = StateEstimator("odometry")
    hour_us = 3_600_000_000
    k = CLOCK_JUMP_STATES
    assert all(_flow(est, 10_000_000, 100.0, 10))
    ahead = _flow(est, 10_100_000 + hour_us, 100.10, 10)
    assert ahead[: k - 1] == [None] * (k - 1) and all(ahead[k - 1 :])
    latest = est.latest
    assert latest is not None and latest.time_boot_us == 10_190_000 + hour_us
    back = _flow(est, 10_200_000, 100.20, 10)
    assert back[: k - 1] == [None] * (k - 1) and all(back[k - 1 :])
    assert est.reboots == 0 and est.clock_jumps == 2
    assert est.rejected_by_reason["clock_jump"] == k - 1
    assert est.rejected_by_reason["backward_clock"] == k - 1
    assert est.rejected == 2 * (k - 1)


def test_a_lone_state_an_hour_ahead_costs_one_state() -> None:
    est = StateEstimator("odometry")
    _flow(est, 10_000_000, 100.0, 10)
    assert est.update(_at(10_100_000 + 3_600_000_000), 100.10) is None
    assert all(_flow(est, 10_110_000, 100.11, 10))
    assert est.rejected == 1 and est.clock_jumps == 0 and est.reboots == 0


def test_a_reboot_after_a_heartbeat_gap_is_taken_at_once() -> None:
    est = StateEstimator("odometry")
    _flow(est, 600_000_000, 100.0, 10)  # 10 min since boot
    est.heartbeat_gap()  # the role: heartbeat back after 5 s of silence
    s = est.update(_at(2_000_000), 105.0)  # the autopilot has been up 2 s
    assert s is not None and est.latest is s
    assert est.reboots == 1 and est.clock_jumps == 0 and est.rejected == 0
    assert all(_flow(est, 2_010_000, 105.01, 10))  # the new base holds
    assert est.update(_at(1_000_000), 105.2) is None  # the gap was used: back is not a reboot
    assert est.reboots == 1


def test_a_reboot_soon_after_boot_is_behind_not_back() -> None:
    """Up 5 s, then 10 s of silence and up 8 s again: the clock moved on 3 s where ours moved
    10 s (behind, not back), and that too is a reboot after a heartbeat gap."""
    est = StateEstimator("odometry")
    _flow(est, 4_900_000, 100.0, 10)
    est.heartbeat_gap()
    assert est.update(_at(8_000_000), 110.09) is not None
    assert est.reboots == 1 and est.rejected == 0


def test_a_clock_back_without_a_heartbeat_gap_is_no_reboot() -> None:
    est = StateEstimator("odometry")
    _flow(est, 600_000_000, 100.0, 10)
    assert est.update(_at(2_000_000), 105.0) is None
    assert est.reboots == 0 and est.rejected_by_reason["backward_clock"] == 1


def test_a_heartbeat_gap_without_a_reboot() -> None:
    est = StateEstimator("odometry")
    _flow(est, 600_000_000, 100.0, 10)
    # A link outage: the clock moved on as ours did; the gap is used up by that state.
    est.heartbeat_gap()
    assert est.update(_at(605_090_000), 105.09) is not None
    assert est.update(_at(2_000_000), 105.10) is None
    # A clock back after a gap, but to a boot time longer than the silence: not a reboot.
    est.heartbeat_gap()
    assert est.update(_at(600_000_000), 110.0) is None
    assert est.reboots == 0 and est.rejected_by_reason["backward_clock"] == 2


def test_reset_forgets_the_time_base() -> None:
    est = StateEstimator("odometry")
    _flow(est, 600_000_000, 100.0, 10)
    est.reset()
    assert est.latest is None
    assert est.update(_at(1_000_000), 101.0) is not None
    assert est.reboots == 0 and est.clock_jumps == 0 and est.rejected == 0


def test_bunched_states_are_all_accepted() -> None:
    est = StateEstimator("odometry")
    assert all(_flow(est, 1_000_000, 10.0, 3))
    # Five states held up 50 ms (a slow tick, a USB latency timer) and read together.
    got = [est.update(_at(1_030_000 + k * PERIOD_US), 10.07) for k in range(5)]
    assert all(got) and est.rejected == 0 and est.latest is got[-1]


def test_a_burst_of_old_states_after_a_stall_makes_no_new_base() -> None:
    """After a 0.6 s stall of the reader, one read holds the oldest states (the tty buffer
    keeps the first bytes): too old to be fresh, and no evidence of a new clock."""
    est = StateEstimator("odometry")
    _flow(est, 1_000_000, 10.0, 3)
    got = [est.update(_at(1_030_000 + k * PERIOD_US), 10.62) for k in range(10)]
    assert got == [None] * 10
    assert est.rejected_by_reason["late"] == 10 and est.clock_jumps == 0
    # The next read has the fresh ones.
    assert est.update(_at(1_620_000), 10.621) is not None


@given(
    st.lists(st.tuples(st.integers(1_000, 50_000), st.floats(0.0, 0.2)), min_size=2, max_size=200)
)
def test_transport_jitter_never_rejects(steps: list[tuple[int, float]]) -> None:
    """Any period from 1 to 50 ms and any latency from 0 to 200 ms (bunching included:
    receive times never go back) keeps every state."""
    est = StateEstimator("odometry")
    t_us, t_rx = 1_000_000, 0.0
    for period_us, latency_s in steps:
        t_us += period_us
        t_rx = max(t_rx, t_us * 1e-6 + latency_s)
        assert est.update(_at(t_us), t_rx) is not None
    assert est.rejected == 0


def _composite_state(
    est: StateEstimator, t_ms: int, t_rx_s: float, attitude_ms: int | None = None
) -> VehicleState | None:
    att_ms = t_ms if attitude_ms is None else attitude_ms
    est.update(mav.attitude_quaternion_encode(att_ms, *_q(0, 0, 0), 0, 0, 0), t_rx_s)
    return est.update(mav.local_position_ned_encode(t_ms, 1, 2, 3, 0, 0, 0), t_rx_s)


def test_composite_source_follows_the_same_clock_rules() -> None:
    est = StateEstimator("composite")
    k = CLOCK_JUMP_STATES
    assert all(_composite_state(est, 1_000 + 10 * j, 10.0 + 0.01 * j) for j in range(10))
    assert _composite_state(est, 1_090, 10.10) is None  # frozen time_boot_ms
    assert _composite_state(est, 590, 10.11) is None  # 0.5 s back
    # An hour ahead: a new base after k states, no reboot.
    ahead = [_composite_state(est, 3_601_100 + 10 * j, 10.12 + 0.01 * j) for j in range(10)]
    assert ahead[: k - 1] == [None] * (k - 1) and all(ahead[k - 1 :])
    assert est.clock_jumps == 1 and est.reboots == 0
    assert est.rejected_by_reason["frozen_clock"] == 1
    assert est.rejected_by_reason["backward_clock"] == 1
    assert est.rejected_by_reason["clock_jump"] == k - 1
    # A reboot: heartbeat gap, clock near 0, taken at once.
    est.heartbeat_gap()
    assert _composite_state(est, 1_500, 15.0) is not None
    assert est.reboots == 1


def test_a_composite_part_sent_again_unchanged_ages() -> None:
    """An attitude whose time_boot_ms stays while the position's moves on is dated back by
    the lag, so the state ages although each attitude message arrives fresh."""
    est = StateEstimator("composite")
    s = _composite_state(est, 1_000, 10.0)
    assert s is not None and s.t_rx_s == 10.0
    s = _composite_state(est, 1_100, 10.1, attitude_ms=1_000)
    assert s is not None and s.t_rx_s == pytest.approx(10.0)
    assert est.age(10.1) == pytest.approx(0.1)


def test_composite_rejections_by_reason() -> None:
    est = StateEstimator("composite")
    est.update(mav.attitude_quaternion_encode(10, 0.5, 0, 0, 0, 0, 0, 0), 0.0)
    est.update(mav.attitude_quaternion_encode(10, math.nan, 0, 0, 0, 0, 0, 0), 0.0)
    est.update(mav.attitude_quaternion_encode(10, 1, 0, 0, 0, math.inf, 0, 0), 0.0)
    est.update(mav.highres_imu_encode(10, 0, 0, 0, math.nan, 0, 0, *[0] * 7, 0b111000), 0.0)
    est.update(mav.highres_imu_encode(10, 0, 0, 0, math.nan, 0, 0, *[0] * 7, 0b000111), 0.0)
    est.update(mav.local_position_ned_encode(10, math.nan, 0, 0, 0, 0, 0), 0.0)
    assert est.take_rejections() == {"bad_quaternion": 1, "nonfinite": 4}


def test_take_rejections_counts_since_the_last_call() -> None:
    est = StateEstimator("odometry")
    assert set(est.rejected_by_reason) == set(REJECTION_REASONS)
    assert est.take_rejections() == {}
    est.update(_at(1_000_000), 10.0)
    est.update(_at(1_000_000), 10.01)  # frozen
    est.update(_odom([0.5, 0, 0, 0], (0, 0, 0)), 10.02)  # not a unit quaternion
    est.update(_odom(_q(0, 0, 0), (0, 0, 0), child=8), 10.03)  # BODY_NED
    est.update(_at(1_000_000), 10.04)  # frozen
    assert est.take_rejections() == {"frozen_clock": 2, "bad_quaternion": 1, "bad_frame": 1}
    assert est.take_rejections() == {}
    est.update(_at(500_000), 10.05)
    assert est.take_rejections() == {"backward_clock": 1}
    assert est.rejected == 5 and sum(est.rejected_by_reason.values()) == 5


@given(
    st.floats(-math.pi, math.pi),
    st.floats(-0.5, 0.5),
    st.floats(-0.5, 0.5),
    st.floats(-3.0, 3.0),
    st.floats(-10.0, 10.0),
)
def test_the_core_frame_gives_the_yaw_fixed_deviation(
    yaw: float, roll: float, pitch: float, reference_yaw: float, offset_m: float
) -> None:
    """``frame @ (x − r)`` — what the control core feeds the controller — equals the explicit
    formula :func:`deviation_yaw_fixed` (kept as its readable definition and this oracle)."""
    est = StateEstimator("odometry")
    s = est.update(_odom(_q(roll, pitch, yaw), (1.0, -0.5, 0.2)), 0.0)
    assert s is not None
    ref_pos = (offset_m, -2.0, -1.0)
    state, x, frame = np.zeros(12), np.zeros(12), np.eye(12)
    state_vector(s, state)
    yaw_fixed_frame(state, reference_yaw, x, frame)
    r = np.zeros(12)
    r[0:3], r[8] = ref_pos, reference_yaw
    np.testing.assert_allclose(
        frame @ (x - r), deviation_yaw_fixed(s, ref_pos, reference_yaw), atol=1e-9
    )


def _with_counter(t_us: int, counter: int, x: float = 1.0) -> object:
    msg = _at(t_us, x)
    msg.reset_counter = counter  # type: ignore[attr-defined]
    return msg


def test_an_estimator_reset_is_a_changed_counter_but_a_reboot_is_not() -> None:
    est = StateEstimator("odometry")
    for k in range(5):
        est.update(_with_counter(1_000_000 + k * PERIOD_US, 5), 10.0 + k * 0.01)
    assert est.resets == 0 and est.take_reset() is None
    est.update(_with_counter(1_050_000, 6, x=3.5), 10.05)  # the counter moved, x stepped 2.5 m
    reset = est.take_reset()
    assert est.resets == 1 and reset is not None and est.take_reset() is None
    assert (reset.old_counter, reset.new_counter) == (5, 6)
    assert reset.position_step_m == pytest.approx(2.5)
    # A reboot restarts the counter with the clock: a new time base, not an estimator reset.
    est.heartbeat_gap()
    assert est.update(_with_counter(2_000_000, 0), 15.0) is not None
    assert est.reboots == 1 and est.resets == 1 and est.take_reset() is None


_f32 = st.floats(-50.0, 50.0, width=32) | st.sampled_from([math.nan, math.inf, -math.inf])


@given(
    st.lists(_f32, min_size=9, max_size=9),
    st.lists(st.floats(-1.25, 1.25, width=32) | st.just(math.nan), min_size=4, max_size=4),
    st.sampled_from([1, 20, 7]),
    st.sampled_from([12, 1, 20, 3]),
    st.lists(st.integers(1_000, 30_000), min_size=1, max_size=4),
)
def test_the_hot_path_takes_an_odometry_as_the_message_path_does(
    pvw: list[float], q: list[float], frame: int, child: int, steps_us: list[int]
) -> None:
    """``update_odometry`` (the fields, unpacked from the wire: daemon.codec) against
    ``update`` (the pymavlink message): the same states, rejections and counters."""
    from daemon.codec import MavlinkCodec, unpack_odometry

    sender = mavlink.MAVLink(None, 1, 1)
    raw = MavlinkCodec(system_id=1, component_id=191, raw_ids={331})
    decoded = MavlinkCodec(system_id=1, component_id=191)
    fast, slow = StateEstimator("odometry"), StateEstimator("odometry")
    t_us, t_s = 1_000_000, 100.0
    for step in steps_us:
        t_us += step
        t_s += step * 1e-6
        msg = sender.odometry_encode(
            t_us, frame, child, *pvw[:3], q, *pvw[3:9], [math.nan] * 21, [math.nan] * 21, 3
        )
        wire = bytes(msg.pack(sender))
        sender.seq = (sender.seq + 1) % 256
        (r,) = raw.feed(wire)
        (m,) = decoded.feed(wire)
        a = fast.update_odometry(unpack_odometry(r.frame), t_s)
        b = slow.update(m, t_s)
        assert a == b
    assert fast.latest == slow.latest
    assert fast.rejected_by_reason == slow.rejected_by_reason
    assert fast.received == slow.received


@given(
    st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
        lambda q: 0.5 < math.sqrt(sum(v * v for v in q)) < 1.5
    ),
    st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    st.sampled_from([12, 1, 20]),
)
def test_the_hot_path_is_the_helpers_to_the_bit(q: list[float], v: list[float], child: int) -> None:
    """The estimator's ODOMETRY path writes rotate_body_to_ned and euler_from_quaternion out on
    shared products; its state is theirs exactly."""
    from daemon.state import euler_from_quaternion, rotate_body_to_ned

    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not abs(norm - 1.0) <= 0.1:
        return  # rejected, not a state
    est = StateEstimator("odometry")
    state = est.update_odometry((5_000, 1.0, 2.0, 3.0, *q, *v, 0.1, 0.2, 0.3, 1, child, 0), 1.0)
    assert state is not None
    unit = (q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm)
    assert state.quaternion_wxyz == unit
    assert state.euler_rad == euler_from_quaternion(*unit)
    vel = rotate_body_to_ned(unit, (v[0], v[1], v[2])) if child == 12 else tuple(v)
    assert state.velocity_ned_m_s == vel
