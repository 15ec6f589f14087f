"""Certificates that ``lower ≤ τ(t)ᵀc_r ≤ upper`` holds for every ``t ≥ 0`` (Section IV).

Two checks of each constraint row ``f_r(t) = τ(t)ᵀ c_r = P_r(t) e^{-λt}``:

* :func:`certify` — the paper's conservative Bézier test: the polynomial part in Bernstein form
  (17), the Bézier upper bound of the exponential (18), their product (19) and the convex-hull
  test (20), refined by de Casteljau splits. Unlike eq. (15), which holds for ``|f|`` only, it
  covers all of ``[0, ∞)``: the interval ``[0, 2(s-1)/λ]`` is checked by Bézier hulls and the
  tail ``[T, ∞)`` by a rigorous bound (docs/algorithm.md §3), so one-sided, asymmetric and zero
  bounds are decided correctly.
* :func:`exact_extrema` / :func:`worst_violations` — the exact supremum and infimum through the
  stationary points, the real roots of ``P' − λP`` (degree ``s-1``); used to locate the worst
  violation instant in Algorithm 1 and to cross-check the Bézier verdict.

Length: the Bézier bounds (17)–(20), the tail bound, the exact stationary points and the
derivative test are one certificate sharing one precomputed kernel; the proofs are in the
docstrings (docs/algorithm.md §3).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import comb, e
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _native
from .basis import LaguerreBasis

FloatArray = NDArray[np.float64]

__all__ = [
    "Certificate",
    "CertificateKernel",
    "certify",
    "exact_extrema",
    "stationary_values",
    "worst_violations",
]


@dataclass(frozen=True)
class Certificate:
    """Verdict of the Bézier check on every constraint row.

    Attributes
    ----------
    satisfied
        True: every row is proven within its bounds for all ``t ≥ 0``. False: a violation
        instant was found on some row. None: undecided within the refinement limit.
    violations
        ``(row, t)`` pairs, t in s, at which a row is known to leave its bounds (points on the
        curve itself: ends of Bézier pieces, or stationary points in Algorithm 1's check).
    undecided_rows
        Rows neither proven nor refuted within the refinement limit.
    refinements
        Number of pieces split in total.
    """

    satisfied: bool | None
    violations: tuple[tuple[int, float], ...] = ()
    undecided_rows: tuple[int, ...] = ()
    refinements: int = 0


def _mono_to_bernstein(degree: int) -> FloatArray:
    """``W`` with ``β = a @ W`` for a polynomial ``Σ a_k σ^k`` on ``σ ∈ [0, 1]``."""
    w = np.zeros((degree + 1, degree + 1))
    for k in range(degree + 1):
        for i in range(k, degree + 1):
            w[k, i] = comb(i, k) / comb(degree, k)
    return w


def _taylor_shift(size: int, shift: float) -> FloatArray:
    """``S`` with ``b = a @ S``: Taylor coefficients at ``shift`` of ``Σ a_j t^j``."""
    s = np.zeros((size, size))
    for j in range(size):
        for k in range(j + 1):
            s[j, k] = comb(j, k) * shift ** (j - k)
    return s


_SATISFIED = Certificate(True)


def _de_casteljau(beta: FloatArray, r: float) -> tuple[FloatArray, FloatArray]:
    """Control points of the two halves of a Bézier curve split at parameter r."""
    n = beta.size
    left, right = np.empty(n), np.empty(n)
    work = beta.astype(np.float64)
    left[0], right[n - 1] = work[0], work[n - 1]
    for level in range(1, n):
        work = (1.0 - r) * work[:-1] + r * work[1:]
        left[level], right[n - 1 - level] = work[0], work[-1]
    return left, right


class CertificateKernel:
    """Precomputed matrices of the Bézier check for one basis (shared by every call).

    Parameters
    ----------
    basis
        The Laguerre basis of the curves.
    exp_degree
        ``n_e`` of eq. (18): degree of the Bézier upper bound of the exponential.
    split_ratio
        Where a piece ``[a, b]`` is split: at ``a + split_ratio·(b − a)`` (Table I: 0.3).
    max_refinements
        Maximum refinement depth of a piece (Table I: 10).
    native
        Run the checks in the compiled kernels (:mod:`mpc._native`): None follows the process's
        choice, True requires them, False keeps numpy. Same verdicts either way.
    """

    def __init__(
        self,
        basis: LaguerreBasis,
        *,
        exp_degree: int = 5,
        split_ratio: float = 0.3,
        max_refinements: int = 10,
        native: bool | None = None,
    ) -> None:
        if exp_degree < 1:
            raise ValueError(f"exp_degree must be ≥ 1, got {exp_degree}")
        if not 0.0 < split_ratio < 1.0:
            raise ValueError(f"split_ratio must lie in (0, 1), got {split_ratio}")
        if max_refinements < 0:
            raise ValueError(f"max_refinements must be ≥ 0, got {max_refinements}")
        self.basis = basis
        self.exp_degree = exp_degree
        self.split_ratio = split_ratio
        self.max_refinements = max_refinements
        s, ne, lam = basis.size, exp_degree, basis.decay
        self.horizon_s = basis.check_horizon_s
        self._poly = np.array(basis.monomial_coefficients)  # (s, s): τ̂ = P @ t^k
        self._to_bern = _mono_to_bernstein(s - 1)
        # Product of a degree-(s-1) and a degree-n_e Bézier curve: γ = (β ⊗ e · w) @ scatter.
        w = np.array([[comb(s - 1, i) * comb(ne, j) / comb(s - 1 + ne, i + j)
                       for j in range(ne + 1)] for i in range(s)])  # fmt: skip
        scatter = np.zeros((s * (ne + 1), s + ne))
        for i in range(s):
            for j in range(ne + 1):
                scatter[i * (ne + 1) + j, i + j] = w[i, j]
        self._product = scatter
        self._exp_nodes = np.arange(ne + 1) / ne
        # h·q = h·P' − λh·P in Bernstein form on a piece of length h: β @ derivative − λhβ, with
        # the derivative n(β_{k+1} − β_k) elevated back to degree n = s − 1.
        deg = s - 1
        diff = np.zeros((s, max(deg, 1)))
        for k in range(deg):
            diff[k + 1, k], diff[k, k] = deg, -deg
        elevate = np.zeros((max(deg, 1), s))
        for k in range(s):
            if k >= 1:
                elevate[k - 1, k] = k / deg
            if k < deg:
                elevate[k, k] = 1.0 - k / deg
        self._derivative = diff @ elevate if deg >= 1 else np.zeros((s, s))
        # Bernstein coefficients from values at equispaced nodes: β = values @ collocation.
        self._nodes = np.linspace(0.0, 1.0, s) if s > 1 else np.zeros(1)
        bern_at_nodes = np.array(
            [[comb(deg, i) * x**i * (1 - x) ** (deg - i) for i in range(s)] for x in self._nodes]
        )
        self._collocation = np.linalg.inv(bern_at_nodes).T
        # de Casteljau at ratio r as matrices: β_left = β @ left, β_right = β @ right.
        self._left, self._right = np.zeros((s, s)), np.zeros((s, s))
        for j in range(s):
            unit = np.zeros(s)
            unit[j] = 1.0
            lo_pts, hi_pts = _de_casteljau(unit, split_ratio)
            self._left[j], self._right[j] = lo_pts, hi_pts
        # sup_{σ≥0} σ^k e^{-λσ} = (k/(λe))^k, with 1 for k = 0.
        self._tail_peak = np.array([1.0] + [(k / (lam * e)) ** k for k in range(1, s)])
        # Taylor shift to an arbitrary point a: S(a)[j, k] = C(j, k) a^(j-k) for j ≥ k.
        j_idx, k_idx = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")
        self._binom = np.where(
            j_idx >= k_idx, np.vectorize(comb)(j_idx, np.minimum(k_idx, j_idx)), 0.0
        )
        self._lag = np.maximum(j_idx - k_idx, 0)
        # Fast path: τ-coefficients → hull control points on [0, T] and tail weights on [T, ∞).
        t_end = self.horizon_s
        powers = t_end ** np.arange(s)
        self._beta0 = (self._poly * powers) @ self._to_bern  # (s, s): β of each τ̂_i on [0, T]
        exp_ctrl = np.exp(-lam * t_end * self._exp_nodes)
        gamma0 = (self._beta0[:, :, None] * exp_ctrl[None, None, :]).reshape(s, -1)
        gamma0 = gamma0 @ self._product  # (s, s+ne)
        self._tail_shift = _taylor_shift(s, t_end)  # move a tail's expansion point by T
        self._taylor0 = self._poly @ self._tail_shift  # Taylor coefficients at T
        self._tail_to_bern = np.diag(powers) @ self._to_bern  # tail's first T as a Bézier piece
        tail = self._taylor0 * (np.exp(-lam * t_end) * self._tail_peak)
        # One matmul gives both: columns [0, s+n_e) hull points, the rest tail terms.
        self._fast = np.ascontiguousarray(np.hstack([gamma0, tail]))
        self._n_hull = s + ne
        module = _native.select(native)
        self.compiled = None if module is None else self._compile(module)
        """The compiled kernel (``mpc._kernels.Kernel``) holding these matrices, or None."""

    def _compile(self, module: Any) -> Any:
        """The same matrices in a compiled kernel."""
        c = np.ascontiguousarray
        return module.Kernel(
            self.basis.size,
            self.exp_degree,
            self.basis.decay,
            self.horizon_s,
            self.split_ratio,
            self.max_refinements,
            c(self._fast),
            c(self._poly),
            c(self._derivative),
            c(self._collocation),
            c(self._nodes),
            c(self._left),
            c(self._right),
            c(self._tail_peak),
            c(self._binom),
            c(self._beta0),
            c(self._taylor0),
            c(self._tail_shift),
            c(self._tail_to_bern),
            c(self._product),
            c(self._exp_nodes),
            c(self._to_bern),
        )

    # -- the check --------------------------------------------------------------------------

    def certify(
        self, coefficients: FloatArray, lower: FloatArray, upper: FloatArray
    ) -> Certificate:
        """Bézier certificate for rows ``coefficients`` (n_c, s) against ``lower``/``upper``."""
        ok = self.hull_check(coefficients, lower, upper)
        if ok.all():
            return _SATISFIED
        return self.refine(coefficients, lower, upper, np.flatnonzero(~ok))

    def monotone_check(
        self,
        coefficients: FloatArray,
        times: FloatArray,
        values: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> NDArray[np.bool_]:
        """Rows proven by the derivative test (:meth:`monotone_check_py`, compiled or not)."""
        if self.compiled is None:
            return self.monotone_check_py(coefficients, times, values, lower, upper)
        c = np.ascontiguousarray
        ok = np.empty(coefficients.shape[0], dtype=bool)
        self.compiled.monotone(
            c(coefficients, np.float64),
            c(times, np.float64),
            c(values, np.float64),
            c(lower, np.float64),
            c(upper, np.float64),
            ok,
        )
        return ok

    def monotone_check_py(
        self,
        coefficients: FloatArray,
        times: FloatArray,
        values: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
    ) -> NDArray[np.bool_]:
        """Rows proven by the derivative test on the partition at their stationary points.

        ``times``/``values`` are each row's candidate instants and values (from the exact
        check: 0 and the stationary points). The pieces between consecutive candidates, up to
        ``T' = max(T, last candidate)``, get the derivative test of :meth:`refine`; the tail
        ``[T', ∞)`` is proven when the Taylor coefficients of ``q = P' − λP`` at ``T'`` share one
        sign (then q has no root there, f is monotone and lies between ``f(T')`` and 0), or else
        by the Taylor bound on f. Rigorous whatever the accuracy of ``times``: they only place
        the pieces.
        """
        lam = self.basis.decay
        order = np.argsort(times, axis=1)
        by_row = np.arange(times.shape[0])[:, None]
        knots_t, knots_f = times[by_row, order], values[by_row, order]
        end = np.maximum(knots_t[:, -1], self.horizon_s)
        mono = coefficients @ self._poly
        # Taylor coefficients of P at T' (for f(T') and for the tail's derivative).
        shift = self._binom * end[:, None, None] ** self._lag
        taylor = (mono[:, None, :] @ shift)[:, 0, :]
        f_end = taylor[:, 0] * np.exp(-lam * end)
        a = knots_t
        b = np.concatenate([knots_t[:, 1:], end[:, None]], axis=1)
        f_a = knots_f
        f_b = np.concatenate([knots_f[:, 1:], f_end[:, None]], axis=1)
        h = b - a
        # P at s nodes of each piece (Horner), then Bernstein coefficients by collocation.
        nodes = a[:, :, None] + h[:, :, None] * self._nodes
        beta = _horner(mono[:, None, :], nodes) @ self._collocation
        hq = beta @ self._derivative - (lam * h)[:, :, None] * beta
        decay = np.exp(-lam * a)
        rise = np.maximum(hq.max(axis=2), 0.0) * decay
        fall = np.maximum(-hq.min(axis=2), 0.0) * decay
        top = np.minimum(f_a + rise, f_b + fall)
        bottom = np.maximum(f_a - fall, f_b - rise)
        ok = ((top <= upper[:, None]) & (bottom >= lower[:, None])).all(axis=1)
        ok &= (f_end <= upper) & (f_end >= lower)
        # Tail: q's Taylor coefficients at T' from P's: d_k = (k+1) b_{k+1} − λ b_k.
        q_tail = _derivative_minus_decay(taylor, lam)
        monotone = (q_tail >= 0.0).all(axis=1) | (q_tail <= 0.0).all(axis=1)
        if monotone.all():
            return np.asarray(ok, dtype=bool)
        tail = taylor * self._tail_peak * np.exp(-lam * end)[:, None]
        bounded = (np.minimum(tail, 0.0).sum(axis=1) >= lower) & (
            np.maximum(tail, 0.0).sum(axis=1) <= upper
        )
        return np.asarray(ok & (monotone | bounded), dtype=bool)

    def _partition(
        self, c: FloatArray, rows: NDArray[np.intp], breakpoints: FloatArray
    ) -> tuple[NDArray[np.intp], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Pieces ``[0, t_1], …, [t_k, T']`` and tail ``[T', ∞)`` with ``T' = max(T, t_k)``.

        Every row gets the same number of pieces (one per breakpoint column plus one); a
        repeated breakpoint gives a piece of zero length, which is decided by its end value.
        """
        s = self.basis.size
        n_rows, k = breakpoints.shape
        mono = c @ self._poly
        cuts = np.maximum(breakpoints, 0.0)
        ends = np.maximum(cuts.max(axis=1), self.horizon_s)
        knots = np.sort(np.hstack([np.zeros((n_rows, 1)), cuts, ends[:, None]]), axis=1)
        a, b = knots[:, :-1].reshape(-1), knots[:, 1:].reshape(-1)
        row = np.repeat(rows, k + 1)
        m = np.repeat(mono, k + 1, axis=0)
        # Taylor shift to a, scale to [0, 1], convert to Bernstein form; all pieces at once.
        shifted = np.einsum("pj,pjk->pk", m, self._binom * a[:, None, None] ** self._lag)
        beta = (shifted * (b - a)[:, None] ** np.arange(s)) @ self._to_bern
        tail_tay = np.einsum("pj,pjk->pk", mono, self._binom * ends[:, None, None] ** self._lag)
        return row, a, b, beta, ends, tail_tay

    def hull_check(
        self, coefficients: FloatArray, lower: FloatArray, upper: FloatArray
    ) -> NDArray[np.bool_]:
        """Rows proven by the unrefined hulls of ``[0, T]`` and the tail bound of ``[T, ∞)``."""
        if self.compiled is None:
            return self.hull_check_py(coefficients, lower, upper)
        c = np.ascontiguousarray
        ok = np.empty(coefficients.shape[0], dtype=bool)
        self.compiled.hull(
            c(coefficients, np.float64), c(lower, np.float64), c(upper, np.float64), ok
        )
        return ok

    def hull_check_py(
        self, coefficients: FloatArray, lower: FloatArray, upper: FloatArray
    ) -> NDArray[np.bool_]:
        """:meth:`hull_check` in numpy."""
        y = coefficients @ self._fast
        hull, tail = y[:, : self._n_hull], y[:, self._n_hull :]
        ok = ((hull >= lower[:, None]) & (hull <= upper[:, None])).all(axis=1)
        ok &= np.minimum(tail, 0.0).sum(axis=1) >= lower
        ok &= np.maximum(tail, 0.0).sum(axis=1) <= upper
        return np.asarray(ok, dtype=bool)

    def refine(
        self,
        coefficients: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        rows: NDArray[np.intp],
        breakpoints: FloatArray | None = None,
    ) -> Certificate:
        """The refinement (:meth:`refine_py`), compiled or not."""
        if self.compiled is None:
            return self.refine_py(coefficients, lower, upper, rows, breakpoints)
        c = np.ascontiguousarray
        satisfied, violations, undecided, splits = self.compiled.refine(
            c(coefficients, np.float64),
            c(lower, np.float64),
            c(upper, np.float64),
            c(rows, np.int64),
            None if breakpoints is None else c(breakpoints, np.float64),
        )
        if satisfied == 1:
            return Certificate(True, (), (), splits)
        return Certificate(None if satisfied < 0 else False, violations, undecided, splits)

    def candidates(self, coefficients: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:func:`stationary_values` of rows ``coefficients`` (n_c, s), compiled or not."""
        if self.compiled is not None:
            c = np.ascontiguousarray(coefficients, np.float64)
            t, f = np.empty_like(c), np.empty_like(c)
            if self.compiled.candidates(c, t, f):
                return t, f
        # No compiled kernel, or a row of lower degree: numpy's general root finder.
        return _candidates(self.basis, coefficients)

    def refine_py(
        self,
        coefficients: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        rows: NDArray[np.intp],
        breakpoints: FloatArray | None = None,
    ) -> Certificate:
        """Refine the given rows level by level, all pieces of a level at once.

        A finite piece ``[a, b]`` carries the Bernstein coefficients β of P on it; the tail
        piece ``[a, ∞)`` carries the Taylor coefficients of P at a. A finite piece is split by
        de Casteljau at ``split_ratio``; the tail is split into ``[a, a + T]`` and ``[a + T, ∞)``.

        ``breakpoints`` (``(n_c, k)`` times, s; values ≤ 0 ignored), when given, split each
        row's first partition there instead of using ``[0, T]`` and ``[T, ∞)``: at a row's
        stationary points the hull is tight, so a curve that touches its bound is decided in a
        level or two instead of ten. Any partition of ``[0, ∞)`` is as rigorous as another.
        """
        lam, r = self.basis.decay, self.split_ratio
        c = coefficients[rows]
        if breakpoints is None:
            fin_row, fin_a = rows.copy(), np.zeros(rows.size)
            fin_b = np.full(rows.size, self.horizon_s)
            fin_beta = c @ self._beta0
            tail_row, tail_a = rows.copy(), np.full(rows.size, self.horizon_s)
            tail_tay = c @ self._taylor0
        else:
            fin_row, fin_a, fin_b, fin_beta, tail_a, tail_tay = self._partition(
                c, rows, breakpoints[rows]
            )
            tail_row = rows.copy()
        violated: dict[int, float] = {}
        undecided: set[int] = set()
        splits = 0
        for depth in range(self.max_refinements + 1):
            if fin_row.size == 0 and tail_row.size == 0:
                break
            lo_f, hi_f = lower[fin_row, None], upper[fin_row, None]
            exp_ctrl = np.exp(-lam * (fin_a[:, None] + (fin_b - fin_a)[:, None] * self._exp_nodes))
            gamma = (fin_beta[:, :, None] * exp_ctrl[:, None, :]).reshape(fin_row.size, -1)
            gamma = gamma @ self._product
            out = ~((gamma >= lo_f) & (gamma <= hi_f))  # NaN counts as outside
            # γ_0 = f(a) and γ_last = f(b) lie on the curve: a bound passed there is a violation.
            bad = out[:, 0] | out[:, -1]
            # Second, sufficient test from the derivative f' = q e^{-λt}, q = P' − λP: the hull of
            # q's Bernstein coefficients bounds f' on the piece (docs/algorithm.md §3). Tight on
            # monotone pieces, where the paper's hull is loosest for a curve along a bound.
            hq = fin_beta @ self._derivative - (lam * (fin_b - fin_a))[:, None] * fin_beta
            rise = np.maximum(hq.max(axis=1), 0.0) * exp_ctrl[:, 0]
            fall = np.maximum(-hq.min(axis=1), 0.0) * exp_ctrl[:, 0]
            f_a, f_b = gamma[:, 0], gamma[:, -1]
            top = np.minimum(f_a + rise, f_b + fall)
            bottom = np.maximum(f_a - fall, f_b - rise)
            proven = (top <= hi_f[:, 0]) & (bottom >= lo_f[:, 0])
            fin_open = out.any(axis=1) & ~bad & ~proven
            for i in np.flatnonzero(bad):
                violated.setdefault(int(fin_row[i]), float(fin_a[i] if out[i, 0] else fin_b[i]))
            if tail_row.size:
                lo_t, hi_t = lower[tail_row], upper[tail_row]
                d = tail_tay * self._tail_peak * np.exp(-lam * tail_a)[:, None]
                f_t = d[:, 0]  # = f(a): the k = 0 term is P(a) e^{-λa}
                bad_t = (f_t < lo_t) | (f_t > hi_t)
                for i in np.flatnonzero(bad_t):
                    violated.setdefault(int(tail_row[i]), float(tail_a[i]))
                tail_ok = (np.minimum(d, 0.0).sum(axis=1) >= lo_t) & (
                    np.maximum(d, 0.0).sum(axis=1) <= hi_t
                )
                tail_open = ~tail_ok & ~bad_t
            else:
                tail_open = np.zeros(0, dtype=bool)
            if violated:
                dead = np.fromiter(violated, dtype=np.intp)
                fin_open &= ~np.isin(fin_row, dead)
                tail_open &= ~np.isin(tail_row, dead)
            if depth == self.max_refinements:
                undecided.update(fin_row[fin_open].tolist())
                undecided.update(tail_row[tail_open].tolist())
                break
            splits += int(fin_open.sum() + tail_open.sum())
            # Split the open finite pieces: de Casteljau at the split ratio, as two matmuls.
            beta, a, b, row = (
                fin_beta[fin_open],
                fin_a[fin_open],
                fin_b[fin_open],
                fin_row[fin_open],
            )
            mid = a + r * (b - a)
            parts = [beta @ self._left, beta @ self._right]
            starts, stops, owners = [a, mid], [mid, b], [row, row]
            if tail_open.any():
                # The open tails become a finite piece [a, a + T] and a tail [a + T, ∞).
                tay, ta, trow = tail_tay[tail_open], tail_a[tail_open], tail_row[tail_open]
                parts.append(tay @ self._tail_to_bern)
                starts.append(ta)
                stops.append(ta + self.horizon_s)
                owners.append(trow)
                tail_tay, tail_a, tail_row = tay @ self._tail_shift, ta + self.horizon_s, trow
            else:
                tail_row = tail_row[:0]
            fin_beta = np.vstack(parts)
            fin_a, fin_b, fin_row = (
                np.concatenate(starts),
                np.concatenate(stops),
                np.concatenate(owners),
            )
        if violated:
            return Certificate(
                False, tuple(sorted(violated.items())), tuple(sorted(undecided)), splits
            )
        if undecided:
            return Certificate(None, (), tuple(sorted(undecided)), splits)
        return Certificate(True, (), (), splits)


@lru_cache(maxsize=32)
def _kernel(
    size: int, decay: float, exp_degree: int, split: float, depth: int
) -> CertificateKernel:
    return CertificateKernel(
        LaguerreBasis(size, decay), exp_degree=exp_degree, split_ratio=split, max_refinements=depth
    )


def _rows(basis: LaguerreBasis, coefficients: ArrayLike) -> FloatArray:
    c = np.atleast_2d(np.asarray(coefficients, dtype=np.float64))
    if c.ndim != 2 or c.shape[1] != basis.size:
        raise ValueError(f"coefficients must have shape (n_c, {basis.size}), got {c.shape}")
    if not np.isfinite(c).all():
        raise ValueError("coefficients must be finite")
    return c


def _bounds(lower: ArrayLike, upper: ArrayLike, n_rows: int) -> tuple[FloatArray, FloatArray]:
    lo = np.broadcast_to(np.asarray(lower, dtype=np.float64), (n_rows,))
    hi = np.broadcast_to(np.asarray(upper, dtype=np.float64), (n_rows,))
    if np.any(lo > 0.0) or np.any(hi < 0.0):
        raise ValueError("bounds must satisfy lower ≤ 0 ≤ upper (every curve decays to 0)")
    return lo, hi


def certify(
    basis: LaguerreBasis,
    coefficients: ArrayLike,
    lower: ArrayLike,
    upper: ArrayLike,
    *,
    exp_degree: int = 5,
    split_ratio: float = 0.3,
    max_refinements: int = 10,
) -> Certificate:
    """Check ``lower ≤ τ(t)ᵀ c_r ≤ upper`` for every row r and every ``t ≥ 0``.

    Parameters
    ----------
    basis
        Basis of the curves.
    coefficients
        ``(n_c, s)`` τ-coefficients, one row per constraint.
    lower, upper
        ``(n_c,)`` bounds (or scalars), with ``lower ≤ 0 ≤ upper``; ±inf allowed.
    exp_degree, split_ratio, max_refinements
        ``n_e``, the split ratio and the refinement limit of Table I.

    Returns
    -------
    Certificate
        ``satisfied`` True only if every row is proven within its bounds on all of ``[0, ∞)``
        (up to floating-point rounding of the control points).
    """
    c = _rows(basis, coefficients)
    lo, hi = _bounds(lower, upper, c.shape[0])
    kernel = _kernel(basis.size, basis.decay, exp_degree, float(split_ratio), max_refinements)
    return kernel.certify(c, lo, hi)


def stationary_values(
    basis: LaguerreBasis, coefficients: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Candidate extremum instants of each row and the row's values there.

    Returns
    -------
    t, f
        ``(n_c, s)`` each: ``t[:, 0] = 0`` and the stationary points (s); ``f`` the values.
        ``sup_t f_r = max(0, max_j f[r, j])`` and likewise for the infimum.
    """
    return _candidates(basis, _rows(basis, coefficients))


def _horner(mono: FloatArray, t: FloatArray) -> FloatArray:
    """``P(t)`` for power-basis coefficients ``mono[..., k]`` (increasing powers), broadcast
    against ``t``: rows of coefficients along the leading axes, instants along the last."""
    out = np.empty(np.broadcast_shapes((*mono.shape[:-1], 1), t.shape))
    out[...] = mono[..., -1:]
    for k in range(mono.shape[-1] - 2, -1, -1):
        out *= t
        out += mono[..., k : k + 1]
    return out


def _derivative_minus_decay(mono: FloatArray, lam: float) -> FloatArray:
    """Power-basis coefficients of ``P' − λP`` from those of P (rows along axis 0): the
    stationary points of ``P e^{-λt}`` are its roots."""
    q = -lam * mono
    q[:, :-1] += mono[:, 1:] * np.arange(1, mono.shape[-1])
    return q


try:  # numpy's own batched eigenvalue kernel, without np.linalg.eigvals' per-call checks
    from numpy.linalg import _umath_linalg

    def _eigvals(stack: FloatArray) -> NDArray[np.complex128]:
        return np.asarray(_umath_linalg.eigvals(stack, signature="d->D"))

    _eigvals(np.eye(2)[None])
except Exception:  # pragma: no cover - a numpy without the private module

    def _eigvals(stack: FloatArray) -> NDArray[np.complex128]:
        return np.asarray(np.linalg.eigvals(stack), dtype=np.complex128)


def _candidates(basis: LaguerreBasis, c: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(n_c, s)`` instants holding each row's extremes (0 and the stationary points) and the
    row's values there.

    The stationary points of ``P e^{-λt}`` are the roots of ``P' − λP`` (degree ``s − 1``),
    found as eigenvalues of companion matrices, all rows in one call. Every candidate is a point
    of the curve, so taking the real part of every root (clipped at 0) can only add harmless
    candidates and never misses a real root that rounding pushed off the real axis.
    """
    s, lam = basis.size, basis.decay
    n_rows = c.shape[0]
    t = np.zeros((n_rows, s))
    mono = c @ basis.monomial_coefficients  # (n_c, s), increasing powers
    if s > 1:
        q = _derivative_minus_decay(mono, lam)
        lead = q[:, -1]
        scale = np.abs(q).max(axis=1)
        regular = np.abs(lead) > 1e-12 * scale
        deg = s - 1
        every = bool(regular.all())
        monic = (q[:, :-1] / lead[:, None]) if every else (q[regular, :-1] / lead[regular, None])
        if monic.shape[0]:
            companion = np.zeros((monic.shape[0], deg, deg))
            companion[:, np.arange(1, deg), np.arange(deg - 1)] = 1.0
            companion[:, :, -1] = -monic
            roots = np.maximum(_eigvals(companion).real, 0.0)
            if every:
                t[:, 1:] = roots
            else:
                t[regular, 1:] = roots
        if not every:
            for r in np.flatnonzero(~regular & (scale > 0.0)):
                # A (numerically) lower degree: drop the negligible leading coefficients first.
                significant = np.flatnonzero(np.abs(q[r]) > 1e-12 * scale[r])
                trimmed = q[r, : significant[-1] + 1] / scale[r]
                found = np.roots(trimmed[::-1]) if trimmed.size > 1 else np.empty(0)
                t[r, 1 : 1 + found.size] = np.maximum(found.real, 0.0)
        # Beyond ~700/λ every curve underflows to 0: such a root is no extremum worth evaluating.
        t[~(t <= 700.0 / lam)] = 0.0
    return t, _horner(mono, t) * np.exp(-lam * t)


def exact_extrema(
    basis: LaguerreBasis, coefficients: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Exact supremum and infimum of each row over ``[0, ∞)``.

    The extremes of ``f = P e^{-λt}`` lie at ``t = 0``, at a stationary point (a root of
    ``P' − λP``) or in the limit ``t → ∞`` where ``f → 0``.

    Returns
    -------
    t_max, f_max, t_min, f_min
        ``(n_c,)`` each; the instant (s, ``inf`` for the limit) and value of the supremum and
        infimum of each row.
    """
    c = _rows(basis, coefficients)
    t, f = _candidates(basis, c)
    rows = np.arange(c.shape[0])
    i, j = np.argmax(f, axis=1), np.argmin(f, axis=1)
    f_max, f_min = f[rows, i], f[rows, j]
    # The limit t → ∞ is 0: it is the supremum (infimum) when every candidate is below (above).
    t_max = np.where(f_max > 0.0, t[rows, i], np.inf)
    t_min = np.where(f_min < 0.0, t[rows, j], np.inf)
    return t_max, np.maximum(f_max, 0.0), t_min, np.minimum(f_min, 0.0)


def worst_violations(
    basis: LaguerreBasis, coefficients: ArrayLike, lower: ArrayLike, upper: ArrayLike
) -> list[tuple[int, float, float]]:
    """Rows that leave their bounds, with the instant and amount of their worst violation.

    Returns
    -------
    list of (row, t, amount)
        ``amount > 0`` is how far (in the row's units) the row passes its bound at ``t`` (s).
    """
    c = _rows(basis, coefficients)
    lo, hi = _bounds(lower, upper, c.shape[0])
    t_max, f_max, t_min, f_min = exact_extrema(basis, c)
    out: list[tuple[int, float, float]] = []
    for r in range(c.shape[0]):
        over, under = f_max[r] - hi[r], lo[r] - f_min[r]
        if over > 0.0 or under > 0.0:
            if over >= under:
                out.append((r, float(t_max[r]), float(over)))
            else:
                out.append((r, float(t_min[r]), float(under)))
    return out
