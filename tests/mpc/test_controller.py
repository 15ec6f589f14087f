"""The receding-horizon controller: warm starts, fallbacks, budgets, closed loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from configs.files import vehicle_config_path
from configs.vehicle import load_controller
from mpc import Controller, ControllerConfig, LaguerreBasis, Problem, Status
from mpc.models.flying_platform import FlyingPlatform

DEFAULT_CONFIG = vehicle_config_path()

A2 = np.array([[0.0, 1.0], [0.0, 0.0]])
B2 = np.array([[0.0], [1.0]])
C2 = np.array([[0.0, 0.0, 1.0]])


def small_controller(**kwargs: object) -> Controller:
    problem = Problem(A2, B2, np.eye(2), np.eye(1), C2, [-1.0], [1.0], LaguerreBasis(5, 5.0))
    return Controller(problem, trim_input=[0.25], period_s=0.01, **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def platform() -> Controller:
    return load_controller()


def test_step_returns_trim_plus_first_input() -> None:
    ctrl = small_controller()
    u, sol = ctrl.step(np.array([0.3, 0.0]), np.array([0.1, 0.0]))
    assert sol.certified
    np.testing.assert_allclose(u, 0.25 + sol.input(0.0))
    # The problem was solved for x − reference.
    np.testing.assert_allclose(sol.state(0.0), [0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(ctrl.predicted_input(0.05), 0.25 + sol.input(0.05))


def test_fallback_uses_the_shifted_prediction() -> None:
    ctrl = small_controller()
    _, first = ctrl.step(np.array([0.2, 0.0]))
    u, sol = ctrl.step(np.array([0.0, 500.0]))  # (9) infeasible with |u| ≤ 1, s = 5, λ = 5
    assert sol.status is Status.FALLBACK and sol.fallback_from is Status.INFEASIBLE
    assert not sol.certified and sol.iterations == 0 and np.isnan(sol.cost)  # nothing solved
    np.testing.assert_allclose(u, 0.25 + first.input(0.01), atol=1e-12)
    u2, _ = ctrl.step(np.array([0.0, 500.0]))
    np.testing.assert_allclose(u2, 0.25 + first.input(0.02), atol=1e-12)
    assert ctrl.fallbacks == 2 and np.isfinite(u2).all()


def test_fallback_without_history_is_trim() -> None:
    ctrl = small_controller()
    u, sol = ctrl.step(np.array([0.0, 500.0]))
    assert sol.status is Status.NO_PLAN
    np.testing.assert_array_equal(u, [0.25])


def test_solver_exception_does_not_escape(monkeypatch: pytest.MonkeyPatch) -> None:
    ctrl = small_controller()
    ctrl.step(np.array([0.2, 0.0]))

    def broken(*args: object, **kwargs: object) -> None:
        raise np.linalg.LinAlgError("singular")

    # The tick's own entry (checked arguments) and the public one (retries, direct steps).
    monkeypatch.setattr(ctrl.problem, "_solve", broken)
    monkeypatch.setattr(ctrl.problem, "solve", broken)
    u, sol = ctrl.step(np.array([0.2, 0.0]))
    assert sol.status is Status.FALLBACK and sol.fallback_from is Status.SOLVER_ERROR
    assert np.isfinite(u).all()


def test_a_state_of_the_wrong_shape_falls_back(caplog: pytest.LogCaptureFixture) -> None:
    ctrl = small_controller()
    ctrl.step(np.array([0.2, 0.0]))
    u, sol = ctrl.step(np.array([0.2, 0.0, 0.0]))
    assert sol.status is Status.FALLBACK and sol.fallback_from is Status.SOLVER_ERROR
    assert np.isfinite(u).all()
    assert "expected (2,)" in caplog.text


def test_warm_start_shifts_active_instants(platform: Controller) -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    x = np.zeros(12)
    x[0] = 1.0
    _, sol = ctrl.step(x)
    assert sol.active_times.size > 0
    seed = ctrl._seed
    for t in sol.active_times:
        if t - ctrl.period_s > 0:
            assert np.min(np.abs(seed - (t - ctrl.period_s))) < 1e-12
    np.testing.assert_array_equal(
        np.intersect1d(seed, ctrl.problem.basis.initial_sampling_instants()).size, 5
    )


def test_time_budget_stops_early() -> None:
    x = np.zeros(12)
    x[0], x[4] = 1.0, 1.0
    config = ControllerConfig(max_iterations=20, governor_iterations=20)
    free = Controller.for_model(FlyingPlatform(), config)
    free.step(np.zeros(12))  # at the reference: the governor has nothing left to move
    _, unbounded = free.step(x)
    assert unbounded.iterations >= 2 and unbounded.certified  # needs more than one QP
    ctrl = Controller.for_model(FlyingPlatform(), config)
    ctrl.step(np.zeros(12))
    ctrl.time_budget_ns = 1  # the deadline has passed once the first QP is solved
    u, sol = ctrl.step(x)
    # No certified plan this tick: the previous one, shifted, is applied.
    assert sol.status is Status.FALLBACK and sol.fallback_from is Status.TIME_BUDGET
    assert not sol.certified and np.isfinite(u).all()
    stopped = ctrl.problem.solve(x, max_iterations=20, deadline_ns=1)
    assert stopped.status is Status.TIME_BUDGET and stopped.iterations == 1


def test_closed_loop_recovers_within_bounds(platform: Controller) -> None:
    ctrl = Controller.for_model(platform.model)
    A, B = ctrl.problem.A, ctrl.problem.B
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    phi = expm(block * ctrl.period_s)
    Ad, Bd = phi[:n, :n], phi[:n, n:]
    x = np.zeros(12)
    x[0], x[1] = 0.8, -0.5
    certified = 0
    for _ in range(400):
        u, sol = ctrl.step(x)
        certified += sol.certified
        rows = ctrl.problem.C @ np.concatenate([x, u - ctrl.trim_input])
        assert np.all(rows <= ctrl.problem.upper + 1e-9)
        assert np.all(rows >= ctrl.problem.lower - 1e-9)
        x = Ad @ x + Bd @ (u - ctrl.trim_input)
    assert np.linalg.norm(x[:3]) < 0.02
    assert certified >= 398


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    text = DEFAULT_CONFIG.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[controller]\n", "[controller]\nmax_iteration = 3\n", 1))
    with pytest.raises(ValueError, match=r"bad.toml: controller.max_iteration: unknown key"):
        load_controller(bad)
    bad.write_text(text.replace('backend = "daqp"', "backend = 3", 1))
    with pytest.raises(ValueError, match=r"controller.backend: expected one of 'daqp', 'piqp'"):
        load_controller(bad)
    bad.write_text(text.replace('backend = "daqp"', 'backend = "osqp"', 1))
    with pytest.raises(ValueError, match=r"controller.backend: expected one of 'daqp', 'piqp'"):
        load_controller(bad)
    bad.write_text(text.replace("period_s = 0.01", "period_s = -0.01", 1))
    with pytest.raises(ValueError, match=r"controller.period_s: must be > 0"):
        load_controller(bad)
    bad.write_text(text.replace("basis_size = 5 ", "basis_size = 5.0 ", 1))
    with pytest.raises(ValueError, match=r"controller.basis_size: expected an integer"):
        load_controller(bad)
    bad.write_text(text.replace("governor_iterations = 5 ", "governor_iterations = 1 ", 1))
    with pytest.raises(ValueError, match=r"controller.governor_iterations: must be ≥ max_it"):
        load_controller(bad)
    bad.write_text(text.replace("split_ratio = 0.3 ", "split_ratio = 1.0 ", 1))
    with pytest.raises(ValueError, match=r"controller.split_ratio: must be < 1"):
        load_controller(bad)


def test_from_config_builds_the_flying_platform(platform: Controller) -> None:
    assert platform.problem.n_free == 33
    assert platform.period_s == pytest.approx(0.01)
    np.testing.assert_allclose(platform.trim_input, FlyingPlatform().trim_input())
    u, sol = platform.step(np.zeros(12))
    np.testing.assert_allclose(u, platform.trim_input, atol=1e-12)
    assert sol.certified and sol.iterations == 1


def test_nan_state_falls_back_and_never_returns_nan() -> None:
    ctrl = small_controller()
    _, first = ctrl.step(np.array([0.2, 0.0]))
    u, sol = ctrl.step(np.array([np.nan, 0.0]))
    assert sol.status is Status.FALLBACK and sol.fallback_from is Status.SOLVER_ERROR
    np.testing.assert_allclose(u, 0.25 + first.input(0.01), atol=1e-12)


def test_config_file_controller_table_equals_the_defaults() -> None:
    import tomllib

    with DEFAULT_CONFIG.open("rb") as fh:
        table = tomllib.load(fh)["controller"]
    assert ControllerConfig.from_table(table) == ControllerConfig()
    assert set(table) == {f.name for f in dataclasses.fields(ControllerConfig)}  # every key
    assert ControllerConfig.from_table({}) == ControllerConfig()  # all optional
    with pytest.raises(ValueError, match=r"^<config>: controller.tolerance: expected a number"):
        ControllerConfig.from_table({"tolerance": "1e-5"})
