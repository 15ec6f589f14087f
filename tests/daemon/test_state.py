"""State mapping: quaternions, velocity frames, the yaw-fixed deviation, rejection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from daemon.state import (
    StateEstimator,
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


def test_composite_source_and_reboot() -> None:
    est = StateEstimator("composite")
    assert est.update(mav.local_position_ned_encode(10, 1, 2, 3, 0, 0, 0), 0.0) is None
    est.update(mav.attitude_quaternion_encode(10, *_q(0, 0, 1.0), 0.1, 0.2, 0.3), 0.001)
    est.update(mav.highres_imu_encode(10, 0, 0, 0, 1, 2, 3, 0, 0, 0, 0, 0, 0, 0, 0b111000), 0.002)
    s = est.update(mav.local_position_ned_encode(5_000, 1, 2, 3, 0.1, 0, 0), 0.003)
    assert s is not None and s.t_rx_s == 0.001  # the oldest part
    assert s.rates_frd_rad_s == (1, 2, 3) and s.euler_rad[2] == pytest.approx(1.0)
    est.update(mav.local_position_ned_encode(100, 1, 2, 3, 0.1, 0, 0), 0.004)
    assert est.reboots == 1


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
