"""``ihmpc replay``: a recorded flight fed back through a fresh controller, tick by tick.

The controller is deterministic given its inputs and its warm start, so a log recorded by one
version of ``mpc`` and replayed by another shows, tick by tick, where the two differ. Replay
runs offline and as fast as it goes (no clock, no link).

Every log kind drives the daemon's own :class:`daemon.core.ControlCore` — the same supervisor,
plausibility check, reference governor input, controller and final clamp — with a fresh
controller, so a replay cannot disagree with the daemon's policy; only the inputs differ.

From a tick log (``.ihtl``, the reference source)
    Each record gives the core its tick time, the recorded absolute state and its age, the
    requested reference (a change is applied as the daemon had accepted it) and whether the
    link was up (every mode but WAIT_LINK). The core's input on a tick that carries one is
    compared with the record's ``u`` (thrust vectors after the final clamp); a tick on which
    one side has an input and the other none counts as an infinite deviation.
From a ``.tlog`` (a reconstruction)
    Every SET_ACTUATOR_CONTROL_TARGET pair the daemon sent is one tick; its state is the last
    ODOMETRY (through the daemon's own ``StateEstimator``; its age by the clocks joined
    through the setpoints' ``time_usec``), the set-points are the SET_POSITION_TARGET_LOCAL_NED
    received since the previous tick (validated by the core as the daemon did), the link is up
    while the autopilot's HEARTBEAT is recent. Silent ticks are added on the tick grid where the
    state had gone stale, so that the supervisor sees the silences (HOLD, FAILSAFE); they are
    not compared. Both sides go through the float32 of MAVLink and back, so they are compared
    in N like the tick log.
With ``--against LOG2``
    The replayed inputs are compared with LOG2's recorded ones instead, output tick by output
    tick from the first of each (LOG2's own states are not used).
DroneCAN commands (a log folder with a candump ``ihmpcd-*.log``, or a ``.ihtl`` with one of the
same stem next to it)
    The replayed inputs also go through the daemon's ``ActuatorMap`` and the CAN node's
    conversion (``daemon.can.node.fan_raw_command``, ``flap_position``) and are compared with
    the commands decoded from the candump log (``daemon.can.log.read_commands``; the k-th
    RawCommand + ArrayCommand is the k-th record with ``sent = 1``), tick by tick, in the
    units on the bus: RawCommand counts and float16 radians. The tolerance is
    ``can_tolerance`` quanta (default 1): one count (``max_fan_thrust_n`` / 8191 = 4.9 mN) for
    a fan, one float16 step at the flap limit (2⁻¹³ rad = 1.2·10⁻⁴ rad for 12°) for a flap —
    a replay of the same controller is exact (0), one quantum allows a rounding to fall the
    other way. With ``--against LOG2`` the replayed commands are compared with LOG2's candump
    log, output tick by output tick.

The controller's configuration is ``--config``, else the ``ihmpcd.toml`` next to the log (as
``ihmpc fly`` leaves it), else the project's ``configs/flying_platform.toml``.

Length: the replay, its report and its printed form; the recorded ticks and the CAN
comparison are in :mod:`ihmpc.replay_ticks` and :mod:`ihmpc.replay_can`.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .replay_can import CanComparison, can_log_of, compare_commands, flap_quantum_rad, json_fields
from .replay_ticks import RecordedTicks, ReplayError, default_config, recorded_ticks

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "DEFAULT_CAN_TOLERANCE",
    "DEFAULT_TOLERANCE_N",
    "CanComparison",
    "RecordedTicks",
    "ReplayError",
    "ReplayReport",
    "can_log_of",
    "default_config",
    "flap_quantum_rad",
    "format_report",
    "recorded_ticks",
    "replay",
]

DEFAULT_TOLERANCE_N = 1e-4
"""Default largest deviation of a replayed input, N: 4 ppm of the hover thrust per fan, far
above the float32 rounding of a .tlog (~1e-6 N) and the noise of another BLAS (~1e-12 N), far
below any change of the controller that matters (a weight or bound change moves the inputs by
millinewtons or more)."""

DEFAULT_CAN_TOLERANCE = 1.0
"""Default largest deviation of a replayed CAN command, in quanta: one RawCommand count for a
fan, one float16 step at the flap limit for a flap (:func:`flap_quantum_rad`)."""

INPUT_NAMES = tuple(f"T_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))


@dataclass(frozen=True)
class ReplayReport:
    """The outcome of a replay.

    Attributes
    ----------
    source, against : str
        The replayed log, and the log whose inputs were compared (= source without --against).
    config : str
        The controller configuration used.
    replayed : int
        Ticks fed to the controller (steps and holds).
    compared : int
        Ticks compared.
    tolerance_n : float
        Largest allowed deviation, N.
    max_deviation_n : float
        Largest ``|u_replayed − u_recorded|`` over inputs and ticks, N (0 if nothing compared).
    worst_index : int
        Index of that tick among the log's ticks (records of a tick log), -1 if none.
    worst_t_s : float
        Its time since the log's first tick, s.
    worst_input : str
        Which input (``T_ij``: fan i, axis j).
    worst_replayed_n, worst_recorded_n : float
        The two values there, N.
    exceeded : int
        Ticks beyond the tolerance.
    first_exceeded_index : int
        The first of them (where the two first differ), -1 if none.
    length_difference : int
        Output ticks of ``against`` minus output ticks replayed (0 without --against).
    wall_s : float
        Replay time, s.
    """

    source: str
    against: str
    config: str
    replayed: int
    compared: int
    tolerance_n: float
    max_deviation_n: float
    worst_index: int
    worst_t_s: float
    worst_input: str
    worst_replayed_n: float
    worst_recorded_n: float
    exceeded: int
    first_exceeded_index: int
    length_difference: int
    wall_s: float
    can: CanComparison | None = None

    @property
    def ok(self) -> bool:
        """Something was compared, no deviation exceeds the tolerance, nor a CAN command."""
        inputs_ok = self.compared > 0 and self.max_deviation_n <= self.tolerance_n
        return inputs_ok and (self.can is None or self.can.ok)

    def to_json(self) -> dict[str, Any]:
        """As a JSON object (plus ``ok``; ``can`` null without a candump log)."""
        out = json_fields(self.__dict__)
        out["can"] = None if self.can is None else self.can.to_json()
        out["ok"] = self.ok
        return out


def _output_ticks(
    ticks: RecordedTicks, n_inputs: int = 9
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Records that carry a controller output and were sent (not a FAILSAFE sequence's
    command), and their candump row numbers."""
    row = np.cumsum(ticks.sent) - 1
    out = np.flatnonzero(ticks.sent & np.isfinite(ticks.u[:, :n_inputs]).all(axis=1))
    return out, row[out]


def _replay_inputs(
    ticks: RecordedTicks, core: Any, actuators: Any
) -> tuple[FloatArray, FloatArray]:
    """Feed the ticks to the control core: the inputs it sends, N, and their controls (16).

    Both NaN where the core sends nothing (its FAILSAFE belongs to the output).
    """
    from daemon.core import Setpoint
    from daemon.ticklog import TICK_DTYPE

    out = np.full((len(ticks), 9), np.nan)
    out_controls = np.full((len(ticks), 16), np.nan)
    row = np.zeros(1, dtype=TICK_DTYPE)[0]
    for k in range(len(ticks)):
        for request in ticks.requests.get(k, ()):
            if isinstance(request, Setpoint):
                core.set_setpoint(request)
            else:
                position, yaw, frame, type_mask = request
                core.request_setpoint(position, yaw, frame=frame, type_mask=type_mask)
        state = ticks.state[k]
        age = float(ticks.state_age_s[k])
        result = core.tick(
            float(ticks.t_s[k]),
            state=state if np.isfinite(state).all() else None,
            state_age_s=age if math.isfinite(age) else None,
            link_up=bool(ticks.link_up[k]),
            row=row,
        )
        if result.command is None:
            continue
        controls = actuators.controls(result.command)
        out_controls[k] = controls
        if ticks.via_tlog:
            # As the recorded side: float32 controls on the wire, decoded back to thrust.
            out[k] = actuators.decode(controls.astype(np.float32).astype(np.float64))
        else:
            out[k] = row["u"]
    return out, out_controls


class _Actuators:
    """The daemon's actuator map plus the decoding back to the model's input."""

    def __init__(self, model: Any) -> None:
        from daemon.actuators import ActuatorMap

        self._map = ActuatorMap.for_model(model)
        self._model = model

    @property
    def map(self) -> Any:
        """The daemon's :class:`daemon.actuators.ActuatorMap`."""
        return self._map

    def controls(self, command: Any) -> FloatArray:
        return np.array(self._map.controls(command))

    def decode(self, controls: FloatArray) -> FloatArray:
        """16 controls → the model's input (9 wide: a multirotor's N first, then NaN)."""
        u = np.asarray(self._map.to_input(self._map.decode(controls)), dtype=np.float64)
        out = np.full(9, np.nan)
        out[: u.shape[0]] = u
        return out


def replay(
    log: Path,
    *,
    against: Path | None = None,
    config: Path | None = None,
    tolerance: float = DEFAULT_TOLERANCE_N,
    can_tolerance: float = DEFAULT_CAN_TOLERANCE,
) -> ReplayReport:
    """Replay ``log`` through a fresh controller and compare the inputs.

    Parameters
    ----------
    log : Path
        Log folder, tick log or .tlog.
    against : Path, optional
        Compare with this log's recorded inputs instead of ``log``'s own.
    config : Path, optional
        Controller (and, for a .tlog, daemon) configuration; default in the module docstring.
    tolerance : float
        Largest allowed deviation, N.
    can_tolerance : float
        Largest allowed deviation of a CAN command, quanta (module docstring); used when the
        log compared against holds a candump log.

    Raises
    ------
    ReplayError
        A log holds no tick to replay.
    """
    from configs.vehicle import load_controller
    from daemon.config import load_config
    from daemon.core import ControlCore
    from daemon.supervisor import Plausibility, Supervisor

    cfg = config or default_config(log)
    ticks = recorded_ticks(log, cfg)
    controller = load_controller(cfg)
    actuators = _Actuators(controller.model)
    daemon_cfg = load_config(cfg)
    core = ControlCore(
        controller=controller,
        actuators=actuators.map,
        supervisor=Supervisor.from_config(daemon_cfg.supervisor),
        plausibility=Plausibility.from_config(daemon_cfg.supervisor),
        reference=daemon_cfg.reference,
    )
    t0 = time.perf_counter()
    produced, controls = _replay_inputs(ticks, core, actuators)
    wall = time.perf_counter() - t0
    # The model's inputs: the Flying Platform's 9 thrust components, a multirotor's N rotors.
    n_in = int(controller.model.n_inputs)
    produced = produced[:, :n_in]
    names = INPUT_NAMES if n_in == 9 else tuple(f"T_{i + 1}" for i in range(n_in))
    index = np.arange(len(ticks))
    mine_out, mine_rows = _output_ticks(ticks, n_in)
    can_cmp: CanComparison | None = None

    def compare_can(
        mine: npt.NDArray[np.int64], can_log: Path, theirs: npt.NDArray[np.int64], cfg_: Path
    ) -> CanComparison:
        amap = actuators.map
        return compare_commands(
            controls=controls, mine=mine, can_log=can_log, theirs=theirs, config=cfg_,
            max_fan_thrust_n=float(amap.max_thrust_n),
            max_flap_rad=float(amap.max_flap_rad) if amap.n_servos else 0.0,
            tolerance_quanta=can_tolerance, layout=amap.layout,
        )  # fmt: skip

    if against is None:
        reference, ref_index = ticks.u[:, :n_in], index
        length_difference = 0
        can_log = can_log_of(log)
        if can_log is not None:
            can_cmp = compare_can(mine_out, can_log, mine_rows, cfg)
    else:
        other_cfg = config or default_config(against)
        other = recorded_ticks(against, other_cfg)
        can_log = can_log_of(against)
        if can_log is not None:
            theirs_out, theirs_rows = _output_ticks(other, n_in)
            m = min(len(mine_out), len(theirs_out))
            can_cmp = compare_can(mine_out[:m], can_log, theirs_rows[:m], other_cfg)
        mine = np.flatnonzero(np.isfinite(produced).all(axis=1))
        theirs = np.flatnonzero(np.isfinite(other.u[:, :n_in]).all(axis=1))
        n = min(len(mine), len(theirs))
        length_difference = len(theirs) - len(mine)
        reference = np.full_like(produced, np.nan)
        reference[mine[:n]] = other.u[theirs[:n], :n_in]
        ref_index = index
    both = np.isfinite(produced).all(axis=1) & np.isfinite(reference).all(axis=1)
    dev = np.abs(produced - reference)
    dev[~both] = 0.0
    # A tick the daemon sent an input on and the replay does not (or the reverse, against its
    # own log) disagrees in policy: infinitely far.
    if against is None:
        lost = np.isfinite(reference).all(axis=1) != np.isfinite(produced).all(axis=1)
        lost &= ~ticks.synthetic
        dev[lost] = math.inf
        both |= lost
    per_tick = dev.max(axis=1) if len(dev) else np.zeros(0)
    compared = int(both.sum())
    if compared:
        k = int(np.argmax(np.where(both, per_tick, -1.0)))
        j = int(np.argmax(dev[k]))
        worst = (k, float(ticks.t_s[k] - ticks.t_s[0]), names[j])
        values = (float(produced[k, j]), float(reference[ref_index[k], j]))
    else:
        worst, values = (-1, math.nan, ""), (math.nan, math.nan)
    over = np.flatnonzero(per_tick > tolerance)
    return ReplayReport(
        source=ticks.source,
        against=str(against) if against is not None else ticks.source,
        config=str(cfg),
        replayed=int(np.count_nonzero(np.isfinite(produced).all(axis=1))),
        compared=compared,
        tolerance_n=float(tolerance),
        max_deviation_n=float(per_tick.max()) if compared else 0.0,
        worst_index=worst[0],
        worst_t_s=worst[1],
        worst_input=worst[2],
        worst_replayed_n=values[0],
        worst_recorded_n=values[1],
        exceeded=int(over.size),
        first_exceeded_index=int(over[0]) if over.size else -1,
        length_difference=length_difference,
        wall_s=wall,
        can=can_cmp,
    )


def format_report(r: ReplayReport) -> str:
    """A few lines for the terminal."""
    compared = r.compared and (r.can is None or r.can.compared)
    verdict = "OK" if r.ok else "DEVIATION" if compared else "NOTHING COMPARED"
    lines = [
        f"replay {r.source}" + ("" if r.against == r.source else f" against {r.against}"),
        f"  config {r.config}",
        f"  {r.replayed} ticks replayed in {r.wall_s:.2f} s, {r.compared} compared",
        f"  largest deviation {r.max_deviation_n:.3g} N (tolerance {r.tolerance_n:.3g} N)",
    ]
    if r.worst_index >= 0:
        lines.append(
            f"    at tick {r.worst_index} (t = {r.worst_t_s:.3f} s), {r.worst_input}:"
            f" replayed {r.worst_replayed_n:.6f} N, recorded {r.worst_recorded_n:.6f} N"
        )
    if r.exceeded:
        lines.append(
            f"  {r.exceeded} ticks beyond tolerance, the first at tick {r.first_exceeded_index}"
        )
    if r.length_difference:
        lines.append(f"  output ticks: {r.length_difference:+d} in the log compared against")
    c = r.can
    if c is not None:
        lines.append(f"  CAN commands against {c.source}: {c.compared} ticks compared")
        lines.append(
            f"  largest CAN deviation fan {c.max_fan_counts} counts"
            f" ({c.max_fan_counts * c.fan_quantum_n:.3g} N), flap {c.max_flap_rad:.3g} rad"
            f" (tolerance {c.tolerance_quanta:g} quantum: 1 count = {c.fan_quantum_n * 1e3:.2f}"
            f" mN, {c.flap_quantum_rad:.3g} rad)"
        )
        if c.worst_fan_index >= 0 and c.max_fan_counts:
            lines.append(
                f"    fan at tick {c.worst_fan_index}, {c.worst_fan}: replayed"
                f" {c.worst_fan_values[0]}, recorded {c.worst_fan_values[1]}"
            )
        if c.worst_flap_index >= 0 and c.max_flap_rad:
            lines.append(
                f"    flap at tick {c.worst_flap_index}, {c.worst_flap}: replayed"
                f" {c.worst_flap_values[0]:.6f} rad, recorded {c.worst_flap_values[1]:.6f} rad"
            )
        if c.exceeded:
            lines.append(
                f"  {c.exceeded} CAN ticks beyond tolerance, the first at tick"
                f" {c.first_exceeded_index}"
            )
        if not c.compared:
            lines.append("  no CAN command compared")
    lines.append(f"  {verdict}")
    return "\n".join(lines)
