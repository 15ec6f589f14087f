"""``ihmpc fly`` with relative paths: every user path is resolved against the caller's folder
before the children start in theirs, and nothing but what was asked for lands in that folder
(before ``ihmpc fly`` resolved ``--log-dir``, the children got it relative and the SITL wrote
its logs into its own working folder)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ihmpc.cli import main

pytestmark = pytest.mark.slow


def test_relative_log_dir_and_json_land_under_the_callers_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    rc = main(
        ["fly", "--scenario", "hover", "--lockstep", "--duration", "1",
         "--log-dir", "rel/logs", "--json", "s.json"]
    )  # fmt: skip
    out = capsys.readouterr()
    assert rc == 0, out.err[-3000:]
    logs = tmp_path / "rel" / "logs"
    assert f"logs in {logs}" in out.err  # the banner names the absolute folder
    # The caller's folder holds what was asked for and nothing else.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rel", "s.json"]
    assert [p.name for p in (tmp_path / "rel").iterdir()] == ["logs"]
    names = {p.name for p in logs.iterdir()}
    assert {"truth.csv", "events.csv", "sitl.log", "ihmpcd.log", "ihmpcd.toml"} <= names
    assert any(n.endswith(".ihtl") for n in names) and any(n.endswith(".tlog") for n in names)
    assert json.loads((tmp_path / "s.json").read_text())["scenario"] == "hover"
    # Both children were given absolute paths only.
    meta = json.loads((logs / "flight.json").read_text())
    for command in (meta["sitl_command"], meta["daemon_command"]):
        for flag in ("--log-dir", "--config"):
            value = command[command.index(flag) + 1]
            assert Path(value).is_absolute(), (flag, value)
        assert command[command.index("--log-dir") + 1] == str(logs)
    assert Path(meta["config"]).is_absolute()
