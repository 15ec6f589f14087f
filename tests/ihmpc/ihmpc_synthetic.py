"""Small synthetic log folders with known summary figures (no SITL, no daemon)."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from daemon.recorder import Recorder
from mpc.models.flying_platform import FlyingPlatform
from sitl.truthlog import TRUTH_COLUMNS, TruthLog

PERIOD_S = 0.01
ENGAGE_SIM_S = 1.0  # sim time of OFFBOARD engagement, s
DURATION_S = 5.0  # scenario time flown, s
SHIFT_S = 2.0  # set-point change, scenario s
BACK_IN_S = 1.0  # the error stays ≥ 0.05 m this long after the change, s
VIOLATION_N = 0.25  # one realized T_11 beyond its upper bound by this much, N


@dataclass(frozen=True)
class Expected:
    """The figures the synthetic folder must give."""

    rms_position_error_m: float
    max_position_error_m: float
    recovery_time_s: float
    input_bound_violation: float
    ticks: int
    missed_ticks: int
    certified_fraction: float
    solve_ms_max: float
    latency_ms_p50: float
    jitter_ms_max: float


def write_truth(folder: Path, *, recovers: bool = True) -> None:
    """truth.csv and events.csv: hover at (0, 0, -1.5), a shift to x = 1 at 2 s.

    Error: 0.03 / 0.04 m alternating in x on the settled part (scenario [4, 5) s: 2 s after
    the shift), 1 m for 1 s after the shift, then 0.03 m (or 0.2 m: never recovers).
    """
    model = FlyingPlatform()
    trim = model.trim_input()
    _, _, upper = model.input_constraints()
    log = TruthLog(folder)
    col = {name: i for i, name in enumerate(TRUTH_COLUMNS)}
    n_pre = round(ENGAGE_SIM_S / PERIOD_S)
    n = n_pre + round(DURATION_S / PERIOD_S) + 1
    for k in range(n):
        t = k * PERIOD_S
        st = t - ENGAGE_SIM_S if k >= n_pre else math.nan
        row: list[object] = [0.0] * len(TRUTH_COLUMNS)
        row[col["t_s"]] = t
        row[col["scenario_t_s"]] = st
        row[col["mode"]] = "OFFBOARD" if k >= n_pre else "AUTO_LOITER"
        row[col["armed"]] = True
        row[col["failsafe"]] = False
        row[col["on_ground"]] = False
        sp_x = 1.0 if (not math.isnan(st) and st >= SHIFT_S - 1e-9) else 0.0
        if math.isnan(st) or st < SHIFT_S - 1e-9:
            err = 0.03 if k % 2 else 0.04
        elif st < SHIFT_S + BACK_IN_S - 1e-9:
            err = 1.0
        else:
            err = (0.03 if k % 2 else 0.04) if recovers else 0.2
        row[col["x_ned_m"]] = sp_x - err
        row[col["z_ned_m"]] = -1.5
        row[col["sp_x_ned_m"]] = sp_x
        row[col["sp_z_ned_m"]] = -1.5
        for j, name in enumerate(f"T{i}{a}_n" for i in (1, 2, 3) for a in "xyz"):
            row[col[name]] = float(trim[j])
        applied = trim.copy()
        if k == n_pre + 250:  # scenario 2.5 s: fan 1's side thrust beyond its bound
            applied[0] = float(trim[0] + upper[0] + VIOLATION_N)
            row[col["T1x_n"]] = applied[0]
        fans, flaps = model.thrust_to_actuators(applied)
        for i in (1, 2, 3):
            row[col[f"fan{i}_n"]] = float(trim[3 * i - 1])
            row[col[f"fan{i}_cmd_n"]] = float(fans[i - 1])
            for j, ab in enumerate("ab"):
                row[col[f"flap{i}{ab}_cmd_rad"]] = float(flaps[i - 1, j])
        log.row(row)
    log.event(0.0, math.nan, "setpoint", "(0.0; 0.0; -1.5) yaw 0.0")
    log.event(ENGAGE_SIM_S, 0.0, "offboard_engaged")
    log.event(ENGAGE_SIM_S + SHIFT_S, SHIFT_S, "setpoint", "(1.0; 0.0; -1.5) yaw 0.0")
    log.close()


def write_setpoint_track(
    folder: Path,
    setpoints: Sequence[tuple[float, tuple[float, float, float]]],
    error_m: Callable[[float], float],
    duration_s: float,
) -> None:
    """truth.csv only: 1 s of PX4 hold 3 m off, then ``duration_s`` of OFFBOARD.

    ``setpoints`` are ``(scenario time s, NED m)``, sorted, the first at 0; the vehicle is
    ``error_m(t)`` metres north of the set-point in force at scenario time ``t``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    log = TruthLog(folder)
    col = {name: i for i, name in enumerate(TRUTH_COLUMNS)}
    n_pre = round(ENGAGE_SIM_S / PERIOD_S)
    for k in range(n_pre + round(duration_s / PERIOD_S) + 1):
        st = (k - n_pre) * PERIOD_S if k >= n_pre else math.nan
        flown = k >= n_pre
        active = [p for t, p in setpoints if t <= st + 1e-9][-1] if flown else setpoints[0][1]
        err = error_m(st) if flown else 3.0
        row: list[object] = [0.0] * len(TRUTH_COLUMNS)
        row[col["t_s"]] = k * PERIOD_S
        row[col["scenario_t_s"]] = st
        row[col["mode"]] = "OFFBOARD" if k >= n_pre else "AUTO_LOITER"
        for axis, value in zip("xyz", active, strict=True):
            row[col[f"{axis}_ned_m"]] = value + (err if axis == "x" else 0.0)
            row[col[f"sp_{axis}_ned_m"]] = value
        log.row(row)
    log.close()


def write_ticks(folder: Path) -> None:
    """A tick log: 10 WAIT_STATE, 100 ACTIVE (5 uncertified, one with 2 missed deadlines),
    5 HOLD, 5 FAILSAFE; no .tlog, so the ACTIVE span is the flight."""
    rec = Recorder(folder, tlog=False, header={"period_s": PERIOD_S, "lockstep": False})
    modes = [1] * 10 + [2] * 100 + [3] * 5 + [4] * 5
    for k, mode in enumerate(modes):
        row = rec.next_row()
        a = k - 10  # index among the ACTIVE ticks
        active = mode == 2
        row["t_s"] = 100.0 + k * PERIOD_S
        row["tick"] = k
        row["mode"] = mode
        row["status"] = (1 if a % 20 == 0 else 0) if active else (6 if mode == 3 else 255)
        row["certified"] = active and a % 20 != 0
        row["sent"] = mode in (2, 3)
        row["missed"] = 2 if a == 50 else 7 if k == 3 else 0
        row["lateness_s"] = 1e-5 * a if active else 0.5
        row["solve_time_s"] = 1e-5 * a if active else math.nan
        row["latency_s"] = 0.002 if active else math.nan
        row["compute_s"] = 0.001
        row["u"] = FlyingPlatform().trim_input()
        row["x"] = 0.0
        row["state"] = 0.0
        row["reference"] = 0.0
        row["actuators"] = 0.0
        rec.commit()
    rec.close()


def make_flight(folder: Path, *, recovers: bool = True) -> Expected:
    """Write a synthetic log folder; the figures it must give."""
    folder.mkdir(parents=True, exist_ok=True)
    write_truth(folder, recovers=recovers)
    write_ticks(folder)
    n_pre = round(ENGAGE_SIM_S / PERIOD_S)
    first = n_pre + round((SHIFT_S + 2.0) / PERIOD_S)  # 2 s after the shift
    last = n_pre + round(DURATION_S / PERIOD_S)
    settled = np.array([0.03 if k % 2 else 0.04 for k in range(first, last + 1)])
    return Expected(
        rms_position_error_m=float(np.sqrt(np.mean(settled**2))),
        max_position_error_m=0.04,
        recovery_time_s=BACK_IN_S,
        input_bound_violation=VIOLATION_N,
        ticks=100,
        missed_ticks=2,
        certified_fraction=0.95,
        solve_ms_max=0.99,
        latency_ms_p50=2.0,
        jitter_ms_max=0.99,
    )
