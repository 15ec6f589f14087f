"""QP backends behind one small interface.

Algorithm 1 only ever solves the *least-distance* QP left after the null-space elimination of
(6b) (see :class:`mpc.Problem`)::

    minimise ½‖ξ‖²   subject to   lower ≤ G ξ ≤ upper

so a backend is an object with ``solve(G, lower, upper) -> QPResult``. Backends are found by name
in :data:`BACKENDS`; a missing package is reported with the command that installs it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from . import _native

FloatArray = NDArray[np.float64]

__all__ = ["BACKENDS", "INFINITY", "QPBackend", "QPResult", "make_backend"]

# Finite stand-in for ±inf bounds: both solvers treat ≥ 1e30 as unbounded.
_INF = 1e30
INFINITY = _INF
# warm hint (−1, 0, +1) + 1 → DAQP sense (lower active, free, upper active).
_DAQP_SENSE = np.array([3, 0, 1], dtype=np.int32)


@dataclass(frozen=True)
class QPResult:
    """Solution of one least-distance QP.

    Attributes
    ----------
    x
        Primal solution ξ, or None unless ``status == "optimal"``.
    duals
        One multiplier per row of G (sign: > 0 upper bound active, < 0 lower bound active);
        ``active`` tells which rows the backend considers active.
    signs
        Per row: +1 upper bound active, −1 lower bound active, 0 inactive (a warm start for the
        next solve). A row is active when its multiplier is non-zero (exactly, for an
        active-set solver; above the backend's documented threshold for an interior-point
        solver); :attr:`active` is ``signs != 0``.
    status
        ``"optimal"``, ``"infeasible"`` or ``"error"``.
    iterations
        Solver iterations.
    """

    x: FloatArray | None
    duals: FloatArray
    signs: NDArray[np.int8]
    status: str
    iterations: int

    @property
    def active(self) -> NDArray[np.bool_]:
        return np.asarray(self.signs != 0)


class QPBackend(Protocol):
    """The interface every backend implements."""

    name: str

    def solve(
        self,
        G: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        warm: NDArray[np.int8] | None = None,
    ) -> QPResult:
        """Solve ``min ½‖ξ‖² s.t. lower ≤ Gξ ≤ upper``.

        G is C-contiguous and the bounds finite (±1e30 stands for none). ``warm`` (per row:
        +1 upper active, −1 lower active, 0 free) is a hint of the active set; a backend may
        ignore it. It never changes the solution, only the work to reach it.
        """
        ...


def _import(module: str, package: str) -> object:
    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - exercised only where the package is missing
        raise ImportError(
            f"QP backend needs the {package!r} package: pip install {package}"
            + (" (or the project's extra: pip install 'ihmpc[piqp]')" if package == "piqp" else "")
        ) from exc


class DaqpBackend:
    """DAQP, a dual active-set solver: exact zero multipliers for inactive rows.

    Parameters
    ----------
    n_vars
        Number of unknowns.
    tolerance
        Primal feasibility tolerance (absolute, in the units of the constraint rows).
    """

    name = "daqp"

    def __init__(self, n_vars: int, *, tolerance: float = 1e-6, native: bool | None = None) -> None:
        self._daqp = _import("daqp", "daqp")
        self._tolerance = float(tolerance)
        self._native = _native.select(native)
        # DAQP's own C entry where the compiled kernels can call it: the same solver as
        # daqp.solve, without its wrapper (mpc/_kernels.c; tests/mpc/test_kernels.py).
        self._direct = _native.daqp_direct(self._native, self._daqp)  # type: ignore[arg-type]

    def solve(
        self,
        G: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        warm: NDArray[np.int8] | None = None,
    ) -> QPResult:
        direct = self._direct
        if direct is not None:
            m, n = G.shape
            x, duals, signs = np.empty(n), np.empty(m), np.empty(m, dtype=np.int8)
            exitflag, iterations = direct(G, upper, lower, warm, self._tolerance, x, duals, signs)
            if exitflag >= 1:
                return QPResult(x, duals, signs, "optimal", iterations)
            return QPResult(None, duals, signs, _failure(exitflag), iterations)
        # DAQP's sense flags: 1 = active, 2 = lower; so 1 upper-active, 3 lower-active.
        k = self._native
        sense = None
        if warm is not None:
            if k is not None:
                sense = np.empty(warm.size, dtype=np.int32)
                k.daqp_sense(np.ascontiguousarray(warm, dtype=np.int8), sense)
            else:
                sense = _DAQP_SENSE[warm + 1]
        # H = None, f = None: DAQP's least-distance problem (H = I, f = 0) as such, without
        # factorising an identity and forming G·I⁻¹ (~20 k instructions a call); the same
        # iterates (tests/mpc/test_problem.py).
        x, _, exitflag, info = self._daqp.solve(  # type: ignore[attr-defined]
            None,
            None,
            G,
            upper,
            lower,
            sense,
            primal_tol=self._tolerance,
        )
        duals = np.ascontiguousarray(info["lam"], dtype=np.float64)
        if k is not None:
            signs = np.empty(duals.size, dtype=np.int8)
            k.qp_signs(duals, signs)
        else:  # an active-set solver's inactive multipliers are exactly 0
            signs = np.sign(duals).astype(np.int8)
        iterations = int(info["iterations"])
        if exitflag >= 1:
            return QPResult(np.asarray(x, dtype=np.float64), duals, signs, "optimal", iterations)
        return QPResult(None, duals, signs, _failure(exitflag), iterations)


def _failure(exitflag: int) -> str:
    """QPResult.status of a DAQP exit flag below 1 (−1: primal infeasible)."""
    return "infeasible" if exitflag == -1 else "error"


class PiqpBackend:
    """PIQP's dense interior-point solver.

    Interior-point multipliers are never exactly zero: a row counts as active when its
    multiplier exceeds ``active_threshold · max(1, max|λ|)`` (default 1e-6), which at PIQP's
    tolerance separates active from inactive rows of this QP reliably.
    """

    name = "piqp"

    def __init__(
        self,
        n_vars: int,
        *,
        tolerance: float = 1e-6,
        active_threshold: float = 1e-6,
        native: bool | None = None,
    ) -> None:
        self._piqp = _import("piqp", "piqp")
        self._hessian = np.asfortranarray(np.eye(n_vars))
        self._gradient = np.zeros(n_vars)
        self._tolerance = float(tolerance)
        self._threshold = float(active_threshold)

    def solve(
        self,
        G: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        warm: NDArray[np.int8] | None = None,
    ) -> QPResult:
        piqp = self._piqp  # no warm start in PIQP's released bindings: `warm` is ignored
        solver = piqp.DenseSolver()  # type: ignore[attr-defined]
        solver.settings.eps_abs = self._tolerance
        solver.settings.eps_rel = 0.0
        solver.setup(
            self._hessian,
            self._gradient,
            None,
            None,
            np.asfortranarray(G),
            lower,
            upper,
        )
        status = solver.solve()
        result = solver.result
        iterations = int(result.info.iter)
        n_rows = G.shape[0]
        if status != piqp.PIQP_SOLVED:  # type: ignore[attr-defined]
            bad = status == piqp.PIQP_PRIMAL_INFEASIBLE  # type: ignore[attr-defined]
            zeros = np.zeros(n_rows)
            return QPResult(
                None, zeros, zeros.astype(np.int8), "infeasible" if bad else "error", iterations
            )
        duals = np.asarray(result.z_u, dtype=np.float64) - np.asarray(result.z_l, np.float64)
        scale = max(1.0, float(np.abs(duals).max(initial=0.0)))
        active = np.abs(duals) > self._threshold * scale
        signs = np.asarray(np.sign(duals) * active, dtype=np.int8)
        return QPResult(np.asarray(result.x, dtype=np.float64), duals, signs, "optimal", iterations)


BACKENDS: dict[str, Callable[..., QPBackend]] = {"daqp": DaqpBackend, "piqp": PiqpBackend}


def make_backend(
    name: str, n_vars: int, *, tolerance: float = 1e-6, native: bool | None = None
) -> QPBackend:
    """Instantiate the backend called ``name`` for ``n_vars`` unknowns (``native``: the
    compiled glue of :mod:`mpc._native`, as :class:`mpc.Problem` takes it)."""
    try:
        factory = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown QP backend {name!r}; choose one of {sorted(BACKENDS)}") from None
    return factory(n_vars, tolerance=tolerance, native=native)
