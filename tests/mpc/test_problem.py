"""Problem (6), its null-space elimination, and Algorithm 1."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.linalg import solve_continuous_are

from mpc import LaguerreBasis, Problem, ProblemError, Status
from mpc.models.flying_platform import FlyingPlatform
from mpc.qp import make_backend

# A double integrator with input and velocity bounds, asymmetric and one of them 0-sided-tight.
A2 = np.array([[0.0, 1.0], [0.0, 0.0]])
B2 = np.array([[0.0], [1.0]])
C2 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
LO2, HI2 = np.array([-1.0, -2.0]), np.array([0.5, 1.0])


def double_integrator(**kwargs: object) -> Problem:
    return Problem(A2, B2, np.eye(2), np.eye(1), C2, LO2, HI2, LaguerreBasis(8, 1.0), **kwargs)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def platform() -> Problem:
    model = FlyingPlatform()
    A, B = model.linearize()
    Q, R = model.cost_matrices()
    C, lo, hi = model.input_constraints()
    return Problem(A, B, Q, R, C, lo, hi, LaguerreBasis(5, 5.0))


def _grid_rows(problem: Problem, solution: object, t: np.ndarray) -> np.ndarray:
    z = np.vstack([solution.state(t), solution.input(t)])  # type: ignore[attr-defined]
    return problem.C @ z


def test_sizes_of_the_condensed_problem(platform: Problem) -> None:
    assert platform.Aeq.shape == (72, 105)
    assert platform.n_free == 33
    np.testing.assert_allclose(platform.N.T @ platform.H @ platform.N, np.eye(33), atol=1e-9)
    np.testing.assert_allclose(platform.N.T @ platform.H @ platform.F, 0.0, atol=1e-9)
    np.testing.assert_allclose(platform.Aeq @ platform.N, 0.0, atol=1e-9)
    np.testing.assert_allclose(platform.Aeq @ platform.F, platform.D, atol=1e-9)


@pytest.mark.parametrize("scale", [0.05, 0.3, 0.6])
def test_solution_satisfies_dynamics_and_initial_state(platform: Problem, scale: float) -> None:
    rng = np.random.default_rng(int(scale * 100))
    x0 = rng.normal(size=12) * scale * np.array([1, 1, 1, 1, 1, 1, 0.2, 0.2, 0.2, 1, 1, 1])
    sol = platform.solve(x0, max_iterations=20)
    assert sol.ok
    np.testing.assert_allclose(sol.state(0.0), x0, atol=1e-10)
    # ẋ̃ = Ax̃ + Bũ exactly: the coefficients of both sides agree (τ̇ = Mτ).
    lhs = sol.state_coefficients @ platform.basis.generator
    rhs = platform.A @ sol.state_coefficients + platform.B @ sol.input_coefficients
    np.testing.assert_allclose(lhs, rhs, atol=1e-9 * max(1.0, np.abs(rhs).max()))
    # ... and pointwise, by central differences.
    t = np.linspace(0.05, 2.0, 20)
    h = 1e-6
    xdot = (sol.state(t + h) - sol.state(t - h)) / (2 * h)
    np.testing.assert_allclose(
        xdot, platform.A @ sol.state(t) + platform.B @ sol.input(t), atol=1e-5
    )


@pytest.mark.parametrize("x0", [[0.1, 0.0], [2.0, 0.0], [5.0, -1.0]])
def test_cost_equals_the_integral(x0: list[float]) -> None:
    problem = double_integrator()
    sol = problem.solve(np.array(x0), max_iterations=30)
    assert sol.ok

    def running(t: float) -> float:
        x, u = sol.state(t), sol.input(t)
        return 0.5 * float(x @ x + u @ u)

    integral = quad(running, 0.0, np.inf, limit=400, epsabs=1e-12, epsrel=1e-10)[0]
    assert sol.cost == pytest.approx(integral, rel=1e-8)
    eta = sol.coefficients
    assert sol.cost == pytest.approx(0.5 * eta @ problem.H @ eta, rel=1e-10)


def test_unconstrained_cost_approaches_riccati_from_above() -> None:
    model = FlyingPlatform()
    A, B = model.linearize()
    Q, R = model.cost_matrices()
    P = solve_continuous_are(A, B, Q, R)
    x0 = np.random.default_rng(3).normal(size=12) * 0.01
    riccati = 0.5 * x0 @ P @ x0
    costs = []
    for size in (2, 3, 4, 5, 6, 8):
        problem = Problem(A, B, Q, R, np.zeros((1, 21)), [-1.0], [1.0], LaguerreBasis(size, 5.0))
        costs.append(problem.solve(x0).cost)
    assert all(c >= riccati * (1 - 1e-9) for c in costs)
    assert all(a >= b - 1e-12 for a, b in itertools.pairwise(costs))
    assert costs[3] < riccati * 1.02  # s = 5 within 2 % (BRIEF: 1.3 % on a similar model)


def test_cost_strictly_increases_over_iterations_and_certifies() -> None:
    problem = double_integrator(margin=1e-3)
    sol = problem.solve(np.array([5.0, -1.0]), max_iterations=50)
    assert sol.status is Status.CERTIFIED and sol.certified and sol.converged
    history = np.array(sol.cost_history)
    assert history.size >= 3
    assert np.all(np.diff(history) > 0.0)
    t = np.linspace(0.0, 20.0 / problem.basis.decay, 20001)
    rows = _grid_rows(problem, sol, t)
    assert np.all(rows.max(axis=1) <= HI2) and np.all(rows.min(axis=1) >= LO2)


def test_sample_set_never_exceeds_n_max() -> None:
    problem = double_integrator(margin=0.0)
    for n_max in (9, 10, 12):
        sol = problem.solve(np.array([5.0, -1.0]), max_iterations=30, n_max=n_max)
        assert sol.sample_times.size <= n_max


def test_certified_solution_matches_a_densely_sampled_qp(platform: Problem) -> None:
    x0 = np.zeros(12)
    x0[0], x0[4] = 1.0, 0.5
    tight = Problem(
        platform.A, platform.B, platform.Q, platform.R, platform.C, platform.lower,
        platform.upper, platform.basis, margin=1e-4,
    )  # fmt: skip
    sol = tight.solve(x0, max_iterations=50)
    assert sol.certified
    t = np.linspace(0.0, 20.0 / platform.basis.decay, 4001)
    rows = _grid_rows(platform, sol, t)
    assert np.all(rows <= platform.upper[:, None]) and np.all(rows >= platform.lower[:, None])
    # The same problem with (6c) imposed on a dense grid: a relaxation of (6), so its cost is a
    # lower bound, and a tight one.
    dense = np.linspace(0.0, 20.0 / platform.basis.decay, 801)
    base = (platform._KF @ x0).reshape(platform.n_constraints, platform.basis.size)
    G, lo, hi, _ = platform._sampled_rows(dense, base)
    # _sampled_rows backs the bounds off by the problem's margin; use the true bounds here.
    tau = platform.basis(dense)
    offset = (base @ tau).T.reshape(-1)
    lo = np.tile(platform.lower, dense.size) - offset
    hi = np.tile(platform.upper, dense.size) - offset
    result = make_backend("daqp", platform.n_free, tolerance=1e-9).solve(G, lo, hi)
    assert result.x is not None
    dense_cost = platform.unconstrained_cost(x0) + 0.5 * float(result.x @ result.x)
    assert dense_cost <= sol.cost * (1 + 1e-9)
    assert sol.cost == pytest.approx(dense_cost, rel=2e-3)


def test_both_backends_agree(platform: Problem) -> None:
    pytest.importorskip("piqp", reason="piqp is an extra (ihmpc[piqp]): not on armv7 boards")
    x0 = np.zeros(12)
    x0[1], x0[8] = -0.8, 0.2
    other = Problem(
        platform.A, platform.B, platform.Q, platform.R, platform.C, platform.lower,
        platform.upper, platform.basis, backend="piqp",
    )  # fmt: skip
    a = platform.solve(x0, max_iterations=20)
    b = other.solve(x0, max_iterations=20)
    assert a.certified and b.certified
    assert a.cost == pytest.approx(b.cost, rel=1e-5)
    np.testing.assert_allclose(a.input(0.0), b.input(0.0), atol=1e-3)


def test_infeasible_problem_gives_a_status() -> None:
    # λ = 5 and s = 5 cannot bring a double integrator 50 m back with |u| ≤ 0.5: (9) is infeasible.
    problem = Problem(A2, B2, np.eye(2), np.eye(1), C2, LO2, HI2, LaguerreBasis(5, 5.0))
    sol = problem.solve(np.array([50.0, 0.0]))
    assert sol.status is Status.INFEASIBLE
    assert not sol.ok and not sol.certified and np.isnan(sol.cost)


def test_max_iterations_one_reports_uncertified() -> None:
    problem = double_integrator()
    sol = problem.solve(np.array([5.0, -1.0]), max_iterations=1)
    assert sol.iterations == 1
    assert sol.status is Status.UNCERTIFIED and not sol.certified


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"A": np.ones((2, 3))}, "A: must be square"),
        ({"A": [[np.nan, 0.0], [0.0, 0.0]]}, "A: must be finite"),
        ({"B": np.ones((3, 1))}, "B: must have 2 rows"),
        ({"Q": np.array([[1.0, 0.5], [0.0, 1.0]])}, "Q: must be symmetric"),
        ({"Q": -np.eye(2)}, "Q: must be positive definite"),
        ({"R": np.zeros((1, 1))}, "R: must be positive definite"),
        ({"R": np.eye(2)}, r"R: must have shape \(1, 1\)"),
        ({"C": np.ones((2, 2))}, "C: must have n\\+m = 3 columns"),
        ({"lower": [0.1, -1.0]}, "lower: must be ≤ 0"),
        ({"upper": [1.0, -0.1]}, "upper: must be ≥ 0"),
        ({"upper": [1.0]}, "upper: must have one entry per row"),
        ({"lower": [np.nan, -1.0]}, "lower: must not contain NaN"),
        ({"basis": 5}, "basis: must be an mpc.LaguerreBasis"),
        ({"margin": 1.0}, "margin: must lie in"),
        ({"backend": "cvx"}, "unknown QP backend"),
    ],
)
def test_bad_input_gives_documented_errors(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {
        "A": A2, "B": B2, "Q": np.eye(2), "R": np.eye(1), "C": C2, "lower": LO2, "upper": HI2,
        "basis": LaguerreBasis(5, 1.0),
    }  # fmt: skip
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        Problem(**args)  # type: ignore[arg-type]


def test_unsolvable_dynamics_constraint_is_refused() -> None:
    # −λ an eigenvalue of A with no input acting on it: (6b) has no solution for some x0.
    A = np.array([[-1.0, 0.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ProblemError, match="not solvable for every x0"):
        Problem(A, B, np.eye(2), np.eye(1), np.zeros((1, 3)), [-1.0], [1.0], LaguerreBasis(3, 1.0))


def test_bad_state_is_refused(platform: Problem) -> None:
    with pytest.raises(ProblemError, match="x0"):
        platform.solve(np.full(12, np.nan))
    with pytest.raises(ProblemError, match="x0"):
        platform.solve(np.zeros(11))


def test_warm_start_hints_do_not_change_the_solution(platform: Problem) -> None:
    x0 = np.zeros(12)
    x0[0], x0[4] = 0.9, 0.4
    cold = platform.solve(x0, max_iterations=10)
    assert cold.active_times.size > 0
    times = np.concatenate([platform.basis.initial_sampling_instants(), cold.active_times + 1e-3])
    signs = np.concatenate(
        [np.zeros((platform.basis.size, platform.n_constraints), np.int8), cold.active_signs]
    )
    # One QP on the same instants: the same unique minimiser, warm or cold, up to the QP's
    # feasibility tolerance (Table I: 1e-5 relative to the largest bound, 26 N here).
    warm = platform.solve(x0, sample_times=times, warm_signs=signs, max_iterations=1)
    plain = platform.solve(x0, sample_times=times, max_iterations=1)
    assert warm.cost == pytest.approx(plain.cost, rel=1e-5)
    np.testing.assert_allclose(warm.input(0.0), plain.input(0.0), atol=5e-3)  # N
    # Algorithm 1 to the end: both certify, at the same cost up to the QP tolerance.
    warm = platform.solve(x0, sample_times=times, warm_signs=signs, max_iterations=10)
    plain = platform.solve(x0, sample_times=times, max_iterations=10)
    assert warm.certified and plain.certified
    assert warm.cost == pytest.approx(plain.cost, rel=1e-4)
    # Signs agree with the side of the bound each active row sits on.
    assert set(np.unique(cold.active_signs)) <= {-1, 0, 1}


def test_warm_signs_are_not_modified(platform: Problem) -> None:
    times = platform.basis.initial_sampling_instants()
    signs = np.zeros((times.size, platform.n_constraints), np.int8)
    signs[-1, 0] = 1
    platform.solve(np.zeros(12), sample_times=times, warm_signs=signs)
    assert signs[-1, 0] == 1


def test_a_non_finite_qp_solution_is_a_solver_error(
    platform: Problem, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mpc.qp import QPResult

    def broken(
        G: np.ndarray, lower: np.ndarray, upper: np.ndarray, warm: object = None
    ) -> QPResult:
        rows = G.shape[0]
        return QPResult(
            np.full(G.shape[1], np.nan), np.zeros(rows), np.zeros(rows, bool), "optimal", 1
        )

    monkeypatch.setattr(platform.backend, "solve", broken)
    monkeypatch.setattr(platform, "compiled_loop", False)  # the loop that calls the backend
    x0 = np.zeros(12)
    x0[0] = 1.0
    sol = platform.solve(x0)
    assert sol.status is Status.SOLVER_ERROR and not sol.ok


@pytest.mark.parametrize("compiled_loop", [True, False])
def test_later_qps_on_fewer_rows_give_the_plans_of_the_whole_qp(
    compiled_loop: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A later iteration's QP is solved first on the last QP's active rows and the new
    instants' (Problem._relaxed; the compiled loop does the same in C); its solution is kept
    only when it holds every row left out. Five set-point shifts flown twice, that way and
    with the whole QP every time: the same iterations, statuses and inputs (to 1e-9 N), and
    the relaxed QPs were solved and kept."""
    from scipy.linalg import expm

    from mpc import Controller, ControllerConfig

    model = FlyingPlatform()
    relaxed, whole = (Controller.for_model(model, ControllerConfig()) for _ in range(2))
    if compiled_loop and not relaxed.problem.compiled_loop:
        pytest.skip("no compiled loop here (compiled kernels and DAQP called directly)")
    relaxed.problem.compiled_loop = compiled_loop
    whole.problem.compiled_loop = False
    monkeypatch.setattr(whole.problem, "_relaxed", lambda *args: None)
    kept = []
    if not compiled_loop:
        original = relaxed.problem._relaxed

        def counted(*args: object) -> object:
            result = original(*args)  # type: ignore[arg-type]
            kept.append(result is not None)
            return result

        monkeypatch.setattr(relaxed.problem, "_relaxed", counted)
    A, B = model.linearize()
    n, m = B.shape
    zoh = expm(np.block([[A, B], [np.zeros((m, n + m))]]) * 0.01)
    Ad, Bd = zoh[:n, :n], zoh[:n, n:]
    worst = 0.0
    two = 0
    for shift in (0.5, 1.0, 1.5, -1.0, 2.0):
        x, reference = np.zeros(n), np.zeros(n)
        for tick in range(150):
            reference[0] = shift if 20 <= tick < 50 else 0.0
            ua, sa = relaxed.step(x, reference)
            ub, sb = whole.step(x, reference)
            assert (sa.status, sa.iterations) == (sb.status, sb.iterations), (shift, tick)
            worst = max(worst, float(np.abs(ua - ub).max()))
            two += sa.iterations >= 2
            x = Ad @ x + Bd @ (ua - relaxed.trim_input)
    assert worst <= 1e-9 and two > 10
    if compiled_loop:
        loop = relaxed.problem._loop
        assert loop is not None
        tried, held = loop.compiled.counts()
    else:
        tried, held = len(kept), sum(kept)
    assert tried >= 10 and held >= tried // 2
