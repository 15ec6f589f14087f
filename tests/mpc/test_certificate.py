"""The Bézier certificate of Section IV, extended to [0, ∞), and the exact stationary points."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mpc import LaguerreBasis, certify, exact_extrema, worst_violations
from mpc.certificate import CertificateKernel, stationary_values

BASIS = LaguerreBasis(5, 5.0)
GRID = np.linspace(0.0, 20.0 / BASIS.decay, 8001)
TAU_GRID = BASIS(GRID)

# A curve like the paper's Fig. 2: five basis functions, −1.8 ≤ f ≤ 8, decided by refinement.
FIG2 = np.array([1.898, 0.471, -0.491, -0.647, -1.778])
# ../shared/BRIEF.md §1: within [−1, 0] on [0, 2(s−1)/λ] = [0, 1.6], positive near t = 1.9.
# Found by maximising f(1.9) subject to −1 ≤ f ≤ 0 on [0, 1.6] (a linear program), then scaled
# and pushed below 0 so that it is strictly inside [−1, 0) on [0, 1.6].
TAIL = 0.95 * np.array([-0.34269668, 0.26777523, -0.4695589, 0.31784782, 0.22663253])
TAIL[0] -= 0.01


def test_fig2_case_is_decided_after_refinements() -> None:
    f = FIG2 @ TAU_GRID
    assert f.max() < 8.0 and f.min() > -1.8
    assert f.max() > 7.0 and f.min() < -1.0  # close to both bounds
    cert = certify(BASIS, FIG2[None, :], -1.8, 8.0)
    assert cert.satisfied is True
    assert cert.refinements >= 2  # the first hull is not conclusive, as in Fig. 2


def test_tail_violation_beyond_the_paper_interval_is_found() -> None:
    t16 = np.linspace(0.0, 1.6, 1601)
    f16 = TAIL @ BASIS(t16)
    assert f16.max() < 0.0 and f16.min() > -1.0
    f = TAIL @ TAU_GRID
    assert f.max() > 0.03 and 1.8 < GRID[np.argmax(f)] < 2.0
    cert = certify(BASIS, TAIL[None, :], -1.0, 0.0)
    assert cert.satisfied is False
    ((row, t),) = cert.violations
    assert row == 0 and t > 1.6
    assert TAIL @ BASIS(t) > 0.0  # the reported instant is on the curve, outside the bounds
    ((row, t_worst, amount),) = worst_violations(BASIS, TAIL[None, :], -1.0, 0.0)
    assert abs(t_worst - GRID[np.argmax(f)]) < 5e-3
    assert amount == pytest.approx(f.max(), rel=1e-6)


def test_exact_extrema_match_dense_grid() -> None:
    rng = np.random.default_rng(0)
    c = rng.normal(size=(200, 5))
    t_max, f_max, _, f_min = exact_extrema(BASIS, c)
    f = c @ TAU_GRID
    # The exact extremes bound the grid's and exceed them only by the grid's resolution.
    assert np.all(f_max >= np.maximum(f.max(axis=1), 0.0) - 1e-12)
    assert np.all(f_min <= np.minimum(f.min(axis=1), 0.0) + 1e-12)
    np.testing.assert_allclose(f_max, np.maximum(f.max(axis=1), 0.0), rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(f_min, np.minimum(f.min(axis=1), 0.0), rtol=1e-4, atol=1e-9)
    finite = np.isfinite(t_max)
    np.testing.assert_allclose(
        np.einsum("ri,ir->r", c[finite], BASIS(t_max[finite])), f_max[finite]
    )


def test_zero_curve_and_infinite_bounds() -> None:
    assert certify(BASIS, np.zeros((2, 5)), [0.0, -1.0], [0.0, 1.0]).satisfied is True
    c = np.array([[5.0, -3.0, 1.0, 0.0, 2.0]])
    assert certify(BASIS, c, -np.inf, np.inf).satisfied is True


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="lower ≤ 0 ≤ upper"):
        certify(BASIS, np.ones((1, 5)), 0.5, 1.0)
    with pytest.raises(ValueError, match="shape"):
        certify(BASIS, np.ones((1, 4)), -1.0, 1.0)
    with pytest.raises(ValueError, match="finite"):
        certify(BASIS, np.full((1, 5), np.nan), -1.0, 1.0)


coefficients = st.lists(
    st.floats(-10.0, 10.0, allow_nan=False, allow_infinity=False), min_size=5, max_size=5
)
# Bounds as fractions of the curve's range: 0 (a bound of exactly 0), one-sided (inf), tight.
fraction = st.sampled_from([0.0, 0.2, 0.5, 0.9, 0.99, 1.0, 1.01, 1.5, np.inf])


@settings(max_examples=3000, deadline=None)
@given(coefficients, fraction, fraction, st.floats(0.9, 1.1))
def test_certificate_never_says_satisfied_when_the_grid_finds_a_violation(
    c: list[float], lo_frac: float, hi_frac: float, wiggle: float
) -> None:
    row = np.array(c)
    f = row @ TAU_GRID
    lower = -lo_frac * wiggle * max(0.0, -f.min()) if np.isfinite(lo_frac) else -np.inf
    upper = hi_frac * wiggle * max(0.0, f.max()) if np.isfinite(hi_frac) else np.inf
    cert = certify(BASIS, row[None, :], lower, upper)
    # A violation of rounding size (a curve through a root of a zero bound) is no violation.
    tol = 1e-12 * np.abs(f).max()
    violated_on_grid = f.max() - upper > tol or lower - f.min() > tol
    exact = worst_violations(BASIS, row[None, :], lower, upper)
    if cert.satisfied is True:
        assert not violated_on_grid
        assert not exact or exact[0][2] < 1e-9 * max(1.0, np.abs(f).max())
    if cert.satisfied is False:
        ((_, t),) = cert.violations
        value = row @ BASIS(t)
        # A point of violation, or one on the bound to rounding next to it (hypothesis found a
        # curve 5.9e-5 below a bound set at its grid minimum, reported at an instant where it
        # equals the bound to 4e-15); the exact check below confirms the violation.
        assert value > upper - tol or value < lower + tol
        # The exact check agrees, unless the violation is of rounding size (a bound set at the
        # curve's own value, as a grid point at t = 0 gives): then the two computations of
        # the same value may fall either side of it.
        assert exact or lower - tol <= value <= upper + tol
    if violated_on_grid:
        assert cert.satisfied is not True
        assert exact


def test_random_rows_at_once_agree_with_the_exact_check() -> None:
    rng = np.random.default_rng(7)
    c = rng.normal(size=(500, 5))
    f = c @ TAU_GRID
    lower = -rng.uniform(0.0, 1.2, 500) * np.maximum(-f.min(axis=1), 0.0)
    upper = rng.uniform(0.0, 1.2, 500) * np.maximum(f.max(axis=1), 0.0)
    cert = certify(BASIS, c, lower, upper)
    exact_rows = {r for r, _, _ in worst_violations(BASIS, c, lower, upper)}
    assert {r for r, _ in cert.violations} <= exact_rows
    undecided = set(cert.undecided_rows)
    # Every row the exact check finds violated is either reported violated or left undecided.
    assert exact_rows <= {r for r, _ in cert.violations} | undecided
    assert len(undecided) < 25  # undecided only for curves that graze a bound


KERNEL = CertificateKernel(BASIS)


@settings(max_examples=1500, deadline=None)
@given(coefficients, fraction, fraction, st.floats(0.9, 1.1), st.floats(0.0, 0.05))
def test_stationary_partition_tests_are_sound(
    c: list[float], lo_frac: float, hi_frac: float, wiggle: float, jitter: float
) -> None:
    """The derivative test on a stationary-point partition, and the refinement started from it,
    never prove a row that leaves its bounds — even with badly placed breakpoints."""
    row = np.array(c)[None, :]
    f = row[0] @ TAU_GRID
    lower = -lo_frac * wiggle * max(0.0, -f.min()) if np.isfinite(lo_frac) else -np.inf
    upper = hi_frac * wiggle * max(0.0, f.max()) if np.isfinite(hi_frac) else np.inf
    lo, hi = np.array([lower]), np.array([upper])
    t, values = stationary_values(BASIS, row)
    rng = np.random.default_rng(len(c) + int(1e3 * jitter))
    moved = np.maximum(t + jitter * rng.normal(size=t.shape), 0.0)
    moved[:, 0] = 0.0
    moved_values = np.einsum("ri,irj->rj", row, BASIS(moved.ravel()).reshape(5, 1, -1))
    tol = 1e-12 * np.abs(f).max()
    violated = f.max() - upper > tol or lower - f.min() > tol
    for times, vals in ((t, values), (moved, moved_values)):
        if KERNEL.monotone_check(row, times, vals, lo, hi)[0]:
            assert not violated
        cert = KERNEL.refine(row, lo, hi, np.array([0]), times)
        if cert.satisfied is True:
            assert not violated


def test_monotone_check_proves_a_curve_along_its_bound() -> None:
    # A curve that sits within 0.2 % of its lower bound on a stretch: the unrefined hull fails,
    # the derivative test on the stationary partition proves it at once.
    t16 = np.linspace(0.0, 1.6, 1601)
    row = FIG2[None, :]
    f = FIG2 @ BASIS(t16)
    lower, upper = np.array([f.min() * 1.002]), np.array([f.max() * 1.002])
    assert not KERNEL.hull_check(row, lower, upper)[0]
    t, values = stationary_values(BASIS, row)
    assert KERNEL.monotone_check(row, t, values, lower, upper)[0]
