"""The ticks of a recorded flight, ready for ``ihmpc replay`` (module docstring of
:mod:`ihmpc.replay`): from a tick log, or reconstructed from a .tlog."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .flightlog import find_one, iter_tlog

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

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
    from daemon.supervisor import Mode
    from daemon.ticklog import read_tick_log

    log = read_tick_log(path)
    r = log.records
    if log.gaps:  # replay goes on over them: the records around a damaged region are whole
        logger.warning(
            "%s: %d damaged region(s), %d bytes skipped", path, log.gaps, log.skipped_bytes
        )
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
    from configs.vehicle import build_model, load_vehicle_params
    from daemon.config import load_config
    from daemon.state import StateEstimator, state_vector
    from sitl.config import ActuatorConfig
    from sitl.vehicle import sim_vehicle

    cfg = load_config(config)
    vehicle = sim_vehicle(build_model(load_vehicle_params(config)), ActuatorConfig())
    autopilot = (cfg.mavlink.autopilot_system_id, cfg.mavlink.autopilot_component_id)
    ours = (cfg.mavlink.autopilot_system_id, cfg.mavlink.component_id)
    # The daemon's estimator mode: lockstep takes repeated states (daemon.state), so a lockstep
    # flight's .tlog replays only with it; the config or the tick log beside the .tlog says.
    lockstep = _lockstep(path, cfg)
    estimator = StateEstimator(cfg.mavlink.state_source, lockstep=lockstep)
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
                motors, servos = vehicle.layout.decode(group0[2], controls)
                u = vehicle.to_input(np.concatenate([motors, servos]))
                raw.append((group0[0], group0[1], group0[3], pending, group0[4], u))
                pending = []
                group0 = None
    if not raw:
        raise ReplayError(f"{path}: no SET_ACTUATOR_CONTROL_TARGET from the daemon")
    if lockstep:
        # A lockstep daemon stamps its .tlog on the simulation's clock (daemon.app): the ticks
        # are placed by those stamps, on which a state and the set-point answering it coincide.
        raw = [(r[1], *r[1:]) for r in raw]
        offset = 0.0
    else:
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


def _lockstep(tlog: Path, cfg: Any) -> bool:
    """Whether the daemon that wrote ``tlog`` ticked in lockstep: ``[loop] lockstep``, else the
    header of the tick log next to it (``ihmpcd --lockstep`` is a flag, not in the config)."""
    from daemon.ticklog import read_tick_log_header

    if cfg.loop.lockstep:
        return True
    found = find_one(tlog.parent, "*.ihtl")
    if found is None:
        return False
    try:
        return bool(read_tick_log_header(found).get("lockstep", False))
    except (OSError, ValueError):
        return False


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
    from configs.files import vehicle_config_path

    folder = log if log.is_dir() else log.parent
    candidate = folder / "ihmpcd.toml"
    return candidate if candidate.exists() else vehicle_config_path()


def recorded_ticks(log: Path, config: Path | None = None) -> RecordedTicks:
    """The ticks of a log folder, tick log or .tlog (see the module docstring)."""
    path, kind = _resolve(log)
    if kind == "ihtl":
        return _from_tick_log(path)
    return _from_tlog(path, config or default_config(log))
