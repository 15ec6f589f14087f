"""Tests of the multirotor model: geometry, trim, linearisation, cost, limits, refusals, and the
controller built from configs/x500.toml flying the nonlinear model."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from configs.vehicle import load_controller, load_vehicle_params
from mpc.models.multirotor import (
    CostScales,
    Multirotor,
    MultirotorParams,
    RotorParams,
    hover_allocation,
    rotor_effectiveness,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
X500_TOML = CONFIGS / "x500.toml"
HEXA_TOML = CONFIGS / "hexa_x.toml"

X500 = Multirotor()


def _hexa() -> Multirotor:
    params = load_vehicle_params(HEXA_TOML)
    assert isinstance(params, MultirotorParams)
    return Multirotor(params)


HEXA = _hexa()


def _odd_vehicle() -> Multirotor:
    """A hexa with canted rotors, products of inertia, anisotropic drag, an idle thrust and a
    centre of mass off the middle: every term of the model is non-trivial."""
    rotors = []
    for rotor in HEXA.params.rotors:
        x, y, _ = rotor.position_frd_m
        azimuth = math.atan2(y, x)
        # Tangential cant, alternating around the circle with the spin (so the horizontal
        # forces of equal thrusts cancel, and the cant adds to the reaction torque's yaw).
        cant = math.radians(8.0) * (1 if rotor.spin == "cw" else -1)
        axis = (-math.sin(cant) * math.sin(azimuth), math.sin(cant) * math.cos(azimuth))
        rotors.append(
            dataclasses.replace(
                rotor,
                position_frd_m=(x + 0.02, y - 0.01, -0.05),
                axis_frd=(axis[0], axis[1], -math.cos(cant)),
                min_thrust_n=0.3,
            )
        )
    params = dataclasses.replace(
        HEXA.params,
        rotors=tuple(rotors),
        inertia_products_kg_m2=(0.001, -0.0005, 0.0008),
        drag_n_s_m=(0.4, 0.6, 0.2),
    )
    return Multirotor(params)


ODD = _odd_vehicle()
MODELS = {"x500": X500, "hexa_x": HEXA, "odd": ODD}


def rz(yaw_rad: float) -> NDArray[np.float64]:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def numeric_jacobian(
    model: Multirotor, x0: NDArray[np.float64], u0: NDArray[np.float64], step: float = 1e-6
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    n = model.n_inputs
    A = np.zeros((12, 12))
    B = np.zeros((12, n))
    for k in range(12):
        dx = np.zeros(12)
        dx[k] = step
        A[:, k] = (model.dynamics(x0 + dx, u0) - model.dynamics(x0 - dx, u0)) / (2 * step)
    for k in range(n):
        du = np.zeros(n)
        du[k] = step
        B[:, k] = (model.dynamics(x0, u0 + du) - model.dynamics(x0, u0 - du)) / (2 * step)
    return A, B


# ----------------------------------------------------------------------------- geometry
def test_x500_effectiveness_by_hand() -> None:
    """Rotor 1 (PX4's CA_ROTOR0) is front right, ccw, KM > 0: up 1 N/N, rolls left (right side
    up), pitches the nose up, and its reaction torque yaws the nose right (+z FRD)."""
    E = X500.effectiveness
    assert E.shape == (6, 4)
    np.testing.assert_allclose(E[:, 0], [0.0, 0.0, -1.0, -0.174, 0.174, 0.016], atol=1e-15)
    np.testing.assert_allclose(E[:, 1], [0.0, 0.0, -1.0, 0.174, -0.174, 0.016], atol=1e-15)
    np.testing.assert_allclose(E[:, 2], [0.0, 0.0, -1.0, 0.174, 0.174, -0.016], atol=1e-15)
    np.testing.assert_allclose(E[:, 3], [0.0, 0.0, -1.0, -0.174, -0.174, -0.016], atol=1e-15)
    assert X500.rotor_spins == ("ccw", "ccw", "cw", "cw")
    np.testing.assert_array_equal(X500.moment_ratios_m, [0.016, 0.016, -0.016, -0.016])
    np.testing.assert_allclose(X500.rotor_positions_frd_m[0], [0.174, 0.174, -0.06])
    np.testing.assert_allclose(X500.rotor_axes_frd, np.tile([0.0, 0.0, -1.0], (4, 1)))
    assert X500.n_inputs == 4 and X500.n_states == 12
    np.testing.assert_allclose(X500.time_constants_up_s, 0.0125)
    np.testing.assert_allclose(X500.time_constants_down_s, 0.025)
    lo, hi = X500.thrust_limits_n()
    np.testing.assert_allclose(lo, 0.0)
    np.testing.assert_allclose(hi, 8.54858e-6 * 1000.0**2)


def test_effectiveness_is_the_moment_of_the_dynamics() -> None:
    """One newton more on rotor 1 at hover: the angular acceleration is J⁻¹ (r × a − k_m a)."""
    u = X500.trim_input()
    u[0] += 1.0
    xdot = X500.dynamics(np.zeros(12), u)
    J = np.diag([0.02167, 0.02167, 0.04])
    np.testing.assert_allclose(J @ xdot[9:12], [-0.174, 0.174, 0.016], atol=1e-12)
    assert xdot[5] == pytest.approx(-1.0 / 2.0)  # NED: up is −z


def test_px4_geometry_params_follow_ca_rotor_conventions() -> None:
    params = X500.px4_geometry_params()
    assert params["CA_ROTOR_COUNT"] == 4
    assert (params["CA_ROTOR0_PX"], params["CA_ROTOR0_PY"]) == (0.174, 0.174)
    assert params["CA_ROTOR0_KM"] == 0.016 and params["CA_ROTOR2_KM"] == -0.016
    assert (params["CA_ROTOR1_AX"], params["CA_ROTOR1_AY"], params["CA_ROTOR1_AZ"]) == (
        0.0,
        0.0,
        -1.0,
    )


def test_hexa_follows_px4_hexa_x_order_and_spins() -> None:
    names = [r.name for r in HEXA.params.rotors]
    assert names == [
        "mid_right",
        "mid_left",
        "front_left",
        "rear_right",
        "front_right",
        "rear_left",
    ]
    assert HEXA.rotor_spins == ("cw", "ccw", "cw", "ccw", "ccw", "cw")
    azimuth_deg = np.degrees(
        np.arctan2(HEXA.rotor_positions_frd_m[:, 1], HEXA.rotor_positions_frd_m[:, 0])
    )
    np.testing.assert_allclose(azimuth_deg, [90, -90, -30, 150, 30, -150], atol=0.05)
    assert np.all(np.sign(HEXA.moment_ratios_m) == [-1, 1, -1, 1, 1, -1])


# ----------------------------------------------------------------------------- trim, Jacobian
@pytest.mark.parametrize("name", sorted(MODELS))
def test_trim_is_an_equilibrium_at_any_position_and_heading(name: str) -> None:
    model = MODELS[name]
    trim = model.trim_input()
    assert trim.shape == (model.n_inputs,)
    np.testing.assert_allclose(model.dynamics(np.zeros(12), trim), 0.0, atol=1e-12)
    x = np.zeros(12)
    x[0:3] = (3.0, -2.0, -1.5)
    x[8] = 2.3
    np.testing.assert_allclose(model.dynamics(x, trim), 0.0, atol=1e-12)
    np.testing.assert_allclose(model.hover_thrust_n, trim)


def test_x500_trim_is_a_quarter_of_the_weight() -> None:
    np.testing.assert_allclose(X500.trim_input(), 2.0 * 9.81 / 4.0)
    np.testing.assert_allclose(HEXA.trim_input(), 2.02 * 9.81 / 6.0)


def test_trim_is_the_least_norm_allocation() -> None:
    """Any other hover allocation of the hexa differs by a null-space vector of E (six rotors,
    rank 4: two degrees of freedom) and has a larger norm."""
    E = HEXA.effectiveness
    trim = HEXA.trim_input()
    null = np.linalg.svd(E)[2][np.linalg.matrix_rank(E) :]
    assert null.shape[0] == 2
    rng = np.random.default_rng(4)
    for _ in range(20):
        other = trim + rng.normal(size=null.shape[0]) @ null
        np.testing.assert_allclose(E @ other, E @ trim, atol=1e-12)
        assert np.linalg.norm(other) > np.linalg.norm(trim)
    np.testing.assert_allclose(hover_allocation(HEXA.params), trim)
    # The canted hexa is fully actuated (rank 6): its hover allocation is the only one.
    assert np.linalg.matrix_rank(ODD.effectiveness) == 6


@pytest.mark.parametrize("name", sorted(MODELS))
def test_linearize_matches_central_differences_at_hover(name: str) -> None:
    model = MODELS[name]
    A, B = model.linearize()
    assert A.shape == (12, 12) and B.shape == (12, model.n_inputs)
    A_num, B_num = numeric_jacobian(model, np.zeros(12), model.trim_input())
    np.testing.assert_allclose(A, A_num, atol=1e-6)
    np.testing.assert_allclose(B, B_num, atol=1e-6)
    assert A[3, 7] == pytest.approx(-9.81) and A[4, 6] == pytest.approx(9.81)


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("yaw_rad", [0.7, -2.4, math.pi])
def test_linearisation_in_heading_frame_is_yaw_independent(name: str, yaw_rad: float) -> None:
    """At hover with heading ψ, with position and velocity in the heading frame, A and B are the
    same as at ψ = 0 (the Flying Platform's convention, docs/conventions.md)."""
    model = MODELS[name]
    A, B = model.linearize()
    x0 = np.zeros(12)
    x0[8] = yaw_rad
    A_world, B_world = numeric_jacobian(model, x0, model.trim_input())
    T = np.eye(12)
    T[0:3, 0:3] = rz(yaw_rad).T
    T[3:6, 3:6] = rz(yaw_rad).T
    np.testing.assert_allclose(T @ A_world @ T.T, A, atol=1e-6)
    np.testing.assert_allclose(T @ B_world, B, atol=1e-6)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_linearisation_is_controllable(name: str) -> None:
    A, B = MODELS[name].linearize()
    blocks = [B]
    for _ in range(11):
        blocks.append(A @ blocks[-1])
    assert np.linalg.matrix_rank(np.hstack(blocks)) == 12


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),
    st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6),
    st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
)
def test_dynamics_is_rigid_body_physics(
    state: list[float], thrust_offsets: list[float], wind: list[float]
) -> None:
    """Newton and Euler hold for any state: m (v̇ − g e_z) = R F_FRD and J ω̇ + ω × J ω = M,
    with F and M the rotors' wrench plus the drag on the air-relative velocity."""
    model = ODD
    x = np.array(state)
    x[8] *= 10.0  # any heading
    u = model.trim_input() + np.array(thrust_offsets)
    w = np.array(wind)
    xdot = model.dynamics(x, u, wind_ned_m_s=w)
    roll, pitch, yaw = x[6:9]
    R = (
        rz(yaw)
        @ np.array(
            [
                [math.cos(pitch), 0, math.sin(pitch)],
                [0, 1, 0],
                [-math.sin(pitch), 0, math.cos(pitch)],
            ]
        )
        @ np.array(
            [[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]]
        )
    )
    force, moment = model.thrust_to_wrench(u)
    force = force - np.array(model.params.drag_n_s_m) * (R.T @ (x[3:6] - w))
    m = model.params.mass_kg
    np.testing.assert_allclose(m * (xdot[3:6] - [0, 0, 9.81]), R @ force, atol=1e-10)
    J = model.params.inertia_tensor_kg_m2
    omega = x[9:12]
    np.testing.assert_allclose(J @ xdot[9:12] + np.cross(omega, J @ omega), moment, atol=1e-10)
    np.testing.assert_allclose(xdot[0:3], x[3:6])


def test_disturbances_and_wind_enter() -> None:
    x = np.zeros(12)
    u = X500.trim_input()
    pushed = X500.dynamics(x, u, force_ned_n=np.array([2.0, 0.0, 0.0]))
    assert pushed[3] == pytest.approx(1.0)
    twisted = X500.dynamics(x, u, torque_frd_nm=np.array([0.0, 0.0, 0.04]))
    assert twisted[11] == pytest.approx(1.0)
    windy = X500.dynamics(x, u, wind_ned_m_s=np.array([1.0, 0.0, 0.0]))
    assert windy[3] == pytest.approx(0.244 / 2.0)  # the drag pushes downwind
    moving = X500.dynamics(np.eye(12)[3], u)
    assert moving[3] == pytest.approx(-0.244 / 2.0)


# ----------------------------------------------------------------------------- cost, limits
def test_cost_defaults_are_bryson_scales() -> None:
    Q, R = X500.cost_matrices()
    scales = [0.15, 0.15, 0.3, 0.3, 0.3, 0.3, 0.15, 0.15, 0.3, 0.3, 0.3, 0.45]
    np.testing.assert_allclose(np.diag(Q), 1.0 / np.square(scales))
    np.testing.assert_array_equal(Q, np.diag(np.diag(Q)))
    # x500: headroom up 8.549 − 4.905 = 3.644 N is smaller than down (4.905 N).
    np.testing.assert_allclose(np.diag(R), 1.0 / (8.54858 - 4.905) ** 2)
    np.testing.assert_array_equal(R, np.diag(np.diag(R)))
    # hexa: 3.303 N down is smaller than 15.93 N up.
    _, R6 = HEXA.cost_matrices()
    np.testing.assert_allclose(np.diag(R6), 1.0 / (2.02 * 9.81 / 6.0) ** 2)
    assert CostScales() == X500.params.cost


def test_cost_scales_change_the_weights() -> None:
    cost = CostScales(position_scale_m=(1.0, 2.0, 0.5), thrust_scale=0.5)
    model = Multirotor(dataclasses.replace(X500.params, cost=cost))
    Q, R = model.cost_matrices()
    np.testing.assert_allclose(np.diag(Q)[:3], [1.0, 0.25, 4.0])
    np.testing.assert_allclose(np.diag(R), 1.0 / (0.5 * (8.54858 - 4.905)) ** 2)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_input_constraints_are_the_thrust_limits_and_the_tilt(name: str) -> None:
    model = MODELS[name]
    n = model.n_inputs
    C, lower, upper = model.input_constraints()
    assert C.shape == (n + 2, 12 + n) and lower.shape == (n + 2,) and upper.shape == (n + 2,)
    np.testing.assert_array_equal(C[:n, :12], 0.0)
    np.testing.assert_array_equal(C[:n, 12:], np.eye(n))
    assert np.all(lower < 0.0) and np.all(upper > 0.0)
    lo, hi = model.thrust_limits_n()
    np.testing.assert_allclose(model.trim_input() + lower[:n], lo)
    np.testing.assert_allclose(model.trim_input() + upper[:n], hi)
    np.testing.assert_allclose(model.input_limits()[0], lower[:n])
    # Rows n, n+1: roll and pitch within ±max_tilt_rad.
    np.testing.assert_array_equal(C[n:], np.eye(12 + n)[[6, 7]])
    np.testing.assert_allclose(upper[n:], model.params.max_tilt_rad)
    np.testing.assert_allclose(lower[n:], -model.params.max_tilt_rad)


def test_no_tilt_rows_with_max_tilt_zero() -> None:
    model = Multirotor(dataclasses.replace(X500.params, max_tilt_rad=0.0))
    C, lower, upper = model.input_constraints()
    assert C.shape == (4, 16) and lower.shape == upper.shape == (4,)


# ----------------------------------------------------------------------------- refusals
def test_rotor_out_quad_is_refused_naming_why() -> None:
    with pytest.raises(ValueError, match=r"^rotors: not fully actuated.*rank 3 of 4") as info:
        dataclasses.replace(X500.params, rotors=X500.params.rotors[1:])
    assert "3 rotors: at least 4 are needed" in str(info.value)
    assert "yaw moment = " in str(info.value)


def test_all_same_spin_quad_is_refused_naming_why() -> None:
    rotors = tuple(dataclasses.replace(r, spin="ccw", km_m=0.016) for r in X500.params.rotors)
    with pytest.raises(ValueError, match=r"rank 3 of 4") as info:
        dataclasses.replace(X500.params, rotors=rotors)
    text = str(info.value)
    assert "yaw moment = 0.016·thrust" in text and "all rotors spin ccw" in text


def test_no_reaction_torque_and_collinear_rotors_are_refused() -> None:
    rotors = tuple(dataclasses.replace(r, km_m=0.0) for r in X500.params.rotors)
    with pytest.raises(ValueError, match=r"yaw moment = 0 \(every km_m is 0"):
        dataclasses.replace(X500.params, rotors=rotors)
    line = tuple(
        dataclasses.replace(r, position_frd_m=(r.position_frd_m[0], 0.0, 0.0))
        for r in X500.params.rotors
    )
    with pytest.raises(ValueError, match=r"roll moment = 0"):
        dataclasses.replace(X500.params, rotors=line)


def test_too_heavy_vehicle_is_refused_naming_the_rotor() -> None:
    with pytest.raises(
        ValueError,
        match=r"^rotors\[0\]\.max_thrust_n: cannot hover: .* asks 9\.81 N of rotors\[0\] "
        r"\(front_right\), more than its max_thrust_n 8\.549 N; also rotors\[1\]",
    ):
        dataclasses.replace(X500.params, mass_kg=4.0)


def test_one_weak_rotor_is_named() -> None:
    rotors = list(X500.params.rotors)
    rotors[2] = dataclasses.replace(rotors[2], max_thrust_n=4.0)
    with pytest.raises(
        ValueError, match=r"^rotors\[2\]\.max_thrust_n: .*rotors\[2\] \(front_left\)"
    ):
        dataclasses.replace(X500.params, rotors=tuple(rotors))


def test_centre_of_mass_outside_the_rotors_is_refused() -> None:
    """All rotors behind the centre of mass: the pitch balance needs a negative thrust."""
    rotors = tuple(
        dataclasses.replace(r, position_frd_m=(r.position_frd_m[0] - 0.5, r.position_frd_m[1], 0))
        for r in X500.params.rotors
    )
    with pytest.raises(ValueError, match=r"cannot hover"):
        dataclasses.replace(X500.params, rotors=rotors)
    rotors = tuple(dataclasses.replace(r, max_thrust_n=100.0) for r in rotors)
    with pytest.raises(ValueError, match=r"^rotors\[\d\]\.min_thrust_n: cannot hover.*less than"):
        dataclasses.replace(X500.params, rotors=rotors)


def test_tilted_rotors_that_cannot_cancel_are_refused() -> None:
    rotors = tuple(dataclasses.replace(r, axis_frd=(0.6, 0.0, -0.8)) for r in X500.params.rotors)
    with pytest.raises(ValueError, match=r"^rotors: cannot hover: .*horizontal force"):
        dataclasses.replace(X500.params, rotors=rotors)


def test_rotor_rules() -> None:
    with pytest.raises(ValueError, match=r"^km_m: must be >= 0 for a ccw rotor"):
        RotorParams(spin="ccw", km_m=-0.016)
    with pytest.raises(ValueError, match=r"^km_m: must be <= 0 for a cw rotor"):
        RotorParams(spin="cw", km_m=0.016)
    with pytest.raises(ValueError, match=r"^min_thrust_n: must be < max_thrust_n"):
        RotorParams(min_thrust_n=9.0)
    with pytest.raises(ValueError, match=r"^axis_frd: must be a unit vector"):
        RotorParams(axis_frd=(0.0, 0.2, -1.0))
    with pytest.raises(ValueError, match=r"^inertia_products_kg_m2: .*positive definite"):
        MultirotorParams(inertia_products_kg_m2=(0.05, 0.0, 0.0))


def test_effectiveness_of_a_tilted_rotor() -> None:
    """PX4's moment = position × axis − km · axis, for any axis."""
    axis = (math.sin(0.3), 0.0, -math.cos(0.3))
    rotor = RotorParams(position_frd_m=(0.1, 0.2, -0.05), axis_frd=axis, km_m=0.02)
    column = rotor_effectiveness((rotor,))[:, 0]
    a = np.array(axis)
    np.testing.assert_allclose(column[:3], a)
    np.testing.assert_allclose(column[3:], np.cross([0.1, 0.2, -0.05], a) - 0.02 * a)


# ----------------------------------------------------------------------------- closed loop
def _rk4(
    model: Multirotor, x: NDArray[np.float64], u: NDArray[np.float64], dt: float
) -> NDArray[np.float64]:
    k1 = model.dynamics(x, u)
    k2 = model.dynamics(x + 0.5 * dt * k1, u)
    k3 = model.dynamics(x + 0.5 * dt * k2, u)
    k4 = model.dynamics(x + dt * k3, u)
    return np.asarray(x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4))


@pytest.mark.parametrize("toml", [X500_TOML, HEXA_TOML], ids=["x500", "hexa_x"])
def test_controller_from_the_file_stabilises_the_nonlinear_model(toml: Path) -> None:
    """The MPC of the file flies the nonlinear rigid body (RK4, 1 ms steps, each tick's input
    held 10 ms) from an offset of half a metre, a tilt and a heading error back to the
    set-point, in the yaw-fixed frame, with every rotor thrust within its limits and the tilt
    within max_tilt_rad."""
    controller = load_controller(toml)
    model = controller.model
    assert isinstance(model, Multirotor)
    lo, hi = model.thrust_limits_n()
    reference_yaw = 0.4
    reference = np.zeros(12)
    reference[0:3] = (1.0, -2.0, -1.5)
    reference[8] = reference_yaw
    x = reference.copy()
    x[0:3] += (0.4, -0.3, 0.2)  # 0.54 m off, below the set-point
    x[6:9] += (0.05, -0.04, 0.3)  # tilted, heading 0.3 rad off
    x[9:12] = (0.1, 0.0, -0.1)
    initial_error = np.linalg.norm(x[0:3] - reference[0:3])
    certified = 0
    ticks = 400  # 4 s
    max_tilt = 0.0
    for _ in range(ticks):
        yaw = x[8]
        T = np.eye(12)
        T[0:3, 0:3] = rz(yaw).T
        T[3:6, 3:6] = rz(yaw).T
        u, solution = controller.step(x, reference, frame=T)
        certified += solution.certified
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        for _ in range(10):
            x = _rk4(model, x, u, 1e-3)
        max_tilt = max(max_tilt, float(np.abs(x[6:8]).max()))
    assert certified == ticks
    assert max_tilt < model.params.max_tilt_rad
    error = np.linalg.norm(x[0:3] - reference[0:3])
    assert error < 0.05 * initial_error
    assert abs(x[8] - reference_yaw) < 0.02
    assert np.abs(x[6:8]).max() < 0.01 and np.abs(x[3:6]).max() < 0.05


@pytest.mark.parametrize("toml", [X500_TOML, HEXA_TOML], ids=["x500", "hexa_x"])
def test_a_far_set_point_is_flown_within_the_tilt_bound(toml: Path) -> None:
    """A 3.6 m step of the set-point, flown on the nonlinear model: the governor and the tilt
    rows keep the attitude within max_tilt_rad, the altitude holds, the vehicle arrives."""
    controller = load_controller(toml)
    model = controller.model
    assert isinstance(model, Multirotor)
    lo, hi = model.thrust_limits_n()
    reference = np.zeros(12)
    reference[0:2] = (3.0, -2.0)
    x = np.zeros(12)
    max_tilt = max_height_error = 0.0
    for _ in range(1000):  # 10 s
        u, solution = controller.step(x, reference)
        assert solution.certified
        assert np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
        for _ in range(10):
            x = _rk4(model, x, u, 1e-3)
        max_tilt = max(max_tilt, float(np.abs(x[6:8]).max()))
        max_height_error = max(max_height_error, abs(float(x[2])))
    assert max_tilt < model.params.max_tilt_rad
    assert max_height_error < 0.05
    assert np.linalg.norm(x[0:3] - reference[0:3]) < 0.01
