"""sitl.plant: the integrated vehicle against the controller's model (A, B) and its instability."""

from __future__ import annotations

import numpy as np
import pytest

from configs.vehicle import load_vehicle_params
from mpc.models.flying_platform import FlyingPlatform
from sitl.config import ActuatorConfig
from sitl.plant import Plant


@pytest.fixture(scope="module")
def model() -> FlyingPlatform:
    return FlyingPlatform(load_vehicle_params())


X_HOVER = np.array([0.0, 0.0, -1.5] + [0.0] * 9)


def _hover_plant(model: FlyingPlatform, offset: np.ndarray | None = None) -> Plant:
    x0 = X_HOVER if offset is None else X_HOVER + offset
    return Plant(model, ActuatorConfig(), ground_z_ned_m=0.0, state=x0)


def _plant_rate(plant: Plant, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """ẋ of the SITL plant for thrust vector command u, actuators at steady state."""
    fan, flap = plant.model.thrust_to_actuators(u)
    plant.command(fan, flap)
    steady = plant.commands  # lag at steady state: position = (saturated) command
    return plant.rigid_body_derivative(x, plant.thrust_vectors(steady))


def test_jacobian_at_hover_equals_model_linearisation(model: FlyingPlatform) -> None:
    plant = _hover_plant(model)
    x0 = plant.state.copy()
    u0 = model.trim_input()
    np.testing.assert_allclose(_plant_rate(plant, x0, u0), 0.0, atol=1e-9)  # hover is trim
    h = 1e-6
    A_fd = np.column_stack(
        [
            (_plant_rate(plant, x0 + h * e, u0) - _plant_rate(plant, x0 - h * e, u0)) / (2 * h)
            for e in np.eye(12)
        ]
    )
    B_fd = np.column_stack(
        [
            (_plant_rate(plant, x0, u0 + h * e) - _plant_rate(plant, x0, u0 - h * e)) / (2 * h)
            for e in np.eye(9)
        ]
    )
    A, B = model.linearize()
    np.testing.assert_allclose(A_fd, A, atol=1e-6)
    np.testing.assert_allclose(B_fd, B, atol=1e-6)


def test_trim_inputs_diverge_at_the_unstable_rate(model: FlyingPlatform) -> None:
    A, _ = model.linearize()
    eigenvalues, eigenvectors = np.linalg.eig(A)
    k = int(np.argmax(eigenvalues.real))
    rate = float(eigenvalues[k].real)
    assert rate > 0
    direction = np.real(eigenvectors[:, k])
    plant = _hover_plant(model, 1e-4 * direction / np.linalg.norm(direction))
    x_hover = X_HOVER
    dt, times, norms = 0.002, [], []
    for step in range(1, 501):  # 1 s, commands held at trim
        plant.step(dt)
        if step % 25 == 0:
            times.append(step * dt)
            norms.append(np.linalg.norm(plant.state - x_hover))
    slope = np.polyfit(times[4:], np.log(norms[4:]), 1)[0]
    assert norms[-1] > 50 * norms[0]
    assert slope == pytest.approx(rate, rel=0.2)


def test_actuator_lag_and_rate_limit(model: FlyingPlatform) -> None:
    cfg = ActuatorConfig(fan_time_constant_s=0.05, fan_rate_limit_n_s=1e6)
    plant = Plant(model, cfg, ground_z_ned_m=0.0, state=X_HOVER)
    fan0 = plant.actuators[0]
    plant.command(np.full(3, fan0 + 10.0), np.zeros((3, 2)))
    for _ in range(25):  # one time constant
        plant.step(0.002)
    assert plant.actuators[0] - fan0 == pytest.approx(10.0 * (1 - np.exp(-1)), rel=1e-6)
    slow = Plant(model, ActuatorConfig(fan_rate_limit_n_s=100.0), ground_z_ned_m=0.0,
                 state=X_HOVER)  # fmt: skip
    slow.command(np.full(3, 40.0), np.zeros((3, 2)))
    slow.step(0.002)
    assert slow.actuators[0] - fan0 == pytest.approx(100.0 * 0.002)


def test_commands_are_saturated(model: FlyingPlatform) -> None:
    plant = _hover_plant(model)
    plant.command(np.array([100.0, -5.0, np.nan]), np.full((3, 2), 1.0))
    p = model.params
    np.testing.assert_allclose(plant.commands[:3], [p.max_fan_thrust_n, 0.0, 0.0])
    np.testing.assert_allclose(plant.commands[3:], p.flap_limit_rad)
