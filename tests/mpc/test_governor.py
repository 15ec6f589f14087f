"""The reference governor (docs/algorithm.md §7) and the certified-plan policy of the controller.

The plant is the controller's own linear model with the input held over each tick (as
``ihmpc bench mpc``), so every failure here is the controller's, not model mismatch.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from scipy.linalg import expm

from mpc import Controller, LaguerreBasis, Problem, ProblemError, Status
from mpc.models.flying_platform import FlyingPlatform

BOX_MIN_M = np.array([-5.0, -5.0, -3.5])  # the daemon's default box about hover (0, 0, -1.5)
BOX_MAX_M = np.array([5.0, 5.0, 1.5])


@pytest.fixture(scope="module")
def plant() -> tuple[np.ndarray, np.ndarray]:
    ctrl = Controller.for_model(FlyingPlatform())
    A, B = ctrl.problem.A, ctrl.problem.B
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    phi = expm(block * ctrl.period_s)
    return phi[:n, :n], phi[:n, n:]


def plausible_state(rng: np.random.Generator) -> np.ndarray:
    """A state of the controller's documented start region: any position and yaw, speed ≤
    1.5 m/s, |roll|, |pitch| ≤ 0.3 rad, body rates ≤ 1.5 rad/s."""
    x = np.zeros(12)
    x[:3] = rng.uniform(BOX_MIN_M, BOX_MAX_M)
    v = rng.normal(size=3)
    x[3:6] = v / np.linalg.norm(v) * 1.5 * rng.uniform()
    x[6:8] = rng.uniform(-0.3, 0.3, 2)
    x[8] = rng.uniform(-np.pi, np.pi)
    w = rng.normal(size=3)
    x[9:12] = w / np.linalg.norm(w) * 1.5 * rng.uniform()
    return x


@pytest.mark.parametrize("seed", range(4))
def test_any_box_reference_from_a_plausible_state_keeps_a_certified_plan(
    plant: tuple[np.ndarray, np.ndarray], seed: int
) -> None:
    Ad, Bd = plant
    rng = np.random.default_rng(seed)
    ctrl = Controller.for_model(FlyingPlatform())
    p = ctrl.problem
    x = plausible_state(rng)
    requested = np.zeros(12)
    requested[:3] = rng.uniform(BOX_MIN_M, BOX_MAX_M)
    requested[8] = rng.uniform(-np.pi, np.pi)
    previous_gap = np.inf
    previous: np.ndarray | None = None
    shifted = 0
    for _ in range(150):
        u, sol = ctrl.step(x, requested)
        # Every tick a certified plan: a new one or (rarely: MAXITER) the previous one shifted.
        assert sol.certified or sol.status is Status.FALLBACK, sol.status
        shifted += not sol.certified
        eff = sol.effective_reference
        assert eff is not None and sol.requested_reference is not None
        np.testing.assert_array_equal(sol.requested_reference, requested)
        # The effective reference moves monotonically toward the requested one, on the segment
        # from where it was.
        gap = float(np.linalg.norm(requested - eff))
        assert gap <= previous_gap + 1e-12
        if previous is not None:
            step = requested - previous
            moved = eff - previous
            kappa = sol.fraction
            assert 0.0 <= kappa <= 1.0
            if step.any() and eff is not requested:
                np.testing.assert_allclose(moved, kappa * step, atol=1e-12)
        previous_gap, previous = gap, eff
        u_dev = u - ctrl.trim_input
        rows = p.C @ np.concatenate([x - eff, u_dev])
        assert np.all(rows <= p.upper + 1e-9) and np.all(rows >= p.lower - 1e-9)
        x = Ad @ x + Bd @ u_dev
    assert shifted <= 2


def test_a_clear_step_is_taken_whole_and_the_first_tick_starts_at_the_vehicle() -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    x = np.zeros(12)
    x[:3] = (2.0, -1.0, 0.5)
    x[8] = 0.3
    # A step whose plan keeps clear of the bounds is taken at once: κ = 1.
    requested = x.copy()
    requested[0] += 0.05
    _, sol = ctrl.step(x, requested)
    assert sol.certified and sol.fraction == 1.0
    np.testing.assert_array_equal(sol.effective_reference, requested)
    # A larger request whose own plan certifies is passed through as it is, constraints active
    # (the paper's behaviour): the governor only moves toward requests not admissible at once.
    further = requested.copy()
    further[0] += 1.0
    _, sol = ctrl.step(x, further)
    assert sol.certified and sol.fraction == 1.0 and sol.iterations >= 2
    np.testing.assert_array_equal(sol.effective_reference, further)
    # After a reset the governor starts again at the steady state nearest the vehicle (its
    # position and yaw) and moves along the segment from there toward the request.
    ctrl.reset()
    far = x.copy()
    far[:3] = (-4.0, 4.0, -3.0)
    _, sol = ctrl.step(x, far)
    assert sol.certified and 0.0 < sol.fraction < 1.0
    np.testing.assert_allclose(sol.effective_reference, x + sol.fraction * (far - x), atol=1e-12)


def test_a_large_step_is_governed_and_the_problem_without_it_is_infeasible() -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    p = ctrl.problem
    requested = np.zeros(12)
    requested[0] = -4.5
    assert p.solve(-requested, max_iterations=20).status is Status.INFEASIBLE
    _, sol = ctrl.step(np.zeros(12), requested)
    assert sol.certified and 0.0 < sol.fraction < 1.0
    assert sol.effective_reference is not None
    assert 0.0 > sol.effective_reference[0] > -4.5


def test_governed_solution_satisfies_the_dynamics_for_the_moved_reference() -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    p = ctrl.problem
    x0 = np.zeros(12)
    x0[3] = 0.5
    d = np.zeros(12)
    d[1] = 3.0
    sol = p.solve(x0, direction=d, max_iterations=4)
    assert sol.certified and 0.0 <= sol.fraction <= 1.0
    np.testing.assert_allclose(p.Aeq @ sol.coefficients, p.D @ (x0 - sol.fraction * d), atol=1e-9)
    np.testing.assert_allclose(sol.state(0.0), x0 - sol.fraction * d, atol=1e-9)
    # J is the plan's own cost: ½ηᵀHη.
    eta = sol.coefficients
    assert sol.cost == pytest.approx(0.5 * eta @ p.H @ eta, rel=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_a_certified_governed_plan_holds_its_bounds_on_a_dense_grid(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    p = Controller.for_model(FlyingPlatform()).problem
    x0 = np.zeros(12)
    x0[3:6] = rng.normal(size=3) * 0.5
    d = np.zeros(12)
    d[:3] = rng.uniform(BOX_MIN_M, BOX_MAX_M)
    sol = p.solve(x0, direction=d, max_iterations=6)
    assert sol.certified and 0.0 <= sol.fraction <= 1.0
    t = np.linspace(0.0, 6.0, 6001)
    rows = p.C @ np.vstack([sol.state(t), sol.input(t)])
    assert np.all(rows <= p.upper[:, None] + 1e-9) and np.all(rows >= p.lower[:, None] - 1e-9)


def test_the_frame_maps_deviations_and_the_governor_survives_it() -> None:
    """step(x, r, frame=T) equals step(T x, T r) for a fixed rotation T."""
    yaw = 0.7
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(12)
    for k in (0, 3):
        T[k : k + 2, k : k + 2] = [[c, s], [-s, c]]
    a, b = Controller.for_model(FlyingPlatform()), Controller.for_model(FlyingPlatform())
    x = np.zeros(12)
    x[:6] = (1.0, 2.0, 0.0, 0.3, -0.2, 0.0)
    r = np.zeros(12)
    r[:3] = (4.0, -3.0, -2.0)
    for _ in range(5):
        ua, sa = a.step(x, r, frame=T)
        ub, sb = b.step(T @ x, T @ r)
        np.testing.assert_allclose(ua, ub, atol=1e-9)
        assert sa.fraction == pytest.approx(sb.fraction, abs=1e-9)
        assert sa.effective_reference is not None and sb.effective_reference is not None
        np.testing.assert_allclose(T @ sa.effective_reference, sb.effective_reference, atol=1e-9)


def test_an_uncertified_tick_applies_the_shifted_certified_plan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    x = np.zeros(12)
    x[0] = 0.5  # constraints active: a plan with a non-trivial input
    _, first = ctrl.step(x, np.zeros(12))
    assert first.certified
    eff = first.effective_reference
    # Every solve uncertified: the tick's own entry and the public one (retries, direct steps).
    real_solve, real_tick = ctrl.problem.solve, ctrl.problem._solve
    for name, real in (("solve", real_solve), ("_solve", real_tick)):

        def uncertified(*args: object, _real: Any = real, **kwargs: object) -> object:
            sol = _real(*args, **kwargs)
            return dataclasses.replace(sol, status=Status.UNCERTIFIED, certified=False)

        monkeypatch.setattr(ctrl.problem, name, uncertified)
    target = np.zeros(12)
    target[0] = -2.0  # a new request: it must not move the reference without a certified plan
    for k in (1, 2, 3):
        u, sol = ctrl.step(x, target)
        assert sol.status is Status.FALLBACK and sol.fallback_from is Status.UNCERTIFIED
        assert not sol.certified and sol.fraction == 0.0
        np.testing.assert_allclose(u, ctrl.trim_input + first.input(k * ctrl.period_s), atol=1e-9)
        np.testing.assert_array_equal(sol.effective_reference, eff)
        assert sol.shifted_cost == pytest.approx(
            0.5 * sol.coefficients @ ctrl.problem.H @ sol.coefficients
        )
    monkeypatch.setattr(ctrl.problem, "solve", real_solve)
    monkeypatch.setattr(ctrl.problem, "_solve", real_tick)
    _, sol = ctrl.step(x, target)
    assert sol.certified


def test_no_certified_plan_ever_is_no_plan_with_the_trim() -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    x = np.zeros(12)
    x[3:6] = 30.0  # 52 m/s: no admissible plan
    u, sol = ctrl.step(x)
    assert sol.status is Status.NO_PLAN and not sol.certified
    np.testing.assert_array_equal(u, ctrl.trim_input)


def test_problem_with_no_free_parameter_solves() -> None:
    """n = m·s: the dynamics (6b) leave one trajectory; it is certified or (6) infeasible."""
    rng = np.random.default_rng(3)
    n = 5
    A = np.diag(np.ones(n - 1), 1) - 0.5 * np.eye(n)
    B = np.zeros((n, 1))
    B[-1, 0] = 1.0
    C = np.zeros((1, n + 1))
    C[0, n] = 1.0
    p = Problem(A, B, np.eye(n), np.eye(1), C, [-1.0], [1.0], LaguerreBasis(5, 5.0))
    assert p.n_free == 0
    small = p.solve(rng.normal(size=n) * 1e-5)
    assert small.certified
    np.testing.assert_allclose(p.Aeq @ small.coefficients, p.D @ small.state(0.0), atol=1e-9)
    assert p.solve(np.full(n, 1e3)).status is Status.INFEASIBLE


def test_problem_with_too_few_basis_functions_names_s_times_m() -> None:
    A = np.diag(np.ones(5), 1)
    B = np.zeros((6, 1))
    B[-1, 0] = 1.0
    C = np.zeros((1, 7))
    C[0, 6] = 1.0
    with pytest.raises(ProblemError, match=r"s·m = 5·1 = 5 < n = 6.*s ≥ 6"):
        Problem(A, B, np.eye(6), np.eye(1), C, [-1.0], [1.0], LaguerreBasis(5, 5.0))


def test_a_reference_changed_in_place_is_still_governed() -> None:
    ctrl = Controller.for_model(FlyingPlatform())
    reference = np.zeros(12)
    reference[0] = 0.05
    _, first = ctrl.step(np.zeros(12), reference)  # passed through: the effective reference
    assert first.certified and first.fraction == 1.0  # is the request
    reference[0] = -4.5  # the same array, now a request the plan cannot reach at once
    _, sol = ctrl.step(np.zeros(12), reference)
    assert sol.certified and 0.0 < sol.fraction < 1.0
    assert sol.effective_reference is not None and sol.effective_reference[0] > -4.5
