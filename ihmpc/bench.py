"""``ihmpc bench mpc``: the controller in a nominal linear simulation of a vehicle.

The vehicle is the one a configuration file describes (``[vehicle] kind``, :mod:`configs.vehicle`:
the Flying Platform by default, or any multirotor); the scenarios are the same for every vehicle.
Three scenarios: as the paper's Section V-C, ``hover`` (small noisy deviations about hover) and
``setpoint_shift`` (a 1 m horizontal set-point shift held for 0.3 s, then back, as in Fig. 4);
and ``goto`` (issue 9): steps from hover to each corner of the daemon's accepted set-point box
(the file's ``[reference]`` box about its set-point), then a quick succession of set-points,
which only the reference governor makes feasible.
The plant is the controller's own linear model discretised exactly with the input held over
each tick (zero-order hold), so the figures measure the solver, not model mismatch.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from mpc import Controller, ControllerConfig, Status
from mpc.models.flying_platform import FlyingPlatform

FloatArray = NDArray[np.float64]

__all__ = ["ScenarioResult", "bench_vehicle", "qp_backend_times", "run_mpc_bench"]


@dataclass(frozen=True)
class ScenarioResult:
    """Per-tick figures of one benchmark scenario."""

    name: str
    solve_ms: FloatArray
    iterations: NDArray[np.int64]
    certified: NDArray[np.bool_]
    statuses: dict[str, int]
    max_position_error_m: float
    max_bound_violation: float
    planless: int = 0
    """Ticks with neither a new certified plan nor a shifted certified one (status no_plan or
    an uncertified plan applied)."""
    cost_rises: int = 0
    """Ticks whose certified cost exceeds the shifted previous plan's (same reference)."""
    cost_comparisons: int = 0
    """Ticks where that comparison applies: certified, effective reference unchanged."""
    max_cost_rise: float = 0.0
    """Largest relative rise ``J / J_shifted − 1`` over those ticks."""
    reach_s: tuple[float | None, ...] = ()
    """Per set-point event: time to within 5 cm of it and staying, s (None: never)."""

    def summary(self) -> dict[str, object]:
        """The JSON form: ticks, solve_ms p50/p99/max, iterations mean/max, certified fraction."""
        out: dict[str, object] = {
            "ticks": int(self.solve_ms.size),
            "solve_ms": {
                "p50": float(np.percentile(self.solve_ms, 50)),
                "p99": float(np.percentile(self.solve_ms, 99)),
                "max": float(self.solve_ms.max()),
            },
            "iterations": {
                "mean": float(self.iterations.mean()),
                "max": int(self.iterations.max()),
            },
            "certified_fraction": float(self.certified.mean()),
        }
        if self.name == "goto":
            out.update(
                planless_ticks=self.planless,
                fallback_ticks=self.statuses.get("fallback", 0),
                max_bound_violation=self.max_bound_violation,
                cost_rises=self.cost_rises,
                cost_comparisons=self.cost_comparisons,
                max_cost_rise=self.max_cost_rise,
                reach_s=list(self.reach_s),
            )
        return out


def _discretise(A: FloatArray, B: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    phi = expm(block * dt)
    return phi[:n, :n], phi[:n, n:]


def _fly(
    controller: Controller,
    name: str,
    ticks: int,
    reference_at: list[tuple[int, FloatArray]],
    noise_std: FloatArray,
    seed: int,
) -> ScenarioResult:
    problem = controller.problem
    Ad, Bd = _discretise(problem.A, problem.B, controller.period_s)
    rng = np.random.default_rng(seed)
    n = problem.n_states
    x = np.zeros(n)
    reference = np.zeros(n)
    changes = dict(reference_at)
    trim = controller.trim_input
    lower, upper = problem.lower, problem.upper
    C = problem.C
    solve_ms = np.empty(ticks)
    iterations = np.empty(ticks, dtype=np.int64)
    certified = np.empty(ticks, dtype=bool)
    statuses: dict[str, int] = {}
    worst_error = 0.0
    worst_violation = 0.0
    planless = rises = comparisons = 0
    max_rise = 0.0
    events = sorted(changes)
    reach: list[float | None] = [None] * len(events)
    event = -1
    previous_effective: FloatArray | None = None
    for k in range(ticks):
        if k in changes:
            reference = changes[k]
            event = events.index(k)
        start = time.perf_counter_ns()
        u, solution = controller.step(x, reference)
        solve_ms[k] = (time.perf_counter_ns() - start) * 1e-6
        iterations[k] = solution.iterations
        certified[k] = solution.certified
        statuses[solution.status.value] = statuses.get(solution.status.value, 0) + 1
        status = solution.status
        if not solution.certified and status is not Status.FALLBACK:
            planless += 1
        effective = solution.effective_reference
        if (
            solution.certified
            and previous_effective is not None
            and effective is not None
            and np.array_equal(effective, previous_effective)
            and np.isfinite(solution.shifted_cost)
        ):
            comparisons += 1
            rises += solution.cost > solution.shifted_cost * (1 + 1e-9) + 1e-12
            if solution.shifted_cost > 1e-9:
                max_rise = max(max_rise, solution.cost / solution.shifted_cost - 1.0)
        previous_effective = effective
        u_dev = u - trim
        rows = C @ np.concatenate([x - reference, u_dev])
        worst_violation = max(
            worst_violation, float(np.max(rows - upper)), float(np.max(lower - rows))
        )
        x = Ad @ x + Bd @ u_dev + rng.normal(size=n) * noise_std
        error = float(np.linalg.norm((x - reference)[:3]))
        worst_error = max(worst_error, error)
        if event >= 0:
            if error >= 0.05:
                reach[event] = None
            elif reach[event] is None:
                reach[event] = (k + 1 - events[event]) * controller.period_s
    return ScenarioResult(
        name,
        solve_ms,
        iterations,
        certified,
        statuses,
        worst_error,
        max(0.0, worst_violation),
        planless=planless,
        cost_rises=rises,
        cost_comparisons=comparisons,
        max_cost_rise=max_rise,
        reach_s=tuple(reach),
    )


def _warm_up(controller: Controller) -> None:
    """Run every code path once (hull fast path, QP, certificate) before timing, then forget."""
    offset = np.zeros(controller.problem.n_states)
    offset[0] = 1.0
    for x in (np.zeros_like(offset), offset, 0.5 * offset, np.zeros_like(offset)):
        for _ in range(5):
            controller.step(x)
    controller.reset()


def bench_vehicle(
    vehicle: str | os.PathLike[str] | None,
) -> tuple[Any, tuple[FloatArray, FloatArray]]:
    """The model and the ``goto`` box of a vehicle file.

    Parameters
    ----------
    vehicle
        A configuration file (its ``[vehicle]``, :func:`configs.vehicle.load_model`, and its
        ``[reference]`` set-point box); ``None``: the default ``FlyingPlatform()`` and
        :data:`BOX_MIN_M`, :data:`BOX_MAX_M` (the shipped file's box).

    Returns
    -------
    model
        A ``FlyingPlatform`` or ``Multirotor``.
    box
        ``(lower (3,), upper (3,))``: the accepted set-points as deviations from the hover
        set-point, m, NED.

    Raises
    ------
    configs.schema.ConfigError
        The file's ``[vehicle]`` or ``[reference]`` is invalid (``file: table.key: what``).
    """
    if vehicle is None:
        return FlyingPlatform(), (BOX_MIN_M.copy(), BOX_MAX_M.copy())
    from configs import files, schema
    from configs.vehicle import build_model, parse_vehicle_params
    from daemon.config import ReferenceConfig

    where = os.fspath(vehicle)
    document = files.read_toml(where)
    model = build_model(parse_vehicle_params(document, source=where))
    raw = document.get("reference", {})
    if not isinstance(raw, Mapping):
        raise schema.ConfigError(f"{where}: reference: expected a table, got {raw!r}")
    reference = schema.from_table(ReferenceConfig, raw, source=where, table_name="reference")
    centre = np.asarray(reference.position_ned_m, dtype=np.float64)
    lower = np.asarray(reference.box_min_ned_m, dtype=np.float64) - centre
    upper = np.asarray(reference.box_max_ned_m, dtype=np.float64) - centre
    return model, (lower, upper)


def run_mpc_bench(
    *,
    config: ControllerConfig | None = None,
    vehicle: str | os.PathLike[str] | None = None,
    hover_ticks: int = 2000,
    shift_ticks: int = 300,
    repeats: int = 5,
    seed: int = 1,
    goto_hold_ticks: int = 2000,
) -> tuple[str, dict[str, ScenarioResult]]:
    """Run the three scenarios; returns the backend name and the results by scenario.

    ``vehicle`` is the configuration file whose ``[vehicle]`` is flown and whose ``[reference]``
    box ``goto`` visits (:func:`bench_vehicle`); ``None``: the default Flying Platform.
    ``config`` is the ``[controller]`` (default: Table I's). ``setpoint_shift`` is flown
    ``repeats`` times (a fresh controller each time) and the ticks pooled, so that its p99
    rests on enough constrained ticks.
    """
    model, box = bench_vehicle(vehicle)
    cfg = config or ControllerConfig()
    # Per-tick process noise of the hover scenario: millimetres, milliradians (motion capture
    # grade); enough to keep the constraints inactive, as hover in the paper.
    noise = np.array([1e-4] * 3 + [1e-3] * 3 + [2e-4] * 3 + [2e-3] * 3)
    hover_ctrl = Controller.for_model(model, cfg)
    _warm_up(hover_ctrl)
    hover = _fly(hover_ctrl, "hover", hover_ticks, [], noise, seed)
    n = model.n_states
    shifted = np.zeros(n)
    shifted[0] = 1.0  # 1 m north
    pooled: list[ScenarioResult] = []
    for r in range(repeats):
        ctrl = Controller.for_model(model, cfg)
        _warm_up(ctrl)
        events = [(50, shifted), (80, np.zeros(n))]  # shift at 0.5 s, back after 0.3 s
        pooled.append(_fly(ctrl, "setpoint_shift", shift_ticks, events, noise * 0.1, seed + r))
    statuses: dict[str, int] = {}
    for p in pooled:
        for key, value in p.statuses.items():
            statuses[key] = statuses.get(key, 0) + value
    shift = ScenarioResult(
        "setpoint_shift",
        np.concatenate([p.solve_ms for p in pooled]),
        np.concatenate([p.iterations for p in pooled]),
        np.concatenate([p.certified for p in pooled]),
        statuses,
        max(p.max_position_error_m for p in pooled),
        max(p.max_bound_violation for p in pooled),
    )
    # goto without process noise: its cost comparison is then the nominal Lyapunov test (the
    # plant holds u(0) over the tick where the plan has ũ(t): the only mismatch left).
    goto = _goto(model, cfg, noise * 0.0, seed, goto_hold_ticks, box)
    return cfg.backend, {"hover": hover, "setpoint_shift": shift, "goto": goto}


#: The daemon's default set-point box (configs/flying_platform.toml [reference]) about the
#: hover point (0, 0, −1.5) m NED: deviations the daemon accepts.
BOX_MIN_M = np.array([-5.0, -5.0, -3.5])
BOX_MAX_M = np.array([5.0, 5.0, 1.5])


def goto_events(
    hold_ticks: int, seed: int, box: tuple[FloatArray, FloatArray] | None = None
) -> list[tuple[int, FloatArray]]:
    """Set-point events of ``goto``: each of the box's 8 corners from hover (then back to
    hover), each held ``hold_ticks``; then six random box points 0.5 s apart, held at the end.

    ``box`` is ``(lower, upper)``, m, deviations from hover (default :data:`BOX_MIN_M`,
    :data:`BOX_MAX_M`)."""
    box_min, box_max = (BOX_MIN_M, BOX_MAX_M) if box is None else box
    rng = np.random.default_rng(seed)
    events: list[tuple[int, FloatArray]] = []
    k = 0
    for corner in range(8):
        r = np.zeros(12)
        r[:3] = np.where([(corner >> i) & 1 for i in range(3)], box_max, box_min)
        events += [(k, r), (k + hold_ticks, np.zeros(12))]
        k += 2 * hold_ticks
    for _ in range(6):
        r = np.zeros(12)
        r[:3] = rng.uniform(box_min, box_max)
        events.append((k, r))
        k += 50
    return events


def _goto(
    model: Any,
    cfg: ControllerConfig,
    noise: FloatArray,
    seed: int,
    hold_ticks: int,
    box: tuple[FloatArray, FloatArray] | None = None,
) -> ScenarioResult:
    events = goto_events(hold_ticks, seed, box)
    ticks = events[-1][0] + hold_ticks
    ctrl = Controller.for_model(model, cfg)
    ctrl.track_shifted_cost = True
    _warm_up(ctrl)
    return _fly(ctrl, "goto", ticks, events, noise, seed)


def qp_backend_times(
    repeats: int = 300, vehicle: str | os.PathLike[str] | None = None
) -> dict[str, dict[str, float]]:
    """Median wall time, µs, of one condensed QP per backend.

    Two QPs (9) on the Gauss–Radau instants (for the default Flying Platform, 5 × 9 = 45
    two-sided rows, 33 unknowns): ``inactive`` from a small deviation (no constraint active)
    and ``active`` from a 1 m position error (saturated inputs). The backends are called
    directly, so the figures are the solver and its Python binding, not Algorithm 1.
    ``vehicle``: a configuration file, as :func:`run_mpc_bench`'s. A backend whose package is
    not installed (piqp is an extra: no armv7 wheel) has no cases.
    """
    from mpc.qp import make_backend

    model, _ = bench_vehicle(vehicle)
    controller = Controller.for_model(model)
    problem = controller.problem
    times = problem.basis.initial_sampling_instants()
    cases = {"inactive": np.full(12, 1e-3), "active": np.eye(12)[0] * 1.0}
    out: dict[str, dict[str, float]] = {}
    for name in ("daqp", "piqp"):
        out[name] = {}
        try:
            backend = make_backend(name, problem.n_free, tolerance=problem.qp_tolerance)
        except ImportError:
            continue
        for case, x in cases.items():
            base = (problem._KF @ x).reshape(problem.n_constraints, problem.basis.size)
            G, lo, hi, _ = problem._sampled_rows(times, base)
            samples = np.empty(repeats)
            for k in range(repeats):
                start = time.perf_counter_ns()
                backend.solve(G, lo, hi)
                samples[k] = (time.perf_counter_ns() - start) * 1e-3
            out[name][case] = float(np.median(samples))
    return out
