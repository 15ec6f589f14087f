"""The compiled kernels (mpc._kernels) against the pure-Python ones: same verdicts, same values.

Each check runs both ways on the same data — the certificate's pieces on random and
adversarial curves (hypothesis), the QP rows, whole solves of the Flying Platform and the x500,
and closed-loop controllers — and must agree in values (1e-12 where the problem is well
conditioned) and exactly in verdicts, except where a curve touches its bound to rounding
(hypothesis sets bounds at a curve's own extremum): then either verdict is right, and the two
computations of that one value may fall either side of it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from configs.vehicle import load_model
from mpc import Controller, ControllerConfig, LaguerreBasis, Problem, Status
from mpc import _native as kernels
from mpc.certificate import CertificateKernel, _candidates, exact_extrema
from mpc.models.flying_platform import FlyingPlatform

ROOT = Path(__file__).resolve().parents[2]

compiled = pytest.mark.skipif(
    kernels.compiled is None, reason=f"mpc._kernels not built: {kernels.description}"
)


def test_the_extension_is_built_where_a_compiler_is() -> None:
    """CI has gcc: a build that silently fell back to numpy would skip every test below."""
    if shutil.which("gcc") or shutil.which("cc"):
        assert kernels.compiled is not None, kernels.description


def _python(code: str, kernels_choice: str) -> subprocess.CompletedProcess[str]:
    """``python -c code`` on this checkout with ``IHMPC_KERNELS=kernels_choice``."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), "IHMPC_KERNELS": kernels_choice}
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )


def test_the_environment_selects_the_kernels() -> None:
    code = "import mpc._native as k; print(k.description)"
    chosen = _python(code, "python")
    assert chosen.returncode == 0 and chosen.stdout.startswith("pure Python (IHMPC_KERNELS=python)")
    bad = _python(code, "fast")
    assert bad.returncode != 0 and "IHMPC_KERNELS='fast': expected auto, native or python" in (
        bad.stderr
    )


BASES = (LaguerreBasis(5, 5.0), LaguerreBasis(3, 2.0), LaguerreBasis(7, 8.0))
PAIRS = {
    b.size: (CertificateKernel(b, native=True), CertificateKernel(b, native=False))
    for b in BASES
    if kernels.compiled is not None
}
GRIDS = {b.size: (b, b(np.linspace(0.0, 20.0 / b.decay, 4001))) for b in BASES}
fraction = st.sampled_from([0.0, 0.2, 0.5, 0.9, 0.99, 1.0, 1.01, 1.5, np.inf])


def _bounds(f: np.ndarray, lo_frac: float, hi_frac: float, wiggle: float) -> tuple[float, float]:
    lower = -lo_frac * wiggle * max(0.0, -f.min()) if np.isfinite(lo_frac) else -np.inf
    upper = hi_frac * wiggle * max(0.0, f.max()) if np.isfinite(hi_frac) else np.inf
    return lower, upper


def _tie(basis: LaguerreBasis, row: np.ndarray, lower: float, upper: float) -> bool:
    """A decision at rounding level, where a verdict either way is right: the curve's exact
    extremum is its bound, or the monotone test's tail starts at the last stationary point (past
    T), where P' − λP is 0 but for rounding, so the sign test on its Taylor coefficients falls
    either way (hypothesis found one: s = 3, c = (−7, 0, 0.1127))."""
    _, f_max, _, f_min = exact_extrema(basis, row[None, :])
    scale = max(1.0, float(np.abs(row).max()))
    if abs(f_max[0] - upper) <= 1e-11 * scale or abs(f_min[0] - lower) <= 1e-11 * scale:
        return True
    t, _ = _candidates(basis, row[None, :])
    kernel = PAIRS[basis.size][1]
    end = max(float(t.max()), kernel.horizon_s)
    if end <= kernel.horizon_s:
        return False
    taylor = (row @ kernel._poly) @ (kernel._binom * end**kernel._lag)
    q = -basis.decay * taylor
    q[:-1] += taylor[1:] * np.arange(1, basis.size)
    return bool(abs(q[0]) <= 1e-10 * max(float(np.abs(q).max()), 1e-300))


@compiled
@settings(max_examples=1500, deadline=None)
@example(3, [-7.0, 0.0, 0.1126746524915685, 0.0, 0.0, 0.0, 0.0], 1.5, 1.5, 0.9375)
@example(3, [1.5, 2.25, 1e-10, 0.0, 0.0, 0.0, 0.0], 0.0, 0.0, 1.0)
@example(3, [1.0, 1.5, 1e-12, 0.0, 0.0, 0.0, 0.0], 0.0, 0.0, 1.0)
@given(
    st.sampled_from([b.size for b in BASES]),
    st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=7, max_size=7),
    fraction,
    fraction,
    st.floats(0.9, 1.1),
)
def test_certificate_pieces_agree(
    size: int, c: list[float], lo_frac: float, hi_frac: float, wiggle: float
) -> None:
    basis, tau = GRIDS[size]
    native, python = PAIRS[size]
    row = np.array(c[:size])
    lower, upper = _bounds(row @ tau, lo_frac, hi_frac, wiggle)
    lo, hi, rows = np.array([lower]), np.array([upper]), row[None, :]
    tie = _tie(basis, row, lower, upper)
    if not tie:
        assert native.hull_check(rows, lo, hi)[0] == python.hull_check_py(rows, lo, hi)[0]
    # Stationary points: the same instants (any order) and values, as closely as their
    # conditioning allows (near-double roots are known to ~√eps by either method);
    # test_candidates_agree_to_1e_12 holds well-separated ones to 1e-12.
    t_c, f_c = native.candidates(rows)
    t_p, f_p = _candidates(basis, rows)
    scale = max(1.0, float(np.abs(f_p).max()))
    # Where P' − λP is nearly of lower degree (leading coefficient below 1e-6 of the largest),
    # a root runs off to ~1/lead (clipped, or past 700/λ: no candidate) and LAPACK's eigenvalues
    # of the badly scaled companion lose the other roots' digits (hypothesis: c = (1.5, 2.25,
    # 1e-10) gives 0.9166679 for the root 0.9166667): there the compiled candidates must be
    # points of the curve at least as extreme as numpy's; elsewhere both agree.
    mono = row @ basis.monomial_coefficients
    q = -basis.decay * mono
    q[:-1] += mono[1:] * np.arange(1, size)
    if abs(q[-1]) >= 1e-6 * float(np.abs(q).max()):
        np.testing.assert_allclose(np.sort(f_c), np.sort(f_p), rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(np.sort(t_c), np.sort(t_p), rtol=1e-6, atol=1e-9)
    else:
        on_curve = np.einsum("i,ik->k", row, basis(t_c[0]))
        np.testing.assert_allclose(f_c[0], on_curve, rtol=0, atol=1e-12 * scale)
        assert f_c.max() >= f_p.max() - 1e-12 * scale and f_c.min() <= f_p.min() + 1e-12 * scale
    if tie:
        return
    mono_c = native.monotone_check(rows, t_p, f_p, lo, hi)[0]
    assert mono_c == python.monotone_check_py(rows, t_p, f_p, lo, hi)[0]
    for breakpoints in (None, t_p):
        a = native.refine(rows, lo, hi, np.array([0]), breakpoints)
        b = python.refine_py(rows, lo, hi, np.array([0]), breakpoints)
        assert (a.satisfied, a.undecided_rows, a.refinements) == (
            b.satisfied,
            b.undecided_rows,
            b.refinements,
        )
        assert len(a.violations) == len(b.violations)
        for (ra, ta), (rb, tb) in zip(a.violations, b.violations, strict=True):
            assert ra == rb and ta == pytest.approx(tb, rel=1e-12, abs=1e-12)


@compiled
def test_candidates_agree_to_1e_12() -> None:
    """20 000 random rows: the stationary points by Aberth's iteration (C) and by companion
    eigenvalues (LAPACK), and the values there."""
    basis = GRIDS[5][0]
    native = PAIRS[5][0]
    c = np.random.default_rng(1).normal(size=(20_000, 5))
    t_c, f_c = native.candidates(c)
    t_p, f_p = _candidates(basis, c)
    assert native.compiled.candidates(c, np.empty_like(c), np.empty_like(c))  # no fallback
    np.testing.assert_allclose(np.sort(t_c, axis=1), np.sort(t_p, axis=1), rtol=0, atol=1e-12)
    scale = np.maximum(1.0, np.abs(f_p).max(axis=1, keepdims=True))
    np.testing.assert_allclose(
        np.sort(f_c, axis=1) / scale, np.sort(f_p, axis=1) / scale, rtol=0, atol=1e-12
    )


@compiled
def test_many_rows_at_once_agree() -> None:
    """500 random rows in one call of each piece, bounds around the curves' own range."""
    basis, tau = GRIDS[5]
    native, python = PAIRS[5]
    rng = np.random.default_rng(11)
    c = rng.normal(size=(500, 5))
    f = c @ tau
    lower = -rng.uniform(0.0, 1.3, 500) * np.maximum(-f.min(axis=1), 0.0)
    upper = rng.uniform(0.0, 1.3, 500) * np.maximum(f.max(axis=1), 0.0)
    np.testing.assert_array_equal(
        native.hull_check(c, lower, upper), python.hull_check_py(c, lower, upper)
    )
    t, v = _candidates(basis, c)
    np.testing.assert_array_equal(
        native.monotone_check(c, t, v, lower, upper),
        python.monotone_check_py(c, t, v, lower, upper),
    )
    rows = np.flatnonzero(~python.hull_check_py(c, lower, upper))
    assert rows.size > 100
    for breakpoints in (None, t):
        a = native.refine(c, lower, upper, rows, breakpoints)
        b = python.refine_py(c, lower, upper, rows, breakpoints)
        assert a.satisfied == b.satisfied and a.undecided_rows == b.undecided_rows
        assert a.refinements == b.refinements
        assert [r for r, _ in a.violations] == [r for r, _ in b.violations]
        np.testing.assert_allclose(
            [t for _, t in a.violations], [t for _, t in b.violations], rtol=1e-12
        )


def _pair(model: object) -> tuple[Problem, Problem]:
    A, B = model.linearize()  # type: ignore[attr-defined]
    Q, R = model.cost_matrices()  # type: ignore[attr-defined]
    C, lo, hi = model.input_constraints()  # type: ignore[attr-defined]
    basis = LaguerreBasis(5, 5.0)
    return tuple(  # type: ignore[return-value]
        Problem(A, B, Q, R, C, lo, hi, basis, native=flag) for flag in (True, False)
    )


@compiled
@pytest.mark.parametrize("vehicle", ["flying_platform", "x500"])
def test_solves_agree(vehicle: str) -> None:
    model = (
        FlyingPlatform()
        if vehicle == "flying_platform"
        else load_model(ROOT / "configs" / "x500.toml")
    )
    native, python = _pair(model)
    rng = np.random.default_rng(3)
    paths: set[tuple[str, int]] = set()
    for scale in (0.01, 0.3, 1.0, 2.0, 4.0):
        for _ in range(8):
            x = rng.normal(size=native.n_states) * scale
            for direction in (None, rng.normal(size=native.n_states) * scale):
                a = native.solve(x, direction=direction, max_iterations=4)
                b = python.solve(x, direction=direction, max_iterations=4)
                paths.add((a.status.value, a.iterations))
                same = (a.status, a.iterations, a.converged)
                assert same == (b.status, b.iterations, b.converged)
                np.testing.assert_allclose(a.coefficients, b.coefficients, rtol=1e-9, atol=1e-9)
                np.testing.assert_allclose(a.sample_times, b.sample_times, rtol=0, atol=1e-9)
                np.testing.assert_array_equal(a.active_signs, b.active_signs)
                assert a.fraction == pytest.approx(b.fraction, abs=1e-9)
                assert a.cost == pytest.approx(b.cost, rel=1e-9, nan_ok=True)
    # Both the unconstrained path and constrained ones of several iterations were compared.
    assert {it for _, it in paths} >= {1, 2}
    assert len(paths) >= 3


@compiled
def test_daqp_called_directly_is_daqp_solve_bit_for_bit() -> None:
    """The compiled kernels call DAQP's C entry in the daqp extension itself: the same solver,
    so every result must be daqp.solve's to the last bit (x, multipliers, signs, iterations,
    status), with and without warm starts, feasible or not, with no rows."""
    from mpc.qp import DaqpBackend

    problem, _ = _pair(FlyingPlatform())
    n = problem.n_free
    direct = DaqpBackend(n, native=True, tolerance=1e-5)
    if direct._direct is None:
        import importlib.metadata

        pytest.skip(f"daqp {importlib.metadata.version('daqp')}: not called directly")
    wrapped = DaqpBackend(n, native=True, tolerance=1e-5)
    wrapped._direct = None  # daqp.solve, as without the compiled kernels
    rng = np.random.default_rng(11)
    statuses: set[str] = set()
    warm_started = active = 0
    for k in range(120):
        times = np.concatenate([problem._initial_times, rng.uniform(0.0, 4.0, k % 9)])
        x = rng.normal(size=problem.n_states) * (0.02 + 0.1 * (k % 4))  # most feasible
        base = (problem._KF @ x).reshape(problem.n_constraints, problem.basis.size)
        G, lo, hi, _ = problem._sampled_rows(times, base, None, False)
        G, lo, hi = G.copy(), lo.copy(), hi.copy()
        if k % 17 == 0:  # contradictory bounds on one row: infeasible
            lo[0], hi[0] = 1.0, -1.0
        warm = None
        if k % 3:
            warm = rng.choice(np.array([-1, 0, 0, 0, 1], dtype=np.int8), size=G.shape[0])
            warm_started += 1
        a = direct.solve(G, lo, hi, warm)
        b = wrapped.solve(G, lo, hi, warm)
        statuses.add(a.status)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        if a.status != "optimal":  # no solution; DAQP leaves the multipliers undefined
            assert a.x is None and b.x is None
            continue
        assert a.x is not None and b.x is not None and a.x.tobytes() == b.x.tobytes()
        assert a.duals.tobytes() == b.duals.tobytes() and a.signs.tobytes() == b.signs.tobytes()
        active += int(np.count_nonzero(a.signs) > 0)
    assert statuses == {"optimal", "infeasible"} and warm_started > 50 and active > 30
    empty = np.zeros((0, n))
    a = direct.solve(empty, np.zeros(0), np.zeros(0), None)
    b = wrapped.solve(empty, np.zeros(0), np.zeros(0), None)
    assert a.status == b.status == "optimal" and a.x is not None and b.x is not None
    assert a.x.tobytes() == b.x.tobytes() and a.duals.size == 0


def _same_solution(a: object, b: object) -> None:
    """Two Solutions equal to the last bit (floats compared as bytes: NaN, −0)."""
    for name in ("status", "certified", "converged", "iterations", "fraction"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("coefficients", "sample_times", "active_times", "active_signs"):
        u, v = getattr(a, name), getattr(b, name)
        assert u.shape == v.shape and u.tobytes() == v.tobytes(), name
    assert np.array(a.cost_history).tobytes() == np.array(b.cost_history).tobytes()
    assert np.float64(a.cost).tobytes() == np.float64(b.cost).tobytes()
    assert a.certificate == b.certificate


@compiled
@pytest.mark.parametrize("vehicle", ["flying_platform", "x500"])
def test_the_compiled_loop_is_the_python_loop_bit_for_bit(vehicle: str) -> None:
    """Algorithm 1's ungoverned iterations in C (mpc._kernels.Loop) against the Python loop
    on the same compiled kernels: every field of every Solution to the last bit, from cold
    and warm starts, with the reserve's bounds, a small N_max (inactive instants dropped),
    1 to 4 iterations and a deadline already passed; then as a controller's solves."""
    model = (
        FlyingPlatform()
        if vehicle == "flying_platform"
        else load_model(ROOT / "configs" / "x500.toml")
    )
    compiled_loop, python_loop = _pair(model)[0], _pair(model)[0]
    if not compiled_loop.compiled_loop:
        pytest.skip("DAQP is not called directly here: the compiled loop is not used")
    python_loop.compiled_loop = False
    n_c = compiled_loop.n_constraints
    rng = np.random.default_rng(17)
    seen: set[tuple[str, int]] = set()
    dropped = 0
    for k in range(160):
        x = rng.normal(size=compiled_loop.n_states) * (0.05, 0.2, 0.4, 0.8)[k % 4]
        times = warm = None
        if k % 3:
            times = np.concatenate([compiled_loop._initial_times, rng.uniform(0.0, 3.0, k % 7)])
            warm = rng.choice(np.array([-1, 0, 0, 0, 1], np.int8), size=(times.size, n_c))
        n_max = (135, 12, times.size + 2 if times is not None else 9)[k % 3]
        kwargs = dict(
            sample_times=times,
            warm_signs=warm,
            max_iterations=1 + k % 4,
            n_max=n_max,
            reserve=k % 5 == 0,
            deadline_ns=0 if k % 8 == 2 else None,
        )
        a = compiled_loop.solve(x, **kwargs)  # type: ignore[arg-type]
        b = python_loop.solve(x, **kwargs)  # type: ignore[arg-type]
        _same_solution(a, b)
        seen.add((a.status.value, a.iterations))
        dropped += int(a.sample_times.size == n_max and a.iterations > 1)
    statuses = {status for status, _ in seen}
    assert {"certified", "time_budget"} <= statuses
    assert {iterations for _, iterations in seen} >= {1, 2, 3}
    assert dropped > 0
    cfg = ControllerConfig()
    a_ctl, b_ctl = (
        Controller(problem, trim_input=model.trim_input(), period_s=cfg.period_s)
        for problem in (compiled_loop, python_loop)
    )
    A, B = model.linearize()
    x = np.zeros(compiled_loop.n_states)
    target = np.zeros(compiled_loop.n_states)
    for tick in range(200):
        target[0] = 1.0 if 20 <= tick < 120 else 0.0
        ua, sa = a_ctl.step(x, target)
        ub, sb = b_ctl.step(x, target)
        assert ua.tobytes() == ub.tobytes(), tick
        _same_solution(sa, sb)
        x = x + 0.01 * (A @ x + B @ (ua - a_ctl.trim_input))


@compiled
def test_a_problem_that_ran_the_compiled_loop_is_freed() -> None:
    """The loop (a C object the collector does not see) holds its problem weakly."""
    import gc
    import weakref

    problem = _pair(FlyingPlatform())[0]
    x = np.zeros(problem.n_states)
    x[0] = 1.0
    assert problem.solve(x).iterations >= 1 and problem._loop is not None
    gone = weakref.ref(problem)
    del problem
    gc.collect()
    assert gone() is None


@compiled
def test_the_compiled_loop_reports_an_infeasible_qp() -> None:
    """DAQP's infeasibility comes out of the compiled loop as the Python loop's: the status,
    the iterations, the instants and the cost history so far."""
    compiled_loop, python_loop = _pair(FlyingPlatform())[0], _pair(FlyingPlatform())[0]
    if not compiled_loop.compiled_loop:
        pytest.skip("DAQP is not called directly here: the compiled loop is not used")
    python_loop.compiled_loop = False
    # A state far outside what the inputs can hold: the sampled QP has no solution.
    x = np.zeros(compiled_loop.n_states)
    x[6:9] = 400.0
    a, b = compiled_loop.solve(x), python_loop.solve(x)
    assert a.status is Status.INFEASIBLE and not a.ok
    _same_solution(a, b)


@compiled
def test_rows_agree_with_and_without_the_governor() -> None:
    native, python = _pair(FlyingPlatform())
    rng = np.random.default_rng(5)
    times = np.concatenate([native._initial_times, rng.uniform(0.0, 3.0, 7)])
    base = rng.normal(size=(native.n_constraints, native.basis.size))
    x = rng.normal(size=native.n_states)
    gov = native._governor(x, rng.normal(size=native.n_states))
    assert gov is not None
    for g, reserve in ((None, False), (None, True), (gov, False)):
        a = native._sampled_rows(times, base, g, reserve)
        b = python._sampled_rows(times, base, g, reserve)
        for u, v in zip(a[:3], b[:3], strict=True):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12)
        assert a[3] == b[3]


@compiled
def test_closed_loop_inputs_agree() -> None:
    """300 ticks of a 1 m set-point shift and back, each controller on its own kernels."""
    model = FlyingPlatform()
    cfg = ControllerConfig()
    a, b = (
        Controller(problem, trim_input=model.trim_input(), period_s=cfg.period_s)
        for problem in _pair(model)
    )
    A, B = model.linearize()
    x = np.zeros(12)
    target = np.zeros(12)
    worst = 0.0
    for tick in range(300):
        target[0] = 1.0 if 20 <= tick < 150 else 0.0
        ua, sa = a.step(x, target)
        ub, sb = b.step(x, target)
        assert (sa.status, sa.iterations) == (sb.status, sb.iterations), tick
        worst = max(worst, float(np.abs(ua - ub).max()))
        x = x + 0.01 * (A @ x + B @ (ua - a.trim_input))
    assert worst <= 1e-9


GOLDEN = ROOT / "tests" / "data" / "golden"


@pytest.mark.parametrize("scenario", ["hover", "setpoint_shift"])
def test_golden_logs_replay_to_1e_9_with_either_kernel(scenario: str) -> None:
    """The recorded flights' inputs (from before the compiled kernels) come back to 1e-9 N,
    compiled in this process and in numpy in another (IHMPC_KERNELS=python)."""
    from ihmpc.replay import replay

    report = replay(GOLDEN / scenario, tolerance=1e-9)
    assert report.ok and report.compared > 500, report
    code = (
        "import sys; from pathlib import Path; from ihmpc.replay import replay; "
        f"r = replay(Path({str(GOLDEN / scenario)!r}), tolerance=1e-9); "
        "print(r.compared, r.max_deviation_n); sys.exit(0 if r.ok else 1)"
    )
    done = _python(code, "python")
    assert done.returncode == 0, done.stdout + done.stderr
    compared, deviation = done.stdout.split()
    assert int(compared) == report.compared and float(deviation) <= 1e-9
