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
MSG_SET_POSITION_TARGET_LOCAL_NED = 84
MSG_SET_ACTUATOR_CONTROL_TARGET = 139


class ReplayError(ValueError):
    """The log cannot be replayed (no ticks, unknown kind of file)."""


@dataclass(frozen=True)
class RecordedTicks:
    """The ticks of a log, ready to replay through :class:`daemon.core.ControlCore`.

    Attributes
    ----------
    source : str
        The file they come from.
    t_s : ndarray (n,)
        Tick start, the daemon's monotonic clock, s.
    state : ndarray (n, 12)
        The freshest absolute state at each tick (``daemon.state.state_vector`` layout; NaN
        rows: none yet).
    state_age_s : ndarray (n,)
        Its age, s (NaN: none).
    link_up : ndarray (n,) of bool
        The autopilot link was up.
    requests : dict
        Tick index → set-points to apply before that tick: a ``daemon.core.Setpoint`` the
        daemon had accepted (tick log), or the fields of a SET_POSITION_TARGET_LOCAL_NED that
        the core validates as the daemon did (.tlog).
    u : ndarray (n, 9)
        Recorded input, N (NaN without output).
    sent : ndarray (n,) of bool
        A command was sent this tick (FAILSAFE sequences included).
    synthetic : ndarray (n,) of bool
        A tick the .tlog does not show, put on the tick grid in a silence (not compared).
    via_tlog : bool
        Reconstructed from a .tlog (inputs went through float32 controls).
    """

    source: str
    t_s: FloatArray
    state: FloatArray
    state_age_s: FloatArray
    link_up: npt.NDArray[np.bool_]
    requests: dict[int, list[Any]]
    u: FloatArray
    sent: npt.NDArray[np.bool_]
    synthetic: npt.NDArray[np.bool_]
    via_tlog: bool = False

    def __len__(self) -> int:
        return len(self.t_s)


def _from_tick_log(path: Path) -> RecordedTicks:
    from daemon.core import Setpoint
    from daemon.recorder import read_tick_log
    from daemon.supervisor import Mode

    log = read_tick_log(path)
    r = log.records
    if log.ignored_bytes:
        logger.warning("%s: %d bytes after the last valid record ignored", path, log.ignored_bytes)
    reference = r["reference"].astype(np.float64)
    requests: dict[int, list[Any]] = {}
    previous = None
    for k in range(len(r)):
        key = (*reference[k, :3], reference[k, 8])
        if key != previous:
            pos = (float(key[0]), float(key[1]), float(key[2]))
            requests[k] = [Setpoint(pos, math.remainder(float(key[3]), 2 * math.pi))]
            previous = key
    return RecordedTicks(
        str(path),
        r["t_s"].astype(np.float64),
        r["state"].astype(np.float64),
        r["state_age_s"].astype(np.float64),
        # Only WAIT_LINK follows from a link down (ACTIVE and HOLD do not look at it).
        r["mode"] != Mode.WAIT_LINK,
        requests,
        r["u"].astype(np.float64),
        r["sent"] == 1,
        np.zeros(len(r), dtype=bool),
    )


def _from_tlog(path: Path, config: Path) -> RecordedTicks:
    from daemon.config import load_config
    from daemon.state import StateEstimator, state_vector
    from mpc.models.actuator_controls import decode_controls
    from mpc.models.flying_platform import FlyingPlatform, FlyingPlatformParams

    cfg = load_config(config)
    model = FlyingPlatform(FlyingPlatformParams.from_toml(config))
    p = model.params
    autopilot = (cfg.mavlink.autopilot_system_id, cfg.mavlink.autopilot_component_id)
    ours = (cfg.mavlink.autopilot_system_id, cfg.mavlink.component_id)
    estimator = StateEstimator(cfg.mavlink.state_source)
    # Per output tick: (time_usec s, unix s, state or None, pending requests, last heartbeat
    # unix s, u).
    raw: list[tuple[float, float, Any, list[Any], float, FloatArray]] = []
    pending: list[Any] = []
    heartbeat_unix_s = -math.inf
    group0: tuple[float, float, FloatArray, Any, float] | None = None
    for frame in iter_tlog(path):
        m = frame.msg
        src = (m.get_srcSystem(), m.get_srcComponent())
        mid = m.get_msgId()
        if src == autopilot:
            estimator.update(m, frame.t_unix_s)
            if mid == 0 and m.type != 18:  # HEARTBEAT, not a companion's
                heartbeat_unix_s = frame.t_unix_s
        elif mid == MSG_SET_POSITION_TARGET_LOCAL_NED and (
            (m.target_system, m.target_component) == ours
        ):
            pending.append(
                ((float(m.x), float(m.y), float(m.z)), float(m.yaw), int(m.coordinate_frame),
                 int(m.type_mask))
            )  # fmt: skip
        elif mid == MSG_SET_ACTUATOR_CONTROL_TARGET and src == ours:
            controls = np.asarray(m.controls, dtype=np.float64)
            if m.group_mlx == 0:
                group0 = (
                    m.time_usec * 1e-6, frame.t_unix_s, controls, estimator.latest,
                    heartbeat_unix_s,
                )  # fmt: skip
            elif m.group_mlx == 1 and group0 is not None:
                fan, flap = decode_controls(
                    group0[2], controls, max_thrust_n=p.max_fan_thrust_n,
                    max_flap_rad=p.flap_limit_rad,
                )  # fmt: skip
                u = model.actuators_to_thrust(fan, flap)
                raw.append((group0[0], group0[1], group0[3], pending, group0[4], u))
                pending = []
                group0 = None
    if not raw:
        raise ReplayError(f"{path}: no SET_ACTUATOR_CONTROL_TARGET from the daemon")
    # Unix time − monotonic time: the setpoint frames are stamped when written, just after
    # their tick started, so the smallest difference is the closest to the true offset.
    offset = float(np.min(np.array([r[1] for r in raw]) - np.array([r[0] for r in raw])))
    # The ticks the daemon sent, one silent tick before the first (the supervisor needs one
    # step to WAIT_STATE before the one to ACTIVE), and silent ones on the tick grid wherever
    # the last state had gone stale (FAILSAFE, a dropout), so that the supervisor sees the
    # silences it saw. With a fresh state the daemon sends (a tick the .tlog would show), so no
    # silent tick is put where the state is fresh; the controller's solves in FAILSAFE are not
    # reconstructed (a tick log has them).
    period = cfg.loop.period_s or 0.01
    stale = cfg.supervisor.state_stale_s
    times: list[float] = [raw[0][0] - period]
    rows: list[int] = [-1]
    for k, r in enumerate(raw):
        if k:
            before = raw[k - 1]
            for j in range(1, round((r[0] - before[0]) / period)):
                t = before[0] + j * period
                st = before[2]
                if st is None or t + offset - st.t_rx_s > stale:
                    times.append(t)
                    rows.append(-1 - (k - 1))  # silent: the state known after output k − 1
        times.append(r[0])
        rows.append(k)
    n = len(times)
    state = np.full((n, 12), np.nan)
    age = np.full(n, np.nan)
    link = np.zeros(n, dtype=bool)
    u_rec = np.full((n, 9), np.nan)
    sent = np.zeros(n, dtype=bool)
    requests: dict[int, list[Any]] = {}
    for i, (t, row) in enumerate(zip(times, rows, strict=True)):
        src_row = raw[row if row >= 0 else -1 - row]
        st, hb = src_row[2], src_row[4]
        if i == 0:
            st = None  # before the first output: link up, no state yet
        if st is not None:
            state_vector(st, state[i])
            age[i] = t + offset - st.t_rx_s
        link[i] = t + offset - hb <= cfg.supervisor.link_timeout_s
        if row >= 0:
            u_rec[i] = src_row[5]
            sent[i] = True
            if src_row[3]:
                requests[i] = list(src_row[3])
    synthetic = np.array(rows) < 0
    return RecordedTicks(
        str(path), np.array(times), state, age, link, requests, u_rec, sent, synthetic,
        via_tlog=True,
    )  # fmt: skip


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
    """Records that carry a controller output and were sent (not a FAILSAFE sequence's
    command), and their candump row numbers."""
    row = np.cumsum(ticks.sent) - 1
    out = np.flatnonzero(ticks.sent & np.isfinite(ticks.u).all(axis=1))
    return out, row[out]


def _replay_inputs(
    ticks: RecordedTicks, core: Any, actuators: Any
) -> tuple[FloatArray, FloatArray]:
    """Feed the ticks to the control core: the inputs it sends, N, and their controls (16).

    Both NaN where the core sends nothing (its FAILSAFE belongs to the output).
    """
    from daemon.core import Setpoint
    from daemon.recorder import TICK_DTYPE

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
    """The daemon's actuator map plus the decoding back to thrust vectors."""

    def __init__(self, model: Any) -> None:
        from daemon.actuators import ActuatorMap
        from mpc.models.actuator_controls import decode_controls

        self._map = ActuatorMap.for_model(model)
        self._model = model
        self._decode = decode_controls

    @property
    def map(self) -> Any:
        """The daemon's :class:`daemon.actuators.ActuatorMap`."""
        return self._map

    def controls(self, command: Any) -> FloatArray:
        return np.array(self._map.controls(command))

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
    from daemon.config import load_config
    from daemon.core import ControlCore
    from daemon.supervisor import Plausibility, Supervisor
    from mpc import Controller

    cfg = config or default_config(log)
    ticks = recorded_ticks(log, cfg)
    controller = Controller.from_config(cfg)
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
        worst = (k, float(ticks.t_s[k] - ticks.t_s[0]), INPUT_NAMES[j])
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
