"""Receding-horizon controller: Algorithm 1 every tick, warm-started from the previous tick.

Each :meth:`Controller.step` solves problem (6) from the current state deviation and applies the
first instant of the predicted input. Across ticks the controller keeps the previous solution:

* its *active* sampling instants shifted by the tick, ``t − Δ`` (negative ones dropped), join
  the Gauss–Radau instants of eq. (27) as ``I_0``, with their active bounds as the QP's warm
  start;
* its coefficients shifted with ``e^{M_λΔ}`` give the predicted input ``ũ(t + Δ)``, defined for
  all t: the fallback when a tick has no usable solution (infeasible QP, solver failure), and the
  input a supervisor applies while the state is stale (:meth:`Controller.predicted_input`).
  The tail of a feasible trajectory is feasible, so a certified prediction stays within its
  bounds for all t (the fallback solution itself reports ``certified = False``: nothing was
  solved that tick).

Length: the controller's configuration, the governor's reference bookkeeping and the
certified-plan fallback share its per-tick state; one class, docstrings for the maths.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import null_space

from configs.schema import FieldError, choice, field, from_table, integer, number

from .basis import LaguerreBasis
from .problem import Problem, Solution, Status

FloatArray = NDArray[np.float64]
logger = logging.getLogger(__name__)

__all__ = ["Controller", "ControllerConfig"]

_POSITIVE = number(0.0, open_lo=True)

_SNAP = 1e-4
"""The governor's step left below this (m, rad) is taken whole."""


@dataclass(frozen=True)
class ControllerConfig:
    """The ``[controller]`` table of the vehicle configuration.

    Each field's type and range check is in its metadata (:mod:`configs.schema`), the rules
    between fields in :meth:`cross_check`; :mod:`configs.vehicle` reads the file. Every key is
    optional (these defaults, Table I's where the paper gives them).

    Attributes
    ----------
    decay_per_s
        Basis decay λ, 1/s (Table I: 5).
    basis_size
        Number of basis functions s (Table I: 5).
    period_s
        Control period Δ, s (paper: 100 Hz).
    backend
        QP backend, ``"daqp"`` or ``"piqp"``.
    max_iterations
        MAXITER of Algorithm 1 per tick (Table I: 2; see docs/algorithm.md for our default).
    n_max
        N_max, the largest number of sampling instants (Table I: 135).
    margin
        Relative back-off of the QP's bounds (docs/algorithm.md).
    tolerance
        Relative QP tolerance (Table I: 1e-5).
    time_budget_s
        No new iteration of Algorithm 1 starts after this much of the tick, s; 0 disables.
    exp_degree, split_ratio, max_refinements
        Certificate parameters (Table I: 5, 0.3, 10).
    governor_weight
        β of the reference governor's offset cost (docs/algorithm.md §7).
    governor_margin
        Relative back-off of the QP's bounds while the governor moves the reference, ≥ margin.
    governor_iterations
        MAXITER of a tick on which the governor moves the reference (≥ max_iterations).
    """

    decay_per_s: float = field(5.0, _POSITIVE, "basis decay λ, 1/s")
    basis_size: int = field(5, integer(1), "number of basis functions s")
    period_s: float = field(0.01, _POSITIVE, "control period Δ, s")
    backend: str = field("daqp", choice("daqp", "piqp"), "QP backend")
    max_iterations: int = field(2, integer(1), "MAXITER of Algorithm 1 per tick")
    n_max: int = field(135, integer(1), "N_max, the most sampling instants (≥ basis_size)")
    margin: float = field(1e-2, number(0.0, 1.0, open_hi=True), "relative back-off of the bounds")
    tolerance: float = field(1e-5, _POSITIVE, "relative QP tolerance")
    time_budget_s: float = field(0.0, number(0.0), "no new iteration after this, s (0: off)")
    exp_degree: int = field(5, integer(1), "n_e, Bézier degree of the exponential bound")
    split_ratio: float = field(
        0.3, number(0.0, 1.0, open_lo=True, open_hi=True), "de Casteljau split ratio"
    )
    max_refinements: int = field(10, integer(0), "certificate refinement depth")
    governor_weight: float = field(1.0, _POSITIVE, "β, the governor's offset cost")
    governor_margin: float = field(
        0.25, number(0.0, 1.0, open_hi=True), "back-off while the governor moves (≥ margin)"
    )
    governor_iterations: int = field(
        5, integer(1), "MAXITER when the governor moves (≥ max_iterations)"
    )

    def cross_check(self) -> None:
        """The rules between keys (:func:`configs.schema.from_table` calls it).

        Raises
        ------
        configs.schema.FieldError
            Naming the key at fault.
        """
        if self.n_max < self.basis_size:
            raise FieldError("n_max", f"must be ≥ basis_size = {self.basis_size}, got {self.n_max}")
        if self.governor_iterations < self.max_iterations:
            raise FieldError(
                "governor_iterations",
                f"must be ≥ max_iterations = {self.max_iterations}, got {self.governor_iterations}",
            )
        if self.governor_margin < self.margin:
            raise FieldError(
                "governor_margin",
                f"must lie in [margin, 1) = [{self.margin:g}, 1), got {self.governor_margin!r}",
            )

    @classmethod
    def from_table(cls, table: Mapping[str, Any], *, source: str = "<config>") -> ControllerConfig:
        """Validate a ``[controller]`` table; errors read ``source: controller.key: what``.

        :func:`configs.schema.from_table` with this class's field checkers.

        Raises
        ------
        configs.schema.ConfigError
            A :class:`ValueError`.
        """
        return from_table(cls, table, source=source, table_name="controller")


class Controller:
    """Receding-horizon parametrized MPC.

    Parameters
    ----------
    problem
        The problem (6) in deviation coordinates.
    trim_input
        Input about which ``problem`` is linearised, ``(m,)``; :meth:`step` returns absolute
        inputs ``trim_input + ũ(0)``.
    period_s
        Tick length Δ, s.
    max_iterations, n_max
        Algorithm 1's MAXITER and N_max per tick.
    time_budget_s
        Per-tick budget, s: no new iteration starts after it (the solution then reports
        ``certified = False``, status ``time_budget``). 0 or None disables.
    governor_iterations
        MAXITER on ticks where the governor moves the reference (default ``max_iterations``).
    model
        The vehicle model the problem came from, if any (kept for callers).
    """

    def __init__(
        self,
        problem: Problem,
        *,
        trim_input: ArrayLike | None = None,
        period_s: float = 0.01,
        max_iterations: int = 2,
        n_max: int = 135,
        time_budget_s: float | None = None,
        governor_iterations: int | None = None,
        model: Any = None,
    ) -> None:
        self.problem = problem
        m = problem.n_inputs
        trim = np.zeros(m) if trim_input is None else np.array(trim_input, dtype=np.float64)
        if trim.shape != (m,) or not np.isfinite(trim).all():
            raise ValueError(f"trim_input: must be {m} finite values")
        if not period_s > 0:
            raise ValueError("period_s: must be > 0")
        self.trim_input = trim
        self.period_s = float(period_s)
        self.max_iterations = int(max_iterations)
        self.governor_iterations = max(self.max_iterations, int(governor_iterations or 0))
        self.n_max = int(n_max)
        self.time_budget_ns = int(time_budget_s * 1e9) if time_budget_s else None
        self.model = model
        self._shift = problem.basis.shift(self.period_s)
        self._last: Solution | None = None
        self._initial_times = problem.basis.initial_sampling_instants()
        self._initial_signs = np.zeros(
            (self._initial_times.size, problem.n_constraints), dtype=np.int8
        )
        self._seed, self._seed_signs = self._initial_times, self._initial_signs
        self.ticks = 0
        self.fallbacks = 0
        self._bad_state = False
        self._effective: FloatArray | None = None
        self._requested: FloatArray | None = None
        self._no_plan = False
        self.track_shifted_cost = False
        """Fill :attr:`Solution.shifted_cost` on every certified tick (4 µs; benchmarks)."""
        self._zero_reference = np.zeros(problem.n_states)
        self._native = problem._native
        # P_s-orthogonal projection onto null(A): the steady state nearest to a state.
        null = null_space(problem.A)
        if null.size:
            gram = null.T @ problem.P_s @ null
            self._projector = null @ np.linalg.solve(gram, null.T @ problem.P_s)
        else:
            self._projector = np.zeros((problem.n_states, problem.n_states))

    @classmethod
    def for_model(cls, model: Any, config: ControllerConfig | None = None) -> Controller:
        """Controller for a vehicle model exposing ``linearize``, ``cost_matrices``,
        ``input_constraints`` and ``trim_input``."""
        cfg = config or ControllerConfig()
        A, B = model.linearize()
        Q, R = model.cost_matrices()
        C, lower, upper = model.input_constraints()
        problem = Problem(
            A,
            B,
            Q,
            R,
            C,
            lower,
            upper,
            LaguerreBasis(cfg.basis_size, cfg.decay_per_s),
            backend=cfg.backend,
            margin=cfg.margin,
            tolerance=cfg.tolerance,
            exp_degree=cfg.exp_degree,
            split_ratio=cfg.split_ratio,
            max_refinements=cfg.max_refinements,
            governor_weight=cfg.governor_weight,
            governor_margin=cfg.governor_margin,
        )
        return cls(
            problem,
            trim_input=model.trim_input(),
            period_s=cfg.period_s,
            max_iterations=cfg.max_iterations,
            n_max=cfg.n_max,
            time_budget_s=cfg.time_budget_s,
            governor_iterations=cfg.governor_iterations,
            model=model,
        )

    # -- the tick ---------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the previous solution and the governor's reference (e.g. after FAILSAFE)."""
        self._last = None
        self._effective = None
        self._requested = None
        self._seed, self._seed_signs = self._initial_times, self._initial_signs

    @property
    def effective_reference(self) -> FloatArray | None:
        """The governor's reference of the last certified plan (caller's coordinates)."""
        return self._effective

    def step(
        self,
        x: ArrayLike,
        reference: ArrayLike | None = None,
        *,
        frame: ArrayLike | None = None,
    ) -> tuple[FloatArray, Solution]:
        """Solve one tick and return ``(input, solution)``.

        Parameters
        ----------
        x
            Current state, ``(n,)``.
        reference
            Requested reference state, ``(n,)``, in the coordinates of ``x``; default 0. The
            governor moves an *effective* reference toward it no faster than problem (6) stays
            feasible and certified (docs/algorithm.md §7); the problem is solved for
            ``frame·(x − effective)``.
        frame
            ``(n, n)`` map from deviations in the caller's coordinates to the model's (e.g. the
            yaw-fixed rotation); default the identity. References stay constant in the
            caller's coordinates, so the governor's state survives a rotating frame.

        Returns
        -------
        input
            Absolute input to apply now, ``trim_input + ũ(0)``; always finite.
        solution
            A new certified plan; or, when this tick has none, the previous certified plan
            shifted by the tick (status ``fallback``, ``fallback_from`` saying why; its tail
            is feasible for all t); with no certified plan at all, this tick's uncertified
            plan (its ũ(0) respects the QP's bounds, t = 0 being sampled) or the trim.
            ``requested_reference`` and ``effective_reference`` are set.
        """
        start_ns = time.perf_counter_ns()
        n = self.problem.n_states
        xs = np.ascontiguousarray(x, dtype=np.float64)
        req = (
            self._zero_reference
            if reference is None
            else np.ascontiguousarray(reference, dtype=np.float64)
        )
        T = None if frame is None else np.ascontiguousarray(frame, dtype=np.float64)
        self.ticks += 1
        if xs.shape != (n,) or req.shape != (n,) or (T is not None and T.shape != (n, n)):
            logger.error(
                "state %s, reference %s, frame %s: expected (%d,), (%d,), (%d, %d); applying "
                "the previous prediction",
                xs.shape,
                req.shape,
                None if T is None else T.shape,
                n,
                n,
                n,
                n,
            )
            return self._fallback(Status.SOLVER_ERROR, start_ns, req, None)
        k = self._native
        if k is not None:
            finite = k.finite(xs, req) and (T is None or k.finite(T))
        else:
            # One reduction for both (a sum is finite only if every term is; an overflow to
            # inf flags absurd values too).
            finite = math.isfinite(float(xs.sum()) + float(req.sum())) and (
                T is None or bool(np.isfinite(T).all())
            )
        if not finite:
            # Not a solver failure but bad input: say so once per run of bad ticks, not 100/s.
            if not self._bad_state:
                logger.warning("state or reference not finite: applying the previous prediction")
            self._bad_state = True
            return self._fallback(Status.SOLVER_ERROR, start_ns, req, None)
        self._bad_state = False
        equal = np.array_equal if k is None else k.equal
        eff = self._effective
        if eff is None:
            eff = self._nearest_reference(xs, req, T)
        deadline = start_ns + self.time_budget_ns if self.time_budget_ns else None
        new_request = self._requested is None or not equal(req, self._requested)
        if new_request:
            self._requested = req.copy()
            if eff is not req and not equal(eff, req):
                # A new request is passed through as it is when its plan certifies (the
                # paper's behaviour: a 1 m shift uses the whole authority); the governor moves
                # the reference only toward a request that is not admissible at once.
                direct = self._direct(xs, req, T, deadline)
                if direct is not None:
                    return self._accepted(direct, req, req, start_ns)
        dev = np.empty(n)
        if k is not None:
            k.deviation(xs, eff, T, dev)
        else:
            dev[:] = xs - eff if T is None else T @ (xs - eff)
        step = None
        direction = None
        if eff is not req and not equal(eff, req):
            step = req - eff
            direction = step if T is None else T @ step
        try:
            solution = self.problem._solve(
                dev,
                start_ns,
                direction=direction,
                times=self._seed,
                warm_signs=self._seed_signs,
                max_iterations=self.governor_iterations
                if direction is not None
                else self.max_iterations,
                n_max=self.n_max,
                deadline_ns=deadline,
            )
        except Exception:  # a solver bug must not kill the control loop
            logger.exception("Algorithm 1 raised; falling back to the previous prediction")
            return self._fallback(Status.SOLVER_ERROR, start_ns, req, eff)
        if not solution.certified:
            # Once more at κ = 0, continuing the exchange from the instants it reached: first
            # with the governor's reserve if the reference is moving (plans alternating between
            # two back-offs make the inputs chatter from bound to bound), then with the
            # ordinary back-off (the shifted certified plan is a candidate of (6), not always
            # of the QP with the larger one).
            for reserve in (True, False) if direction is not None else (False,):
                try:
                    solution = self.problem.solve(
                        dev,
                        sample_times=np.concatenate([self._seed, solution.sample_times]),
                        max_iterations=self.governor_iterations,
                        n_max=self.n_max,
                        deadline_ns=deadline,
                        reserve=reserve,
                    )
                except Exception:
                    logger.exception("Algorithm 1 raised; falling back to the previous prediction")
                    return self._fallback(Status.SOLVER_ERROR, start_ns, req, eff)
                if solution.certified:
                    break
            if direction is not None:
                direction = None
                solution = dataclasses.replace(solution, fraction=0.0)
        if not solution.certified:
            return self._fallback(solution.status, start_ns, req, eff, solution)
        if direction is not None and step is not None:
            kappa = solution.fraction
            # The last sliver of a step (the QP trades ~1/β of κ against its other costs) is
            # taken at once: a plan 0.1 mm or 0.1 mrad off its reference is the same plan.
            remaining = (1.0 - kappa) * step
            eff = req if np.abs(remaining).max() <= _SNAP else eff + kappa * step
        return self._accepted(solution, req, eff, start_ns)

    def _accepted(
        self, solution: Solution, req: FloatArray, eff: FloatArray, start_ns: int
    ) -> tuple[FloatArray, Solution]:
        """Apply a certified solution for effective reference ``eff``."""
        # The solution was just made by Problem.solve and is held by no one else: its
        # controller fields are filled in place (dataclasses.replace costs 5 µs a tick).
        object.__setattr__(solution, "requested_reference", req)
        object.__setattr__(solution, "effective_reference", eff)
        if self.track_shifted_cost:
            object.__setattr__(solution, "shifted_cost", self._shifted_cost())
        # A copy when it is the caller's array: a reference changed in place must still be a
        # new request, not a step already taken.
        self._effective = eff.copy() if eff is req else eff
        self._no_plan = False
        self._accept(solution)
        return self._first_input(solution.coefficients), solution

    def _first_input(self, eta: FloatArray) -> FloatArray:
        """``trim + ũ(0)`` of coefficients ``eta``."""
        u = np.empty(self.problem.n_inputs)
        solver = self.problem._solver
        if solver is not None:
            solver.first_input(eta, self.trim_input, u)
        else:
            s = self.problem.basis.size
            eta_u = eta[self.problem.n_states * s :].reshape(-1, s)
            u[:] = self.trim_input + eta_u @ self.problem.basis.initial_value
        return u

    def _direct(
        self, xs: FloatArray, req: FloatArray, T: FloatArray | None, deadline: int | None
    ) -> Solution | None:
        """The plan toward ``req`` itself, if it certifies (else None)."""
        dev = xs - req
        if T is not None:
            dev = T @ dev
        try:
            solution = self.problem.solve(
                dev,
                sample_times=self._seed,
                warm_signs=self._seed_signs,
                max_iterations=self.max_iterations,
                n_max=self.n_max,
                deadline_ns=deadline,
            )
        except Exception:
            logger.exception("Algorithm 1 raised on the direct step; governing instead")
            return None
        return solution if solution.certified else None

    def _nearest_reference(
        self, x: FloatArray, req: FloatArray, T: FloatArray | None
    ) -> FloatArray:
        """The steady state nearest to ``x`` in the cost metric, along the reference directions.

        The first tick (and the first after :meth:`reset`) has no effective reference; the
        governor starts from ``req + T⁻¹ Π T (x − req)``, Π the ``P_s``-orthogonal projection
        onto null(A) (the states any steady state can take with the trim input: for the Flying
        Platform position and yaw).
        """
        dev = x - req
        if T is not None:
            dev = T @ dev
        delta = self._projector @ dev
        if T is not None:
            delta = np.linalg.solve(T, delta)
        return np.asarray(req + delta)

    def _shifted(self, last: Solution) -> FloatArray:
        """``last``'s coefficients shifted by the tick (``e^{M_λΔ}`` on each row)."""
        s = self.problem.basis.size
        return (last.coefficients.reshape(-1, s) @ self._shift).reshape(-1)

    def _shifted_cost(self, eta: FloatArray | None = None) -> float:
        """J of the previous certified plan shifted by the tick (NaN without one)."""
        if eta is None:
            if self._last is None:
                return float("nan")
            eta = self._shifted(self._last)
        return 0.5 * float(eta @ self.problem.H @ eta)

    def predicted_input(self, elapsed_s: float) -> FloatArray:
        """Absolute input ``trim + ũ(elapsed_s)`` of the last accepted solution.

        ``elapsed_s`` counts from that solution's tick. Trim if there is none.
        """
        if self._last is None:
            return self.trim_input.copy()
        u_dev = self._last.input_coefficients @ self.problem.basis(max(0.0, float(elapsed_s)))
        return np.asarray(self.trim_input + u_dev)

    @property
    def last_solution(self) -> Solution | None:
        """The last accepted (non-fallback) solution."""
        return self._last

    def _accept(self, solution: Solution) -> None:
        self._last = solution
        self._accept_instants(solution)

    def _accept_instants(self, solution: Solution) -> None:
        """Seed the next tick with ``solution``'s active instants, shifted by the tick."""
        active = solution.active_times
        if active.size == 0:
            self._seed, self._seed_signs = self._initial_times, self._initial_signs
            return
        k = self._native
        if k is not None:
            total = self._initial_times.size + active.size
            times = np.empty(total)
            signs = np.empty((total, self.problem.n_constraints), dtype=np.int8)
            count = k.seed(
                active,
                np.ascontiguousarray(solution.active_signs, dtype=np.int8),
                self.period_s,
                self._initial_times,
                times,
                signs,
            )
            if count == self._initial_times.size:
                self._seed, self._seed_signs = self._initial_times, self._initial_signs
            else:
                self._seed, self._seed_signs = times[:count], signs[:count]
            return
        shifted = active - self.period_s
        keep = shifted > 0.0
        if keep.any():
            # Drop a shifted instant that lands on an initial one: duplicate QP rows.
            gap = np.abs(shifted[:, None] - self._initial_times[None, :]).min(axis=1)
            keep &= gap > 1e-9
        if not keep.any():
            self._seed, self._seed_signs = self._initial_times, self._initial_signs
            return
        self._seed = np.concatenate([self._initial_times, shifted[keep]])
        self._seed_signs = np.concatenate([self._initial_signs, solution.active_signs[keep]])

    def _fallback(
        self,
        reason: Status,
        start_ns: int,
        req: FloatArray,
        eff: FloatArray | None,
        solution: Solution | None = None,
    ) -> tuple[FloatArray, Solution]:
        """No new certified plan this tick: the previous certified plan, shifted by the tick."""
        self.fallbacks += 1
        elapsed_ns = time.perf_counter_ns() - start_ns
        last = self._last
        if last is None:
            if solution is not None and solution.ok:
                # Nothing certified yet to fall back on: this tick's plan is the best there is.
                self._seed = solution.sample_times
                self._seed_signs = np.zeros(
                    (solution.sample_times.size, self.problem.n_constraints), dtype=np.int8
                )
                u = self._first_input(solution.coefficients)
                if np.isfinite(u).all():
                    return u, dataclasses.replace(
                        solution, requested_reference=req, effective_reference=eff
                    )
            if not self._no_plan:  # once per run of such ticks
                logger.warning("no solution (%s) and no previous one: applying trim", reason.value)
            self._no_plan = True
            m, s = self.problem.n_inputs, self.problem.basis.size
            coefficients = np.zeros((self.problem.n_states + m) * s)
            fallback = Solution(
                status=Status.NO_PLAN,
                certified=False,
                converged=False,
                cost=float("nan"),
                iterations=0,
                sample_times=self._seed,
                active_times=self._seed[:0],
                active_signs=np.zeros((0, self.problem.n_constraints), dtype=np.int8),
                coefficients=coefficients,
                cost_history=(),
                solve_time_s=elapsed_ns * 1e-9,
                certificate=None,
                basis=self.problem.basis,
                n_states=self.problem.n_states,
                fallback_from=reason,
                fraction=0.0,
                requested_reference=req,
                effective_reference=eff,
            )
            return self.trim_input.copy(), fallback
        shifted = self._shifted(last)
        # This tick solved nothing usable: no certificate, cost or iterations of its own. The
        # shifted tail of a certified prediction stays within the bounds for all t, and it
        # belongs to the effective reference it was solved for, which therefore stays.
        fallback = dataclasses.replace(
            last,
            status=Status.FALLBACK,
            certified=False,
            converged=False,
            cost=float("nan"),
            iterations=0,
            cost_history=(),
            certificate=None,
            coefficients=shifted,
            solve_time_s=elapsed_ns * 1e-9,
            fallback_from=reason,
            fraction=0.0,
            requested_reference=req,
            effective_reference=self._effective,
            shifted_cost=self._shifted_cost(shifted),
        )
        # The next fallback continues the prediction from here; its active instants shift on.
        moved = last.active_times - self.period_s
        keep = moved > 0.0
        self._last = dataclasses.replace(
            last,
            coefficients=shifted,
            active_times=moved[keep],
            active_signs=last.active_signs[keep],
        )
        self._accept_instants(self._last)
        u = self._first_input(fallback.coefficients)
        logger.debug("tick %d: %s, applying the shifted prediction", self.ticks, reason.value)
        return u, fallback
