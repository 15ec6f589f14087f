"""Ground-truth logs: ``truth.csv`` (one row per control period) and ``events.csv``.

Both are written line-buffered, so a killed run leaves readable files. Floats are written with
``repr`` (shortest exact round trip), so two runs with equal numbers give identical bytes.
Columns are listed in :data:`TRUTH_COLUMNS` and documented in docs/sitl.md.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

logger = logging.getLogger(__name__)

_STATE = [
    "x_ned_m", "y_ned_m", "z_ned_m",
    "vx_ned_m_s", "vy_ned_m_s", "vz_ned_m_s",
    "roll_rad", "pitch_rad", "yaw_rad",
    "p_frd_rad_s", "q_frd_rad_s", "r_frd_rad_s",
]  # fmt: skip
_THRUST = [f"T{i}{axis}_n" for i in (1, 2, 3) for axis in ("x", "y", "z")]
_ACTUATORS = ["fan1_n", "fan2_n", "fan3_n"] + [f"flap{i}{ab}_rad" for i in (1, 2, 3) for ab in "ab"]
_COMMANDS = [name.replace("_n", "_cmd_n").replace("_rad", "_cmd_rad") for name in _ACTUATORS]
_RAW = [f"g0_{i}" for i in range(3)] + [f"g1_{i}" for i in range(6)]


def truth_columns(
    input_names: Sequence[str], actuator_names: Sequence[str], n_motors: int, n_servos: int
) -> tuple[str, ...]:
    """The columns of a vehicle's truth.csv: the model's input, the actuators, their commands
    (``…_cmd_n``, ``…_cmd_rad``) and the raw offboard controls (``g0_i`` motors, ``g1_i``
    servos); the Flying Platform's are :data:`TRUTH_COLUMNS`."""
    commands = [n.replace("_n", "_cmd_n").replace("_rad", "_cmd_rad") for n in actuator_names]
    raw = [f"g0_{i}" for i in range(n_motors)] + [f"g1_{i}" for i in range(n_servos)]
    return (
        *_HEAD,
        *_STATE,
        *input_names,
        *actuator_names,
        *commands,
        *raw,
        *_TAIL,
    )


_HEAD = ("t_s", "scenario_t_s", "mode", "armed", "failsafe", "on_ground")
_TAIL = (
    "sp_x_ned_m",
    "sp_y_ned_m",
    "sp_z_ned_m",
    "sp_yaw_rad",
    "force_x_ned_n",
    "force_y_ned_n",
    "force_z_ned_n",
    "dropout",
    "setpoints_rx",
    "tx_dropped_frames",
)
TRUTH_COLUMNS: tuple[str, ...] = truth_columns(_THRUST, _ACTUATORS, 3, 6)
"""Columns of the Flying Platform's truth.csv, in order."""

EVENT_COLUMNS = ("t_s", "scenario_t_s", "event", "detail")


def _fmt(value: object) -> str:
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


@dataclass
class TruthLog:
    """Open truth.csv and events.csv in ``log_dir`` (created if needed).

    ``columns``: truth.csv's header (:func:`truth_columns`; default the Flying Platform's).
    """

    log_dir: Path
    columns: tuple[str, ...] = TRUTH_COLUMNS

    def __post_init__(self) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self._truth: TextIO = open(self.log_dir / "truth.csv", "w", buffering=1)  # noqa: SIM115
        self._events: TextIO = open(self.log_dir / "events.csv", "w", buffering=1)  # noqa: SIM115
        self._truth.write(",".join(self.columns) + "\n")
        self._events.write(",".join(EVENT_COLUMNS) + "\n")

    def row(self, values: Sequence[object]) -> None:
        """Write one truth row (``len(columns)`` values)."""
        if len(values) != len(self.columns):
            raise ValueError(f"expected {len(self.columns)} values, got {len(values)}")
        self._truth.write(",".join(_fmt(v) for v in values) + "\n")

    def event(self, time_s: float, scenario_time_s: float, name: str, detail: str = "") -> None:
        """Write one event row."""
        detail = detail.replace(",", ";")
        self._events.write(f"{_fmt(time_s)},{_fmt(scenario_time_s)},{name},{detail}\n")

    def close(self) -> None:
        """Flush and close both files."""
        for f in (self._truth, self._events):
            if not f.closed:
                f.flush()
                f.close()
