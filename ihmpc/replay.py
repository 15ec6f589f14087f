"""``ihmpc replay``: a recorded flight fed back through a fresh controller, tick by tick.

The controller is deterministic given its inputs and its warm start, so a log recorded by one
version of ``mpc`` and replayed by another shows, tick by tick, where the two differ. Replay
runs offline and as fast as it goes (no clock, no link).

From a tick log (``.ihtl``, the reference source)
    Each record that called ``Controller.step`` (statuses certified … fallback) is replayed
    with the recorded deviation ``x`` — exactly what the daemon gave the controller; a HOLD
    record (status ``hold``) replays ``predicted_input(t − t_last_step)``; records without
    output are skipped; entering FAILSAFE resets the controller, as the daemon does. The
    replayed input is compared with the record's ``u`` (thrust vectors after the NaN guard).
From a ``.tlog`` (a reconstruction)
    The daemon's tick is rebuilt from the raw traffic: every SET_ACTUATOR_CONTROL_TARGET
    pair the daemon sent is one tick; its state is the last ODOMETRY (through the daemon's own
    ``StateEstimator``) and its set-point the last accepted SET_POSITION_TARGET_LOCAL_NED, the
    deviation is the daemon's ``deviation_yaw_fixed``. A state older than ``state_stale_s``
    (the clocks joined through the setpoints' ``time_usec``) makes a HOLD tick; a silence
    longer than ``hold_max_s`` a FAILSAFE (controller reset). Both sides go through the
    actuator map, the float32 of MAVLink and back, so they are compared in N like the tick log.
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

from .flightlog import find_one, iter_tlog

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "DEFAULT_CAN_TOLERANCE",
    "DEFAULT_TOLERANCE_N",
    "CanComparison",
    "RecordedTicks",
    "ReplayError",
    "ReplayReport",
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

FLAP_NAMES = tuple(f"flap {i}{ab}" for i in (1, 2, 3) for ab in "ab")
INPUT_NAMES = tuple(f"T_{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3))
STEP, HOLD, SKIP = 0, 1, 2
_HOLD_STATUS = 6
_NO_PLAN_STATUS = 7
_NO_OUTPUT = 255
_FAILSAFE = 4  # daemon.supervisor.Mode.FAILSAFE
_POSITION_IGNORE = 0b111  # SET_POSITION_TARGET_LOCAL_NED type_mask bits (as daemon.app)
_YAW_IGNORE = 1 << 10
_MAV_FRAME_LOCAL_NED = 1
MSG_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_SET_ACTUATOR_CONTROL_TARGET = 139


class ReplayError(ValueError):
    """The log cannot be replayed (no ticks, unknown kind of file)."""


@dataclass(frozen=True)
class RecordedTicks:
    """The ticks of a log, ready to replay.

    Attributes
    ----------
    source : str
        The file they come from.
    t_s : ndarray (n,)
        Tick start, the daemon's monotonic clock, s.
    kind : ndarray (n,) of int
        ``STEP`` (0), ``HOLD`` (1) or ``SKIP`` (2, no output).
    reset : ndarray (n,) of bool
        The controller is reset before this tick (FAILSAFE entered).
    x : ndarray (n, 12)
        Deviation given to the controller (yaw-fixed frame).
    u : ndarray (n, 9)
        Recorded input, N (NaN without output).
    state : ndarray (n, 12)
        Absolute state of each tick (the tick log's ``state`` layout; NaN without one).
    reference : ndarray (n, 12)
        Requested reference of each tick (absolute, the daemon's unwrapped yaw).
    via_tlog : bool
        Reconstructed from a .tlog (inputs went through float32 controls).
    sent : ndarray (n,) of bool, optional
        The record says a command was sent (tick log only; None for a .tlog).
    """

    source: str
    t_s: FloatArray
    kind: npt.NDArray[np.int8]
    reset: npt.NDArray[np.bool_]
    x: FloatArray
    u: FloatArray
    state: FloatArray
    reference: FloatArray
    via_tlog: bool = False
    sent: npt.NDArray[np.bool_] | None = None

    def __len__(self) -> int:
        return len(self.t_s)


def _from_tick_log(path: Path) -> RecordedTicks:
    from daemon.recorder import read_tick_log

    log = read_tick_log(path)
    r = log.records
    if log.ignored_bytes:
        logger.warning("%s: %d bytes after the last valid record ignored", path, log.ignored_bytes)
    status = r["status"].astype(np.int64)
    kind = np.full(len(r), SKIP, dtype=np.int8)
    kind[(status < _HOLD_STATUS) | (status == _NO_PLAN_STATUS)] = STEP
    kind[status == _HOLD_STATUS] = HOLD
    mode = r["mode"].astype(np.int64)
    reset = np.zeros(len(r), dtype=bool)
    reset[1:] = (mode[1:] == _FAILSAFE) & (mode[:-1] != _FAILSAFE)
    return RecordedTicks(
        str(path),
        r["t_s"].astype(np.float64),
        kind,
        reset,
        r["x"].astype(np.float64),
        r["u"].astype(np.float64),
        r["state"].astype(np.float64),
        r["reference"].astype(np.float64),
        sent=r["sent"] == 1,
    )


def _from_tlog(path: Path, config: Path) -> RecordedTicks:
    from daemon.config import load_config
    from daemon.state import StateEstimator, VehicleState, deviation_yaw_fixed, state_vector
    from mpc.models.actuator_controls import decode_controls
    from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams

    cfg = load_config(config)
    model = FlyingPlatform(FlyingPlatformParams.from_toml(config))
    p = model.params
    autopilot = (cfg.mavlink.autopilot_system_id, cfg.mavlink.autopilot_component_id)
    ours = (cfg.mavlink.autopilot_system_id, cfg.mavlink.component_id)
    estimator = StateEstimator(cfg.mavlink.state_source)
    ref_pos: tuple[float, float, float] = tuple(cfg.reference.position_ned_m)  # type: ignore[assignment]
    ref_yaw = float(cfg.reference.yaw_rad)
    lo, hi = cfg.reference.box_min_ned_m, cfg.reference.box_max_ned_m
    raw: list[tuple[float, float, VehicleState | None, FloatArray, FloatArray, FloatArray]] = []
    ref_yaw_unwrapped = ref_yaw
    group0: tuple[float, float, FloatArray] | None = None
    for frame in iter_tlog(path):
        m = frame.msg
        src = (m.get_srcSystem(), m.get_srcComponent())
        mid = m.get_msgId()
        if src == autopilot:
            estimator.update(m, frame.t_unix_s)
        elif mid == MSG_SET_POSITION_TARGET_LOCAL_NED and (
            (m.target_system, m.target_component) == ours
        ):
            pos = (float(m.x), float(m.y), float(m.z))
            yaw = ref_yaw if m.type_mask & _YAW_IGNORE else float(m.yaw)
            if (
                cfg.reference.accept_setpoints
                and m.coordinate_frame == _MAV_FRAME_LOCAL_NED
                and not m.type_mask & _POSITION_IGNORE
                and all(math.isfinite(v) for v in (*pos, yaw))
                and all(lo[i] <= pos[i] <= hi[i] for i in range(3))
            ):
                ref_pos, ref_yaw = pos, math.remainder(yaw, 2 * math.pi)
                # As the daemon: the governor's yaw is unwrapped across set-points.
                ref_yaw_unwrapped += math.remainder(ref_yaw - ref_yaw_unwrapped, 2 * math.pi)
        elif mid == MSG_SET_ACTUATOR_CONTROL_TARGET and src == ours:
            controls = np.asarray(m.controls, dtype=np.float64)
            if m.group_mlx == 0:
                group0 = (m.time_usec * 1e-6, frame.t_unix_s, controls)
                state = estimator.latest
                x = deviation_yaw_fixed(state, ref_pos, ref_yaw) if state else np.full(12, np.nan)
                ref = np.zeros(12)
                ref[0:3], ref[8] = ref_pos, ref_yaw_unwrapped
                pending = (state, x, ref)
            elif m.group_mlx == 1 and group0 is not None:
                fan, flap = decode_controls(
                    group0[2], controls, max_thrust_n=p.max_fan_thrust_n,
                    max_flap_rad=p.flap_limit_rad,
                )  # fmt: skip
                u = model.actuators_to_thrust(fan, flap)
                raw.append((group0[0], group0[1], pending[0], pending[1], u, pending[2]))
                group0 = None
    if not raw:
        raise ReplayError(f"{path}: no SET_ACTUATOR_CONTROL_TARGET from the daemon")
    t = np.array([r[0] for r in raw])
    # Unix time − monotonic time: the setpoint frames are stamped when written, just after
    # their tick started, so the smallest difference is the closest to the true offset.
    offset = float(np.min(np.array([r[1] for r in raw]) - t))
    kind = np.full(len(raw), STEP, dtype=np.int8)
    reset = np.zeros(len(raw), dtype=bool)
    states = np.full((len(raw), 12), np.nan)
    for k, (tk, _, state, _, _, _) in enumerate(raw):
        if state is not None:
            state_vector(state, states[k])
        age = math.inf if state is None else tk + offset - state.t_rx_s
        if age > cfg.supervisor.state_stale_s:
            kind[k] = HOLD
        if k and tk - t[k - 1] > cfg.supervisor.hold_max_s:
            reset[k] = True  # a silence that long went through FAILSAFE
    return RecordedTicks(
        str(path),
        t,
        kind,
        reset,
        np.array([r[3] for r in raw]),
        np.array([r[4] for r in raw]),
        states,
        np.array([r[5] for r in raw]),
        via_tlog=True,
    )


def _resolve(log: Path) -> tuple[Path, str]:
    """The file to replay and its kind ("ihtl" or "tlog")."""
    if log.is_dir():
        found = find_one(log, "*.ihtl")
        if found is not None:
            return found, "ihtl"
        found = find_one(log, "*.tlog")
        if found is not None:
            return found, "tlog"
        raise ReplayError(f"{log}: no tick log (*.ihtl) and no .tlog")
    if not log.exists():
        raise FileNotFoundError(f"{log}: no such file")
    with log.open("rb") as fh:
        magic = fh.read(8)
    if magic == b"IHMPCTL1":
        return log, "ihtl"
    if log.suffix == ".tlog":
        return log, "tlog"
    raise ReplayError(f"{log}: neither a tick log nor a .tlog")


def default_config(log: Path) -> Path:
    """``ihmpcd.toml`` next to the log if there is one, else the project's vehicle config."""
    from mpc.models.flying_platform import DEFAULT_CONFIG

    folder = log if log.is_dir() else log.parent
    candidate = folder / "ihmpcd.toml"
    return candidate if candidate.exists() else Path(DEFAULT_CONFIG)


def recorded_ticks(log: Path, config: Path | None = None) -> RecordedTicks:
    """The ticks of a log folder, tick log or .tlog (see the module docstring)."""
    path, kind = _resolve(log)
    if kind == "ihtl":
        return _from_tick_log(path)
    return _from_tlog(path, config or default_config(log))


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
        out = _json_fields(self.__dict__)
        out["can"] = None if self.can is None else self.can.to_json()
        out["ok"] = self.ok
        return out


def _json_fields(fields: dict[str, Any]) -> dict[str, Any]:
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v)
        for k, v in fields.items()
        if k != "can"
    }


def flap_quantum_rad(limit_rad: float) -> float:
    """Spacing of float16 values just below ``limit_rad`` (the coarsest a flap sees), rad."""
    return float(2.0 ** (math.floor(math.log2(limit_rad)) - 10))


@dataclass(frozen=True)
class CanComparison:
    """Replayed DroneCAN commands against the ones decoded from a candump log.

    Attributes
    ----------
    source : str
        The candump log compared against.
    compared : int
        Ticks compared.
    tolerance_quanta : float
        Largest allowed deviation, quanta.
    fan_quantum_n : float
        Thrust of one RawCommand count, N (``max_fan_thrust_n`` / 8191).
    flap_quantum_rad : float
        One float16 step at the flap limit, rad.
    max_fan_counts : int
        Largest ``|replayed − recorded|`` RawCommand value, counts.
    max_flap_rad : float
        Largest ``|replayed − recorded|`` flap angle, rad (inf where the log lacks one).
    worst_fan_index, worst_flap_index : int
        Tick (record index of the replayed log) of each, -1 if none.
    worst_fan, worst_flap : str
        Which fan (``fan 2``) and flap (``flap 1b``).
    worst_fan_values : tuple of int
        Replayed and recorded RawCommand there, counts.
    worst_flap_values : tuple of float
        Replayed and recorded angle there, rad.
    exceeded : int
        Ticks beyond the tolerance.
    first_exceeded_index : int
        The first of them, -1 if none.
    length_difference : int
        Commands in the log minus commands expected (the stop commands at the end: +3).
    """

    source: str
    compared: int
    tolerance_quanta: float
    fan_quantum_n: float
    flap_quantum_rad: float
    max_fan_counts: int
    max_flap_rad: float
    worst_fan_index: int
    worst_fan: str
    worst_fan_values: tuple[int, int]
    worst_flap_index: int
    worst_flap: str
    worst_flap_values: tuple[float, float]
    exceeded: int
    first_exceeded_index: int
    length_difference: int

    @property
    def ok(self) -> bool:
        """Something was compared and nothing exceeds the tolerance."""
        return (
            self.compared > 0
            and self.max_fan_counts <= self.tolerance_quanta
            and self.max_flap_rad <= self.tolerance_quanta * self.flap_quantum_rad * (1 + 1e-9)
        )

    def to_json(self) -> dict[str, Any]:
        """As a JSON object (plus ``ok``)."""
        out = _json_fields(dict(self.__dict__))
        out["worst_fan_values"] = list(self.worst_fan_values)
        out["worst_flap_values"] = [
            None if not math.isfinite(v) else v for v in self.worst_flap_values
        ]
        out["ok"] = self.ok
        return out


def can_log_of(log: Path) -> Path | None:
    """The candump log of a log folder (``ihmpcd-*.log``) or next to a ``.ihtl`` (same stem)."""
    if log.is_dir():
        return find_one(log, "ihmpcd-*.log")
    sibling = log.with_suffix(".log")
    return sibling if log.suffix == ".ihtl" and sibling.exists() else None


def _expected_can(
    controls: FloatArray, max_flap_rad: float
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """RawCommand values (n, 3) and flap angles (n, 6) the CAN node makes of the controls."""
    from daemon.can.node import fan_raw_command, flap_position

    n = len(controls)
    fans = np.zeros((n, 3), dtype=np.int64)
    flaps = np.full((n, 6), np.nan)
    for k in range(n):
        c = controls[k]
        if not np.isfinite(c).all():
            continue
        fans[k] = [fan_raw_command(float(c[i])) for i in range(3)]
        flaps[k] = [flap_position(float(c[8 + j]) * max_flap_rad, max_flap_rad) for j in range(6)]
    return fans, flaps


def _compare_can(
    *,
    controls: FloatArray,
    mine: npt.NDArray[np.int64],
    can_log: Path,
    theirs: npt.NDArray[np.int64],
    config: Path,
    max_fan_thrust_n: float,
    max_flap_rad: float,
    tolerance_quanta: float,
) -> CanComparison:
    """Compare the replayed commands of records ``mine`` with rows ``theirs`` of ``can_log``.

    ``mine[i]`` (a record index of the replayed log) is paired with row ``theirs[i]`` of the
    decoded commands; rows the log does not have are not compared.
    """
    from daemon.can.log import read_commands
    from daemon.config import load_config

    cc = load_config(config).can
    cmds = read_commands(
        can_log, node_id=cc.node_id, esc_indices=cc.esc_indices, actuator_ids=cc.actuator_ids
    )
    have = theirs < len(cmds)
    mine, theirs = mine[have], theirs[have]
    fans, flaps = _expected_can(controls[mine], max_flap_rad)
    rec_fans = cmds.fan_raw[theirs]
    rec_flaps = cmds.flap_rad[theirs]
    fan_dev = np.abs(fans - rec_fans)
    flap_dev = np.abs(flaps - rec_flaps)
    flap_dev[~np.isfinite(flap_dev)] = math.inf  # a flap missing from the log
    fq = flap_quantum_rad(max_flap_rad)
    over = (fan_dev.max(axis=1, initial=0) > tolerance_quanta) | (
        flap_dev.max(axis=1, initial=0.0) > tolerance_quanta * fq * (1 + 1e-9)
    )
    n = len(mine)
    if n:
        kf, jf = np.unravel_index(int(np.argmax(fan_dev)), fan_dev.shape)
        kl, jl = np.unravel_index(int(np.argmax(flap_dev)), flap_dev.shape)
        fan_part = (
            int(fan_dev[kf, jf]), int(mine[kf]), f"fan {jf + 1}",
            (int(fans[kf, jf]), int(rec_fans[kf, jf])),
        )  # fmt: skip
        flap_part = (
            float(flap_dev[kl, jl]), int(mine[kl]), FLAP_NAMES[jl],
            (float(flaps[kl, jl]), float(rec_flaps[kl, jl])),
        )  # fmt: skip
    else:
        fan_part = (0, -1, "", (0, 0))
        flap_part = (0.0, -1, "", (math.nan, math.nan))
    first = np.flatnonzero(over)
    return CanComparison(
        source=str(can_log),
        compared=n,
        tolerance_quanta=float(tolerance_quanta),
        fan_quantum_n=max_fan_thrust_n / 8191,
        flap_quantum_rad=fq,
        max_fan_counts=fan_part[0],
        max_flap_rad=flap_part[0],
        worst_fan_index=fan_part[1],
        worst_fan=fan_part[2],
        worst_fan_values=fan_part[3],
        worst_flap_index=flap_part[1],
        worst_flap=flap_part[2],
        worst_flap_values=flap_part[3],
        exceeded=int(first.size),
        first_exceeded_index=int(mine[first[0]]) if first.size else -1,
        length_difference=len(cmds) - (int(theirs.max()) + 1 if n else 0),
    )


def _output_ticks(ticks: RecordedTicks) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """Records that carry a controller output and were sent, and their candump row numbers."""
    sent = ticks.sent if ticks.sent is not None else np.isfinite(ticks.u).all(axis=1)
    row = np.cumsum(sent) - 1
    out = np.flatnonzero(sent & (ticks.kind != SKIP))
    return out, row[out]


def _replay_inputs(
    ticks: RecordedTicks, controller: Any, actuators: Any
) -> tuple[FloatArray, FloatArray]:
    """Feed the ticks to ``controller``: the inputs it produces, N, and their controls (16).

    Both NaN for SKIP ticks.
    """
    out = np.full((len(ticks), 9), np.nan)
    out_controls = np.full((len(ticks), 16), np.nan)
    from daemon.state import yaw_fixed_frame

    last_step_s = -math.inf
    x_ref, frame = np.zeros(12), np.eye(12)
    for k in range(len(ticks)):
        if ticks.reset[k]:
            controller.reset()
            last_step_s = -math.inf
        kind = ticks.kind[k]
        if kind == STEP:
            # As the daemon: the state in the references' coordinates and the yaw-fixed frame.
            yaw_fixed_frame(ticks.state[k], float(ticks.reference[k, 8]), x_ref, frame)
            u, _ = controller.step(x_ref, ticks.reference[k], frame=frame)
            last_step_s = float(ticks.t_s[k])
        elif kind == HOLD and math.isfinite(last_step_s):
            u = controller.predicted_input(float(ticks.t_s[k]) - last_step_s)
        else:
            continue
        if ticks.sent is not None and not ticks.sent[k]:
            continue  # solved, as the daemon does outside ACTIVE/HOLD, but nothing was sent
        u_applied, controls = actuators.command(np.asarray(u, dtype=np.float64))
        out_controls[k] = controls
        if ticks.via_tlog:
            # As the recorded side: float32 controls on the wire, decoded back to thrust.
            out[k] = actuators.decode(controls.astype(np.float32).astype(np.float64))
        else:
            out[k] = u_applied
    return out, out_controls


class _Actuators:
    """The daemon's actuator map plus the decoding back to thrust vectors."""

    def __init__(self, model: Any) -> None:
        from daemon.actuators import ActuatorMap
        from mpc.models.actuator_controls import decode_controls

        self._map = ActuatorMap.for_model(model)
        self._model = model
        self._decode = decode_controls

    def command(self, u: FloatArray) -> tuple[FloatArray, FloatArray]:
        u_applied, controls = self._map.command(u)
        return np.array(u_applied), controls.copy()

    def decode(self, controls: FloatArray) -> FloatArray:
        p = self._model.params
        fan, flap = self._decode(
            controls[:8], controls[8:], max_thrust_n=p.max_fan_thrust_n,
            max_flap_rad=p.flap_limit_rad,
        )  # fmt: skip
        return np.asarray(self._model.actuators_to_thrust(fan, flap))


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
    from mpc import Controller

    cfg = config or default_config(log)
    ticks = recorded_ticks(log, cfg)
    controller = Controller.from_config(cfg)
    actuators = _Actuators(controller.model)
    t0 = time.perf_counter()
    produced, controls = _replay_inputs(ticks, controller, actuators)
    wall = time.perf_counter() - t0
    index = np.arange(len(ticks))
    mine_out, mine_rows = _output_ticks(ticks)
    can_cmp: CanComparison | None = None
    p = controller.model.params

    def compare_can(
        mine: npt.NDArray[np.int64], can_log: Path, theirs: npt.NDArray[np.int64], cfg_: Path
    ) -> CanComparison:
        return _compare_can(
            controls=controls, mine=mine, can_log=can_log, theirs=theirs, config=cfg_,
            max_fan_thrust_n=float(p.max_fan_thrust_n), max_flap_rad=float(p.flap_limit_rad),
            tolerance_quanta=can_tolerance,
        )  # fmt: skip

    if against is None:
        reference, ref_index = ticks.u, index
        length_difference = 0
        can_log = can_log_of(log)
        if can_log is not None:
            can_cmp = compare_can(mine_out, can_log, mine_rows, cfg)
    else:
        other_cfg = config or default_config(against)
        other = recorded_ticks(against, other_cfg)
        can_log = can_log_of(against)
        if can_log is not None:
            theirs_out, theirs_rows = _output_ticks(other)
            m = min(len(mine_out), len(theirs_out))
            can_cmp = compare_can(mine_out[:m], can_log, theirs_rows[:m], other_cfg)
        mine = np.flatnonzero(np.isfinite(produced).all(axis=1))
        theirs = np.flatnonzero(np.isfinite(other.u).all(axis=1))
        n = min(len(mine), len(theirs))
        length_difference = len(theirs) - len(mine)
        reference = np.full_like(produced, np.nan)
        reference[mine[:n]] = other.u[theirs[:n]]
        ref_index = index
    both = np.isfinite(produced).all(axis=1) & np.isfinite(reference).all(axis=1)
    dev = np.abs(produced - reference)
    dev[~both] = 0.0
    per_tick = dev.max(axis=1) if len(dev) else np.zeros(0)
    compared = int(both.sum())
    if compared:
        k = int(np.argmax(np.where(both, per_tick, -1.0)))
        j = int(np.argmax(dev[k]))
        worst = (k, float(ticks.t_s[k] - ticks.t_s[0]), INPUT_NAMES[j])
        values = (float(produced[k, j]), float(reference[ref_index[k], j]))
    else:
        worst, values = (-1, math.nan, ""), (math.nan, math.nan)
    over = np.flatnonzero(per_tick > tolerance)
    return ReplayReport(
        source=ticks.source,
        against=str(against) if against is not None else ticks.source,
        config=str(cfg),
        replayed=int(np.count_nonzero(ticks.kind != SKIP)),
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
