"""Summary figures of one flight, from its logs (definitions in docs/flights.md).

Two sources, two clocks:

* the SITL's ``truth.csv`` (sim time, one row per 10 ms) gives what the vehicle really did:
  position errors, recovery, the applied inputs (the actuator commands the vehicle received)
  against their bounds. Only rows in OFFBOARD
  with a scenario time (OFFBOARD engaged) count: before that PX4's own hold controller flies.
  With the DroneCAN output (``FlightLog.output == "can"``) the PX4 never enters OFFBOARD: every
  row with a scenario time (from CAN engagement on) counts, the CAN nodes drive the actuators.
* the daemon's tick log gives what the control loop did: ticks, missed deadlines,
  certificates, solve time, latency, jitter. Only ticks of the flown scenario count: ticks
  whose state's sim time (through the .tlog, :func:`ihmpc.flightlog.tick_sim_times`) lies in
  the OFFBOARD part of the truth log; without a .tlog or truth log, the ticks from the first
  to the last ACTIVE one.

Length: one definition per figure of the summary (docs/flights.md), each with its docstring.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .flightlog import FlightLog, Truth

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "REACH_THRESHOLD_M",
    "RECOVERY_THRESHOLD_M",
    "SETTLE_S",
    "Bounds",
    "Percentiles",
    "SetpointReach",
    "Summary",
    "format_summary",
    "summarize",
]

SETTLE_S = 2.0
"""Time after OFFBOARD engagement, after each set-point change and after the end of each
disturbance that is not part of the settled hover, s."""
RECOVERY_THRESHOLD_M = 0.05
"""Position error below which the vehicle counts as recovered, m."""
REACH_THRESHOLD_M = 0.05
"""Distance to a set-point within which (and staying within until the next one) the vehicle
has reached it, m."""
ACTIVE_MODE = 2  # daemon.supervisor.Mode.ACTIVE

_POSITION = ("x_ned_m", "y_ned_m", "z_ned_m")
_SETPOINT = ("sp_x_ned_m", "sp_y_ned_m", "sp_z_ned_m")
_THRUST = tuple(f"T{i}{axis}_n" for i in (1, 2, 3) for axis in ("x", "y", "z"))
_ACTUATORS = (
    "fan1_n",
    "fan2_n",
    "fan3_n",
    *tuple(f"flap{i}{ab}_rad" for i in (1, 2, 3) for ab in "ab"),
)
_COMMANDS = tuple(n.replace("_n", "_cmd_n").replace("_rad", "_cmd_rad") for n in _ACTUATORS)
_FORCE = ("force_x_ned_n", "force_y_ned_n", "force_z_ned_n")


@dataclass(frozen=True)
class Percentiles:
    """p50, p99 and max of a sample, in the unit of its name (NaN for an empty sample)."""

    p50: float
    p99: float
    max: float
    count: int = 0

    @classmethod
    def of(cls, values: npt.ArrayLike, scale: float = 1.0) -> Percentiles:
        """Of the finite values of ``values`` times ``scale``."""
        v = np.asarray(values, dtype=np.float64) * scale
        v = v[np.isfinite(v)]
        if v.size == 0:
            return cls(math.nan, math.nan, math.nan, 0)
        p50, p99 = np.percentile(v, [50.0, 99.0])
        return cls(float(p50), float(p99), float(v.max()), int(v.size))

    def to_json(self) -> dict[str, float | None]:
        """``{"p50", "p99", "max"}``, None for NaN."""
        return {k: _json_float(getattr(self, k)) for k in ("p50", "p99", "max")}


def _json_float(v: float) -> float | None:
    return None if not math.isfinite(v) else float(v)


@dataclass(frozen=True)
class SetpointReach:
    """One set-point event of the flight and how long the vehicle took to reach it.

    Attributes
    ----------
    t_s : float
        Scenario time from which the set-point is in force, s (0 for the start set-point; else
        the first truth row that shows it, so to the log's 10 ms).
    position_ned_m : tuple of 3 float
        The set-point, NED, m.
    yaw_rad : float
        Its yaw, rad (a change of yaw alone is an event too; reaching it counts position only).
    time_to_reach_s : float or None
        From ``t_s`` until the vehicle comes within :data:`REACH_THRESHOLD_M` of the set-point
        and stays within it until the next set-point event (or the end), s; None if it never
        does.
    """

    t_s: float
    position_ned_m: tuple[float, float, float]
    yaw_rad: float
    time_to_reach_s: float | None

    def to_json(self) -> dict[str, Any]:
        """``{"t_s", "position_ned_m", "yaw_rad", "time_to_reach_s"}``."""
        return {
            "t_s": self.t_s,
            "position_ned_m": list(self.position_ned_m),
            "yaw_rad": self.yaw_rad,
            "time_to_reach_s": self.time_to_reach_s,
        }


@dataclass(frozen=True)
class Bounds:
    """Limits of the realized inputs, and the vehicle's truth.csv names for them.

    Attributes
    ----------
    thrust_lower_n, thrust_upper_n : ndarray (n_u,)
        Absolute bounds of the model's input (the Flying Platform's 9 thrust vectors
        ``(T_11 … T_33)``, a multirotor's rotor thrusts), N: the controller's input bounds
        (``input_constraints()``, deviation bounds) plus the trim.
    actuator_lower, actuator_upper : ndarray (A,)
        Physical actuator limits in truth.csv's order (motors, then servos).
    actuators_to_thrust : callable, optional
        ``commands (K, A) -> u (K, n_u)``: the vehicle's map from actuators to its input, to
        turn the actuator commands the SITL received back into the model's input.
    input_names, actuator_names, command_names : tuple of str
        truth.csv's columns of the input, the actuators and their commands.
    """

    thrust_lower_n: FloatArray
    thrust_upper_n: FloatArray
    actuator_lower: FloatArray
    actuator_upper: FloatArray
    actuators_to_thrust: Any = None
    input_names: tuple[str, ...] = _THRUST
    actuator_names: tuple[str, ...] = _ACTUATORS
    command_names: tuple[str, ...] = _COMMANDS

    @classmethod
    def from_config(cls, config: str | Path | None = None) -> Bounds:
        """From a vehicle TOML (default: the project's)."""
        from configs.vehicle import build_model, load_vehicle_params
        from sitl.config import ActuatorConfig, SitlConfig
        from sitl.vehicle import sim_vehicle

        model = build_model(load_vehicle_params(config))
        C, lower, upper = model.input_constraints()
        n, m = model.n_states, model.n_inputs
        # The box on the inputs: the rows that hold no state (a multirotor adds tilt rows).
        box = ~np.any(C[:, :n], axis=1)
        if not np.array_equal(C[box][:, n:], np.eye(m)):
            raise ValueError("input_constraints() has no box on the inputs")
        trim = model.trim_input()
        try:
            from configs.files import sitl_config_path

            actuators = SitlConfig.from_toml(sitl_config_path()).actuators
        except (OSError, ValueError):
            actuators = ActuatorConfig()
        vehicle = sim_vehicle(model, actuators)

        def to_input(commands: FloatArray) -> FloatArray:
            return np.array([vehicle.to_input(row) for row in commands]).reshape(-1, m)

        return cls(
            trim + lower[box],
            trim + upper[box],
            vehicle.lower,
            vehicle.upper,
            to_input,
            vehicle.input_names,
            vehicle.names,
            tuple(n.replace("_n", "_cmd_n").replace("_rad", "_cmd_rad") for n in vehicle.names),
        )


def _violation(values: FloatArray, lower: FloatArray, upper: FloatArray) -> float:
    """Largest amount by which a row of ``values`` leaves [lower, upper]; 0 if never."""
    v = values[np.isfinite(values).all(axis=1)]
    if v.size == 0:
        return 0.0
    return float(max(0.0, (v - upper).max(), (lower - v).max()))


@dataclass(frozen=True)
class Summary:
    """The figures ``ihmpc fly`` prints and ``--json`` writes (docs/flights.md defines them).

    Lengths are m, inputs N, times s unless the name says ms. NaN (None in JSON) where the
    logs do not hold what a figure needs.
    """

    scenario: str
    ticks: int
    missed_ticks: int
    rms_position_error_m: float
    max_position_error_m: float
    recovery_time_s: float | None
    input_bound_violation: float
    certified_fraction: float
    solve_ms: Percentiles
    latency_ms: Percentiles
    jitter_ms: Percentiles
    # Beyond the issue's keys.
    lockstep: bool | None = None
    offboard_s: float = math.nan
    settled_s: float = math.nan
    recovery_from_s: float = math.nan
    actuator_bound_violation: float = math.nan
    commanded_bound_violation: float = math.nan
    plant_thrust_excess_n: float = math.nan
    compute_ms: Percentiles = field(default_factory=lambda: Percentiles.of([]))
    statuses: dict[str, int] = field(default_factory=dict)
    clock: str = ""
    output: str = "mavlink"
    final_position_error_m: float = math.nan
    setpoints: tuple[SetpointReach, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The JSON object (the issue's keys first)."""

        def num(v: float | None) -> float | None:
            return None if v is None else _json_float(v)

        return {
            "scenario": self.scenario,
            "ticks": self.ticks,
            "missed_ticks": self.missed_ticks,
            "rms_position_error_m": num(self.rms_position_error_m),
            "max_position_error_m": num(self.max_position_error_m),
            "recovery_time_s": num(self.recovery_time_s),
            "input_bound_violation": num(self.input_bound_violation),
            "certified_fraction": num(self.certified_fraction),
            "solve_ms": self.solve_ms.to_json(),
            "latency_ms": self.latency_ms.to_json(),
            "jitter_ms": self.jitter_ms.to_json(),
            "lockstep": self.lockstep,
            "offboard_s": num(self.offboard_s),
            "settled_s": num(self.settled_s),
            "recovery_from_s": num(self.recovery_from_s),
            "actuator_bound_violation": num(self.actuator_bound_violation),
            "commanded_bound_violation": num(self.commanded_bound_violation),
            "plant_thrust_excess_n": num(self.plant_thrust_excess_n),
            "compute_ms": self.compute_ms.to_json(),
            "statuses": dict(self.statuses),
            "clock": self.clock,
            "output": self.output,
            "final_position_error_m": num(self.final_position_error_m),
            "setpoints": [sp.to_json() for sp in self.setpoints],
        }


# ------------------------------------------------------------------------------ truth side
@dataclass(frozen=True)
class _TruthFigures:
    rms_m: float
    max_m: float
    recovery_s: float | None
    recovery_from_s: float
    input_violation_n: float
    plant_thrust_excess_n: float
    actuator_violation: float
    offboard_s: float
    settled_s: float


def _changes(values: FloatArray) -> npt.NDArray[np.bool_]:
    """Rows whose value differs from the previous row's (the first row: False)."""
    out = np.zeros(len(values), dtype=bool)
    if len(values) > 1:
        out[1:] = np.any(values[1:] != values[:-1], axis=1)
    return out


def _truth_figures(
    truth: Truth, bounds: Bounds, events_rate_impulse_s: list[float], *, can: bool = False
) -> Any:
    st = truth["scenario_t_s"]
    flown = np.isfinite(st) & (st >= 0.0)
    if not can:  # with CAN the nodes hold the actuators from engagement to the end
        flown &= truth.mode == "OFFBOARD"
    if not flown.any():
        return None
    t = st[flown]
    err = np.linalg.norm(truth.stack(_POSITION)[flown] - truth.stack(_SETPOINT)[flown], axis=1)
    sp = truth.stack((*_SETPOINT, "sp_yaw_rad"))[flown]
    force = truth.stack(_FORCE)[flown]
    dropout = truth["dropout"][flown] > 0.5
    disturbed = np.any(force != 0.0, axis=1) | dropout
    # Events, scenario time, s: (start, end) of what perturbs the hover.
    spans: list[tuple[float, float]] = [(float(x), float(x)) for x in t[_changes(sp)]]
    spans += [(x, x) for x in events_rate_impulse_s if t[0] <= x <= t[-1]]
    edges = np.diff(np.concatenate(([0], disturbed.astype(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    for i0, i1 in zip(starts, ends, strict=True):
        spans.append((float(t[i0]), float(t[i1 - 1])))
    settled = (t >= SETTLE_S) & ~disturbed
    for a, b in spans:
        settled &= ~((t >= a) & (t < b + SETTLE_S))
    # Recovery from the last event's start (engagement, t = 0, if there is none).
    last = max((a for a, _ in spans), default=0.0)
    after = t >= last
    above = np.flatnonzero(after & (err >= RECOVERY_THRESHOLD_M))
    if not after.any() or (above.size and above[-1] == len(t) - 1):
        recovery: float | None = None  # still (or never seen) below the threshold at the end
    elif above.size == 0:
        recovery = 0.0
    else:
        recovery = float(t[above[-1] + 1] - last)
    thrust = truth.stack(bounds.input_names)[flown]
    acts = truth.stack(bounds.actuator_names)[flown]
    # The input the vehicle was commanded, as the SITL received it, in the model's input.
    commands = truth.stack(bounds.command_names)[flown]
    if bounds.actuators_to_thrust is not None and len(commands):
        commanded = np.asarray(bounds.actuators_to_thrust(commands))
        input_violation = _violation(commanded, bounds.thrust_lower_n, bounds.thrust_upper_n)
    else:
        input_violation = math.nan
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    return _TruthFigures(
        rms_m=float(np.sqrt(np.mean(err[settled] ** 2))) if settled.any() else math.nan,
        max_m=float(err[settled].max()) if settled.any() else math.nan,
        recovery_s=recovery,
        recovery_from_s=last,
        input_violation_n=input_violation,
        plant_thrust_excess_n=_violation(thrust, bounds.thrust_lower_n, bounds.thrust_upper_n),
        actuator_violation=_violation(acts, bounds.actuator_lower, bounds.actuator_upper),
        offboard_s=float(len(t)) * period,
        settled_s=float(settled.sum()) * period,
    )


def _setpoint_figures(truth: Truth) -> tuple[float, tuple[SetpointReach, ...]]:
    """``final_position_error_m`` and the set-point events, over every truth row with a
    scenario time (engagement to the end of the run, whatever the PX4 mode)."""
    st = truth["scenario_t_s"]
    rows = np.isfinite(st) & (st >= 0.0)
    if not rows.any():
        return math.nan, ()
    t = st[rows]
    sp = truth.stack((*_SETPOINT, "sp_yaw_rad"))[rows]
    err = np.linalg.norm(truth.stack(_POSITION)[rows] - sp[:, :3], axis=1)
    starts = [0, *np.flatnonzero(_changes(sp)).tolist()]
    ends = [*starts[1:], len(t)]
    events = []
    for i0, i1 in zip(starts, ends, strict=True):
        t_event = 0.0 if i0 == 0 else round(float(t[i0]), 6)  # rounding: float noise only
        above = np.flatnonzero(err[i0:i1] >= REACH_THRESHOLD_M)
        reach: float | None
        if above.size == 0:
            reach = 0.0
        elif i0 + above[-1] == i1 - 1:
            reach = None  # still (or again) outside at the next event or at the end
        else:
            reach = round(float(t[i0 + above[-1] + 1]) - t_event, 6)
        x, y, z, yaw = (float(v) for v in sp[i0])
        events.append(SetpointReach(t_event, (x, y, z), yaw, reach))
    return float(err[-1]), tuple(events)


# ------------------------------------------------------------------------------ tick side
def flight_ticks(flight: FlightLog) -> npt.NDArray[np.bool_]:
    """Mask of the tick-log records that belong to the flown scenario (module docstring)."""
    assert flight.ticks is not None
    r = flight.ticks.records
    st = flight.tick_scenario_s
    if st is not None and flight.truth is not None and np.isfinite(st).any():
        tst = flight.truth["scenario_t_s"]
        end = float(np.nanmax(tst)) if np.isfinite(tst).any() else math.inf
        mask: npt.NDArray[np.bool_] = np.isfinite(st) & (st >= 0.0) & (st <= end + 1e-6)
        return mask
    active = np.flatnonzero(r["mode"] == ACTIVE_MODE)
    mask = np.zeros(len(r), dtype=bool)
    if active.size:
        mask[active[0] : active[-1] + 1] = True
    return mask


def summarize(flight: FlightLog, *, bounds: Bounds | None = None) -> Summary:
    """The :class:`Summary` of a flight.

    Parameters
    ----------
    flight : FlightLog
        The logs (:func:`ihmpc.flightlog.load_flight`).
    bounds : Bounds, optional
        Input limits (default: from the flight's ``ihmpcd.toml``, else the project config).
    """
    if bounds is None:
        cfg = flight.folder / "ihmpcd.toml"
        bounds = Bounds.from_config(cfg if cfg.exists() else None)
    impulses = [
        e.scenario_t_s
        for e in flight.events
        if e.event == "rate_impulse" and math.isfinite(e.scenario_t_s)
    ]
    tf = (
        _truth_figures(flight.truth, bounds, impulses, can=flight.output == "can")
        if flight.truth is not None
        else None
    )
    final_error, setpoints = (
        _setpoint_figures(flight.truth) if flight.truth is not None else (math.nan, ())
    )
    ticks = missed = 0
    certified = math.nan
    solve = latency = jitter = compute = Percentiles.of([])
    commanded = math.nan
    statuses: dict[str, int] = {}
    lockstep: bool | None = None
    if flight.ticks is not None and len(flight.ticks.records):
        header = flight.ticks.header
        lockstep = bool(header.get("lockstep")) if "lockstep" in header else None
        r = flight.ticks.records[flight_ticks(flight)]
        ticks = len(r)
        missed = int(r["missed"].sum())
        certified = float(np.mean(r["certified"] == 1)) if ticks else math.nan
        solve = Percentiles.of(r["solve_time_s"], 1e3)
        latency = Percentiles.of(r["latency_s"], 1e3)
        jitter = Percentiles.of(r["lateness_s"], 1e3)
        compute = Percentiles.of(np.where(r["sent"] == 1, r["compute_s"], np.nan), 1e3)
        sent = r["sent"] == 1
        n_u = len(bounds.thrust_lower_n)  # a multirotor's inputs fill the first of u's 9
        commanded = _violation(r["u"][sent][:, :n_u], bounds.thrust_lower_n, bounds.thrust_upper_n)
        from daemon.ticklog import STATUS_CODES

        known = header.get("status_names") or {v: k for k, v in STATUS_CODES.items()}
        names = {int(k): str(v) for k, v in known.items()}
        codes, counts = np.unique(r["status"], return_counts=True)
        statuses = {
            names.get(int(c), "none" if c == 255 else str(int(c))): int(n)
            for c, n in zip(codes, counts, strict=True)
        }
    return Summary(
        scenario=flight.scenario,
        ticks=ticks,
        missed_ticks=missed,
        rms_position_error_m=tf.rms_m if tf else math.nan,
        max_position_error_m=tf.max_m if tf else math.nan,
        recovery_time_s=tf.recovery_s if tf else None,
        input_bound_violation=tf.input_violation_n if tf else math.nan,
        certified_fraction=certified,
        solve_ms=solve,
        latency_ms=latency,
        jitter_ms=jitter,
        lockstep=lockstep,
        offboard_s=tf.offboard_s if tf else math.nan,
        settled_s=tf.settled_s if tf else math.nan,
        recovery_from_s=tf.recovery_from_s if tf else math.nan,
        actuator_bound_violation=tf.actuator_violation if tf else math.nan,
        commanded_bound_violation=commanded,
        plant_thrust_excess_n=tf.plant_thrust_excess_n if tf else math.nan,
        compute_ms=compute,
        statuses=statuses,
        clock=_clock(flight, lockstep),
        output=flight.output,
        final_position_error_m=final_error,
        setpoints=setpoints,
    )


def _clock(flight: FlightLog, tick_on_state: bool | None) -> str:
    """ "lockstep", "real time" or "real time, daemon ticks on state" (from flight.json)."""
    sitl_lockstep = flight.meta.get("lockstep")
    if sitl_lockstep is None:
        return ""
    if sitl_lockstep:
        return "lockstep"
    return "real time, daemon ticks on state" if tick_on_state else "real time"


def format_summary(s: Summary) -> str:
    """The summary as a small text table."""

    def f(v: float | None, spec: str = ".4f", unit: str = "") -> str:
        if v is None or not math.isfinite(v):
            return "—"
        return f"{v:{spec}}{unit}"

    def pct(p: Percentiles) -> str:
        return f"{f(p.p50, '.3f')} / {f(p.p99, '.3f')} / {f(p.max, '.3f')}"

    clock = s.clock or {True: "lockstep", False: "real time", None: "?"}[s.lockstep]
    rows = [
        (
            "scenario",
            f"{s.scenario} ({clock}, {f(s.offboard_s, '.2f', ' s')}"
            + (" on CAN)" if s.output == "can" else " in OFFBOARD)"),
        ),
        ("ticks", f"{s.ticks} (missed {s.missed_ticks})"),
        ("rms position error", f"{f(s.rms_position_error_m)} m over {f(s.settled_s, '.2f')} s"),
        ("max position error", f"{f(s.max_position_error_m)} m (settled part)"),
        (
            "recovery time",
            f"{f(s.recovery_time_s, '.2f', ' s')} from t = {f(s.recovery_from_s, '.2f')} s"
            f" to < {RECOVERY_THRESHOLD_M} m",
        ),
        (
            "input bound violation",
            f"{f(s.input_bound_violation, '.3g')} N applied"
            f" (daemon's log {f(s.commanded_bound_violation, '.3g')} N,"
            f" actuators {f(s.actuator_bound_violation, '.3g')};"
            f" plant thrust excess {f(s.plant_thrust_excess_n, '.3g')} N)",
        ),
        ("certified fraction", f(s.certified_fraction, ".4f")),
        ("solve ms p50/p99/max", pct(s.solve_ms)),
        ("compute ms p50/p99/max", pct(s.compute_ms)),
        ("latency ms p50/p99/max", pct(s.latency_ms)),
        ("jitter ms p50/p99/max", pct(s.jitter_ms)),
        ("statuses", ", ".join(f"{k} {v}" for k, v in s.statuses.items()) or "—"),
        (
            "final position error",
            f"{f(s.final_position_error_m)} m"
            + (f" to {_point(s.setpoints[-1].position_ned_m)} m" if s.setpoints else ""),
        ),
    ]
    for i, sp in enumerate(s.setpoints):
        until = "the end" if i == len(s.setpoints) - 1 else "the next"
        reached = (
            f"reached in {sp.time_to_reach_s:.2f} s"
            if sp.time_to_reach_s is not None
            else f"not reached (< {REACH_THRESHOLD_M} m and staying there until {until})"
        )
        rows.append(
            (f"set-point {i}", f"t = {sp.t_s:.2f} s {_point(sp.position_ned_m)} m: {reached}")
        )
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def _point(p: tuple[float, float, float]) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"
