"""End to end: ``ihmpc fly`` flies short lockstep flights (both real programs on ptys), with the
MAVLink and the DroneCAN output; replay checks the CAN commands."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from daemon.can.backend import STOP_REPEATS
from daemon.ticklog import CAN_STATUS_FIELDS, read_tick_log
from ihmpc.cli import main
from ihmpc.replay import format_report, replay

pytestmark = pytest.mark.slow

REQUIRED_KEYS = {
    "scenario", "ticks", "missed_ticks", "rms_position_error_m", "max_position_error_m",
    "recovery_time_s", "input_bound_violation", "certified_fraction", "solve_ms",
    "latency_ms", "jitter_ms",
}  # fmt: skip


def _children() -> set[int]:
    me = os.getpid()
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me:
            out.add(int(stat.parent.name))
    return out


def test_fly_lockstep_hover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    logs = tmp_path / "logs"
    summary_json = tmp_path / "s.json"
    rc = main(
        ["fly", "--scenario", "hover", "--lockstep", "--duration", "3",
         "--log-dir", str(logs), "--json", str(summary_json)]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err[-3000:]
    assert "rms position error" in out.out
    s = json.loads(summary_json.read_text())
    assert set(s) >= REQUIRED_KEYS
    assert s["scenario"] == "hover"
    assert 290 <= s["ticks"] <= 310 and s["missed_ticks"] == 0
    assert s["rms_position_error_m"] < 0.02
    assert s["certified_fraction"] >= 0.99
    assert s["input_bound_violation"] == 0.0
    # Everything the flight leaves, and nothing left running.
    names = {p.name for p in logs.iterdir()}
    assert {"truth.csv", "events.csv", "ihmpcd.toml", "flight.json", "sitl.log"} <= names
    assert any(n.endswith(".ihtl") for n in names) and any(n.endswith(".tlog") for n in names)
    assert _children() == set()
    # A fresh log replays exactly, from the tick log and reconstructed from the .tlog.
    assert replay(logs).ok
    assert replay(next(logs.glob("*.tlog"))).ok
    # MAVLink output: no DroneCAN status in the tick log.
    records = read_tick_log(next(logs.glob("*.ihtl"))).records
    for name in CAN_STATUS_FIELDS:
        assert np.isnan(records[name]).all(), name


@pytest.fixture(scope="module")
def can_flight(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object], int]:
    """A short lockstep ``ihmpc fly --output can`` (SITL --can-link, daemon --output can)."""
    tmp = tmp_path_factory.mktemp("fly_can")
    logs = tmp / "logs"
    summary_json = tmp / "s.json"
    rc = main(
        ["fly", "--scenario", "setpoint_shift", "--lockstep", "--duration", "4", "--output",
         "can", "--log-dir", str(logs), "--json", str(summary_json)]
    )  # fmt: skip
    summary = json.loads(summary_json.read_text()) if summary_json.exists() else {}
    return logs, summary, rc


def test_fly_lockstep_over_can(can_flight: tuple[Path, dict[str, object], int]) -> None:
    logs, s, rc = can_flight
    assert rc == 0, (logs / "ihmpcd.log").read_text()[-3000:]
    assert set(s) >= REQUIRED_KEYS and s["output"] == "can"
    assert 390 <= s["ticks"] <= 410 and s["missed_ticks"] == 0  # type: ignore[operator]
    assert s["input_bound_violation"] == 0.0
    assert s["certified_fraction"] >= 0.99  # type: ignore[operator]
    assert s["recovery_time_s"] is not None and s["recovery_time_s"] <= 2.0  # type: ignore[operator]
    meta = json.loads((logs / "flight.json").read_text())
    assert "--can-link" in meta["sitl_command"]
    assert meta["daemon_command"][-6:-2] == ["--output", "can", "--can-interface", "slcan"]
    assert _children() == set()
    # The DroneCAN status is in the tick log: finite once every node has reported.
    log = read_tick_log(next(logs.glob("*.ihtl")))
    r = log.records[log.records["sent"] == 1]
    for name in CAN_STATUS_FIELDS:
        v = r[name].reshape(len(r), -1)
        heard = v[:, :3] if name.startswith("esc_") else v  # 3 fans; no ESC in the other slots
        assert np.isfinite(heard[30:]).all(), name  # 10 Hz status: all heard within 0.3 s
        assert np.isnan(v[:, heard.shape[1] :]).all(), name
    assert (r["esc_rpm"][30:, :3] > 1000).all() and (r["esc_age_s"][30:, :3] < 0.2).all()
    assert (np.abs(r["servo_position_rad"][30:]) <= math.radians(12.0)).all()


def test_replay_checks_the_can_commands(
    can_flight: tuple[Path, dict[str, object], int], tmp_path: Path
) -> None:
    logs, _, rc = can_flight
    assert rc == 0
    report = replay(logs)
    assert report.ok and report.can is not None, format_report(report)
    assert report.can.compared >= 390
    assert report.can.max_fan_counts == 0 and report.can.max_flap_rad == 0.0
    # + the stop commands the bus took: all, none (the SITL gone first) or some (going)
    assert 0 <= report.can.length_difference <= STOP_REPEATS
    # One RawCommand frame changed in a copy: caught, located, exit 1.
    bad = tmp_path / "bad"
    shutil.copytree(logs, bad)
    (can_log,) = bad.glob("ihmpcd-*.log")
    lines = can_log.read_text().splitlines()
    raw = [i for i, ln in enumerate(lines) if " 08040664#" in ln and ln.endswith(" T")]
    i = raw[150]
    head, rest = lines[i].split("#", 1)
    data, flag = rest.split(" ", 1)
    b = bytearray.fromhex(data)
    b[2] ^= 0x10  # inside fan 2's int14
    lines[i] = f"{head}#{b.hex().upper()} {flag}"
    can_log.write_text("\n".join(lines) + "\n")
    tampered = replay(bad)
    assert not tampered.ok and tampered.can is not None
    assert tampered.can.exceeded == 1 and tampered.can.max_fan_counts >= 2
    sent = np.flatnonzero(read_tick_log(next(bad.glob("*.ihtl"))).records["sent"] == 1)
    assert tampered.can.first_exceeded_index == sent[150]
    assert tampered.max_deviation_n == 0.0  # the inputs themselves still replay exactly
    assert main(["replay", str(bad)]) == 1
    assert main(["replay", str(logs)]) == 0
    # --against: the clean flight's replayed commands against the tampered log's.
    against = replay(logs, against=bad)
    assert not against.ok and against.can is not None and against.can.exceeded == 1
