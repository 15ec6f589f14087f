"""``ihmpc fly --scenario FILE.toml``: usage errors, and a short lockstep flight from a file whose
set-points reach the daemon (the flight's quality is not what is tested here)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from daemon.ticklog import read_tick_log
from ihmpc.cli import main
from ihmpc.fly import FlightError, FlightSpec, fly

CORNER = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "corner.toml"


@pytest.mark.parametrize(
    ("scenario", "message"),
    [
        ("nope", "argument --scenario: unknown scenario 'nope': give one of hover"),
        ("missing.toml", "argument --scenario: missing.toml: cannot read"),
    ],
)
def test_bad_scenario_is_a_usage_error(
    scenario: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as info:
        main(["fly", "--scenario", scenario])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.splitlines()) == 1  # one line, no usage block


def test_invalid_file_is_refused_before_flying(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = 5\n")
    with pytest.raises(SystemExit):
        main(["fly", "--scenario", str(bad)])
    assert f"{bad}: setpoint: missing" in capsys.readouterr().err
    with pytest.raises(FlightError, match="setpoint: missing"):
        fly(FlightSpec(scenario=str(bad)), tmp_path / "logs")
    assert not (tmp_path / "logs").exists()


@pytest.mark.slow
def test_fly_a_scenario_file_by_relative_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    shutil.copy(CORNER, tmp_path / "corner.toml")
    monkeypatch.chdir(tmp_path)  # the SITL runs in the repository: the path must be resolved
    rc = main(
        ["fly", "--scenario", "corner.toml", "--lockstep", "--duration", "2.5",
         "--log-dir", "logs", "--json", "s.json"]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err[-3000:]
    assert "final position error" in out.out and "set-point 1" in out.out
    s = json.loads(Path("s.json").read_text())
    assert [(e["t_s"], e["position_ned_m"]) for e in s["setpoints"]] == [
        (0.0, [0.0, 0.0, -1.5]),
        (pytest.approx(1.0, abs=0.011), [5.0, 2.0, -1.0]),
    ]
    assert s["setpoints"][0]["time_to_reach_s"] == 0.0
    assert s["final_position_error_m"] > 0.05  # 1.5 s into a 5.4 m leg
    # The daemon took the file's set-point as its reference (it came as from a ground station).
    records = read_tick_log(next(Path("logs").glob("*.ihtl"))).records
    references = np.unique(records["reference"][:, :3], axis=0)
    assert [tuple(r) for r in references] == [(0.0, 0.0, -1.5), (5.0, 2.0, -1.0)]
