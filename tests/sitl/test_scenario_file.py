"""sitl.scenario_file: the example files, every validation error, the set-points on the wire."""

from __future__ import annotations

import csv
import itertools
import math
import subprocess
import sys
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2
from sitl_testkit import REPO, Companion, SitlProcess

from sitl.scenario_file import (
    ScenarioError,
    is_scenario_file,
    load_scenario_file,
    parse_scenario,
    resolve_scenario,
    scenario_choices,
)
from sitl.scenarios import SCENARIOS, ForcePulse, LinkDropout, RateImpulse, SetpointEvent

EXAMPLES = REPO / "configs" / "scenarios"

MINIMAL = """
duration_s = 3.0
[[setpoint]]
t_s = 0.0
position_ned_m = [0.0, 0.0, -1.5]
"""


def test_corner_example() -> None:
    s = load_scenario_file(EXAMPLES / "corner.toml")
    assert s.name == "corner" and s.duration_s == 20.0
    assert s.setpoints == (
        SetpointEvent(0.0, (0.0, 0.0, -1.5)),
        SetpointEvent(1.0, (5.0, 2.0, -1.0)),
        SetpointEvent(9.0, (5.0, 5.0, -5.0)),
    )
    assert s.setpoint_at(-math.inf).position_ned_m == (0.0, 0.0, -1.5)  # before engagement
    assert s.setpoint_at(0.99).position_ned_m == (0.0, 0.0, -1.5)
    assert s.setpoint_at(1.0).position_ned_m == (5.0, 2.0, -1.0)
    assert s.setpoint_at(20.0).position_ned_m == (5.0, 5.0, -5.0)
    last_leg = math.dist(s.setpoints[1].position_ned_m, s.setpoints[2].position_ned_m)
    assert last_leg == pytest.approx(5.0)  # with a 4 m climb


def test_quick_succession_example() -> None:
    s = load_scenario_file(EXAMPLES / "quick_succession.toml")
    times = [e.time_s for e in s.setpoints]
    assert times[0] == 0.0 and len(times) >= 4
    assert all(0.5 <= b - a <= 1.0 for a, b in itertools.pairwise(times))
    for e in s.setpoints:  # inside the box the daemon accepts, (-5, -5, -5)..(5, 5, 0) m
        assert all(-5.0 <= v <= 5.0 for v in e.position_ned_m) and e.position_ned_m[2] <= 0.0


def test_every_field_and_defaults() -> None:
    s = parse_scenario(
        """
        duration_s = 4
        wind_ned_m_s = [1, 0, 0]
        [[setpoint]]
        t_s = 0
        position_ned_m = [0, 0, -1.5]
        [[setpoint]]
        t_s = 2.0
        position_ned_m = [1, 0, -1.5]
        yaw_rad = -3.14159
        [[force_pulse]]
        start_s = 1.0
        duration_s = 0.3
        force_ned_n = [0, 10, 0]
        [[rate_impulse]]
        time_s = 2.5
        delta_rates_frd_rad_s = [1, 0, 0]
        [[dropout]]
        start_s = 3.0
        duration_s = 0.2
        """,
        "some/dir/mine.toml",
    )
    assert s.name == "mine" and s.description == ""  # the file stem
    assert s.duration_s == 4.0 and s.wind_ned_m_s == (1.0, 0.0, 0.0)
    assert s.setpoints[1] == SetpointEvent(2.0, (1.0, 0.0, -1.5), -3.14159)
    assert s.force_pulses == (ForcePulse(1.0, 0.3, (0.0, 10.0, 0.0)),)
    assert s.rate_impulses == (RateImpulse(2.5, (1.0, 0.0, 0.0)),)
    assert s.dropouts == (LinkDropout(3.0, 0.2),)
    assert s.disturbance_at(1.1).force_ned_n is not None and s.dropout_at(3.1)


def _error(text: str) -> str:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text, "corner.toml")
    return str(info.value)


SP = "[[setpoint]]\nt_s = 0.0\nposition_ned_m = [0.0, 0.0, -1.5]\n"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "speed = 1\n" + MINIMAL,
            "corner.toml: speed: unknown key (known: description, duration_s, name, wind_ned_m_s)",
        ),
        (
            MINIMAL + "[wind]\nspeed = 1\n",
            "corner.toml: wind: unknown table (known: dropout, force_pulse, rate_impulse, setpoint",
        ),
        (
            MINIMAL + "[[gust]]\nt_s = 1\n",
            "corner.toml: gust: unknown table (known: dropout, force_pulse, rate_impulse, setpoint",
        ),
        (SP, "corner.toml: duration_s: missing (required)"),
        ("duration_s = 0\n" + SP, "corner.toml: duration_s: must be > 0, got 0"),
        ("duration_s = nan\n" + SP, "corner.toml: duration_s: expected a finite number, got nan"),
        ("duration_s = true\n" + SP, "corner.toml: duration_s: expected a number, got True"),
        ("duration_s = 3\nname = 4\n" + SP, "corner.toml: name: expected a string, got 4"),
        ("duration_s = 3\n", "corner.toml: setpoint: missing (at least one [[setpoint]]"),
        (
            "duration_s = 3\n[setpoint]\nt_s = 0\n",
            "corner.toml: setpoint: expected an array of tables [[setpoint]], got",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1.0\nposition_ned_m = [1.0, 0.0, -1.5]\n"
            "[[setpoint]]\nt_s = 2.0\nposition_ned_m = [1.0, 0.0]\n",
            "corner.toml: setpoint[2].position_ned_m: expected a list of 3 numbers, got [1.0, 0.0]",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1.0\nposition_ned_m = [1.0, inf, -1.5]\n",
            "corner.toml: setpoint[1].position_ned_m: expected a list of 3 finite numbers",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1.0\nposition_ned_m = '1, 0, 0'\n",
            "corner.toml: setpoint[1].position_ned_m: expected a list of 3 numbers, got '1, 0, 0'",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = -1.0\nposition_ned_m = [1.0, 0.0, -1.5]\n",
            "corner.toml: setpoint[1].t_s: must be >= 0, got -1.0",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1.0\n",
            "corner.toml: setpoint[1].position_ned_m: missing (required)",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1\nposition_ned_m = [0, 0, -1]\nyaw = 1\n",
            "corner.toml: setpoint[1].yaw: unknown key (known: position_ned_m, t_s, yaw_rad)",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 1\nposition_ned_m = [0, 0, -1]\nyaw_rad = 3.2\n",
            "corner.toml: setpoint[1].yaw_rad: must be <= 3.14159, got 3.2",
        ),
        (
            "duration_s = 3\n[[setpoint]]\nt_s = 0.5\nposition_ned_m = [0, 0, -1.5]\n",
            "corner.toml: setpoint[0].t_s: the first set-point is the start set-point, at t_s = 0",
        ),
        (
            MINIMAL + "[[setpoint]]\nt_s = 2\nposition_ned_m = [0, 0, -1]\n"
            "[[setpoint]]\nt_s = 1\nposition_ned_m = [0, 0, -2]\n",
            "corner.toml: setpoint[2].t_s: must be > setpoint[1].t_s = 2.0 (sorted by time)",
        ),
        (
            MINIMAL + "[[force_pulse]]\nstart_s = -0.5\nduration_s = 1\nforce_ned_n = [0, 1, 0]\n",
            "corner.toml: force_pulse[0].start_s: must be >= 0, got -0.5",
        ),
        (
            MINIMAL + "[[force_pulse]]\nstart_s = 1\nduration_s = 0\nforce_ned_n = [0, 1, 0]\n",
            "corner.toml: force_pulse[0].duration_s: must be > 0, got 0",
        ),
        (
            MINIMAL + "[[rate_impulse]]\ntime_s = 1\n",
            "corner.toml: rate_impulse[0].delta_rates_frd_rad_s: missing (required)",
        ),
        (
            MINIMAL + "[[dropout]]\nstart_s = 1\nduration_s = 0.2\nlength_s = 1\n",
            "corner.toml: dropout[0].length_s: unknown key (known: duration_s, start_s)",
        ),
        ("duration_s = [\n", "corner.toml: invalid TOML:"),
    ],
)
def test_validation_errors_name_file_table_and_key(text: str, message: str) -> None:
    assert _error(text).startswith(message)


def test_names_and_files_resolve(tmp_path: Path) -> None:
    for name, scenario in SCENARIOS.items():
        assert resolve_scenario(name) is scenario
    path = tmp_path / "hover"  # an existing file, without the suffix; a name wins over a file
    path.write_text(MINIMAL)
    assert is_scenario_file(str(path)) and resolve_scenario(str(path)).duration_s == 3.0
    assert is_scenario_file("missing.toml") and not is_scenario_file("gust")
    with pytest.raises(ScenarioError, match=r"missing\.toml: cannot read"):
        resolve_scenario("missing.toml")
    with pytest.raises(ScenarioError, match="unknown scenario 'nope': give one of hover"):
        resolve_scenario("nope")


def test_shipped_scenario_files_resolve_by_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)  # found through the package, not the current folder
    assert resolve_scenario("corner") == load_scenario_file(EXAMPLES / "corner.toml")
    assert resolve_scenario("quick_succession").name == "quick_succession"
    assert scenario_choices() == (*SCENARIOS, "corner", "quick_succession")
    with pytest.raises(ScenarioError, match=r"give one of hover.*, corner, quick_succession or"):
        resolve_scenario("nope")


def test_sitl_refuses_a_bad_file_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("extra = 1\n" + MINIMAL)
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "--link", str(tmp_path / "tty"), "--scenario", str(bad)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert f"ihmpc-sitl: {bad}: extra: unknown key (known:" in proc.stderr


GENTLE = """
name = "gentle"
duration_s = 1.6
[[setpoint]]
t_s = 0.0
position_ned_m = [0.0, 0.0, -1.5]
[[setpoint]]
t_s = 0.5
position_ned_m = [0.25, 0.0, -1.5]
[[setpoint]]
t_s = 1.0
position_ned_m = [0.25, 0.25, -1.75]
yaw_rad = 0.25
"""


def test_file_setpoints_reach_the_companion_as_from_a_ground_station(tmp_path: Path) -> None:
    """``ihmpc-sitl --scenario FILE.toml`` sends the file's set-points as it sends a named
    scenario's: SET_POSITION_TARGET_LOCAL_NED from system 255, at their scenario times."""
    scenario = tmp_path / "gentle.toml"
    scenario.write_text(GENTLE)
    sitl = SitlProcess(
        tmp_path / "tty", "--lockstep", "--scenario", str(scenario), log_dir=tmp_path / "log"
    )
    try:
        assert "scenario gentle" in sitl.startup_line
        comp = Companion(sitl.link)
        comp.request_rate(mavlink2.MAVLINK_MSG_ID_ODOMETRY, 100.0)
        log = comp.fly(ticks=10_000, engage_at_ticks=(120,), wall_timeout_s=60)
        comp.close()
        assert sitl.wait(10) == 0
    finally:
        sitl.kill()
    with open(tmp_path / "log" / "events.csv", newline="") as fh:
        events = list(csv.DictReader(fh))
    engaged_s = next(float(e["t_s"]) for e in events if e["event"] == "offboard_engaged")
    changes = [log.setpoints[0]] + [b for a, b in itertools.pairwise(log.setpoints) if a[1] != b[1]]
    assert [c[1][:3] for c in changes] == [(0.0, 0.0, -1.5), (0.25, 0.0, -1.5), (0.25, 0.25, -1.75)]
    assert changes[2][1][3] == pytest.approx(0.25)
    sent_at = [c[0] * 1e-3 - engaged_s for c in changes[1:]]  # time_boot_ms: sim time
    assert sent_at == pytest.approx([0.5, 1.0], abs=0.011)
