"""The actuator map and its final clamp for every kind of vehicle: the Flying Platform (3 fans,
6 flaps), the x500 quadrotor and a hexarotor (rotors only), and the controls they encode to."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from configs import files
from configs.vehicle import load_model
from daemon.actuators import ActuatorCommand, ActuatorMap
from daemon.ticklog import TICK_DTYPE
from mpc.models.actuator_controls import ActuatorLayout, encode_controls
from mpc.models.flying_platform import FlyingPlatform

CONFIGS = files.vehicle_config_path().parent
X500: Any = load_model(CONFIGS / "x500.toml")
HEXA: Any = load_model(CONFIGS / "hexa_x.toml")
FP = FlyingPlatform()


def test_x500_map_is_the_rotor_thrusts() -> None:
    m = ActuatorMap.for_model(X500)
    low, high = X500.thrust_limits_n()
    assert (m.n_inputs, m.n_motors, m.n_servos) == (4, 4, 0)
    np.testing.assert_array_equal(m.lower, low)
    np.testing.assert_array_equal(m.upper, high)
    np.testing.assert_array_equal(m.trim_u, X500.trim_input())
    np.testing.assert_array_equal(m.trim_command.motor_thrust_n, X500.trim_input())
    assert m.trim_command.servo_rad.shape == (0,)
    u = np.array([1.0, 2.0, 3.0, 4.0])
    applied, command = m.command(u)
    np.testing.assert_array_equal(applied, u)
    np.testing.assert_array_equal(command.motor_thrust_n, u)
    assert command.servo_rad.shape == (0,)
    assert (m.nonfinite_inputs, m.clamped_controls) == (0, 0)
    np.testing.assert_allclose(m.to_input(command), u)
    assert m.max_thrust_n == pytest.approx(float(high.max())) and m.max_flap_rad == 0.0


def test_x500_clamp_per_rotor() -> None:
    m = ActuatorMap.for_model(X500)
    low, high = X500.thrust_limits_n()
    trim = X500.trim_input()
    # A NaN input: the whole input is the trim (one non-finite input, nothing clamped).
    applied, command = m.command(np.array([1.0, math.nan, 3.0, 4.0]))
    np.testing.assert_array_equal(applied, trim)
    np.testing.assert_array_equal(command.motor_thrust_n, trim)
    assert (m.nonfinite_inputs, m.clamped_controls) == (1, 0)
    # Out of limits, per rotor: each clipped into its own [min, max], each counted.
    _, command = m.command(np.array([-1.0, 2.0, high[2] + 5.0, np.inf]))
    assert m.nonfinite_inputs == 2  # inf is not finite either: the trim
    np.testing.assert_array_equal(command.motor_thrust_n, trim)
    _, command = m.command(np.array([-1.0, 2.0, high[2] + 5.0, 4.0]))
    np.testing.assert_array_equal(command.motor_thrust_n, [low[0], 2.0, high[2], 4.0])
    assert m.clamped_controls == 2
    # A wrong number of inputs is treated as a non-finite one.
    applied, command = m.command(np.zeros(9))
    np.testing.assert_array_equal(applied, trim)
    assert m.nonfinite_inputs == 3


def test_a_broken_map_sends_the_trim_and_nan_actuators_take_the_trims_value() -> None:
    layout = ActuatorLayout([10.0] * 4)
    outputs: list[tuple[Any, Any]] = []

    def to_actuators(u: Any) -> tuple[Any, Any]:
        return outputs.pop() if outputs else (u, ())

    m = ActuatorMap(layout=layout, to_actuators=to_actuators, trim_u=np.full(4, 2.0))
    outputs.append((np.array([1.0, math.nan, 20.0, -3.0]), ()))  # a map that goes wrong
    _, command = m.command(np.ones(4))
    np.testing.assert_array_equal(command.motor_thrust_n, [1.0, 2.0, 10.0, 0.0])
    assert m.clamped_controls == 3
    outputs.append((np.ones(3), ()))  # the wrong number of motors
    _, command = m.command(np.ones(4))
    assert command is m.trim_command


def test_x500_controls_rotors_in_group_0() -> None:
    m = ActuatorMap.for_model(X500)
    high = X500.thrust_limits_n()[1]
    u = np.array([0.0, 0.25, 0.5, 1.0]) * high
    _, command = m.command(u)
    controls = m.controls(command)
    assert controls.shape == (16,)
    np.testing.assert_allclose(controls[:4], [-1.0, -0.5, 0.0, 1.0], atol=1e-12)
    assert (controls[4:8] == 0).all() and (controls[8:] == 0).all()  # group 1: all 0
    assert m.controls(command) is controls  # encoded once per command
    back = m.decode(controls)
    np.testing.assert_allclose(back.motor_thrust_n, u, atol=1e-12)
    assert back.servo_rad.shape == (0,)


def test_hexa_map_six_rotors_in_group_0() -> None:
    m = ActuatorMap.for_model(HEXA)
    assert (m.n_inputs, m.n_motors, m.n_servos) == (6, 6, 0)
    trim = HEXA.trim_input()
    high = HEXA.thrust_limits_n()[1]
    u = trim.copy()
    u[0], u[5] = math.inf, -1.0  # inf: the trim for everything
    _, command = m.command(u)
    np.testing.assert_array_equal(command.motor_thrust_n, trim)
    u = trim.copy()
    u[0], u[5] = 2 * high[0], -1.0
    _, command = m.command(u)
    assert command.motor_thrust_n[0] == high[0] and command.motor_thrust_n[5] == 0.0
    assert m.clamped_controls == 2
    controls = m.controls(command)
    np.testing.assert_allclose(controls[:6], 2 * command.motor_thrust_n / high - 1, atol=1e-12)
    assert controls[0] == 1.0 and controls[5] == -1.0
    assert (controls[6:] == 0).all()


def test_flying_platform_map_is_the_old_one() -> None:
    """3 fans and the 6 flaps flattened (fan 1 a, fan 1 b, fan 2 a, …); the controls are
    ``encode_controls``'s bit for bit."""
    m = ActuatorMap.for_model(FP)
    p = FP.params
    assert (m.n_inputs, m.n_motors, m.n_servos) == (9, 3, 6)
    assert m.max_thrust_n == p.max_fan_thrust_n and m.max_flap_rad == p.flap_limit_rad
    rng = np.random.default_rng(5)
    for _ in range(200):
        u = FP.trim_input() + rng.normal(0.0, [4.0, 4.0, 15.0] * 3)
        _, command = m.command(u)
        fan, flap = FP.thrust_to_actuators(u)
        fan = np.clip(fan, 0.0, p.max_fan_thrust_n)
        flap = np.clip(flap, -p.flap_limit_rad, p.flap_limit_rad)
        np.testing.assert_array_equal(command.motor_thrust_n, fan)
        np.testing.assert_array_equal(command.servo_rad, flap.reshape(-1))
        g0, g1 = encode_controls(
            fan, flap, max_thrust_n=p.max_fan_thrust_n, max_flap_rad=p.flap_limit_rad
        )
        np.testing.assert_array_equal(m.controls(command), np.concatenate([g0, g1]))
        inside = (fan > 0).all() and (fan < p.max_fan_thrust_n).all()
        if inside and (np.abs(flap) < p.flap_limit_rad).all():
            np.testing.assert_allclose(m.to_input(command), u, atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(
    u=st.lists(
        st.floats(-20.0, 30.0) | st.sampled_from([math.nan, math.inf, -math.inf]),
        min_size=4,
        max_size=4,
    )
)
def test_nothing_nonfinite_or_out_of_limits_reaches_an_x500_rotor(u: list[float]) -> None:
    m = ActuatorMap.for_model(X500)
    _, command = m.command(np.array(u))
    t = command.motor_thrust_n
    assert np.isfinite(t).all() and (t >= m.lower).all() and (t <= m.upper).all()
    c = m.controls(command)
    assert np.isfinite(c).all() and (np.abs(c) <= 1).all() and (c[4:] == 0).all()


def test_a_multirotor_input_fills_the_tick_logs_u_first() -> None:
    """The tick log's ``u`` is 9 wide: a multirotor's N inputs first, the rest NaN (how the
    control core records ``u_applied``)."""
    m = ActuatorMap.for_model(X500)
    applied, _ = m.command(X500.trim_input())
    row = np.zeros(1, dtype=TICK_DTYPE)[0]
    row["u"] = math.nan
    row["u"][: applied.size] = applied
    np.testing.assert_array_equal(row["u"][:4], X500.trim_input())
    assert np.isnan(row["u"][4:]).all()


def test_limits_and_trim_are_checked() -> None:
    layout = ActuatorLayout([10.0] * 2, [0.2])
    ok = {"layout": layout, "to_actuators": lambda u: (u[:2], u[2:]), "trim_u": np.ones(3)}
    assert ActuatorMap(**ok).n_servos == 1  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="3 values"):
        ActuatorMap(**ok, lower=np.zeros(2))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lower < upper"):
        ActuatorMap(**ok, lower=np.zeros(3), upper=np.zeros(3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="2 motor thrusts and 1 servo"):
        ActuatorMap(layout=layout, to_actuators=lambda u: (u, ()), trim_u=np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        ActuatorMap(**{**ok, "trim_u": np.array([1.0, math.nan, 0.0])})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="no inverse"):
        ActuatorMap(**ok).to_input(ActuatorCommand(np.ones(2), np.zeros(1)))  # type: ignore[arg-type]


def _general(m: ActuatorMap) -> ActuatorMap:
    """The same map on the general (numpy) path: its callable, limits and trim."""
    return ActuatorMap(
        layout=m.layout, to_actuators=m._to_actuators, trim_u=m.trim_u, lower=m.lower,
        upper=m.upper,
    )  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(
    model=st.sampled_from([FP, X500, HEXA]),
    scale=st.sampled_from([0.1, 1.0, 4.0, 1e3]),
    noise=st.lists(st.floats(-3.0, 3.0), min_size=9, max_size=9),
    bad=st.sampled_from([None, math.nan, math.inf, -math.inf, 1e300]),
    widen=st.booleans(),
)
def test_the_scalar_path_is_the_numpy_path_bit_for_bit(
    model: Any, scale: float, noise: list[float], bad: float | None, widen: bool
) -> None:
    """The tick's scalar map, clamp and controls (for_model's maps, issue 15) give what the
    general numpy path gives, to the bit: commands, controls, the input applied and the
    counters, inside and outside the limits, with non-finite inputs, and with limits wider
    than the controls' range (the controls' clip then matters)."""
    fast = ActuatorMap.for_model(model)
    if widen:
        kind = {"flap_ratios": fast._flap_ratios} if fast.n_servos else {"identity": True}
        fast = ActuatorMap(
            layout=fast.layout, to_actuators=fast._to_actuators, trim_u=fast.trim_u,
            lower=fast.lower - 1.0, upper=fast.upper * 1.5, **kind,
        )  # fmt: skip
    slow = _general(fast)
    n = fast.n_inputs
    u = fast.trim_u + scale * np.array(noise[:n])
    if bad is not None:
        u[len(noise) % n] = bad
    with np.errstate(over="ignore"):
        u_fast, c_fast = fast.command(u.copy())
        u_slow, c_slow = slow.command(u.copy())
    np.testing.assert_array_equal(u_fast, u_slow)
    np.testing.assert_array_equal(c_fast.motor_thrust_n, c_slow.motor_thrust_n)
    np.testing.assert_array_equal(c_fast.servo_rad, c_slow.servo_rad)
    np.testing.assert_array_equal(fast.controls(c_fast), slow.controls(c_slow))
    assert fast.controls_list(c_fast) == slow.controls(c_slow).tolist()
    assert (fast.nonfinite_inputs, fast.clamped_controls) == (
        slow.nonfinite_inputs,
        slow.clamped_controls,
    )


def test_controls_of_another_command_are_encoded_and_the_tick_s_list_is_its_own() -> None:
    m = ActuatorMap.for_model(FP)
    _, tick = m.command(FP.trim_input())
    listed = m.controls_list(tick)
    assert m.controls_list(tick) is listed  # the tick's: a lookup
    other = ActuatorCommand(np.full(3, 10.0), np.zeros(6))
    np.testing.assert_allclose(m.controls(other)[:3], -0.5)
    assert m.controls_list(tick) == m.controls(tick).tolist()  # encoded again, not stale
