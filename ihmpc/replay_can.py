"""``ihmpc replay`` of DroneCAN commands: the replayed inputs through the CAN node's conversion,
compared with the commands decoded from a candump log (module docstring of :mod:`ihmpc.replay`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from mpc.models.actuator_controls import ActuatorLayout

from .flightlog import find_one

FloatArray = npt.NDArray[np.float64]

FLAP_NAMES = tuple(f"flap {i}{ab}" for i in (1, 2, 3) for ab in "ab")


def json_fields(fields: dict[str, Any]) -> dict[str, Any]:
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
        out = json_fields(dict(self.__dict__))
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
    controls: FloatArray, layout: ActuatorLayout
) -> tuple[npt.NDArray[np.int64], FloatArray]:
    """RawCommand values (n, M) and servo angles (n, S) the CAN node makes of the controls."""
    from daemon.can.node import command_values

    n = len(controls)
    fans = np.zeros((n, layout.n_motors), dtype=np.int64)
    flaps = np.full((n, layout.n_servos), np.nan)
    for k in range(n):
        c = controls[k]
        if not np.isfinite(c).all():
            continue
        motors, servos = command_values(c, layout)
        fans[k] = motors
        flaps[k] = servos
    return fans, flaps


def compare_commands(
    *,
    controls: FloatArray,
    mine: npt.NDArray[np.int64],
    can_log: Path,
    theirs: npt.NDArray[np.int64],
    config: Path,
    max_fan_thrust_n: float,
    max_flap_rad: float,
    tolerance_quanta: float,
    layout: ActuatorLayout | None = None,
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
    # The log's last command cut between its frames (the bus or the process went away in the
    # middle of the tick's transfers: its servo angles are missing) is not a deviation.
    if len(cmds) and cmds.servo_rad.shape[1] and np.isnan(cmds.servo_rad[-1]).all():
        have &= theirs != len(cmds) - 1
    mine, theirs = mine[have], theirs[have]
    if layout is None:  # the Flying Platform's 3 fans and 6 flaps
        layout = ActuatorLayout(np.full(3, max_fan_thrust_n), np.full(6, max_flap_rad))
    fans, flaps = _expected_can(controls[mine], layout)
    rec_fans = cmds.motor_raw[theirs]
    rec_flaps = cmds.servo_rad[theirs]
    fan_dev = np.abs(fans - rec_fans)
    flap_dev = np.abs(flaps - rec_flaps)
    flap_dev[~np.isfinite(flap_dev)] = math.inf  # a flap missing from the log
    fq = flap_quantum_rad(max_flap_rad) if layout.n_servos else 0.0
    over = (fan_dev.max(axis=1, initial=0) > tolerance_quanta) | (
        flap_dev.max(axis=1, initial=0.0) > tolerance_quanta * fq * (1 + 1e-9)
    )
    n = len(mine)
    if n:
        kf, jf = np.unravel_index(int(np.argmax(fan_dev)), fan_dev.shape)
        fan_part = (
            int(fan_dev[kf, jf]), int(mine[kf]), f"fan {jf + 1}",
            (int(fans[kf, jf]), int(rec_fans[kf, jf])),
        )  # fmt: skip
        if layout.n_servos:
            kl, jl = np.unravel_index(int(np.argmax(flap_dev)), flap_dev.shape)
            name = FLAP_NAMES[jl] if layout.n_servos == 6 else f"servo {jl + 1}"
            flap_part = (
                float(flap_dev[kl, jl]), int(mine[kl]), name,
                (float(flaps[kl, jl]), float(rec_flaps[kl, jl])),
            )  # fmt: skip
        else:
            flap_part = (0.0, -1, "", (math.nan, math.nan))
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
