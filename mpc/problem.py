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
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import block_diag, cho_factor, cho_solve, null_space, solve_triangular

from .basis import LaguerreBasis
from .certificate import Certificate, CertificateKernel, _candidates
from .qp import INFINITY, QPBackend, make_backend
from .solution import Solution, Status

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)

__all__ = ["Problem", "ProblemError", "Solution", "Status"]

_PROVEN = Certificate(True)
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
        self.backend = make_backend(backend, self.n_free, tolerance=self.qp_tolerance)
        self._governor_backend: QPBackend | None = None
        self.kernel = CertificateKernel(
            basis, exp_degree=exp_degree, split_ratio=split_ratio, max_refinements=max_refinements
        )
        self._tau_mono = np.array(basis.monomial_coefficients)
        self._powers = np.arange(s)[:, None]
        self._initial_times = basis._initial_instants

    # -- helpers ----------------------------------------------------------------------------

    def unconstrained_cost(self, x0: ArrayLike) -> float:
        """``½ x0ᵀ P_s x0``: the optimum of (6) without (6c)."""
        x = np.asarray(x0, dtype=np.float64)
        return 0.5 * float(x @ self.P_s @ x)

    def _sampled_rows(
        self,
        times: FloatArray,
        base: FloatArray,
        gov: _Governor | None = None,
        reserve: bool = False,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """QP rows for instants ``times``: ``lower' − o ≤ G ξ ≤ upper' − o``.

        With a governor the unknowns are ``(ξ, κ̂)``: one more column (the rows' change per
        unit κ̂) and one last row, the box ``0 ≤ κ ≤ 1``.
        """
        # τ(t) from its monomial form: 4 array operations instead of the recurrence's dozen; the
        # rounding of large powers only matters where e^{-λt} has made τ negligible.
        tau = (self._tau_mono @ (times**self._powers)) * np.exp(-self.basis.decay * times)
        rows = times.size * self.n_constraints
        G = (tau.T @ self._KN_by_tau).reshape(rows, self.n_free)
        offset = (base @ tau).T  # (N, n_c), instant-major like G
        if gov is None:
            lo, hi = (
                (self._gov_lower, self._gov_upper) if reserve else (self._qp_lower, self._qp_upper)
            )
            return G, (lo - offset).reshape(-1), (hi - offset).reshape(-1)
        G_aug = np.zeros((rows + 1, self.n_free + 1))
        G_aug[:rows, : self.n_free] = G
        G_aug[:rows, self.n_free] = (gov.per_unit @ tau).T.reshape(-1)
        G_aug[rows, self.n_free] = 1.0
        lower = np.append((self._gov_lower - offset).reshape(-1), gov.box_lower)
        upper = np.append((self._gov_upper - offset).reshape(-1), gov.box_upper)
        return G_aug, lower, upper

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
        return _Governor(d, star, root, -base_d / root, -root * star, root * (1.0 - star))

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
        s, n_c = self.basis.size, self.n_constraints
        if sample_times is None:
            times = self._initial_times
            signs = np.zeros(times.size * n_c, dtype=np.int8)
        elif warm_signs is None:
            times = np.asarray(sample_times, dtype=np.float64)
            times = np.unique(times[times >= 0.0])[:n_max]
            signs = np.zeros(times.size * n_c, dtype=np.int8)
        else:
            times = np.asarray(sample_times, dtype=np.float64)[:n_max]
            signs = np.array(warm_signs, dtype=np.int8)[: times.size].reshape(-1)  # a copy

        gov = self._governor(x, direction)
        box_sign = np.zeros(1 if gov is not None else 0, dtype=np.int8)
        kappa = 1.0
        if gov is not None:
            kappa = gov.star
            x_eff = x - kappa * gov.direction
            backend = self._governor_backend
            if backend is None:
                backend = make_backend(
                    self._backend_name, self.n_free + 1, tolerance=self.qp_tolerance
                )
                self._governor_backend = backend
        else:
            x_eff, backend = x, self.backend
        base = (self._KF @ x_eff).reshape(n_c, s)
        history: list[float] = []
        status = Status.UNCERTIFIED
        certificate: Certificate | None = None
        converged = False
        iterations = 0
        xi = np.zeros(self.n_free)
        governed = gov is not None or reserve
        fast_lo, fast_hi = (
            (self._res_lower, self._res_upper) if governed else (self.lower, self.upper)
        )
        if (gov is None or 0.0 <= kappa <= 1.0) and self.kernel.hull_check(
            base, fast_lo, fast_hi
        ).all():
            # The unconstrained optimum is proven feasible for all t: it is the optimum of (6)
            # and, being feasible at every instant, the solution of (9) on I_0 too.
            history.append(self.unconstrained_cost(x_eff))
            signs[:] = 0
            return self._solution(
                Status.CERTIFIED,
                True,
                x_eff,
                xi,
                1,
                times,
                signs,
                history,
                _PROVEN,
                start_ns,
                kappa,
            )
        if self.n_free == 0 and gov is None:
            # No freedom left: F x0 is the only trajectory; it holds or (6) is infeasible.
            certificate, _ = self._check(base)
            if certificate.satisfied is False:
                return self._failed(Status.INFEASIBLE, 1, times, [], start_ns)
            status = Status.CERTIFIED if certificate.satisfied else Status.UNCERTIFIED
            history.append(self.unconstrained_cost(x))
            return self._solution(
                status,
                status is Status.CERTIFIED,
                x,
                xi,
                1,
                times,
                signs,
                history,
                certificate,
                start_ns,
                kappa,
            )
        while True:
            iterations += 1
            G, qlo, qhi = self._sampled_rows(times, base, gov, reserve)
            if iterations == 1 and np.all(qlo <= 0.0) and np.all(qhi >= 0.0):
                # The unconstrained minimiser is feasible: it solves (9) exactly.
                xi = np.zeros(self.n_free)
                signs = np.zeros(times.size * n_c, dtype=np.int8)
                coeffs = base
                x_now = x_eff
            else:
                result = backend.solve(G, qlo, qhi, np.concatenate([signs, box_sign]))
                if result.x is None:
                    status = (
                        Status.INFEASIBLE if result.status == "infeasible" else Status.SOLVER_ERROR
                    )
                    return self._failed(status, iterations, times, history, start_ns)
                if not np.isfinite(result.x).all():
                    return self._failed(Status.SOLVER_ERROR, iterations, times, history, start_ns)
                xi = result.x[: self.n_free]
                signs = result.signs[: times.size * n_c]
                coeffs = base + (self._KN @ xi).reshape(n_c, s)
                x_now = x_eff
                if gov is not None:
                    box_sign = result.signs[times.size * n_c :]
                    # κ within [0, 1] exactly (the QP holds the box to its tolerance), and the
                    # rows certified below are those of the plan returned.
                    kappa = min(1.0, max(0.0, gov.star + float(result.x[self.n_free]) / gov.root))
                    coeffs = coeffs + (kappa - gov.star) * gov.root * gov.per_unit
                    x_now = x - kappa * gov.direction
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
                new = new[np.min(np.abs(new[:, None] - times[None, :]), axis=1) > 1e-9]
            if new.size == 0:
                status = Status.UNCERTIFIED
                break
            by_instant = signs.reshape(times.size, n_c)
            if times.size + new.size > n_max:
                keep = by_instant.any(axis=1)
                times, by_instant = times[keep], by_instant[keep]
                new = new[: max(0, n_max - times.size)]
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

    def _solution(
        self,
        status: Status,
        converged: bool,
        x: FloatArray,
        xi: FloatArray,
        iterations: int,
        times: FloatArray,
        signs: NDArray[np.int8],
        history: list[float],
        certificate: Certificate | None,
        start_ns: int,
        fraction: float = 1.0,
    ) -> Solution:
        eta = self.F @ x + self.N @ xi
        if signs.any():
            by_instant = signs.reshape(-1, self.n_constraints)
            active = by_instant.any(axis=1)
            order = np.argsort(times[active])
            active_times = times[active][order]
            active_signs = by_instant[active][order]
        else:
            active_times, active_signs = _NO_TIMES, _NO_SIGNS
        return Solution(
            status=status,
            certified=status is Status.CERTIFIED,
            converged=converged,
            cost=history[-1],
            iterations=iterations,
            sample_times=np.sort(times),
            active_times=active_times,
            active_signs=active_signs,
            coefficients=eta,
            cost_history=tuple(history),
            solve_time_s=(time.perf_counter_ns() - start_ns) * 1e-9,
            certificate=certificate,
            basis=self.basis,
            n_states=self.n_states,
            fraction=fraction,
        )

    def _check(
        self, coeffs: FloatArray, *, governed: bool = False
    ) -> tuple[Certificate, FloatArray]:
        """Certificate of the true bounds and the instants that violate the QP's bounds.

        The cheap unrefined hull test runs first. If it fails, the exact stationary points are
        computed: when they show a violation of the true bounds the Bézier refinement could only
        confirm it, so it is skipped; otherwise the refinement decides.
        """
        # While governing, the certified bounds are the reserve's (inside the true ones): the
        # shifted plan then keeps the reserve for all t, so the next tick's reserve problem
        # has it as a candidate (docs/algorithm.md §7).
        lower, upper = (self._res_lower, self._res_upper) if governed else (self.lower, self.upper)
        proven = self.kernel.hull_check(coeffs, lower, upper)
        if proven.all():
            return _PROVEN, _NO_TIMES
        rows = np.flatnonzero(~proven)
        c = coeffs[rows]
        t, f = _candidates(self.basis, c)
        lo, hi = lower[rows, None], upper[rows, None]
        if governed:
            qlo, qhi = self._gov_lower[rows, None], self._gov_upper[rows, None]
        else:
            qlo, qhi = self._qp_lower[rows, None], self._qp_upper[rows, None]
        new = np.unique(t[(f > qhi) | (f < qlo)])
        excess = np.maximum(f - hi, lo - f)
        if (excess > 0.0).any():
            worst = np.argmax(excess, axis=1)
            bad = np.flatnonzero(excess.max(axis=1) > 0.0)
            found = tuple((int(rows[i]), float(t[i, worst[i]])) for i in bad)
            return Certificate(False, found), new
        monotone = self.kernel.monotone_check(c, t, f, lo[:, 0], hi[:, 0])
        if monotone.all():
            return _PROVEN, new
        breakpoints = np.zeros_like(coeffs)
        breakpoints[rows] = t
        open_rows = rows[~monotone]
        return self.kernel.refine(coeffs, lower, upper, open_rows, breakpoints), new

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
