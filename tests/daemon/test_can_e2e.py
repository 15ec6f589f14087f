"""End to end with ``[output] backend = "can"``: ``ihmpcd`` and ``ihmpc-sitl --can-link`` as
subprocesses, lockstep; state over the MAVLink pty, commands over DroneCAN through python-can's
slcan interface on the second pty. The targets are those of the MAVLink output."""

from __future__ import annotations

import csv
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from test_e2e_sitl import ROOT, write_config

from daemon.can.backend import STOP_REPEATS
from daemon.can.log import read_commands
from daemon.supervisor import Mode
from daemon.ticklog import TickLog, read_tick_log

pytestmark = pytest.mark.slow
LIMIT = math.radians(12.0)


@dataclass
class CanFlight:
    rc: int
    stderr: str
    sitl_out: str
    log: TickLog
    can_log: Path
    truth: dict[str, np.ndarray]  # type: ignore[type-arg]


def _read_truth(path: Path) -> dict[str, np.ndarray]:  # type: ignore[type-arg]
    with path.open() as f:
        rows = list(csv.DictReader(f))
    out = {}
    for k in rows[0]:
        try:
            out[k] = np.array([float(r[k]) for r in rows])
        except ValueError:
            continue
    return out


def fly_can(tmp: Path, scenario: str, duration_s: float) -> CanFlight:
    link, can_link, logs, truth = tmp / "link", tmp / "can", tmp / "logs", tmp / "truth"
    cfg = write_config(tmp / "fly.toml", loop={"status_period_s": 0.5})
    out = tmp / "sitl.out"
    with out.open("wb") as f:
        sitl = subprocess.Popen(
            [sys.executable, "-m", "sitl", "--link", str(link), "--can-link", str(can_link),
             "--lockstep", "--scenario", scenario, "--duration", str(duration_s),
             "--log-dir", str(truth)],
            cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
        )  # fmt: skip
    t0 = time.monotonic()
    while not (link.exists() and can_link.exists()):
        assert time.monotonic() - t0 < 20 and sitl.poll() is None, out.read_text()
        time.sleep(0.02)
    daemon = subprocess.Popen(
        [sys.executable, "-m", "daemon", "--config", str(cfg), "--device", str(link),
         "--lockstep", "--log-dir", str(logs), "--output", "can", "--can-interface", "slcan",
         "--can-channel", str(can_link)],
        cwd=ROOT, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    try:
        assert sitl.wait(timeout=60) == 0, out.read_text()[-3000:]
        time.sleep(0.2)
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=20)
    finally:
        for p in (sitl, daemon):
            if p.poll() is None:
                p.kill()
                p.wait()
    (tick,) = logs.glob("*.ihtl")
    (can_log,) = logs.glob("*.log")
    return CanFlight(
        daemon.returncode, err.decode(), out.read_text(), read_tick_log(tick), can_log,
        _read_truth(truth / "truth.csv"),
    )  # fmt: skip


def _position_error(t: dict[str, np.ndarray]) -> np.ndarray:  # type: ignore[type-arg]
    pos = np.column_stack([t["x_ned_m"], t["y_ned_m"], t["z_ned_m"]])
    sp = np.column_stack([t["sp_x_ned_m"], t["sp_y_ned_m"], t["sp_z_ned_m"]])
    return np.linalg.norm(pos - sp, axis=1)  # type: ignore[no-any-return]


def _check_bounds(f: CanFlight) -> None:
    t = f.truth
    fans = np.column_stack([t[f"fan{i}_n"] for i in (1, 2, 3)])
    flaps = np.column_stack([t[f"flap{i}{ab}_rad"] for i in (1, 2, 3) for ab in "ab"])
    assert np.isfinite(fans).all() and (fans >= 0).all() and (fans <= 40.0 + 1e-9).all()
    assert (np.abs(flaps) <= LIMIT + 1e-9).all()
    cmds = read_commands(f.can_log)
    assert len(cmds) > 0
    assert (cmds.motor_raw >= 0).all() and (cmds.motor_raw <= 8191).all()
    r = f.log.records
    sent = r[r["sent"] == 1]
    assert (np.abs(sent["actuators"]) <= 1).all()
    # One RawCommand + ArrayCommand per sent tick, and the CAN log holds exactly what the tick
    # log says was commanded. Two races at the end of a lockstep run, both real: the SITL
    # exits (and its slcan pty dies) while the answer to its last state is queued — the tick
    # log's `sent` is "queued for the bus", and the daemon then logs the bus lost; or the
    # pty outlives the SIGTERM long enough for some of the stop sequence (zero thrust, cut
    # anywhere, test_can_transport checks it whole) to reach the bus.
    extra = len(cmds) - len(sent)
    assert -1 <= extra <= STOP_REPEATS, extra
    if extra < 0:
        assert "CAN bus lost" in f.stderr
        sent = sent[: len(cmds)]
    n, cmds_motor, cmds_servo = len(sent), cmds.motor_control, cmds.servo_rad
    cut = 0
    if n and not np.isfinite(cmds_servo[n - 1]).all():
        # The first race, cutting the last answer between its RawCommand and its
        # ArrayCommand (two writes on the slcan pty): that tick is not compared.
        assert "CAN bus lost" in f.stderr, f.stderr[-2000:]
        n, cut = n - 1, 1
        sent = sent[:n]
    assert (cmds.motor_raw[n + cut :] == 0).all()
    tail = cmds_servo[n + cut :]
    assert (np.isnan(tail) | (tail == 0.0)).all()
    assert np.isfinite(cmds_servo[:n]).all() and (np.abs(cmds_servo[:n]) <= LIMIT).all()
    assert cmds_motor[:n] == pytest.approx(sent["actuators"][:, :3], abs=2e-4)
    assert cmds_servo[:n] == pytest.approx(sent["actuators"][:, 8:14] * LIMIT, abs=2e-4)


@pytest.fixture(scope="module")
def hover(tmp_path_factory: pytest.TempPathFactory) -> CanFlight:
    return fly_can(tmp_path_factory.mktemp("can_hover"), "hover", 4.0)


@pytest.fixture(scope="module")
def shift(tmp_path_factory: pytest.TempPathFactory) -> CanFlight:
    return fly_can(tmp_path_factory.mktemp("can_shift"), "setpoint_shift", 4.5)


def test_lockstep_hover_over_can(hover: CanFlight) -> None:
    assert hover.rc == 0, hover.stderr[-3000:]
    assert "CAN engaged" in hover.sitl_out
    assert "timeouts=0" in hover.sitl_out  # every period got its CAN command in lockstep
    t = hover.truth
    flying = t["scenario_t_s"] >= 0
    err = _position_error(t)[flying]
    rms = float(np.sqrt((err**2).mean()))
    print(f"CAN lockstep hover: rms position error {rms * 1e3:.2f} mm over {flying.sum()} rows")
    assert rms <= 0.02
    sent_modes = hover.log.records["mode"][hover.log.records["sent"] == 1]
    # In lockstep the daemon still ages its state on the wall clock, so a stall of this shared
    # machine can make a tick HOLD (prediction, still sent); never FAILSAFE in a clean hover.
    assert set(sent_modes.tolist()) <= {Mode.ACTIVE, Mode.HOLD}
    assert (sent_modes == Mode.ACTIVE).mean() > 0.95
    _check_bounds(hover)
    assert "can_malformed 0" in hover.stderr and "can_crc 0" in hover.stderr
    # esc.Status and actuator.Status in the tick log, as the emulated nodes report them.
    sent = hover.log.records[hover.log.records["sent"] == 1][30:]
    fans = slice(0, 3)  # the three fans' slots; NaN in the rest
    assert (sent["esc_rpm"][:, fans] > 1000).all() and np.isnan(sent["esc_rpm"][:, 3:]).all()
    assert (sent["esc_current_a"][:, fans] > 0).all()
    assert (sent["esc_age_s"][:, fans] < 0.2).all() and (sent["servo_age_s"] < 0.2).all()
    assert np.isfinite(sent["servo_position_rad"]).all()
    assert (np.abs(sent["servo_position_rad"]) <= LIMIT + 1e-3).all()


def test_lockstep_setpoint_shift_over_can(shift: CanFlight) -> None:
    assert shift.rc == 0, shift.stderr[-3000:]
    t = shift.truth
    st = t["scenario_t_s"]
    err = _position_error(t)
    sp = t["sp_x_ned_m"]
    last_change = st[np.flatnonzero(np.diff(sp) != 0)[-1] + 1]
    after = st >= last_change
    above = np.flatnonzero(after & (err >= 0.05))
    assert above.size and above[-1] < len(st) - 1, "never recovered"
    recovery = float(st[above[-1] + 1] - last_change)
    print(f"CAN lockstep setpoint_shift: recovery {recovery:.2f} s (< 0.05 m)")
    assert recovery <= 2.0
    _check_bounds(shift)
