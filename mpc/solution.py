"""What Algorithm 1 and the controller return: :class:`Status` and :class:`Solution`."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .basis import LaguerreBasis
from .certificate import Certificate

FloatArray = NDArray[np.float64]

__all__ = ["Solution", "Status"]

_NAN = float("nan")


class Status(StrEnum):
    """Outcome of :meth:`Problem.solve` (and of :meth:`mpc.Controller.step`)."""

    CERTIFIED = "certified"
    """The bounds are proven to hold for every t ≥ 0."""
    UNCERTIFIED = "uncertified"
    """MAXITER reached, or the certificate stayed undecided: bounds may be violated."""
    TIME_BUDGET = "time_budget"
    """Stopped early by the time budget: bounds may be violated."""
    INFEASIBLE = "infeasible"
    """The sampled QP (9) is infeasible, hence so is (6)."""
    SOLVER_ERROR = "solver_error"
    """The QP backend failed."""
    FALLBACK = "fallback"
    """Controller only: no new certified plan this tick; the previous certified plan, shifted
    by the tick, is applied (its tail is feasible for all t)."""
    NO_PLAN = "no_plan"
    """Controller only: no certified plan this tick nor before; the trim is applied."""


@dataclass(frozen=True, eq=False)
class Solution:
    """Result of Algorithm 1 for one initial state.

    Attributes
    ----------
    status
        See :class:`Status`.
    certified
        True only if the true bounds hold for every ``t ≥ 0`` (Bézier certificate).
    converged
        Algorithm 1 has no instant left to add: the rows that the unrefined hull does not prove
        stay within the QP's (backed-off) bounds at their exact stationary points.
    cost
        ``J = ½ η_zᵀ H η_z``; equals ``½∫ x̃ᵀQx̃ + ũᵀRũ dt``. NaN when there is no solution.
    iterations
        QPs (9) solved (the first may be skipped when the unconstrained optimum is feasible
        at the initial instants; it then still counts as one).
    sample_times
        Final constraint sampling instants ``I_k``, s.
    active_times
        The instants of ``I_k`` with a non-zero multiplier in the last QP, s, increasing.
    active_signs
        ``(len(active_times), n_c)``: per active instant and row, +1 upper bound active, −1
        lower bound active, 0 inactive.
    coefficients
        ``η_z = (η_x, η_u)``, shape ``((n+m)s,)``; NaN when there is no solution.
    cost_history
        ``J(I_k)`` for each iteration.
    solve_time_s
        Wall time of the call, s.
    """

    status: Status
    certified: bool
    converged: bool
    cost: float
    iterations: int
    sample_times: FloatArray
    active_times: FloatArray
    active_signs: NDArray[np.int8]
    coefficients: FloatArray
    cost_history: tuple[float, ...]
    solve_time_s: float
    certificate: Certificate | None
    basis: LaguerreBasis = field(repr=False)
    n_states: int = field(repr=False)
    fallback_from: Status | None = None
    """For a controller fallback: the status of the failed solve."""
    fraction: float = 1.0
    """Governor step κ ∈ [0, 1] taken toward the requested reference (1 without a governor)."""
    requested_reference: FloatArray | None = field(default=None, repr=False)
    """Controller only: the reference asked for, in the caller's coordinates."""
    effective_reference: FloatArray | None = field(default=None, repr=False)
    """Controller only: the reference this plan is solved for (the governor's)."""
    shifted_cost: float = float("nan")
    """Controller only: J of the previous certified plan shifted by the tick (NaN if none; on
    a certified tick only with ``Controller.track_shifted_cost``)."""

    @classmethod
    def _new(
        cls,
        status: Status,
        converged: bool,
        cost: float,
        iterations: int,
        sample_times: FloatArray,
        active_times: FloatArray,
        active_signs: NDArray[np.int8],
        coefficients: FloatArray,
        cost_history: tuple[float, ...],
        solve_time_s: float,
        certificate: Certificate | None,
        basis: LaguerreBasis,
        n_states: int,
        fraction: float,
    ) -> Solution:
        """Algorithm 1's result without the frozen ``__init__`` (one ``object.__setattr__`` a
        field: 30 k instructions under callgrind against 13 k): every field set at once, the
        controller's at their defaults."""
        self = object.__new__(cls)
        self.__dict__.update(
            status=status,
            certified=status is Status.CERTIFIED,
            converged=converged,
            cost=cost,
            iterations=iterations,
            sample_times=sample_times,
            active_times=active_times,
            active_signs=active_signs,
            coefficients=coefficients,
            cost_history=cost_history,
            solve_time_s=solve_time_s,
            certificate=certificate,
            basis=basis,
            n_states=n_states,
            fallback_from=None,
            fraction=fraction,
            requested_reference=None,
            effective_reference=None,
            shifted_cost=_NAN,
        )
        return self

    @property
    def ok(self) -> bool:
        """A solution exists (it may still be uncertified)."""
        return self.status not in (
            Status.INFEASIBLE,
            Status.SOLVER_ERROR,
            Status.FALLBACK,
            Status.NO_PLAN,
        )

    @property
    def state_coefficients(self) -> FloatArray:
        """``η_x`` as ``(n, s)``: row j holds the τ-coefficients of state j."""
        s = self.basis.size
        return self.coefficients[: self.n_states * s].reshape(self.n_states, s)

    @property
    def input_coefficients(self) -> FloatArray:
        """``η_u`` as ``(m, s)``."""
        s = self.basis.size
        return self.coefficients[self.n_states * s :].reshape(-1, s)

    def state(self, t: ArrayLike) -> FloatArray:
        """Predicted state ``x̃(t)``, shape ``(n, len(t))`` (``(n,)`` for scalar t)."""
        return self.state_coefficients @ self.basis(t)

    def input(self, t: ArrayLike) -> FloatArray:
        """Predicted input ``ũ(t)``, shape ``(m, len(t))`` (``(m,)`` for scalar t)."""
        return self.input_coefficients @ self.basis(t)
