"""A real PX4 flight log (ULog) read into a frozen, validated state timeline for the log player.

The log player streams a flight's estimated state to the daemon as MAVLink ODOMETRY, with
HEARTBEATs carrying the flight's modes and position set-points; this module does the reading:
pyulog → :class:`Flight`, whose every array is checked and read-only. It never writes anything.

Topics, by preference (multi-instance 0 of each; :attr:`Flight.sources` says which were used):

1. ``vehicle_local_position`` (NED ``x, y, z, vx, vy, vz``, validity flags, reset counters and
   deltas) with ``vehicle_attitude`` (``q``: scalar-first Hamilton, body FRD → NED) and the body
   rates of ``vehicle_angular_velocity`` (``xyz``; PX4 ≈ 1.10 on) or, in older logs, of
   ``vehicle_attitude`` itself (``rollspeed, pitchspeed, yawspeed``);
2. else ``vehicle_odometry`` in any of its three layouts, told apart by their fields:

   ======================  ==================================  ==================  ============
   layout                  fields                              pose frame read     velocity
   ======================  ==================================  ==================  ============
   PX4 ≥ 1.14              ``position[3]``, ``pose_frame``     1 NED               1 NED, 3 FRD
   2022 main (≈ 1.14 dev)  ``position[3]``, ``local_frame``    1 NED               1 NED, 3 FRD
   PX4 1.11–1.13           ``x, y, z``, ``local_frame``        0 NED               0, 1 NED; 3
   ======================  ==================================  ==================  ============

   (3 is the body FRD frame: such velocities are rotated to NED with the same sample's
   quaternion.) Frame code 0 in the newer layouts means "unknown": those samples are read as
   invalid (NaN). Any other code is refused with :class:`UlogError`: FRD world frames have an
   arbitrary heading, and the daemon works in NED. In the 1.11–1.13 layout (``LOCAL_FRAME_NED``
   = 0, ``LOCAL_FRAME_FRD`` = 1, ``LOCAL_FRAME_OTHER`` = 2, ``BODY_FRAME_FRD`` = 3), velocity
   code 1 is read as NED because that is what it carries there: ekf2's ``PublishOdometry`` of
   those versions fills ``vx, vy, vz`` from ``_ekf.getVelocity()`` (NED) and labels them
   ``LOCAL_FRAME_FRD`` while the pose is ``LOCAL_FRAME_NED``; a note in :attr:`Flight.notes`
   says when this reading was used.

The time axis is the position topic's (the driving topic): one state per sample, sorted, a
repeated timestamp keeping its last sample, zero timestamps (a topic never published) dropped.
Attitude and rates are zero-order held onto it (the latest sample at or before each state);
states before the first attitude or rates sample, or whose quaternion or rates are not finite,
are dropped. Position and velocity may be NaN, but only where their validity flag is False.

Resets: every change of an estimator reset counter between consecutive states is an
:class:`EstimatorReset` at the first state carrying the new value; :attr:`Flight.reset_counter`
(the ODOMETRY ``reset_counter``) is the sum of all the state's counters mod 256, so any reset
changes it, and it changes only at those states.

Gaps are intervals between consecutive states longer than ``gap_threshold_s``; their kind says
why (:class:`Gap`). pyulog stamps a dropout ('O' message) with the largest timestamp read before
it, so a single far-off timestamp early in a log (the sample log's ``mission`` topic says
1194 s, its flight ends at 27 s) moves every later dropout there. :attr:`Flight.dropouts` keeps
pyulog's values, as ``ulog_info`` prints them; to place dropouts in gaps this module re-reads
the file's message order (only when it has dropouts) and takes the median of the 16 data
timestamps written just before each 'O' message, never before the start of logging (the
logger's time then, robust to a few stale or far-off stamps): :attr:`Flight.dropout_times_us`.

Set-points come from the flight itself: ``vehicle_local_position_setpoint`` (``x, y, z, yaw``),
else ``trajectory_setpoint`` (``position[3]`` or ``x, y, z``; ``yaw``). A NaN component (PX4
controls that axis by velocity) is replaced, axis by axis, by the fallback; with neither topic
(or only NaN positions), the fallback is the whole set-point, sampled on the state times. The
fallback is the flight's own position ``setpoint_lag_s`` earlier (the first position until then)
and the yaw of its attitude then: a reference the vehicle actually passed through keeps the
controller's error as large as a real flight's, where a constant or a far-off point would make
it grow without bound or vanish.

Modes come from ``vehicle_status`` (``nav_state``; armed when ``arming_state`` is 2, as in every
PX4 1.x); :func:`px4_custom_mode` packs a ``nav_state`` into the HEARTBEAT ``custom_mode``.

Errors are one line, ``FILE: what is wrong``: an unreadable or non-ULog file, a log without the
topics it needs (``FILE: no vehicle attitude (needs vehicle_attitude or vehicle_odometry;
found: ...)``), an odometry frame that is not read.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import math
import os
import struct
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

# pyulog ships without type information (no py.typed): its objects are typed Any here.
from pyulog import ULog  # type: ignore[import-untyped]

from sitl import modes as px4

logger = logging.getLogger(__name__)

__all__ = [
    "EstimatorReset",
    "Flight",
    "Gap",
    "ModeSample",
    "UlogError",
    "load_flight",
    "px4_custom_mode",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
CounterArray = NDArray[np.uint8]


class UlogError(ValueError):
    """A ULog file cannot be read, or lacks what a flight needs; the message is one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(message.split()))


@dataclass(frozen=True)
class EstimatorReset:
    """A change of the estimator's reset counters between two consecutive states.

    ``time_us`` is the first state with the new counter value, µs (the log's clock);
    ``kinds`` the counters that moved, of "xy", "z", "vxy", "vz", "heading", "quat",
    "odometry"; ``delta_position_ned_m`` the position jump (m, NED) from ``delta_xy`` and
    ``delta_z`` when the position reset and they are logged (0 on an axis that did not
    reset), else None.
    """

    time_us: int
    kinds: tuple[str, ...]
    delta_position_ned_m: tuple[float, float, float] | None


GAP_KINDS: Final = ("state", "silent", "dropout")


@dataclass(frozen=True)
class Gap:
    """An interval between consecutive states longer than the gap threshold, µs.

    ``kind``: "dropout" when a ULog dropout (the logger lost data) lies in [start_us, end_us];
    else "state" when other topics were logged inside it (the state topic paused); else
    "silent" (nothing at all was logged). Inside means away from its two ends by the gap
    threshold (at most a quarter of the gap): what other topics logged in the same estimator
    cycle as the states around the gap does not count.
    """

    start_us: int  # the last state before the gap
    end_us: int  # the first state after it
    kind: str

    @property
    def duration_s(self) -> float:
        """Length of the gap, s."""
        return (self.end_us - self.start_us) * 1e-6


@dataclass(frozen=True)
class ModeSample:
    """From ``time_us`` (µs) on, PX4's ``nav_state`` and whether it is armed."""

    time_us: int
    nav_state: int
    armed: bool


@dataclass(frozen=True, eq=False)
class Flight:
    """A PX4 flight's estimated state, set-points and modes, as read by :func:`load_flight`.

    Times are the log's clock, µs (PX4's ``hrt_absolute_time``). The N states share
    ``time_us`` (strictly increasing); quaternions are unit, finite; position and velocity are
    NaN only where their validity flag is False. Every array is read-only; the construction
    checks shapes, dtypes and these invariants (``ValueError``).
    """

    path: Path
    px4_version: str  # "v1.11.2" from ver_sw_release, else ver_sw_branch, else "unknown"
    sources: dict[str, str]  # role → topic: position, velocity, attitude, rates, setpoint, modes
    time_us: IntArray  # (N,)
    position_ned_m: FloatArray  # (N, 3), m, NED
    velocity_ned_m_s: FloatArray  # (N, 3), m/s, NED
    q_wxyz: FloatArray  # (N, 4), body FRD → NED, scalar first
    rates_frd_rad_s: FloatArray  # (N, 3), rad/s, body FRD
    position_valid: BoolArray  # (N,) xy and z valid (True where the topic has no flags)
    velocity_valid: BoolArray  # (N,)
    reset_counter: CounterArray  # (N,) for ODOMETRY.reset_counter
    resets: tuple[EstimatorReset, ...]
    gaps: tuple[Gap, ...]
    dropouts: tuple[tuple[int, int], ...]  # (time_us, duration_ms) as pyulog gives them
    modes: tuple[ModeSample, ...]  # at least one
    setpoint_time_us: IntArray  # (K,)
    setpoint_position_ned_m: FloatArray  # (K, 3), m, NED, finite
    setpoint_yaw_rad: FloatArray  # (K,), rad, finite
    start_us: int  # first timestamp of any message in the log
    end_us: int  # last one
    messages: tuple[tuple[int, int, str], ...]  # (time_us, syslog level 0–7, text)
    dropout_times_us: tuple[int, ...] = ()  # each dropout's time in the file's order (see module)
    notes: tuple[str, ...] = ()  # readings and repairs worth knowing (frames, fills, drops)
    setpoints_filled: int = 0  # set-point components taken from the fallback
    gap_threshold_s: float = 0.05
    hold_age_max_us: dict[str, int] = field(default_factory=dict)  # topic → oldest held sample
    parameters: dict[str, int | float] = field(default_factory=dict)  # the PX4's, at log start

    def __post_init__(self) -> None:
        _check_flight(self)

    @property
    def n_states(self) -> int:
        """Number of states N."""
        return int(self.time_us.shape[0])

    def duration_s(self) -> float:
        """Time from the first state to the last, s."""
        return float(self.time_us[-1] - self.time_us[0]) * 1e-6

    def summary(self) -> str:
        """A few lines for a person: version, topics, states, gaps, resets, validity, set-points."""
        n = self.n_states
        periods_us = np.diff(self.time_us)
        rate = f"{1e6 / float(np.median(periods_us)):.1f} Hz median" if n > 1 else "one state"
        by_kind = ", ".join(f"{sum(g.kind == k for g in self.gaps)} {k}" for k in GAP_KINDS)
        longest = max((g.end_us - g.start_us for g in self.gaps), default=0) * 1e-3
        reset_kinds = sorted({k for r in self.resets for k in r.kinds})
        drop_ms = sum(d for _, d in self.dropouts)
        topics = ", ".join(f"{role} {topic}" for role, topic in self.sources.items())
        held = ", ".join(f"{t} {age * 1e-3:.0f} ms" for t, age in self.hold_age_max_us.items())
        lines = [
            f"{self.path.name}: PX4 {self.px4_version}",
            f"topics: {topics}",
            f"states: {n} over {self.duration_s():.2f} s ({rate}), "
            f"t = {self.time_us[0] * 1e-6:.3f}–{self.time_us[-1] * 1e-6:.3f} s; "
            f"log span {self.start_us * 1e-6:.3f}–{self.end_us * 1e-6:.3f} s",
            f"gaps > {self.gap_threshold_s * 1e3:g} ms: {len(self.gaps)} ({by_kind})"
            + (f", longest {longest:.0f} ms" if self.gaps else ""),
            f"resets: {len(self.resets)}"
            + (f" ({', '.join(reset_kinds)})" if reset_kinds else "")
            + f"; dropouts: {len(self.dropouts)} ({drop_ms} ms)",
            f"valid: position {100 * self.position_valid.mean():.1f} %, "
            f"velocity {100 * self.velocity_valid.mean():.1f} %"
            + (f"; oldest held sample: {held}" if held else ""),
            f"set-points: {self.setpoint_time_us.shape[0]} from {self.sources['setpoint']}"
            + (
                f" ({self.setpoints_filled} NaN components filled)" if self.setpoints_filled else ""
            ),
            f"modes: {len(self.modes)} change-points, nav_state "
            + ", ".join(str(s) for s in dict.fromkeys(m.nav_state for m in self.modes))
            + f", armed {100 * _armed_fraction(self):.0f} % of the states",
            *(f"note: {note}" for note in self.notes),
        ]
        return "\n".join(lines)


def load_flight(
    path: str | os.PathLike[str],
    *,
    setpoint_lag_s: float = 2.0,
    gap_threshold_s: float = 0.05,
) -> Flight:
    """Read a PX4 ULog into a :class:`Flight` (see the module for the topics and choices).

    Parameters
    ----------
    path
        The ``.ulg`` file.
    setpoint_lag_s
        How far back the fallback set-point looks along the flight's own position, s (≥ 0).
    gap_threshold_s
        Intervals between consecutive states longer than this are :class:`Gap`, s (> 0).

    Raises
    ------
    UlogError
        The file is not a readable ULog, lacks the state topics, or uses an odometry frame
        that is not read; one line, ``FILE: what``.
    """
    if not (math.isfinite(setpoint_lag_s) and setpoint_lag_s >= 0.0):
        raise ValueError(f"setpoint_lag_s must be finite and ≥ 0, got {setpoint_lag_s}")
    if not (math.isfinite(gap_threshold_s) and gap_threshold_s > 0.0):
        raise ValueError(f"gap_threshold_s must be finite and > 0, got {gap_threshold_s}")
    path = Path(path)
    ulog = _read_ulog(path)
    topics = _Topics(ulog)
    state = _read_state(path, topics)
    notes = [*_version_notes(ulog), *state.notes]

    lag_us = round(setpoint_lag_s * 1e6)
    setpoints = _read_setpoints(topics, state, lag_us, setpoint_lag_s)
    if setpoints.filled:
        notes.append(
            f"{setpoints.filled} set-point components were NaN (velocity-controlled axes) "
            f"and come from the position {float(setpoint_lag_s)} s earlier"
        )
    modes, modes_source = _read_modes(topics, int(state.time_us[0]))
    dropout_times_us = _dropout_times_in_file(path, ulog)
    if dropout_times_us is None:
        dropout_times_us = [int(d.timestamp) for d in ulog.dropouts]
        notes.append("dropouts placed at pyulog's timestamps (the file order could not be read)")
    messages = _messages(ulog)
    start_us, end_us = _log_span(ulog, topics, messages)
    return Flight(
        path=path,
        px4_version=_px4_version(ulog.msg_info_dict),
        sources={**state.sources, "setpoint": setpoints.source, "modes": modes_source},
        time_us=state.time_us,
        position_ned_m=state.position_ned_m,
        velocity_ned_m_s=state.velocity_ned_m_s,
        q_wxyz=state.q_wxyz,
        rates_frd_rad_s=state.rates_frd_rad_s,
        position_valid=state.position_valid,
        velocity_valid=state.velocity_valid,
        reset_counter=_reset_counter(state.counters, state.time_us.shape[0]),
        resets=_resets(state),
        gaps=_gaps(state.time_us, round(gap_threshold_s * 1e6), topics, dropout_times_us),
        dropouts=tuple((int(d.timestamp), int(d.duration)) for d in ulog.dropouts),
        modes=modes,
        setpoint_time_us=setpoints.time_us,
        setpoint_position_ned_m=setpoints.position_ned_m,
        setpoint_yaw_rad=setpoints.yaw_rad,
        start_us=start_us,
        end_us=end_us,
        messages=messages,
        dropout_times_us=tuple(dropout_times_us),
        notes=tuple(notes),
        setpoints_filled=setpoints.filled,
        gap_threshold_s=gap_threshold_s,
        hold_age_max_us=state.hold_age_max_us,
        parameters={
            str(k): v if isinstance(v, int) else float(v)
            for k, v in ulog.initial_parameters.items()
        },
    )


# --- modes -----------------------------------------------------------------------------------

# PX4 main and sub modes sitl.modes does not carry (commander's px4_custom_mode.h).
_PX4_MAIN_MODE_RATTITUDE_LEGACY: Final = 8
_PX4_SUB_MODE_POSCTL_ORBIT: Final = 1
_PX4_SUB_MODE_AUTO_FOLLOW_TARGET: Final = 8
_PX4_SUB_MODE_AUTO_PRECLAND: Final = 9
_PX4_SUB_MODE_AUTO_VTOL_TAKEOFF: Final = 10
_PX4_SUB_MODE_EXTERNAL1: Final = 11

# nav_state → (main mode, sub mode): PX4's get_px4_custom_mode (v1.13, commander's
# px4_custom_mode.h from v1.14) and, before it, mavlink_messages.cpp's
# get_mavlink_navigation_mode (v1.10–v1.12). Slots PX4 later freed and reused keep the meaning
# of the versions whose logs this reader targets: 8 AUTO_LANDENGFAIL (≤ 1.13), 9
# AUTO_LANDGPSFAIL (≤ 1.12), 16 RATTITUDE (≤ 1.12); 6 and 7 (RCRECOVER, RTGS: no HEARTBEAT mode
# since 2020; 6 is POSITION_SLOW in PX4 ≥ 1.15) are not mapped.
_NAV_STATE_MODES: Final[Mapping[int, tuple[int, int]]] = {
    0: (px4.PX4_MAIN_MODE_MANUAL, 0),
    1: (px4.PX4_MAIN_MODE_ALTCTL, 0),
    2: (px4.PX4_MAIN_MODE_POSCTL, 0),
    3: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_MISSION),
    4: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_LOITER),
    5: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_RTL),
    8: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_LAND),
    9: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_LAND),
    10: (px4.PX4_MAIN_MODE_ACRO, 0),
    12: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_LAND),  # DESCEND
    13: (px4.PX4_MAIN_MODE_MANUAL, 0),  # TERMINATION
    14: (px4.PX4_MAIN_MODE_OFFBOARD, 0),
    15: (px4.PX4_MAIN_MODE_STABILIZED, 0),
    16: (_PX4_MAIN_MODE_RATTITUDE_LEGACY, 0),
    17: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_TAKEOFF),
    18: (px4.PX4_MAIN_MODE_AUTO, px4.PX4_SUB_MODE_AUTO_LAND),
    19: (px4.PX4_MAIN_MODE_AUTO, _PX4_SUB_MODE_AUTO_FOLLOW_TARGET),
    20: (px4.PX4_MAIN_MODE_AUTO, _PX4_SUB_MODE_AUTO_PRECLAND),
    21: (px4.PX4_MAIN_MODE_POSCTL, _PX4_SUB_MODE_POSCTL_ORBIT),
    22: (px4.PX4_MAIN_MODE_AUTO, _PX4_SUB_MODE_AUTO_VTOL_TAKEOFF),
    # EXTERNAL1–8 (PX4 ≥ 1.15): AUTO with sub modes EXTERNAL1–8.
    **{23 + i: (px4.PX4_MAIN_MODE_AUTO, _PX4_SUB_MODE_EXTERNAL1 + i) for i in range(8)},
}


def px4_custom_mode(nav_state: int) -> int:
    """The HEARTBEAT ``custom_mode`` PX4 sends in ``nav_state``: main << 16 | sub << 24.

    An unknown ``nav_state`` gives 0, as PX4's own function does (it starts from
    ``custom_mode.data = 0`` and its switch has no default).
    """
    main_mode, sub_mode = _NAV_STATE_MODES.get(nav_state, (0, 0))
    return (main_mode << 16) | (sub_mode << 24)


# --- reading ---------------------------------------------------------------------------------


def _read_ulog(path: Path) -> Any:
    # pyulog prints its warnings (corruption, unknown ids) to stdout: they go to this logger.
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            ulog = ULog(str(path))
    except Exception as error:  # pyulog raises ULogException, struct.error, ValueError, …
        raise UlogError(
            f"{path}: not a readable ULog file ({type(error).__name__}: {error})"
        ) from error
    for line in printed.getvalue().splitlines():
        logger.warning("%s: pyulog: %s", path, line)
    return ulog


class _Series:
    """One topic instance: its samples sorted by time, repeated stamps keeping the last, zero
    stamps (never published) dropped; columns are indexed on demand."""

    def __init__(self, name: str, columns: Mapping[str, NDArray[Any]]) -> None:
        stamps = np.asarray(columns["timestamp"]).astype(np.int64)  # µs since boot < 2⁶³
        kept = np.flatnonzero(stamps > 0)
        kept = kept[np.argsort(stamps[kept], kind="stable")]
        time_us = stamps[kept]
        last = np.append(time_us[1:] != time_us[:-1], True)
        self.name = name
        self.index = kept[last]
        self.time_us: IntArray = time_us[last]
        self.columns = columns

    def __len__(self) -> int:
        return int(self.time_us.shape[0])

    def has(self, *names: str) -> bool:
        return all(name in self.columns for name in names)

    def column(self, name: str) -> NDArray[Any]:
        return np.asarray(self.columns[name])[self.index]  # type: ignore[no-any-return]

    def floats(self, names: Sequence[str]) -> FloatArray:
        return np.column_stack([self.column(n).astype(np.float64) for n in names])


class _Topics:
    """The log's topics: instance 0 by name, and every instance's timestamps."""

    def __init__(self, ulog: Any) -> None:
        # A topic without a timestamp field cannot be placed in time: it is left out.
        stamped = [d for d in ulog.data_list if "timestamp" in d.data]
        self._data = {d.name: d for d in stamped if d.multi_id == 0}
        self._series: dict[str, _Series | None] = {}
        self.all_times_us = [
            np.sort(t[t > 0])
            for t in (np.asarray(d.data["timestamp"]).astype(np.int64) for d in stamped)
        ]

    def get(self, name: str) -> _Series | None:
        if name not in self._series:
            data = self._data.get(name)
            series = _Series(name, data.data) if data is not None else None
            self._series[name] = series if series is not None and len(series) else None
        return self._series[name]

    def names(self) -> list[str]:
        return sorted(self._data)


@dataclass(frozen=True)
class _State:
    """The states with their sources, before resets, gaps and set-points are derived."""

    time_us: IntArray
    position_ned_m: FloatArray
    velocity_ned_m_s: FloatArray
    q_wxyz: FloatArray
    rates_frd_rad_s: FloatArray
    position_valid: BoolArray
    velocity_valid: BoolArray
    counters: dict[str, CounterArray]  # reset kind → counter at each state
    delta_xy_m: FloatArray | None  # (N, 2) the driving sample's delta_xy, m
    delta_z_m: FloatArray | None  # (N,)
    sources: dict[str, str]
    notes: list[str]
    hold_age_max_us: dict[str, int]

    def take(self, keep: NDArray[np.intp]) -> _State:
        """The states at indices ``keep``."""
        arrays: dict[str, Any] = {
            f.name: value[keep]
            for f in dataclasses.fields(self)
            if isinstance(value := getattr(self, f.name), np.ndarray)
        }
        counters = {k: c[keep] for k, c in self.counters.items()}
        return dataclasses.replace(self, **arrays, counters=counters)


_STATE_TOPICS: Final = (
    "vehicle_local_position",
    "vehicle_attitude",
    "vehicle_angular_velocity",
    "vehicle_odometry",
)
_ATTITUDE_RATES: Final = ("rollspeed", "pitchspeed", "yawspeed")
_Q_FIELDS: Final = ("q[0]", "q[1]", "q[2]", "q[3]")


def _items(name: str, n: int = 3) -> tuple[str, ...]:
    """pyulog's names of an array field's items: position[0], position[1], …"""
    return tuple(f"{name}[{i}]" for i in range(n))


def _read_state(path: Path, topics: _Topics) -> _State:
    local = topics.get("vehicle_local_position")
    attitude = topics.get("vehicle_attitude")
    if attitude is not None and not attitude.has(*_Q_FIELDS):
        attitude = None
    angular = topics.get("vehicle_angular_velocity")
    if angular is not None and not angular.has(*_items("xyz")):
        angular = None
    odometry = topics.get("vehicle_odometry")
    rates = angular or (
        attitude if attitude is not None and attitude.has(*_ATTITUDE_RATES) else None
    )
    if local is not None and attitude is not None and rates is not None:
        state = _from_local_position(local, attitude, rates)
    elif odometry is not None:
        state = _from_odometry(path, odometry)
    else:
        present = [n for n in _STATE_TOPICS if topics.get(n) is not None]
        others = len(topics.names()) - len(present)
        found = ", ".join(present) or "none of them"
        found += f" (+{others} other topic{'s' if others != 1 else ''})"
        if local is None:
            need = "vehicle position (needs vehicle_local_position or vehicle_odometry"
        elif attitude is None:
            need = "vehicle attitude (needs vehicle_attitude or vehicle_odometry"
        else:
            need = (
                "body rates (needs vehicle_angular_velocity, rollspeed/pitchspeed/yawspeed in "
                "vehicle_attitude, or vehicle_odometry"
            )
        raise UlogError(f"{path}: no {need}; found: {found})")
    return _finite_states(path, state)


def _hold(sample_time_us: IntArray, time_us: IntArray) -> NDArray[np.intp]:
    """Index of the latest sample at or before each time (−1 where there is none)."""
    return np.searchsorted(sample_time_us, time_us, side="right") - 1


_LOCAL_COUNTERS: Final = (
    ("xy", "xy_reset_counter"),
    ("z", "z_reset_counter"),
    ("vxy", "vxy_reset_counter"),
    ("vz", "vz_reset_counter"),
    ("heading", "heading_reset_counter"),
)


def _flags(series: _Series, *names: str) -> BoolArray:
    """All the named flags set, True where the topic does not log them."""
    valid = np.ones(len(series), dtype=bool)
    for name in names:
        if series.has(name):
            valid &= series.column(name) != 0
    return valid


def _from_local_position(local: _Series, attitude: _Series, rates: _Series) -> _State:
    held_attitude = _hold(attitude.time_us, local.time_us)
    held_rates = _hold(rates.time_us, local.time_us)
    keep = np.flatnonzero((held_attitude >= 0) & (held_rates >= 0))
    time_us = local.time_us[keep]
    i_att, i_rates = held_attitude[keep], held_rates[keep]
    rate_fields = _ATTITUDE_RATES if rates is attitude else _items("xyz")
    counters = {
        k: local.column(f)[keep].astype(np.uint8) for k, f in _LOCAL_COUNTERS if local.has(f)
    }
    if attitude.has("quat_reset_counter"):
        counters["quat"] = attitude.column("quat_reset_counter")[i_att].astype(np.uint8)
    notes = []
    if keep.shape[0] < len(local):
        notes.append(
            f"{len(local) - keep.shape[0]} position samples before the first attitude or rates "
            "sample dropped"
        )
    position = local.floats(("x", "y", "z"))[keep]
    velocity = local.floats(("vx", "vy", "vz"))[keep]
    return _State(
        time_us=time_us,
        position_ned_m=position,
        velocity_ned_m_s=velocity,
        q_wxyz=attitude.floats(_Q_FIELDS)[i_att],
        rates_frd_rad_s=rates.floats(rate_fields)[i_rates],
        position_valid=_flags(local, "xy_valid", "z_valid")[keep],
        velocity_valid=_flags(local, "v_xy_valid", "v_z_valid")[keep],
        counters=counters,
        delta_xy_m=local.floats(_items("delta_xy", 2))[keep]
        if local.has(*_items("delta_xy", 2))
        else None,
        delta_z_m=local.column("delta_z")[keep].astype(np.float64)
        if local.has("delta_z")
        else None,
        sources={
            "position": local.name,
            "velocity": local.name,
            "attitude": attitude.name,
            "rates": rates.name,
        },
        notes=notes,
        hold_age_max_us={
            series.name: int(np.max(time_us - series.time_us[at], initial=0))
            for series, at in ((attitude, i_att), (rates, i_rates))
        },
    )


@dataclass(frozen=True)
class _OdometryLayout:
    """One generation of vehicle_odometry: its fields and the frame codes this module reads."""

    name: str
    position: tuple[str, ...]
    velocity: tuple[str, ...]
    rates: tuple[str, ...]
    pose_frame: str
    pose_ned: frozenset[int]
    velocity_ned: frozenset[int]
    velocity_body: frozenset[int]
    unknown: frozenset[int]  # frame codes meaning "not known": the samples are invalid
    frame_names: Mapping[int, str]


_OLD_ODOMETRY: Final = "PX4 1.11–1.13"
_NEW_FRAME_NAMES: Final = {
    0: "UNKNOWN",
    1: "NED",
    2: "FRD (world, arbitrary heading)",
    3: "BODY_FRD",
}
_ODOMETRY_LAYOUTS: Final = (
    _OdometryLayout(
        name="PX4 ≥ 1.14",
        position=_items("position"),
        velocity=_items("velocity"),
        rates=_items("angular_velocity"),
        pose_frame="pose_frame",
        pose_ned=frozenset({1}),
        velocity_ned=frozenset({1}),
        velocity_body=frozenset({3}),
        unknown=frozenset({0}),
        frame_names=_NEW_FRAME_NAMES,
    ),
    _OdometryLayout(
        name="2022 main (position[3] with local_frame)",
        position=_items("position"),
        velocity=_items("velocity"),
        rates=_items("angular_velocity"),
        pose_frame="local_frame",
        pose_ned=frozenset({1}),
        velocity_ned=frozenset({1}),
        velocity_body=frozenset({3}),
        unknown=frozenset({0}),
        frame_names=_NEW_FRAME_NAMES,
    ),
    _OdometryLayout(
        name=_OLD_ODOMETRY,
        position=("x", "y", "z"),
        velocity=("vx", "vy", "vz"),
        rates=_ATTITUDE_RATES,
        pose_frame="local_frame",
        pose_ned=frozenset({0}),
        velocity_ned=frozenset({0, 1}),  # 1: ekf2's NED velocity labelled LOCAL_FRAME_FRD
        velocity_body=frozenset({3}),
        unknown=frozenset(),
        frame_names={
            0: "LOCAL_FRAME_NED",
            1: "LOCAL_FRAME_FRD",
            2: "LOCAL_FRAME_OTHER",
            3: "BODY_FRAME_FRD",
        },
    ),
)


def _frame_codes(
    path: Path,
    odometry: _Series,
    field_name: str,
    layout: _OdometryLayout,
    accepted: frozenset[int],
) -> NDArray[np.int64]:
    codes = odometry.column(field_name).astype(np.int64)
    refused = sorted(set(np.unique(codes).tolist()) - accepted - layout.unknown)
    if refused:
        code = refused[0]
        read = ", ".join(f"{c} {layout.frame_names.get(c, '?')}" for c in sorted(accepted))
        raise UlogError(
            f"{path}: vehicle_odometry ({layout.name}): {field_name} {code} "
            f"({layout.frame_names.get(code, 'not a known frame')}) is not read; "
            f"only {read}"
        )
    return codes


def _from_odometry(path: Path, odometry: _Series) -> _State:
    layout = next(
        (
            lay
            for lay in _ODOMETRY_LAYOUTS
            if odometry.has(*lay.position, *lay.velocity, *lay.rates, *_Q_FIELDS, lay.pose_frame)
            and odometry.has("velocity_frame")
        ),
        None,
    )
    if layout is None:
        fields = ", ".join(sorted(odometry.columns))
        raise UlogError(
            f"{path}: vehicle_odometry has none of the known layouts (fields: {fields})"
        )
    pose_codes = _frame_codes(path, odometry, layout.pose_frame, layout, layout.pose_ned)
    velocity_codes = _frame_codes(
        path, odometry, "velocity_frame", layout, layout.velocity_ned | layout.velocity_body
    )
    q = odometry.floats(_Q_FIELDS)
    position = odometry.floats(layout.position)
    position[np.isin(pose_codes, list(layout.unknown))] = np.nan
    velocity = odometry.floats(layout.velocity)
    body = np.isin(velocity_codes, list(layout.velocity_body))
    if body.any():
        velocity[body] = _rotate_frd_to_ned(_normalised(q[body]), velocity[body])
    velocity[np.isin(velocity_codes, list(layout.unknown))] = np.nan
    notes = [f"vehicle_odometry read as the {layout.name} layout"]
    if body.any():
        notes.append(f"{int(body.sum())} odometry velocities rotated from body FRD to NED")
    if layout.name == _OLD_ODOMETRY and bool((velocity_codes == 1).any()):
        notes.append(
            "odometry velocity_frame 1 (LOCAL_FRAME_FRD) read as NED, as ekf2 1.11–1.13 fills it"
        )
    counters = {}
    if odometry.has("reset_counter"):
        counters["odometry"] = odometry.column("reset_counter").astype(np.uint8)
    else:
        notes.append("vehicle_odometry logs no reset_counter: no resets can be seen")
    return _State(
        time_us=odometry.time_us,
        position_ned_m=position,
        velocity_ned_m_s=velocity,
        q_wxyz=q,
        rates_frd_rad_s=odometry.floats(layout.rates),
        position_valid=np.ones(len(odometry), dtype=bool),  # no flags: finiteness decides
        velocity_valid=np.ones(len(odometry), dtype=bool),
        counters=counters,
        delta_xy_m=None,
        delta_z_m=None,
        sources={role: odometry.name for role in ("position", "velocity", "attitude", "rates")},
        notes=notes,
        hold_age_max_us={},
    )


def _finite_states(path: Path, state: _State) -> _State:
    """Drops states whose attitude or rates cannot be sent; NaN position or velocity → invalid."""
    norm = np.linalg.norm(state.q_wxyz, axis=1)
    usable = (
        np.isfinite(state.q_wxyz).all(axis=1)
        & (norm > 1e-6)
        & np.isfinite(state.rates_frd_rad_s).all(axis=1)
    )
    kept = state.take(np.flatnonzero(usable))
    if kept.time_us.shape[0] == 0:
        raise UlogError(
            f"{path}: no state with a finite attitude and body rates "
            f"(from {state.sources['attitude']} and {state.sources['rates']})"
        )
    if not usable.all():
        state.notes.append(
            f"{int((~usable).sum())} states without a finite attitude or rates dropped"
        )
    finite_position = np.isfinite(kept.position_ned_m).all(axis=1)
    if not finite_position.any():
        raise UlogError(
            f"{path}: no state with a finite position (from {state.sources['position']})"
        )
    return dataclasses.replace(
        kept,
        q_wxyz=_normalised(kept.q_wxyz),
        position_valid=kept.position_valid & finite_position,
        velocity_valid=kept.velocity_valid & np.isfinite(kept.velocity_ned_m_s).all(axis=1),
    )


def _normalised(q_wxyz: FloatArray) -> FloatArray:
    return np.asarray(q_wxyz / np.linalg.norm(q_wxyz, axis=1, keepdims=True), np.float64)


def _rotate_frd_to_ned(q_wxyz: FloatArray, v_frd: FloatArray) -> FloatArray:
    """v_ned = R(q) v_frd row by row, for unit quaternions (scalar first, body FRD → NED)."""
    w = q_wxyz[:, :1]
    u = q_wxyz[:, 1:]
    t = 2.0 * np.cross(u, v_frd)
    return np.asarray(v_frd + w * t + np.cross(u, t), dtype=np.float64)


def _yaw_rad(q_wxyz: FloatArray) -> FloatArray:
    """ZYX yaw of unit quaternions (w, x, y, z), rad."""
    w, x, y, z = q_wxyz.T
    return np.asarray(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)), np.float64)


# --- derived ---------------------------------------------------------------------------------


def _reset_counter(counters: Mapping[str, CounterArray], n: int) -> CounterArray:
    total = np.zeros(n, dtype=np.uint32)
    for counter in counters.values():
        total += counter
    return (total % 256).astype(np.uint8)


def _resets(state: _State) -> tuple[EstimatorReset, ...]:
    if not state.counters or state.time_us.shape[0] < 2:
        return ()
    kinds = list(state.counters)
    moved = np.stack([c[1:] != c[:-1] for c in state.counters.values()])  # (kinds, N − 1)
    resets = []
    for step in np.flatnonzero(moved.any(axis=0)):
        i = int(step) + 1
        which = tuple(k for k, m in zip(kinds, moved[:, step], strict=True) if m)
        resets.append(EstimatorReset(int(state.time_us[i]), which, _reset_delta(state, i, which)))
    return tuple(resets)


def _reset_delta(
    state: _State, i: int, kinds: tuple[str, ...]
) -> tuple[float, float, float] | None:
    xy, z = "xy" in kinds, "z" in kinds
    if not (xy or z) or (xy and state.delta_xy_m is None) or (z and state.delta_z_m is None):
        return None
    dx = dy = dz = 0.0
    if xy and state.delta_xy_m is not None:
        dx, dy = float(state.delta_xy_m[i, 0]), float(state.delta_xy_m[i, 1])
    if z and state.delta_z_m is not None:
        dz = float(state.delta_z_m[i])
    return (dx, dy, dz)


def _gaps(
    time_us: IntArray, threshold_us: int, topics: _Topics, dropout_times_us: Sequence[int]
) -> tuple[Gap, ...]:
    long = np.flatnonzero(np.diff(time_us) > threshold_us)
    if long.shape[0] == 0:
        return ()
    starts, ends = time_us[long], time_us[long + 1]
    # What other topics logged next to the gap's two states (the same estimator cycle) does
    # not make it a pause of the position topic alone: only its interior counts.
    margin = np.minimum(threshold_us, (ends - starts) // 4)
    logged_inside = np.zeros(long.shape[0], dtype=np.int64)
    for stamps in topics.all_times_us:
        logged_inside += np.searchsorted(stamps, ends - margin, "left") - np.searchsorted(
            stamps, starts + margin, "right"
        )
    drops = np.sort(np.asarray(dropout_times_us, dtype=np.int64))
    dropped = np.searchsorted(drops, ends, "right") - np.searchsorted(drops, starts, "left")
    return tuple(
        Gap(int(s), int(e), "dropout" if d > 0 else "state" if n > 0 else "silent")
        for s, e, d, n in zip(starts, ends, dropped, logged_inside, strict=True)
    )


@dataclass(frozen=True)
class _Setpoints:
    time_us: IntArray
    position_ned_m: FloatArray
    yaw_rad: FloatArray
    source: str
    filled: int


_SETPOINT_POSITIONS: Final = (("x", "y", "z"), _items("position"))


def _read_setpoints(topics: _Topics, state: _State, lag_us: int, lag_s: float) -> _Setpoints:
    # The fallback walks the states with a finite position (an invalid one still is where the
    # estimator put the vehicle); the yaw comes from every state's attitude.
    with_position = np.flatnonzero(np.isfinite(state.position_ned_m).all(axis=1))
    yaw = _yaw_rad(state.q_wxyz)
    fallback_name = f"position {float(lag_s)} s earlier"

    def fallback(time_us: IntArray) -> tuple[FloatArray, FloatArray]:
        at = np.maximum(_hold(state.time_us, time_us - lag_us), 0)
        at_position = np.maximum(_hold(state.time_us[with_position], time_us - lag_us), 0)
        return state.position_ned_m[with_position[at_position]], yaw[at]

    for name in ("vehicle_local_position_setpoint", "trajectory_setpoint"):
        series = topics.get(name)
        if series is None:
            continue
        fields = next((f for f in _SETPOINT_POSITIONS if series.has(*f)), None)
        if fields is None:
            continue
        position = series.floats(fields)
        if not np.isfinite(position).any():
            continue
        setpoint_yaw = (
            series.column("yaw").astype(np.float64)
            if series.has("yaw")
            else np.full(len(series), np.nan)
        )
        fill_position, fill_yaw = fallback(series.time_us)
        missing_position = ~np.isfinite(position)
        missing_yaw = ~np.isfinite(setpoint_yaw)
        position[missing_position] = fill_position[missing_position]
        setpoint_yaw[missing_yaw] = fill_yaw[missing_yaw]
        return _Setpoints(
            time_us=series.time_us,
            position_ned_m=position,
            yaw_rad=setpoint_yaw,
            source=name,
            filled=int(missing_position.sum() + missing_yaw.sum()),
        )
    position, fill_yaw = fallback(state.time_us)
    return _Setpoints(state.time_us, position, fill_yaw, fallback_name, 0)


_ARMING_STATE_ARMED: Final = 2  # vehicle_status.ARMING_STATE_ARMED in every PX4 1.x


def _read_modes(topics: _Topics, first_state_us: int) -> tuple[tuple[ModeSample, ...], str]:
    status = topics.get("vehicle_status")
    if status is None or not status.has("nav_state", "arming_state"):
        return (ModeSample(first_state_us, 0, False),), "none (no vehicle_status: MANUAL, disarmed)"
    nav_state = status.column("nav_state").astype(np.int64)
    armed = status.column("arming_state") == _ARMING_STATE_ARMED
    changed = np.flatnonzero(
        np.concatenate(([True], (nav_state[1:] != nav_state[:-1]) | (armed[1:] != armed[:-1])))
    )
    samples = tuple(
        ModeSample(int(status.time_us[i]), int(nav_state[i]), bool(armed[i])) for i in changed
    )
    return samples, status.name


def _messages(ulog: Any) -> tuple[tuple[int, int, str], ...]:
    logged = [
        *ulog.logged_messages,
        *(m for ms in ulog.logged_messages_tagged.values() for m in ms),
    ]
    rows = [(int(m.timestamp), _syslog_level(int(m.log_level)), str(m.message)) for m in logged]
    return tuple(sorted(rows, key=lambda row: row[0]))


def _syslog_level(ulog_level: int) -> int:
    # ULog levels are the ASCII digits '0'–'7' (syslog, as MAVLink severities): give the digit.
    digit = ulog_level - ord("0")
    return digit if 0 <= digit <= 7 else ulog_level


def _log_span(
    ulog: Any, topics: _Topics, messages: Sequence[tuple[int, int, str]]
) -> tuple[int, int]:
    stamps = [int(t[i]) for t in topics.all_times_us if t.shape[0] for i in (0, -1)]
    stamps += [t for t, _, _ in messages if t > 0]
    stamps += [int(d.timestamp) for d in ulog.dropouts if d.timestamp > 0]
    if not stamps:
        stamps = [int(ulog.start_timestamp)]
    return min(stamps), max(stamps)


def _px4_version(info: Mapping[str, Any]) -> str:
    release = info.get("ver_sw_release")
    if isinstance(release, int) and release >> 8:
        major, minor, patch, kind = ((release >> shift) & 0xFF for shift in (24, 16, 8, 0))
        # 0xAABBCCTT: TT below 64 development, ≥ 64 alpha, ≥ 128 beta, ≥ 192 RC, 255 release.
        suffix = ""
        if 64 <= kind < 255:
            suffix = " (alpha)" if kind < 128 else " (beta)" if kind < 192 else " (RC)"
        return f"v{major}.{minor}.{patch}{suffix}"
    branch = info.get("ver_sw_branch")
    return branch if isinstance(branch, str) and branch else "unknown"


def _version_notes(ulog: Any) -> list[str]:
    info = ulog.msg_info_dict
    release = info.get("ver_sw_release")
    notes = []
    if isinstance(release, int) and release >> 8 and (release & 0xFF) < 64:
        notes.append(f"development build (ver_sw_branch {info.get('ver_sw_branch', '?')})")
    if getattr(ulog, "file_corruption", False):  # pyulog ≥ 1.1
        notes.append("pyulog found corrupt data in the file and skipped it")
    return notes


# --- dropouts in file order ------------------------------------------------------------------

_HEADER: Final = struct.Struct("<HB")
_FIELD_BYTES: Final = {
    "int8_t": 1, "uint8_t": 1, "bool": 1, "char": 1, "int16_t": 2, "uint16_t": 2,
    "int32_t": 4, "uint32_t": 4, "float": 4, "int64_t": 8, "uint64_t": 8, "double": 8,
}  # fmt: skip
_RECENT_STAMPS: Final = 16
_ULOG_HEADER_BYTES: Final = 16


def _timestamp_offset(formats: Mapping[str, Any], name: str) -> int | None:
    """Byte offset of a format's uint64 ``timestamp``; None after a nested type or without."""
    message_format = formats.get(name)
    if message_format is None:
        return None
    offset = 0
    for type_name, array_size, field_name in message_format.fields:
        if field_name == "timestamp":
            return offset if type_name == "uint64_t" else None
        size = _FIELD_BYTES.get(type_name)
        if size is None:
            return None
        offset += size * max(array_size, 1)
    return None


def _dropout_times_in_file(path: Path, ulog: Any) -> list[int] | None:
    """Each dropout's time from the file's message order (see the module); None if the walk
    does not find pyulog's dropouts (a corrupt or appended file)."""
    if not ulog.dropouts:
        return []
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    offsets: dict[int, int] = {}
    recent: deque[int] = deque(maxlen=_RECENT_STAMPS)
    times: list[int] = []
    position = _ULOG_HEADER_BYTES
    while position + _HEADER.size <= len(raw):
        size, kind = _HEADER.unpack_from(raw, position)
        body = position + _HEADER.size
        position = body + size
        if position > len(raw):
            break
        if kind == ord("A") and size > 3:
            msg_id = struct.unpack_from("<H", raw, body + 1)[0]
            name = raw[body + 3 : position].decode("utf-8", "replace")
            offset = _timestamp_offset(ulog.message_formats, name)
            if offset is not None:
                offsets[msg_id] = offset
        elif kind == ord("D") and size >= 2:
            offset = offsets.get(struct.unpack_from("<H", raw, body)[0])
            if offset is not None and body + 2 + offset + 8 <= position:
                recent.append(struct.unpack_from("<Q", raw, body + 2 + offset)[0])
        elif kind == ord("O"):
            # The logger writes dropouts only once logging has started: not before the header's
            # start, which data written at the start (topics' last values) can precede.
            logger_time_us = int(np.median(recent)) if recent else 0
            times.append(max(logger_time_us, int(ulog.start_timestamp)))
    return times if len(times) == len(ulog.dropouts) else None


# --- checks ----------------------------------------------------------------------------------


def _armed_fraction(flight: Flight) -> float:
    mode_times = np.array([m.time_us for m in flight.modes], dtype=np.int64)
    armed = np.array([m.armed for m in flight.modes])
    at = _hold(mode_times, flight.time_us)
    return float(np.mean(np.where(at >= 0, armed[np.maximum(at, 0)], False)))


def _check_flight(flight: Flight) -> None:
    n = flight.time_us.shape[0] if flight.time_us.ndim == 1 else -1
    k = flight.setpoint_time_us.shape[0] if flight.setpoint_time_us.ndim == 1 else -1
    arrays: dict[str, tuple[NDArray[Any], tuple[int, ...], type]] = {
        "time_us": (flight.time_us, (n,), np.int64),
        "position_ned_m": (flight.position_ned_m, (n, 3), np.float64),
        "velocity_ned_m_s": (flight.velocity_ned_m_s, (n, 3), np.float64),
        "q_wxyz": (flight.q_wxyz, (n, 4), np.float64),
        "rates_frd_rad_s": (flight.rates_frd_rad_s, (n, 3), np.float64),
        "position_valid": (flight.position_valid, (n,), np.bool_),
        "velocity_valid": (flight.velocity_valid, (n,), np.bool_),
        "reset_counter": (flight.reset_counter, (n,), np.uint8),
        "setpoint_time_us": (flight.setpoint_time_us, (k,), np.int64),
        "setpoint_position_ned_m": (flight.setpoint_position_ned_m, (k, 3), np.float64),
        "setpoint_yaw_rad": (flight.setpoint_yaw_rad, (k,), np.float64),
    }
    for name, (array, shape, dtype) in arrays.items():
        if not isinstance(array, np.ndarray) or array.shape != shape or array.dtype != dtype:
            got = getattr(array, "shape", None), getattr(array, "dtype", type(array).__name__)
            raise ValueError(f"Flight.{name}: expected {dtype.__name__} {shape}, got {got}")
    problems = [
        (n < 1, "no state"),
        (k < 1, "no set-point"),
        (bool(np.any(np.diff(flight.time_us) <= 0)), "time_us is not strictly increasing"),
        (not np.isfinite(flight.q_wxyz).all(), "q_wxyz is not finite"),
        (not np.allclose(np.linalg.norm(flight.q_wxyz, axis=1), 1.0), "q_wxyz is not unit"),
        (not np.isfinite(flight.rates_frd_rad_s).all(), "rates_frd_rad_s is not finite"),
        (bool(np.any(flight.position_valid & ~np.isfinite(flight.position_ned_m).all(axis=1))),
         "a valid position is not finite"),
        (bool(np.any(flight.velocity_valid & ~np.isfinite(flight.velocity_ned_m_s).all(axis=1))),
         "a valid velocity is not finite"),
        (not np.isfinite(flight.setpoint_position_ned_m).all(), "a set-point is not finite"),
        (not np.isfinite(flight.setpoint_yaw_rad).all(), "a set-point yaw is not finite"),
        (not flight.modes, "no mode sample"),
        (any(g.kind not in GAP_KINDS for g in flight.gaps), "unknown gap kind"),
    ]  # fmt: skip
    for failed, what in problems:
        if failed:
            raise ValueError(f"Flight {flight.path}: {what}")
    for array, _, _ in arrays.values():
        array.flags.writeable = False
