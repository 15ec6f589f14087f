"""Tests of the Flying Platform model: physics, linearisation, cost, limits, actuator map."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

import mpc
from configs.files import vehicle_config_path
from configs.schema import describe
from configs.vehicle import load_vehicle, load_vehicle_params
from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams

DEFAULT_CONFIG = vehicle_config_path()

MODEL = FlyingPlatform()
T_Z = MODEL.hover_thrust_n


def rz(yaw_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def numeric_jacobian(
    model: FlyingPlatform, x0: NDArray[np.float64], u0: NDArray[np.float64], step: float = 1e-6
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    A = np.zeros((12, 12))
    B = np.zeros((12, 9))
    for k in range(12):
        dx = np.zeros(12)
        dx[k] = step
        A[:, k] = (model.dynamics(x0 + dx, u0) - model.dynamics(x0 - dx, u0)) / (2 * step)
    for k in range(9):
        du = np.zeros(9)
        du[k] = step
        B[:, k] = (model.dynamics(x0, u0 + du) - model.dynamics(x0, u0 - du)) / (2 * step)
    return A, B


# ----------------------------------------------------------------------------- trim, Jacobian
def test_trim_is_equilibrium() -> None:
    trim = MODEL.trim_input()
    assert trim.shape == (9,)
    np.testing.assert_allclose(trim, np.tile([0.0, 0.0, 8.0 * 9.81 / 3.0], 3))
    np.testing.assert_allclose(MODEL.dynamics(np.zeros(12), trim), 0.0, atol=1e-12)


def test_trim_is_equilibrium_at_any_position_and_heading() -> None:
    x = np.zeros(12)
    x[0:3] = (3.0, -2.0, -1.5)
    x[8] = 2.3
    np.testing.assert_allclose(MODEL.dynamics(x, MODEL.trim_input()), 0.0, atol=1e-12)


def test_linearize_matches_central_differences_at_hover() -> None:
    A, B = MODEL.linearize()
    assert A.shape == (12, 12) and B.shape == (12, 9)
    A_num, B_num = numeric_jacobian(MODEL, np.zeros(12), MODEL.trim_input())
    np.testing.assert_allclose(A, A_num, atol=1e-6)
    np.testing.assert_allclose(B, B_num, atol=1e-6)
    # Not trivially zero: the couplings that matter are there.
    assert A[3, 7] == pytest.approx(-9.81) and A[4, 6] == pytest.approx(9.81)
    assert abs(A[10, 3]) > 1.0 and abs(A[9, 4]) > 1.0  # crosswind -> pitch, roll


@pytest.mark.parametrize("yaw_rad", [0.7, -2.4, math.pi])
def test_linearisation_in_heading_frame_is_yaw_independent(yaw_rad: float) -> None:
    """At hover with heading ψ, with position and velocity in the heading frame, A and B
    are the same as at ψ = 0."""
    A, B = MODEL.linearize()
    x0 = np.zeros(12)
    x0[8] = yaw_rad
    A_world, B_world = numeric_jacobian(MODEL, x0, MODEL.trim_input())
    # Heading-frame coordinates: x_h = T x with T = diag(Rzᵀ, Rzᵀ, I, I).
    T = np.eye(12)
    T[0:3, 0:3] = rz(yaw_rad).T
    T[3:6, 3:6] = rz(yaw_rad).T
    np.testing.assert_allclose(T @ A_world @ T.T, A, atol=1e-6)
    np.testing.assert_allclose(T @ B_world, B, atol=1e-6)


def test_linearisation_predicts_small_deviation_at_nonzero_yaw() -> None:
    """A perturbation given in the heading frame, rotated into NED, evolves as A predicts."""
    rng = np.random.default_rng(3)
    A, B = MODEL.linearize()
    yaw = 1.1
    dx_h = 1e-6 * rng.standard_normal(12)
    du = 1e-6 * rng.standard_normal(9)
    x = np.zeros(12)
    x[0:3] = rz(yaw) @ dx_h[0:3]
    x[3:6] = rz(yaw) @ dx_h[3:6]
    x[6:9] = dx_h[6:9] + np.array([0.0, 0.0, yaw])
    x[9:12] = dx_h[9:12]
    xdot = MODEL.dynamics(x, MODEL.trim_input() + du)
    xdot_h = xdot.copy()
    xdot_h[0:3] = rz(yaw).T @ xdot[0:3]
    xdot_h[3:6] = rz(yaw).T @ xdot[3:6]
    # First-order terms are ~1e-5, the neglected second-order ones ~1e-11.
    np.testing.assert_allclose(xdot_h, A @ dx_h + B @ du, rtol=0, atol=1e-10)


# ----------------------------------------------------------------------------- stability
def test_unstable_pole_near_5_rad_s_and_controllable() -> None:
    A, B = MODEL.linearize()
    eig = np.linalg.eigvals(A)
    assert 3.0 <= eig.real.max() <= 7.0
    unstable = eig[eig.real > 1e-9]
    # One unstable pair: roll and pitch, coupled by the rotors' gyroscopic moment.
    assert len(unstable) == 2
    n = A.shape[0]
    blocks = [B]
    for _ in range(n - 1):
        blocks.append(A @ blocks[-1])
    assert np.linalg.matrix_rank(np.hstack(blocks)) == n


def test_without_rotor_gyroscope_the_unstable_poles_are_real() -> None:
    params = dataclasses.replace(MODEL.params, rotor_angular_momentum_hover_n_m_s=0.0)
    eig = np.linalg.eigvals(FlyingPlatform(params).linearize()[0])
    unstable = eig[eig.real > 1e-9]
    assert len(unstable) == 2
    np.testing.assert_allclose(unstable.imag, 0.0, atol=1e-6)
    assert np.all((unstable.real > 4.5) & (unstable.real < 5.5))


def test_momentum_drag_alone_at_the_lip_cannot_give_5_rad_s() -> None:
    """The argument of docs/model.md: drag at the lip above the CoM gives an oscillatory
    instability far slower than the paper's pole, whatever its coefficient."""
    for mdot in (0.55, 5.0, 50.0):
        params = dataclasses.replace(
            MODEL.params,
            crosswind_moment_hover_n_m_per_m_s=0.0,
            rotor_angular_momentum_hover_n_m_s=0.0,
            duct_mass_flow_hover_kg_s=mdot,
        )
        eig = np.linalg.eigvals(FlyingPlatform(params).linearize()[0])
        k_g = math.sqrt(params.inertia_kg_m2[1] / params.mass_kg)
        assert eig.real.max() <= math.sqrt(9.81 / (32.0 * k_g)) + 1e-9 < 3.0


# ----------------------------------------------------------------------------- cost
def paper_input_cost(du: NDArray[np.float64]) -> float:
    t = du.reshape(3, 3)
    d3 = t[:, 2]  # T_i3 - T_z
    total = 0.1 * (d3.sum() / 3.0) ** 2
    differential = 0.1 * sum(
        ((d3[i] - d3[j]) / 2.0) ** 2 for i in range(3) for j in range(3) if i != j
    )
    horizontal = 0.01 * sum(2.0 * t[i, 0] ** 2 + t[i, 1] ** 2 for i in range(3))
    return float(total + differential + horizontal)


def test_cost_matrices_as_eqs_24_to_26() -> None:
    Q, R = MODEL.cost_matrices()
    np.testing.assert_array_equal(Q, np.diag([50.0, 50, 10, 10, 10, 10, 40, 40, 10, 10, 10, 5]))
    assert R.shape == (9, 9)
    for M in (Q, R):
        np.testing.assert_array_equal(M, M.T)
        assert np.linalg.eigvalsh(M).min() > 0.0
    rng = np.random.default_rng(7)
    for _ in range(200):
        du = rng.normal(scale=5.0, size=9)
        assert du @ R @ du == pytest.approx(paper_input_cost(du), rel=1e-12)
    # Common-mode thrust is charged 0.1 (mean)², i.e. 0.1 / 3 per fan per N².
    common = np.tile([0.0, 0.0, 1.0], 3)
    assert common @ R @ common == pytest.approx(0.1)


# ----------------------------------------------------------------------------- limits
def test_input_constraints_are_eqs_21_to_23_in_deviations() -> None:
    C, lower, upper = MODEL.input_constraints()
    assert C.shape == (9, 21) and lower.shape == (9,) and upper.shape == (9,)
    np.testing.assert_array_equal(C[:, :12], 0.0)
    np.testing.assert_array_equal(C[:, 12:], np.eye(9))
    assert np.all(lower <= 0.0) and np.all(upper >= 0.0)
    p = MODEL.params
    side1 = math.tan(p.flap_limit_rad / p.flap_ratio_c1) * T_Z
    side2 = math.tan(p.flap_limit_rad / p.flap_ratio_c2) * T_Z
    for i in range(3):
        assert (lower[3 * i], upper[3 * i]) == pytest.approx((-side1, side1))
        assert (lower[3 * i + 1], upper[3 * i + 1]) == pytest.approx((-side2, side2))
        assert (lower[3 * i + 2], upper[3 * i + 2]) == pytest.approx((-T_Z, 40.0 - T_Z))
    # Absolute thrust limits (21): [0, T_max].
    trim = MODEL.trim_input()
    assert (trim + lower)[2::3] == pytest.approx([0.0] * 3)
    assert (trim + upper)[2::3] == pytest.approx([40.0] * 3)
    assert p.flap_limit_rad == pytest.approx(math.radians(12.0))


def test_horizontal_limits_are_the_flap_limit_at_hover_thrust() -> None:
    """At T_i3 = T_z, the bound of (22)–(23) is exactly full flap deflection."""
    _, _, upper = MODEL.input_constraints()
    u = MODEL.trim_input()
    u[0] = upper[0]
    u[1] = upper[1]
    _, flap = MODEL.thrust_to_actuators(u)
    np.testing.assert_allclose(flap[0], [MODEL.params.flap_limit_rad] * 2, rtol=1e-12)


# ----------------------------------------------------------------------------- actuators
flap = st.floats(-math.radians(12.0), math.radians(12.0))
fan = st.floats(0.05, 40.0)


@settings(max_examples=200, deadline=None)
@given(st.lists(fan, min_size=3, max_size=3), st.lists(flap, min_size=6, max_size=6))
def test_actuators_to_thrust_round_trip(fans: list[float], flaps: list[float]) -> None:
    fan_n = np.array(fans)
    flap_rad = np.array(flaps).reshape(3, 2)
    u = MODEL.actuators_to_thrust(fan_n, flap_rad)
    assert u.shape == (9,)
    assert np.all(u[2::3] > 0.0)
    fan_back, flap_back = MODEL.thrust_to_actuators(u)
    np.testing.assert_allclose(fan_back, fan_n, rtol=1e-12)
    np.testing.assert_allclose(flap_back, flap_rad, atol=1e-12)
    # thrust angle = flap angle / c
    t = u.reshape(3, 3)
    p = MODEL.params
    np.testing.assert_allclose(
        np.arctan2(t[:, 0], t[:, 2]) * p.flap_ratio_c1, flap_rad[:, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        np.arctan2(t[:, 1], t[:, 2]) * p.flap_ratio_c2, flap_rad[:, 1], atol=1e-12
    )


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
    st.lists(st.floats(0.1, 40.0), min_size=3, max_size=3),
)
def test_thrust_to_actuators_round_trip(horizontal: list[float], vertical: list[float]) -> None:
    u = np.empty(9)
    u[0::3] = horizontal[0::2]
    u[1::3] = horizontal[1::2]
    u[2::3] = vertical
    fan_n, flap_rad = MODEL.thrust_to_actuators(u)
    assert fan_n.shape == (3,) and flap_rad.shape == (3, 2)
    np.testing.assert_allclose(fan_n, np.linalg.norm(u.reshape(3, 3), axis=1))
    np.testing.assert_allclose(MODEL.actuators_to_thrust(fan_n, flap_rad), u, atol=1e-12)


def test_actuator_map_is_vectorised_and_trim_has_no_flap() -> None:
    fan_n, flap_rad = MODEL.thrust_to_actuators(MODEL.trim_input())
    np.testing.assert_allclose(fan_n, [T_Z] * 3)
    np.testing.assert_array_equal(flap_rad, 0.0)
    batch = np.stack([MODEL.trim_input(), MODEL.trim_input() + 0.5])
    fans, flaps = MODEL.thrust_to_actuators(batch)
    assert fans.shape == (2, 3) and flaps.shape == (2, 3, 2)
    np.testing.assert_allclose(MODEL.actuators_to_thrust(fans, flaps), batch, atol=1e-12)


# ----------------------------------------------------------------------------- physics sanity
def test_excess_thrust_accelerates_up() -> None:
    u = MODEL.trim_input() + np.tile([0.0, 0.0, 1.0], 3)  # +1 N per fan
    xdot = MODEL.dynamics(np.zeros(12), u)
    assert xdot[5] == pytest.approx(-3.0 / 8.0)  # NED: up is -z
    np.testing.assert_allclose(xdot[[3, 4, 6, 7, 8, 9, 10]], 0.0, atol=1e-12)
    # The residual reaction torque of three same-way fans is a yaw moment.
    assert xdot[11] == pytest.approx(-3.0 * 0.002 / 0.65)


@pytest.mark.parametrize("yaw_rad", [0.5, 2.0, -1.3])
def test_yawed_vehicle_gives_rotated_acceleration(yaw_rad: float) -> None:
    u = MODEL.trim_input()
    u[0::3] += (0.7, 0.7, 0.7)  # forward thrust on every fan
    u[1] += 0.4
    x = np.zeros(12)
    x[6:8] = (0.05, -0.08)
    x[9:12] = (0.1, -0.2, 0.3)
    x[3:6] = (0.4, -0.3, 0.2)
    x_yawed = x.copy()
    x_yawed[8] = yaw_rad
    x_yawed[3:6] = rz(yaw_rad) @ x[3:6]  # same body-frame airspeed
    ref = MODEL.dynamics(x, u)
    yawed = MODEL.dynamics(x_yawed, u)
    np.testing.assert_allclose(yawed[3:6], rz(yaw_rad) @ ref[3:6], atol=1e-12)
    np.testing.assert_allclose(yawed[[6, 7, 8]], ref[[6, 7, 8]], atol=1e-12)
    np.testing.assert_allclose(yawed[9:12], ref[9:12], atol=1e-12)


def test_forward_flap_thrust_accelerates_forward_and_pitches() -> None:
    u = MODEL.trim_input()
    u[0::3] += 1.0
    xdot = MODEL.dynamics(np.zeros(12), u)
    assert xdot[3] == pytest.approx(3.0 / 8.0)
    # The flaps are below the centre of mass: forward force there pitches the nose up.
    assert xdot[10] == pytest.approx(3.0 * 0.14 / 0.34)


def test_wind_equals_opposite_ground_speed_and_disturbances_enter() -> None:
    x = np.zeros(12)
    x[3:6] = (1.0, -0.5, 0.0)
    u = MODEL.trim_input()
    still = MODEL.dynamics(x, u)
    x_hover = np.zeros(12)
    windy = MODEL.dynamics(x_hover, u, wind_ned_m_s=-x[3:6])
    np.testing.assert_allclose(windy[3:], still[3:], atol=1e-12)
    # Flying forward pitches the nose down (the crosswind moment): the unstable mechanism.
    assert still[10] < 0.0 and still[3] < 0.0  # and the momentum drag decelerates
    pushed = MODEL.dynamics(x_hover, u, force_ned_n=np.array([8.0, 0.0, 0.0]))
    assert pushed[3] == pytest.approx(1.0)
    twisted = MODEL.dynamics(x_hover, u, torque_frd_nm=np.array([0.0, 0.0, 0.65]))
    assert twisted[11] == pytest.approx(1.0)


def test_euler_kinematics_and_gyroscopic_coupling() -> None:
    x = np.zeros(12)
    x[9] = 0.3  # roll rate
    xdot = MODEL.dynamics(x, MODEL.trim_input())
    assert xdot[6] == pytest.approx(0.3)
    # Rotors spin about +z: rolling right makes a nose-up moment p·H.
    assert xdot[10] == pytest.approx(0.3 * 3 * 0.15 / 0.34)


# ----------------------------------------------------------------------------- config
def test_defaults_equal_the_config_file() -> None:
    assert load_vehicle_params() == FlyingPlatformParams()
    assert load_vehicle_params(DEFAULT_CONFIG) == MODEL.params
    assert load_vehicle() == (FlyingPlatformParams(), mpc.ControllerConfig())
    from_file = load_vehicle_params()
    for key, default, _ in describe(FlyingPlatformParams):  # the file lists every default
        assert getattr(from_file, key) == default
    with DEFAULT_CONFIG.open("rb") as stream:
        document = tomllib.load(stream)
    controller = document["controller"]
    assert (controller["decay_per_s"], controller["basis_size"], controller["period_s"]) == (
        5.0,
        5,
        0.01,
    )  # Table I's λ and s, and 100 Hz
    vehicle = document["vehicle"]
    assert {f.name for f in dataclasses.fields(FlyingPlatformParams)} == set(vehicle)
    p = FlyingPlatformParams()
    assert p.mass_kg == 8.0 and p.max_fan_thrust_n == 40.0
    assert len(p.inertia_kg_m2) == 3


def write_variant(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_CONFIG.read_text()
    assert old in text
    path = tmp_path / "variant.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_unknown_key_is_rejected_naming_it(tmp_path: Path) -> None:
    path = write_variant(tmp_path, "mass_kg = 8.0", "mass_kg = 8.0\nwing_span_m = 2.0")
    with pytest.raises(ValueError, match=r"variant\.toml: vehicle\.wing_span_m: unknown key"):
        load_vehicle_params(path)


def test_wrong_type_is_rejected_naming_the_key(tmp_path: Path) -> None:
    path = write_variant(tmp_path, "mass_kg = 8.0", 'mass_kg = "8"')
    with pytest.raises(ValueError, match=r"vehicle\.mass_kg: expected a number"):
        load_vehicle_params(path)
    path = write_variant(tmp_path, "inertia_kg_m2 = [0.34, 0.34, 0.65]", "inertia_kg_m2 = 0.34")
    with pytest.raises(ValueError, match=r"vehicle\.inertia_kg_m2: expected a list of 3"):
        load_vehicle_params(path)


def test_missing_key_and_bad_value_are_rejected(tmp_path: Path) -> None:
    path = write_variant(tmp_path, "reaction_torque_m = 0.002", "")
    with pytest.raises(ValueError, match=r"vehicle\.reaction_torque_m: missing"):
        load_vehicle_params(path)
    path = write_variant(tmp_path, "mass_kg = 8.0", "mass_kg = -8.0")
    with pytest.raises(ValueError, match=r"vehicle\.mass_kg: must be"):
        load_vehicle_params(path)
    path = write_variant(tmp_path, "max_fan_thrust_n = 40.0", "max_fan_thrust_n = 20.0")
    with pytest.raises(ValueError, match=r"vehicle\.max_fan_thrust_n: must exceed"):
        load_vehicle_params(path)


def test_range_checks_name_the_key(tmp_path: Path) -> None:
    cases = [
        ("flap_limit_rad = 0.20943951023931956", "flap_limit_rad = 1.6", "must be < 1.5708"),
        (
            "inertia_kg_m2 = [0.34, 0.34, 0.65]",
            "inertia_kg_m2 = [0.34, 0, 0.65]",
            "each must be > 0",
        ),
        ("duct_lip_z_m = -0.08", "duct_lip_z_m = nan", "expected a finite number"),
        ("duct_mass_flow_hover_kg_s = 0.55", "duct_mass_flow_hover_kg_s = -1", "must be >= 0"),
        ("mass_kg = 8.0", "mass_kg = true", "expected a number, got True"),
    ]
    for old, new, what in cases:
        key = new.split(" =")[0]
        with pytest.raises(ValueError, match=rf"variant\.toml: vehicle\.{key}: {what}"):
            load_vehicle_params(write_variant(tmp_path, old, new))
    path = tmp_path / "no_vehicle.toml"
    path.write_text("[controller]\n")
    with pytest.raises(ValueError, match=r"no_vehicle\.toml: vehicle: missing table"):
        load_vehicle_params(path)


def test_direct_construction_is_checked_too() -> None:
    with pytest.raises(ValueError, match=r"^mass_kg: must be > 0"):
        FlyingPlatformParams(mass_kg=-1.0)
    with pytest.raises(ValueError, match=r"^max_fan_thrust_n: must exceed the hover thrust"):
        FlyingPlatformParams(max_fan_thrust_n=20.0)
