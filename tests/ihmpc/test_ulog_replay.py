"""A PX4 flight log streamed by ``ihmpc-sitl --ulog`` into the real ``ihmpcd``, end to end.

Real processes on a real pty, in lockstep (the counts and orders asserted, never wall time):
the real log's cut replays the same inputs twice, bit for bit; the log's state gaps and an
estimator reset reach the supervisor as HOLD and FAILSAFE with the log's cause; a log without
the needed topics is one line.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pyulog import ULog  # type: ignore[import-untyped]

from daemon.ticklog import read_tick_log
from ihmpc.cli import main
from ihmpc.ulog_report import report

FIXTURES = Path(__file__).resolve().parents[1] / "data" / "ulog"
CUT = FIXTURES / "cubeorange-v1.11.2-cut.ulg"

_spec = importlib.util.spec_from_file_location("ulog_fixtures", FIXTURES / "make_fixtures.py")
assert _spec is not None and _spec.loader is not None
make = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make)


def _replay(log: Path, out: Path, *extra: str) -> dict[str, Any]:
    report_json = str(out / "report.json")
    rc = main(["replay", str(log), "--log-dir", str(out), "--json", report_json, *extra])
    assert rc == 0
    result: dict[str, Any] = json.loads((out / "report.json").read_text())
    return result


def _ticks(folder: Path) -> Any:
    return read_tick_log(next(folder.glob("*.ihtl"))).records


def test_the_same_log_twice_commands_the_same_inputs(tmp_path: Path) -> None:
    a = _replay(CUT, tmp_path / "a")
    b = _replay(CUT, tmp_path / "b")
    ra, rb = _ticks(tmp_path / "a"), _ticks(tmp_path / "b")
    assert len(ra) == len(rb) == a["ticks"]
    for name in ("mode", "status", "sent", "u", "actuators", "state", "reference"):
        np.testing.assert_array_equal(ra[name].view(np.uint8), rb[name].view(np.uint8), name)
    assert a["inputs_sha256"] == b["inputs_sha256"]
    # Every state of the log became a tick: one ODOMETRY per 10 ms of the states' span.
    span_s = a["state_span_s"][1] - a["state_span_s"][0]
    assert a["ticks"] == round(span_s * 1e6) // 10_000 + 1
    assert a["ticks_by_mode"]["ACTIVE"] == a["ticks"] - 1  # the first tick takes the link
    assert [(t["old"], t["new"]) for t in a["transitions"]] == [
        ("WAIT_LINK", "WAIT_STATE"),
        ("WAIT_STATE", "ACTIVE"),
    ]
    assert a["certified_of_solved"] == 1.0
    assert a["sources"]["rates"] == "vehicle_angular_velocity"
    # The inputs it would have commanded: nine thrust components, each finite.
    assert set(a["inputs"]) == {f"T{i}{x}_n" for i in (1, 2, 3) for x in "xyz"}
    assert all(v["min"] <= v["mean"] <= v["max"] for v in a["inputs"].values())


def _with_gaps_and_a_reset(tmp_path: Path) -> Path:
    """The cut with a 150 ms and a 500 ms state gap and a 22 m position reset."""
    ulog = ULog(str(CUT))
    for data in ulog.data_list:
        data.data = {k: np.array(v) for k, v in data.data.items()}
    local = make.topic(ulog, "vehicle_local_position")
    t = local.data["timestamp"].astype(np.int64)
    kept = ~(((t > 21_000_000) & (t < 21_150_000)) | ((t > 21_500_000) & (t < 22_000_000)))
    local.data = {k: v[kept] for k, v in local.data.items()}
    d = local.data
    after = d["timestamp"].astype(np.int64) >= 22_400_000
    d["xy_reset_counter"][after] += 1
    d["delta_xy[0]"][after] = 22.0
    d["x"][after] += 22.0
    path = tmp_path / "gaps-and-reset.ulg"
    ulog.write_ulog(str(path))
    return path


def test_gaps_and_a_reset_reach_the_supervisor_as_on_a_real_link(tmp_path: Path) -> None:
    r = _replay(_with_gaps_and_a_reset(tmp_path), tmp_path / "out")
    assert [g["kind"] for g in r["gaps"]] == ["state", "state"]
    assert [x["kinds"] for x in r["resets"]] == [["xy"]]
    moves = [(t["old"], t["new"]) for t in r["transitions"]]
    assert moves == [
        ("WAIT_LINK", "WAIT_STATE"),
        ("WAIT_STATE", "ACTIVE"),
        ("ACTIVE", "HOLD"),  # the 150 ms gap: the state went stale ...
        ("HOLD", "ACTIVE"),  # ... and came back before hold_max_s
        ("ACTIVE", "HOLD"),  # the 500 ms gap ...
        ("HOLD", "FAILSAFE"),  # ... outlasted hold_max_s = 0.3 s
        ("FAILSAFE", "ACTIVE"),
        ("ACTIVE", "HOLD"),  # the reset's 22 m step: implausible (> 20 m from the set-point)
        ("HOLD", "FAILSAFE"),
    ]
    tr = r["transitions"]
    kinds = [t["cause_kind"] for t in tr]
    assert kinds == ["daemon"] * 2 + ["state gap"] * 5 + ["estimator reset"] * 2
    assert tr[2]["cause"].startswith("state gap 1") and tr[4]["cause"].startswith("state gap 5")
    assert "state" in tr[2]["reason"] and "old" in tr[2]["reason"]
    # On the log's clock: stale (> 35 ms) at the first tick 40 ms after the last ODOMETRY,
    # which is the last grid time before the gap's first missing one (< 10 ms before it).
    for i, gap in ((2, r["gaps"][0]), (4, r["gaps"][1])):
        assert gap["start_s"] + 0.030 < tr[i]["log_time_s"] <= gap["start_s"] + 0.045
    assert tr[7]["cause"].startswith("estimator reset (xy)")
    assert "after an estimator reset" in tr[7]["reason"]
    assert 22.4 <= tr[7]["log_time_s"] <= 22.42
    # The daemon's own events file says what the reset was: a 22 m step.
    events = [json.loads(x) for x in next((tmp_path / "out").glob("*.events")).open()]
    resets = [e for e in events if e["kind"] == "estimator_reset"]
    assert len(resets) == 1 and "position step 22." in resets[0]["text"]
    # Ticks went on through the gaps (the lockstep beacons): none is missing from the grid.
    ticks = _ticks(tmp_path / "out")
    assert np.all(np.diff(ticks["tick"]) == 1)
    span_s = r["state_span_s"][1] - r["state_span_s"][0]
    assert len(ticks) == round(span_s * 1e6) // 10_000 + 1
    assert r["ticks_by_mode"]["FAILSAFE"] > 0 and r["ticks_by_mode"]["HOLD"] > 0


def test_a_long_list_of_transitions_is_cut_on_the_terminal_not_in_the_json() -> None:
    from ihmpc.ulog_report import ReplayTransition, _by_cause, _transition_lines

    many = [
        ReplayTransition(
            float(i), "ACTIVE", "HOLD", "state 40 ms old", f"state gap {i}", "state gap"
        )
        for i in range(40)
    ]
    lines = _transition_lines(many)
    assert len(lines) == 26 and "15 more" in lines[20]
    assert lines[0].strip().startswith("0.000 s") and lines[-1].strip().startswith("39.000 s")
    assert _by_cause(many) == " (by cause: state gap 40)"


def test_a_log_without_the_topics_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(FIXTURES / "no-attitude.ulg")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "no vehicle attitude" in err and err.startswith("ihmpc replay:")


def test_the_report_of_a_folder_that_is_not_a_replay_is_refused(tmp_path: Path) -> None:
    from ihmpc.ulog_report import UlogReportError

    with pytest.raises(UlogReportError, match="not a replay"):
        report(tmp_path)


def _with_parameters(tmp_path: Path, params: dict[str, int | float]) -> Path:
    ulog = ULog(str(CUT))
    ulog._initial_parameters = dict(params)
    path = tmp_path / "with-parameters.ulg"
    ulog.write_ulog(str(path))
    return path


def test_the_flights_own_parameters_are_served_and_its_geometry_checked(tmp_path: Path) -> None:
    """The player answers with the log's parameters; a PX4 >= 1.14 log of an x500 carries its
    CA_ROTOR_*, which ihmpcd with the x500 file checks before flying."""
    from configs.vehicle import load_model

    x500 = Path(__file__).resolve().parents[2] / "configs" / "x500.toml"
    geometry = {
        k: int(v) if k == "CA_ROTOR_COUNT" else float(v)
        for k, v in load_model(x500).px4_geometry_params().items()
    }
    safety = {"COM_OF_LOSS_T": 0.25, "COM_OBL_ACT": 0, "COM_OBL_RC_ACT": 0, "MAV_SYS_ID": 1}
    log = _with_parameters(tmp_path, {**geometry, **safety})
    ok = _replay(log, tmp_path / "ok", "--config", str(x500))
    assert ok["ticks_by_mode"]["ACTIVE"] == ok["ticks"] - 1  # flies from the first state on
    daemon_log = (tmp_path / "ok" / "ihmpcd.log").read_text()
    assert "rotor geometry matches" in daemon_log and "COM_OF_LOSS_T 0.25" in daemon_log
    assert "COM_OF_LOSS_T = " not in daemon_log  # 0.25 s <= hold_max_s: no warning
    # The same log with rotor 3 (index 2) 5 cm off: the daemon refuses, naming it.
    log = _with_parameters(tmp_path, {**geometry, "CA_ROTOR2_PX": 0.124})
    refused = _replay(log, tmp_path / "refused", "--config", str(x500))
    assert refused["ticks_by_mode"]["ACTIVE"] == 0
    assert "CA_ROTOR2_PX" in (tmp_path / "refused" / "ihmpcd.log").read_text()
