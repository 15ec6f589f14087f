r"""The parametrized infinite-horizon problem (6) and Algorithm 1.

Trajectories are ``x̃(t) = (I_n ⊗ τ(t))ᵀη_x`` and ``ũ(t) = (I_m ⊗ τ(t))ᵀη_u`` (eq. 5); the
problem is

.. math::
    J = \min \tfrac12 η_zᵀ H η_z \quad \text{s.t.} \quad 𝒜 η_z = D x_0, \quad
    l ≤ (C ⊗ τ(t)ᵀ) η_z ≤ u \;\; ∀ t ≥ 0,

with ``H = diag(Q ⊗ I_s, R ⊗ I_s)`` (eq. 7 prints ``I_n``, ``I_m``: a misprint; orthonormality of
τ makes ``½ηᵀHη`` equal the cost integral only with ``I_s``), 𝒜 and D as in eq. (8).

The equality (6b) does not depend on x0 except through its right-hand side, so it is eliminated
offline: ``η_z = F x0 + N ξ`` where ``F x0`` is the unconstrained optimum and the columns of N
span the null space of 𝒜 and are H-orthonormal (``NᵀHN = I``, ``NᵀHF = 0``). Then

.. math::
    J = \tfrac12 x_0ᵀ P_s x_0 + \tfrac12 ‖ξ‖², \qquad P_s = FᵀHF,

and each iteration of Algorithm 1 is a small least-distance QP in ξ (33 unknowns instead of 105
for the Flying Platform). ``P_s`` is the parametrized counterpart of the Riccati matrix: with no
active constraint ``J = ½x0ᵀP_s x0 ≥ ½x0ᵀPx0``.

Length: one class, because the offline matrices (null space, condensed rows, backends) and
Algorithm 1 share every array; most of the file is the maths in the docstrings.
"""

from __future__ import annotations

import logging
import time
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import block_diag, cho_factor, cho_solve, null_space, solve_triangular

from . import _native
from .basis import LaguerreBasis
from .certificate import Certificate, CertificateKernel, _candidates
from .qp import INFINITY, QPBackend, QPResult, make_backend
from .solution import Solution, Status

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)

__all__ = ["Problem", "ProblemError", "Solution", "Status"]

_PROVEN = Certificate(True)
# mpc._kernels.Loop.run's status codes.
_LOOP_STATUS = (
    Status.CERTIFIED,
    Status.UNCERTIFIED,
    Status.TIME_BUDGET,
    Status.INFEASIBLE,
    Status.SOLVER_ERROR,
)
_NO_TIMES = np.empty(0)
_NO_SIGNS = np.empty((0, 0), dtype=np.int8)


@dataclass(frozen=True, slots=True)
class _Governor:
    """The governor's extra unknown κ̂ = √h (κ − κ*), h = (1 + β) dᵀP_s d, so the QP stays a
    least-distance problem: ``per_unit`` holds the constraint rows' τ-coefficients per unit κ̂;
    ``box_lower ≤ κ̂ ≤ box_upper`` is ``0 ≤ κ ≤ 1``."""

    direction: FloatArray
    star: float
    root: float
    per_unit: FloatArray
    box_lower: float
    box_upper: float


@dataclass(frozen=True, slots=True)
class _Loop:
    """The compiled loop (``mpc._kernels.Loop``) and the arrays it writes: the instants and
    their signs (first ``n`` of each after a run), the plan's free unknowns."""

    compiled: Any
    capacity: int
    times: FloatArray
    signs: NDArray[np.int8]
    xi: FloatArray


def _loop_takes(
    warm_signs: NDArray[np.int8] | None, times: FloatArray, n_max: int, n_c: int
) -> bool:
    """Whether the compiled loop takes these warm signs: none, or ``(≥ the instants it
    keeps, n_c)`` C-contiguous (the Python loop handles, and reports, anything else)."""
    if warm_signs is None:
        return True
    return (
        warm_signs.ndim == 2
        and warm_signs.shape[1] == n_c
        and warm_signs.shape[0] >= min(times.size, n_max)
        and warm_signs.flags.c_contiguous
    )


class ProblemError(ValueError):
    """Invalid problem data: the message names the argument and what is wrong."""


def _matrix(name: str, value: ArrayLike, shape: tuple[int, int] | None = None) -> FloatArray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 2:
        raise ProblemError(f"{name}: must be a 2-D matrix, got shape {a.shape}")
    if shape is not None and a.shape != shape:
        raise ProblemError(f"{name}: must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ProblemError(f"{name}: must be finite (no NaN or inf)")
    return a


def _spd(name: str, value: FloatArray) -> None:
    if not np.allclose(value, value.T, rtol=1e-10, atol=1e-12):
        raise ProblemError(f"{name}: must be symmetric")
    try:
        np.linalg.cholesky(value)
    except np.linalg.LinAlgError:
        raise ProblemError(f"{name}: must be positive definite") from None


class Problem:
    r"""Problem (6) for a continuous-time LTI system, with Algorithm 1 as :meth:`solve`.

    Parameters
    ----------
    A, B
        ``ẋ = Ax + Bu``, shapes ``(n, n)`` and ``(n, m)``.
    Q, R
        Running cost ``½∫ xᵀQx + uᵀRu dt``; symmetric positive definite.
    C, lower, upper
        Constraints ``lower ≤ C·(x, u) ≤ upper``, C of shape ``(n_c, n+m)``; ``lower ≤ 0 ≤ upper``
        (every trajectory decays to 0); ``±inf`` allowed for a missing side.
    basis
        Laguerre basis τ.
    backend
        QP backend name (``"daqp"`` default, or ``"piqp"``).
    margin
        Relative back-off of the QP's bounds: the QP enforces ``(1 − margin)·bound`` at the
        sampling instants and the certificate checks the true bounds, so a certificate is
        reached although the exchange only converges linearly (docs/algorithm.md). 0 disables.
    tolerance
        Relative QP feasibility tolerance (Table I: 1e-5), scaled by the largest finite bound.
    exp_degree, split_ratio, max_refinements
        Certificate parameters of Table I (``n_e`` = 5, 0.3, 10).
    governor_weight
        β of the reference governor's offset cost ``½β(1 + 1/β − κ)²·dᵀP_s d`` (:meth:`solve`
        with ``direction``); a large β moves the reference as far as feasibility allows, β = 1
        keeps it inside (docs/algorithm.md §7).
    governor_margin
        Relative back-off of the QP's bounds while the governor moves the reference (≥
        ``margin``): input authority kept in reserve for what the model does not predict.
    native
        Compiled kernels (:mod:`mpc._native`): None follows the process's choice (compiled
        when built), True requires them, False runs numpy only. The same plans either way.
    """

    def __init__(
        self,
        A: ArrayLike,
        B: ArrayLike,
        Q: ArrayLike,
        R: ArrayLike,
        C: ArrayLike,
        lower: ArrayLike,
        upper: ArrayLike,
        basis: LaguerreBasis,
        *,
        backend: str = "daqp",
        margin: float = 1e-2,
        tolerance: float = 1e-5,
        exp_degree: int = 5,
        split_ratio: float = 0.3,
        max_refinements: int = 10,
        governor_weight: float = 1.0,
        governor_margin: float | None = None,
        native: bool | None = None,
    ) -> None:
        A_ = _matrix("A", A)
        n = A_.shape[0]
        if A_.shape != (n, n):
            raise ProblemError(f"A: must be square, got shape {A_.shape}")
        B_ = _matrix("B", B)
        if B_.shape[0] != n:
            raise ProblemError(f"B: must have {n} rows like A, got shape {B_.shape}")
        m = B_.shape[1]
        Q_ = _matrix("Q", Q, (n, n))
        R_ = _matrix("R", R, (m, m))
        _spd("Q", Q_)
        _spd("R", R_)
        C_ = _matrix("C", C)
        if C_.shape[1] != n + m:
            raise ProblemError(f"C: must have n+m = {n + m} columns, got shape {C_.shape}")
        n_c = C_.shape[0]
        lo = np.asarray(lower, dtype=np.float64).reshape(-1)
        hi = np.asarray(upper, dtype=np.float64).reshape(-1)
        for name, b in (("lower", lo), ("upper", hi)):
            if b.shape != (n_c,):
                raise ProblemError(
                    f"{name}: must have one entry per row of C ({n_c}), got {b.size}"
                )
            if np.isnan(b).any():
                raise ProblemError(f"{name}: must not contain NaN")
        if np.any(lo > 0.0):
            raise ProblemError(f"lower: must be ≤ 0 (rows {np.flatnonzero(lo > 0).tolist()})")
        if np.any(hi < 0.0):
            raise ProblemError(f"upper: must be ≥ 0 (rows {np.flatnonzero(hi < 0).tolist()})")
        if not isinstance(basis, LaguerreBasis):
            raise ProblemError("basis: must be an mpc.LaguerreBasis")
        if not 0.0 <= margin < 1.0:
            raise ProblemError(f"margin: must lie in [0, 1), got {margin}")
        if not tolerance > 0.0:
            raise ProblemError(f"tolerance: must be positive, got {tolerance}")
        g_margin = margin if governor_margin is None else float(governor_margin)
        if not margin <= g_margin < 1.0:
            raise ProblemError(f"governor_margin: must lie in [margin, 1), got {g_margin}")
        if not governor_weight > 0.0:
            raise ProblemError(f"governor_weight: must be positive, got {governor_weight}")

        self.A, self.B, self.Q, self.R, self.C = A_, B_, Q_, R_, C_
        self.lower, self.upper = lo, hi
        self.basis = basis
        self.n_states, self.n_inputs, self.n_constraints = n, m, n_c
        self.margin = float(margin)
        s = basis.size
        I_s = np.eye(s)
        M = basis.generator

        # Eqs. (7)–(8), with the Kronecker factor I_s in H.
        self.H = block_diag(np.kron(Q_, I_s), np.kron(R_, I_s))
        tau0 = basis.initial_value[None, :]
        self.Aeq = np.block(
            [
                [np.kron(np.eye(n), M.T) - np.kron(A_, I_s), -np.kron(B_, I_s)],
                [np.kron(np.eye(n), tau0), np.zeros((n, m * s))],
            ]
        )
        self.D = np.vstack([np.zeros((n * s, n)), np.eye(n)])
        if m * s < n:
            raise ProblemError(
                f"basis: s·m = {s}·{m} = {s * m} < n = {n}: (6b) has n(s+1) = {n * (s + 1)} "
                f"equations for (n+m)s = {(n + m) * s} unknowns; use s ≥ {-(-n // m)} basis "
                "functions"
            )
        rank = np.linalg.matrix_rank(self.Aeq)
        if rank < self.Aeq.shape[0]:
            raise ProblemError(
                f"(A, B): the dynamics constraint (6b) has rank {rank} < {self.Aeq.shape[0]}, so "
                "it is not solvable for every x0; choose another basis decay λ (e.g. one with −λ "
                "not an eigenvalue of A) or check (A, B)"
            )

        # Null-space elimination of (6b) in H-orthonormal coordinates w = Lᵀη (H = L Lᵀ).
        L = np.linalg.cholesky(self.H)
        A_w = solve_triangular(L, self.Aeq.T, lower=True).T  # 𝒜 L⁻ᵀ
        Z = null_space(A_w)
        self.N = solve_triangular(L.T, Z, lower=False)  # η = L⁻ᵀ Z ξ, so NᵀHN = I
        gram = cho_factor(A_w @ A_w.T)
        self.F = solve_triangular(L.T, A_w.T @ cho_solve(gram, self.D), lower=False)
        self.P_s = self.F.T @ self.H @ self.F
        self.n_free = self.N.shape[1]

        # Constraint rows as τ-coefficients: row r of C·z(t) is τ(t)ᵀ (K η)_r, K = C ⊗ I_s.
        K = np.kron(C_, I_s)
        self._KF = K @ self.F  # (n_c s, n)
        self._KN = K @ self.N  # (n_c s, n_free)
        KN = self._KN.reshape(n_c, s, self.n_free)
        self._KN_by_tau = np.ascontiguousarray(KN.transpose(1, 0, 2).reshape(s, n_c * self.n_free))

        shrink = 1.0 - self.margin
        self._qp_lower = np.maximum(lo * shrink, -INFINITY)
        self._qp_upper = np.minimum(hi * shrink, INFINITY)
        self.governor_weight = float(governor_weight)
        self.governor_margin = g_margin
        # The reserve's bounds (certified while governing) and, backed off from them by the
        # ordinary margin, the governed QP's.
        g_shrink = 1.0 - g_margin
        self._res_lower, self._res_upper = lo * g_shrink, hi * g_shrink
        self._gov_lower = np.maximum(lo * g_shrink * shrink, -INFINITY)
        self._gov_upper = np.minimum(hi * g_shrink * shrink, INFINITY)
        self._backend_name = backend
        finite = np.abs(np.concatenate([lo, hi]))
        finite = finite[np.isfinite(finite) & (finite > 0)]
        scale = float(finite.max()) if finite.size else 1.0
        self.qp_tolerance = tolerance * scale
        """Absolute QP feasibility tolerance handed to the backend (relative × largest bound)."""
        self._native = _native.select(native)
        self.backend = make_backend(
            backend, self.n_free, tolerance=self.qp_tolerance, native=self._native is not None
        )
        self._governor_backend: QPBackend | None = None
        self.kernel = CertificateKernel(
            basis,
            exp_degree=exp_degree,
            split_ratio=split_ratio,
            max_refinements=max_refinements,
            native=self._native is not None,
        )
        self._compiled = self.kernel.compiled
        self._tau_mono = np.array(basis.monomial_coefficients)
        self._powers = np.arange(s)[:, None]
        self._initial_times = basis._initial_instants
        # Contiguous copies for the compiled kernels (and one scratch row block for the
        # unconstrained trajectory, which no Solution keeps).
        self._KF = np.ascontiguousarray(self._KF)
        self._KN = np.ascontiguousarray(self._KN)
        self.F = np.ascontiguousarray(self.F)
        self.N = np.ascontiguousarray(self.N)
        self.P_s = np.ascontiguousarray(self.P_s)
        self._base = np.empty((n_c, s))
        self._no_signs = np.zeros(0, dtype=np.int8)
        self._solver = None
        """The compiled maps of (6) (``mpc._kernels.Solver``), or None."""
        self._buffers = {
            flag: (np.empty((16 * n_c + 1, self.n_free + flag)), np.empty(16 * n_c + 1),
                   np.empty(16 * n_c + 1))
            for flag in (False, True)
        }  # fmt: skip
        if self._native is not None:
            self._solver = self._native.Solver(
                self._KF,
                self._KN,
                self._KN_by_tau,
                self.F,
                self.N,
                self.P_s,
                np.ascontiguousarray(self._tau_mono),
                np.ascontiguousarray(basis.initial_value),
                basis.decay,
                n,
                m,
                n_c,
                s,
                self.n_free,
            )
        self._loop: _Loop | None = None
        """Algorithm 1's ungoverned loop in C (:meth:`_loop_for`), built on first use."""
        self.compiled_loop = (
            self._solver is not None
            and self._compiled is not None
            and bool(getattr(self.backend, "_direct", None))
        )
        """Whether ungoverned solves run Algorithm 1's loop compiled (``mpc._kernels.Loop``:
        compiled kernels and DAQP called directly); the same plans as the Python loop, which
        runs otherwise and for the governor (set it False to compare them)."""

    # -- helpers ----------------------------------------------------------------------------

    def _loop_for(self, n_max: int) -> _Loop:
        """The compiled loop with room for ``n_max`` instants (its buffers are this problem's;
        a larger ``n_max`` than before builds it anew)."""
        loop = self._loop
        if loop is not None and loop.capacity >= n_max:
            return loop
        assert self._native is not None and self._solver is not None
        cap = max(n_max, 135 if loop is None else 2 * loop.capacity)
        n_c, s = self.n_constraints, self.basis.size
        times, signs = np.empty(cap), np.zeros(cap * n_c, dtype=np.int8)
        xi, coeffs, breakpoints = np.empty(self.n_free), np.empty((n_c, s)), np.empty((n_c, s))
        bounds = np.ascontiguousarray(
            [self.lower, self.upper, self._res_lower, self._res_upper, self._qp_lower,
             self._qp_upper, self._gov_lower, self._gov_upper],
            dtype=np.float64,
        )  # fmt: skip

        # The loop's call-back holds the problem weakly: the C object is not seen by the
        # garbage collector, so a strong reference would keep every Problem alive.
        problem = weakref.ref(self)

        def rare(code: int, found: tuple[int, ...], reserve: bool) -> tuple[Certificate, object]:
            owner = problem()
            if owner is None:  # pragma: no cover - the problem runs the loop it owns
                raise ReferenceError("the Problem of this loop is gone")
            return owner._loop_rare(code, found, reserve, coeffs, breakpoints)

        compiled = self._native.Loop(
            self._solver, self._compiled, self._base, times, signs, xi, coeffs, breakpoints,
            bounds, self.qp_tolerance, _PROVEN, Certificate, rare, time.perf_counter_ns,
        )  # fmt: skip
        self._loop = loop = _Loop(compiled, cap, times, signs, xi)
        return loop

    def _loop_rare(
        self,
        code: int,
        found: tuple[int, ...],
        reserve: bool,
        coeffs: FloatArray,
        breakpoints: FloatArray,
    ) -> tuple[Certificate, FloatArray | None]:
        """The checks the compiled loop leaves to Python, on the plan's rows ``coeffs``: the
        refinement of rows ``found`` (``code`` 3: :meth:`_check`'s, new instants unchanged),
        or numpy's whole check (``code`` < 0: a row of lower degree; its new instants)."""
        lower, upper, qp_lower, qp_upper = self._checked_bounds(reserve)
        if code == 3:
            rows = np.array(found, dtype=np.intp)
            return self.kernel.refine(coeffs, lower, upper, rows, breakpoints), None
        return self._check_py(coeffs, lower, upper, qp_lower, qp_upper)

    def _checked_bounds(
        self, governed: bool
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The bounds :meth:`_check` certifies and the QP's it samples: ``(lower, upper,
        qp_lower, qp_upper)``. While governing, the certified bounds are the reserve's (inside
        the true ones): the shifted plan then keeps the reserve for all t, so the next tick's
        reserve problem has it as a candidate (docs/algorithm.md §7)."""
        if governed:
            return self._res_lower, self._res_upper, self._gov_lower, self._gov_upper
        return self.lower, self.upper, self._qp_lower, self._qp_upper

    def unconstrained_cost(self, x0: ArrayLike) -> float:
        """``½ x0ᵀ P_s x0``: the optimum of (6) without (6c)."""
        x = np.asarray(x0, dtype=np.float64)
        if self._solver is not None and x.flags.c_contiguous and x.shape == (self.n_states,):
            return float(self._solver.cost(x, None))
        return 0.5 * float(x @ self.P_s @ x)

    def _sampled_rows(
        self,
        times: FloatArray,
        base: FloatArray,
        gov: _Governor | None = None,
        reserve: bool = False,
        start: int | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
        """QP rows for instants ``times``: ``lower' − o ≤ G ξ ≤ upper' − o``, and whether ξ = 0
        satisfies them all.

        With a governor the unknowns are ``(ξ, κ̂)``: one more column (the rows' change per
        unit κ̂) and one last row, the box ``0 ≤ κ ≤ 1``. ``start``: write them into the
        problem's row buffers after its first ``start`` rows, which stay (Algorithm 1's later
        iterations only add instants), and return the views of every row; None: new arrays.
        """
        n_c, n_free = self.n_constraints, self.n_free
        rows = times.size * n_c
        box = 0 if gov is None else 1
        if gov is None:
            lo, hi = (
                (self._gov_lower, self._gov_upper) if reserve else (self._qp_lower, self._qp_upper)
            )
        else:
            lo, hi = self._gov_lower, self._gov_upper
        if start is None:
            first = 0
            G, qlo, qhi = (
                np.empty((rows + box, n_free + box)),
                np.empty(rows + box),
                np.empty(rows + box),
            )
        else:
            first = start
            G, qlo, qhi = self._row_buffers(start + rows + box, gov is not None, start)
        end = first + rows + box
        solver = self._solver
        if solver is not None:
            if gov is None:
                feasible = solver.rows(times, base, lo, hi, G, qlo, qhi, first)
            else:
                feasible = solver.rows_governed(
                    times, base, gov.per_unit, lo, hi, gov.box_lower, gov.box_upper, G, qlo, qhi,
                    first,
                )  # fmt: skip
            if start is None:  # the arrays are the rows
                return G, qlo, qhi, bool(feasible)
            return G[:end], qlo[:end], qhi[:end], bool(feasible)
        # τ(t) from its monomial form: 4 array operations instead of the recurrence's dozen; the
        # rounding of large powers only matters where e^{-λt} has made τ negligible.
        tau = (self._tau_mono @ (times**self._powers)) * np.exp(-self.basis.decay * times)
        G[first : first + rows, :n_free] = (tau.T @ self._KN_by_tau).reshape(rows, n_free)
        offset = (base @ tau).T  # (N, n_c), instant-major like G
        qlo[first : first + rows] = (lo - offset).reshape(-1)
        qhi[first : first + rows] = (hi - offset).reshape(-1)
        if gov is not None:
            G[first : first + rows, n_free] = (gov.per_unit @ tau).T.reshape(-1)
            G[end - 1, :n_free] = 0.0
            G[end - 1, n_free] = 1.0
            qlo[end - 1], qhi[end - 1] = gov.box_lower, gov.box_upper
        feasible = np.all(qlo[first:end] <= 0.0) and np.all(qhi[first:end] >= 0.0)
        if start is None:
            return G, qlo, qhi, bool(feasible)
        return G[:end], qlo[:end], qhi[:end], bool(feasible)

    def _row_buffers(
        self, rows: int, governed: bool, keep: int
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The compiled path's QP rows, kept between solves (views of their first rows go to
        the backend, which copies them): at least ``rows`` rows, the first ``keep`` kept."""
        buffers = self._buffers[governed]
        if buffers[0].shape[0] < rows:
            size = max(rows, 2 * buffers[0].shape[0])
            cols = self.n_free + (1 if governed else 0)
            grown = (np.empty((size, cols)), np.empty(size), np.empty(size))
            for old, new in zip(buffers, grown, strict=True):
                new[:keep] = old[:keep]
            self._buffers[governed] = buffers = grown
        return buffers

    def _governor(self, x: FloatArray, direction: ArrayLike | None) -> _Governor | None:
        """The governor's variable for reference step ``direction`` (None: no step to take)."""
        if direction is None:
            return None
        d = np.asarray(direction, dtype=np.float64).reshape(-1)
        if d.shape != (self.n_states,) or not np.isfinite(d).all():
            raise ProblemError(f"direction: must be a finite vector of {self.n_states} states")
        Pd = self.P_s @ d
        q_dd = float(d @ Pd)
        if not q_dd > 1e-18:
            return None
        beta = self.governor_weight
        h = (1.0 + beta) * q_dd
        root = np.sqrt(h)
        # Offset cost ½β·dᵀP_s d·(1 + 1/β − κ)²: its target just past 1 makes κ* = 1 from rest
        # at the effective reference, so an admissible step is taken whole.
        star = 1.0 + float(x @ Pd) / h
        base_d = (self._KF @ d).reshape(self.n_constraints, self.basis.size)
        per_unit = np.ascontiguousarray(-base_d / root)
        return _Governor(d, star, root, per_unit, -root * star, root * (1.0 - star))

    # -- Algorithm 1 ------------------------------------------------------------------------

    def solve(
        self,
        x0: ArrayLike,
        *,
        direction: ArrayLike | None = None,
        sample_times: Sequence[float] | FloatArray | None = None,
        warm_signs: NDArray[np.int8] | None = None,
        max_iterations: int = 2,
        n_max: int = 135,
        deadline_ns: int | None = None,
        reserve: bool = False,
    ) -> Solution:
        r"""Algorithm 1: iterative constraint sampling for initial state ``x0``.

        Parameters
        ----------
        x0
            Initial state (deviation from the current effective reference), shape ``(n,)``.
        direction
            Reference governor (docs/algorithm.md §7): the step ``d`` from the current
            effective reference to the requested one. The problem is then solved jointly for
            the fraction κ ∈ [0, 1] of the step and the trajectory from ``x0 − κd``,

            .. math::
                \min_{κ, ξ} \; J(x_0 − κd, ξ) + \tfrac12 β (1 + β^{-1} − κ)^2 dᵀP_s d,

            with the QP's bounds backed off by ``governor_margin``; κ is
            :attr:`Solution.fraction` and the solution's trajectories are deviations from
            the moved reference. None or 0: no governor (κ = 1, nothing to move).
        sample_times
            Initial instants ``I_0``, s (default: eq. (27)); the controller passes the previous
            tick's instants shifted by the tick.
        warm_signs
            ``(len(sample_times), n_c)``: which bound of each row was active at each instant in
            a previous solve (+1 upper, −1 lower, 0 none), a warm start for the QP backend.
            With it, ``sample_times`` is taken as given (distinct, ≥ 0, any order).
        max_iterations
            MAXITER (Table I: 2).
        n_max
            N_max, the largest number of sampling instants (Table I: 135). Inactive instants
            (exactly zero multipliers) are dropped only when the set would exceed it, as in the
            paper's implementation.
        deadline_ns
            ``time.perf_counter_ns()`` value after which no further iteration starts.
        reserve
            Back the QP's bounds off by ``governor_margin`` even without ``direction`` (the
            controller's κ = 0 retry while the reference moves: the same reserve as the
            governed ticks around it, so consecutive plans do not alternate between two
            back-offs).

        Returns
        -------
        Solution
            Never raises for an infeasible problem: ``status`` says so.
        """
        start_ns = time.perf_counter_ns()
        x = np.asarray(x0, dtype=np.float64).reshape(-1)
        if x.shape != (self.n_states,) or not np.isfinite(x).all():
            raise ProblemError(f"x0: must be a finite vector of {self.n_states} states")
        if max_iterations < 1:
            raise ProblemError("max_iterations: must be ≥ 1")
        times: FloatArray | None = None
        if sample_times is not None:
            times = np.asarray(sample_times, dtype=np.float64)
            if warm_signs is None:
                times = np.unique(times[times >= 0.0])[:n_max]
            else:
                warm_signs = np.asarray(warm_signs, dtype=np.int8)
        return self._solve(
            np.ascontiguousarray(x),
            start_ns,
            direction=direction,
            times=times,
            warm_signs=warm_signs,
            max_iterations=max_iterations,
            n_max=n_max,
            deadline_ns=deadline_ns,
            reserve=reserve,
        )

    def _solve(
        self,
        x: FloatArray,
        start_ns: int,
        *,
        direction: ArrayLike | None = None,
        times: FloatArray | None = None,
        warm_signs: NDArray[np.int8] | None = None,
        max_iterations: int = 2,
        n_max: int = 135,
        deadline_ns: int | None = None,
        reserve: bool = False,
    ) -> Solution:
        """:meth:`solve` for arguments already checked (the controller's call, once a tick):
        ``x`` a finite, contiguous ``(n,)`` array; ``times`` None, or distinct instants ≥ 0
        (any order, with ``warm_signs`` of shape ``(len(times), n_c)``)."""
        s, n_c = self.basis.size, self.n_constraints
        if times is None:
            times, warm_signs = self._initial_times, None
        elif times.size > n_max:
            times = times[:n_max]
        gov = self._governor(x, direction)
        kappa = 1.0
        if gov is not None:
            kappa = gov.star
            x_eff = x - kappa * gov.direction
            backend = self._governor_backend
            if backend is None:
                backend = make_backend(
                    self._backend_name,
                    self.n_free + 1,
                    tolerance=self.qp_tolerance,
                    native=self._native is not None,
                )
                self._governor_backend = backend
        else:
            x_eff, backend = x, self.backend
        governed = gov is not None or reserve
        fast_lo, fast_hi = (
            (self._res_lower, self._res_upper) if governed else (self.lower, self.upper)
        )
        base = self._base
        k, solver = self._native, self._solver
        if solver is not None:
            proven = solver.base_hull(self._compiled, x_eff, base, fast_lo, fast_hi)
        else:
            base[...] = (self._KF @ x_eff).reshape(n_c, s)
            proven = bool(self.kernel.hull_check_py(base, fast_lo, fast_hi).all())
        if proven and (gov is None or 0.0 <= kappa <= 1.0):
            # The unconstrained optimum is proven feasible for all t: it is the optimum of (6)
            # and, being feasible at every instant, the solution of (9) on I_0 too.
            return self._solution(
                Status.CERTIFIED,
                True,
                x_eff,
                None,
                1,
                times,
                None,
                [self.unconstrained_cost(x_eff)],
                _PROVEN,
                start_ns,
                kappa,
            )
        history: list[float] = []
        if self.n_free == 0 and gov is None:
            # No freedom left: F x0 is the only trajectory; it holds or (6) is infeasible.
            only, _ = self._check(base)
            if only.satisfied is False:
                return self._failed(Status.INFEASIBLE, 1, times, [], start_ns)
            status = Status.CERTIFIED if only.satisfied else Status.UNCERTIFIED
            history.append(self.unconstrained_cost(x))
            return self._solution(
                status,
                status is Status.CERTIFIED,
                x,
                None,
                1,
                times,
                None,
                history,
                only,
                start_ns,
                kappa,
            )
        if gov is None and self.compiled_loop and _loop_takes(warm_signs, times, n_max, n_c):
            return self._run_loop(
                x_eff, times, warm_signs, max_iterations, n_max, deadline_ns, reserve, start_ns
            )
        xi = np.zeros(self.n_free)
        if warm_signs is None:
            signs = np.zeros(times.size * n_c, dtype=np.int8)
        else:
            signs = np.array(warm_signs[: times.size], dtype=np.int8).reshape(-1)  # a copy
        box_sign = np.zeros(1, dtype=np.int8) if gov is not None else self._no_signs
        status = Status.UNCERTIFIED
        certificate: Certificate | None = None
        converged = False
        iterations = 0
        coeffs = base
        x_now = x_eff
        n_rows = 0  # the QP's rows so far (its instants' rows, then the box row, governing)
        appended: FloatArray | None = None  # instants added since the rows were built
        relax_from = 0  # the last QP's instants' rows, when this one only adds rows
        box = 0 if gov is None else 1
        while True:
            iterations += 1
            # The first iteration's rows, or a later one's: the earlier instants' rows are
            # unchanged (same base, same bounds), so only the new instants' are built after
            # them (the governor's box row, last, is written again).
            if appended is None:
                G, qlo, qhi, feasible = self._sampled_rows(times, base, gov, reserve, 0)
                origin_feasible = feasible
                relax_from = 0
            else:
                relax_from = n_rows - box
                G, qlo, qhi, _ = self._sampled_rows(appended, base, gov, reserve, relax_from)
                origin_feasible = False  # only read on the first iteration
            n_rows, appended = G.shape[0], None
            if iterations == 1 and origin_feasible:
                # The unconstrained minimiser is feasible: it solves (9) exactly.
                xi = np.zeros(self.n_free)
                signs = np.zeros(times.size * n_c, dtype=np.int8)
                coeffs = base
                x_now = x_eff
            else:
                warm = signs if gov is None else np.concatenate([signs, box_sign])
                result = None
                if relax_from and gov is None:
                    # (Not while governing: κ moves the whole plan, and the rows active before
                    # are too often not those active now; the bench's goto lost by it.)
                    result = self._relaxed(backend, G, qlo, qhi, warm, relax_from)
                if result is None:
                    result = backend.solve(G, qlo, qhi, warm)
                if result.x is None:
                    status = (
                        Status.INFEASIBLE if result.status == "infeasible" else Status.SOLVER_ERROR
                    )
                    return self._failed(status, iterations, times, history, start_ns)
                if k is not None:
                    if not k.finite(result.x):
                        return self._failed(
                            Status.SOLVER_ERROR, iterations, times, history, start_ns
                        )
                elif not np.isfinite(result.x).all():
                    return self._failed(Status.SOLVER_ERROR, iterations, times, history, start_ns)
                result_signs = result.signs
                xi = np.ascontiguousarray(result.x[: self.n_free])
                signs = result_signs[: times.size * n_c]
                x_now = x_eff
                if solver is not None:
                    coeffs = np.empty((n_c, s))
                    solver.coeffs(base, xi, coeffs)
                else:
                    coeffs = base + (self._KN @ xi).reshape(n_c, s)
                if gov is not None:
                    box_sign = result_signs[times.size * n_c :]
                    # κ within [0, 1] exactly (the QP holds the box to its tolerance), and the
                    # rows certified below are those of the plan returned.
                    kappa = min(1.0, max(0.0, gov.star + float(result.x[self.n_free]) / gov.root))
                    coeffs = coeffs + (kappa - gov.star) * gov.root * gov.per_unit
                    x_now = np.ascontiguousarray(x - kappa * gov.direction)
            if solver is not None:
                history.append(solver.cost(x_now, xi))
            else:
                history.append(self.unconstrained_cost(x_now) + 0.5 * float(xi @ xi))
            certificate, new = self._check(coeffs, governed=governed)
            if certificate.satisfied is True:
                status, converged = Status.CERTIFIED, True
                break
            if new.size == 0:
                # Within the backed-off bounds by the exact check, yet not proven by Bézier.
                converged = True
                status = Status.UNCERTIFIED
                break
            if iterations >= max_iterations:
                status = Status.UNCERTIFIED
                break
            if deadline_ns is not None and time.perf_counter_ns() >= deadline_ns:
                status = Status.TIME_BUDGET
                break
            if times.size:
                if k is not None:
                    new = new[: k.distinct(new, times, 1e-9)]
                else:
                    new = new[np.min(np.abs(new[:, None] - times[None, :]), axis=1) > 1e-9]
            if new.size == 0:
                status = Status.UNCERTIFIED
                break
            by_instant = signs.reshape(times.size, n_c)
            appended = new
            if times.size + new.size > n_max:
                keep_instants = by_instant.any(axis=1)
                times, by_instant = times[keep_instants], by_instant[keep_instants]
                new = new[: max(0, n_max - times.size)]
                appended = None  # instants dropped: the rows are built anew
                if new.size == 0:  # every instant active at N_max: the same QP again
                    status = Status.UNCERTIFIED
                    break
            # New instants go last, so the active set carries over as the next warm start.
            times = np.concatenate([times, new])
            signs = np.concatenate([by_instant.reshape(-1), np.zeros(new.size * n_c, np.int8)])

        return self._solution(
            status,
            converged,
            x_now,
            xi,
            iterations,
            times,
            signs,
            history,
            certificate,
            start_ns,
            kappa,
        )

    def _relaxed(
        self,
        backend: QPBackend,
        G: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        warm: NDArray[np.int8],
        upto: int,
    ) -> QPResult | None:
        """QP (9) of a later iteration solved on fewer rows, or None.

        Its rows are the earlier instants' (the first ``upto``), unchanged, and the new
        instants' after them. The rows active in the last QP (``warm`` ≠ 0) and the new ones
        make a relaxation of (9); its optimum is (9)'s own when it satisfies, exactly, every
        row left out (a relaxation's optimum that is feasible is optimal, and (9)'s optimum
        is unique). The backend then sees a third to a half of the rows (docs/algorithm.md §4,
        item 5). None: nothing to leave out, or a row left out is not satisfied (solve (9)
        whole).
        """
        keep = np.ones(G.shape[0], dtype=bool)
        keep[:upto] = warm[:upto] != 0
        if keep.all():
            return None
        rows = np.flatnonzero(keep)
        result = backend.solve(np.ascontiguousarray(G[rows]), lower[rows], upper[rows], warm[rows])
        x = result.x
        k = self._native
        if x is None:
            return None
        if k is not None:
            holds = k.finite(x) and k.rows_hold(G, x, lower, upper, warm, upto)
        else:
            left = np.flatnonzero(~keep)
            value = G[left] @ x
            inside = (value >= lower[left]) & (value <= upper[left])
            holds = bool(np.isfinite(x).all() and inside.all())
        if not holds:
            return None
        signs = np.zeros(G.shape[0], dtype=np.int8)
        signs[rows] = result.signs
        duals = np.zeros(G.shape[0])
        duals[rows] = result.duals
        return QPResult(x, duals, signs, result.status, result.iterations)

    def _run_loop(
        self,
        x: FloatArray,
        times: FloatArray,
        warm_signs: NDArray[np.int8] | None,
        max_iterations: int,
        n_max: int,
        deadline_ns: int | None,
        reserve: bool,
        start_ns: int,
    ) -> Solution:
        """:meth:`_solve`'s loop compiled (no governor; ``base`` holds ``x``'s rows)."""
        loop = self._loop_for(n_max)
        if not times.flags.c_contiguous:
            times = np.ascontiguousarray(times)
        code, converged, iterations, n_times, history, certificate = loop.compiled.run(
            x, times, warm_signs, max_iterations, n_max, deadline_ns, reserve
        )
        status = _LOOP_STATUS[code]
        if code >= 3:
            return self._failed(status, iterations, loop.times[:n_times].copy(), history, start_ns)
        return self._solution(
            status,
            bool(converged),
            x,
            loop.xi,
            iterations,
            loop.times[:n_times],
            loop.signs[: n_times * self.n_constraints],
            history,
            certificate,
            start_ns,
        )

    def _solution(
        self,
        status: Status,
        converged: bool,
        x: FloatArray,
        xi: FloatArray | None,
        iterations: int,
        times: FloatArray,
        signs: NDArray[np.int8] | None,
        history: list[float],
        certificate: Certificate | None,
        start_ns: int,
        fraction: float = 1.0,
    ) -> Solution:
        """The solution ``η = F x + N ξ`` (``xi`` None: ξ = 0; ``signs`` None: none active)."""
        if self._solver is not None:
            eta = np.empty(self.F.shape[0])
            self._solver.eta(x, xi, eta)
        else:
            eta = self.F @ x if xi is None else self.F @ x + self.N @ xi
        active_times, active_signs = _NO_TIMES, _NO_SIGNS
        sample_times = times if times is self._initial_times else None
        if signs is not None and self._native is not None:
            n = times.size
            at, sorted_times = np.empty(n), np.empty(n)
            asg = np.empty((n, self.n_constraints), dtype=np.int8)
            count = self._native.active_set(times, signs, at, asg, sorted_times)
            if count:
                active_times, active_signs = at[:count], asg[:count]
            sample_times = sorted_times
        elif signs is not None and signs.any():
            by_instant = signs.reshape(-1, self.n_constraints)
            active = by_instant.any(axis=1)
            order = np.argsort(times[active])
            active_times = times[active][order]
            active_signs = by_instant[active][order]
        if sample_times is None:
            sample_times = np.sort(times)
        return Solution._new(
            status,
            converged,
            history[-1],
            iterations,
            sample_times,
            active_times,
            active_signs,
            eta,
            tuple(history),
            (time.perf_counter_ns() - start_ns) * 1e-9,
            certificate,
            self.basis,
            self.n_states,
            fraction,
        )

    def _check(
        self, coeffs: FloatArray, *, governed: bool = False
    ) -> tuple[Certificate, FloatArray]:
        """Certificate of the true bounds and the instants that violate the QP's bounds.

        The cheap unrefined hull test runs first. If it fails, the exact stationary points are
        computed: when they show a violation of the true bounds the Bézier refinement could only
        confirm it, so it is skipped; otherwise the refinement decides.
        """
        lower, upper, qp_lower, qp_upper = self._checked_bounds(governed)
        compiled = self._compiled
        if compiled is not None:
            new = np.empty(coeffs.size)
            breakpoints = np.empty_like(coeffs)
            code, n_new, found = compiled.check(
                coeffs, lower, upper, qp_lower, qp_upper, new, breakpoints
            )
            if code == 0:
                return _PROVEN, _NO_TIMES
            if code > 0:
                new = new[:n_new]
                if code == 1:
                    return Certificate(False, found), new
                if code == 2:
                    return _PROVEN, new
                rows = np.array(found, dtype=np.intp)
                return self.kernel.refine(coeffs, lower, upper, rows, breakpoints), new
            # code < 0: a row of lower degree; numpy's root finder below decides.
        return self._check_py(coeffs, lower, upper, qp_lower, qp_upper)

    def _check_py(
        self,
        coeffs: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        qp_lower: FloatArray,
        qp_upper: FloatArray,
    ) -> tuple[Certificate, FloatArray]:
        """:meth:`_check` in numpy."""
        proven = self.kernel.hull_check_py(coeffs, lower, upper)
        if proven.all():
            return _PROVEN, _NO_TIMES
        rows = np.flatnonzero(~proven)
        c = coeffs[rows]
        t, f = _candidates(self.basis, c)
        lo, hi = lower[rows, None], upper[rows, None]
        qlo, qhi = qp_lower[rows, None], qp_upper[rows, None]
        new = np.sort(t[(f > qhi) | (f < qlo)])
        if new.size > 1:
            # One instant of each run closer than 1e-9 s: two rows sharing a stationary point
            # (a symmetric pair of actuators) give it twice, equal but for rounding, and two
            # such QP rows are one constraint twice (degenerate for an active-set solver).
            new = new[np.concatenate(([True], np.diff(new) > 1e-9))]
        excess = np.maximum(f - hi, lo - f)
        if (excess > 0.0).any():
            worst = np.argmax(excess, axis=1)
            bad = np.flatnonzero(excess.max(axis=1) > 0.0)
            found = tuple((int(rows[i]), float(t[i, worst[i]])) for i in bad)
            return Certificate(False, found), new
        monotone = self.kernel.monotone_check_py(c, t, f, lo[:, 0], hi[:, 0])
        if monotone.all():
            return _PROVEN, new
        breakpoints = np.zeros_like(coeffs)
        breakpoints[rows] = t
        open_rows = rows[~monotone]
        return self.kernel.refine_py(coeffs, lower, upper, open_rows, breakpoints), new

    def _failed(
        self,
        status: Status,
        iterations: int,
        times: FloatArray,
        history: list[float],
        start_ns: int,
    ) -> Solution:
        logger.debug("Algorithm 1 stopped: %s after %d iterations", status.value, iterations)
        return Solution(
            status=status,
            certified=False,
            converged=False,
            cost=float("nan"),
            iterations=iterations,
            sample_times=times,
            active_times=times[:0],
            active_signs=_NO_SIGNS,
            coefficients=np.full(self.F.shape[0], np.nan),
            cost_history=tuple(history),
            solve_time_s=(time.perf_counter_ns() - start_ns) * 1e-9,
            certificate=None,
            basis=self.basis,
            n_states=self.n_states,
        )
