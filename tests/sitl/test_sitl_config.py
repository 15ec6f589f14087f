"""sitl.config: configs/sitl.toml, type and range checks, ``file: table.key`` errors; and the
SITL's independence from the daemon."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

from sitl.config import (
    DEFAULT_STREAM_RATES_HZ,
    SitlConfig,
    SitlConfigError,
    describe_tables,
)

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "configs" / "sitl.toml"


def test_shipped_file_lists_every_key_with_its_default() -> None:
    assert SitlConfig.from_toml() == SitlConfig()
    assert SitlConfig.from_toml(SHIPPED) == SitlConfig()
    doc = tomllib.loads(SHIPPED.read_text(encoding="utf-8"))
    assert set(doc) == set(describe_tables())
    for name, rows in describe_tables().items():
        for key, default, doc_line in rows:
            assert key in doc[name], f"[{name}] {key} missing from configs/sitl.toml"
            want = list(default) if isinstance(default, tuple) else default
            assert doc[name][key] == want, f"[{name}] {key}"
            assert doc_line


def _literal(value: Any) -> str:
    if isinstance(value, dict):
        return "PX4's"  # [px4.stream_rates_hz], described in its row
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, tuple):
        return "`[" + ", ".join(repr(v) for v in value) + "]`"
    return f"`{value!r}`"


def test_docs_list_every_key_with_its_default() -> None:
    text = (REPO / "docs" / "sitl.md").read_text(encoding="utf-8")
    row = re.compile(r"^\| `(\w+)` \| (.*?) \| .* \|$")
    for name, rows in describe_tables().items():
        heading = re.compile(
            rf"^### `\[{name}\]`\n\n\| key \| default \| meaning \|\n"
            r"\|---\|---\|---\|\n((?:\|.*\n)+)",
            re.M,
        )
        m = heading.search(text)
        assert m is not None, f"[{name}] is not documented in docs/sitl.md"
        got = [g.groups() for g in map(row.match, m.group(1).splitlines()) if g is not None]
        assert got == [(k, _literal(d)) for k, d, _ in rows], f"docs/sitl.md: [{name}]"


def error(text: str) -> str:
    with pytest.raises(SitlConfigError) as info:
        SitlConfig.from_dict(tomllib.loads(text), source="s.toml")
    return str(info.value)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[physic]\n", "s.toml: physic: unknown table (known: actuators, link, lockstep, physics,"),
        ("physics = 3\n", "s.toml: physics: expected a table, got 3"),
        ("[physics]\nrate = 500\n", "s.toml: physics.rate: unknown key (known: control_period_s,"),
        ("[physics]\nrate_hz = '500'\n", "s.toml: physics.rate_hz: expected a number, got '500'"),
        ("[physics]\nrate_hz = 0\n", "s.toml: physics.rate_hz: must be >= 1, got 0"),
        (
            "[physics]\ncontrol_period_s = 0.003\n",
            "s.toml: physics.control_period_s: must be a whole number of physics steps",
        ),
        (
            "[physics]\nstart_position_ned_m = [0, 0]\n",
            "s.toml: physics.start_position_ned_m: expected a list of 3 numbers",
        ),
        (
            "[actuators]\nfan_time_constant_s = 0\n",
            "s.toml: actuators.fan_time_constant_s: must be > 0, got 0",
        ),
        ("[sensors]\ngyro_noise_rad_s = -1\n", "s.toml: sensors.gyro_noise_rad_s: must be >= 0"),
        ("[sensors]\npose_delay_s = inf\n", "s.toml: sensors.pose_delay_s: expected a finite"),
        ("[link]\nbaud = 9600.0\n", "s.toml: link.baud: expected an integer, got 9600.0"),
        ("[link]\ncorrupt_rate = 1.5\n", "s.toml: link.corrupt_rate: must be <= 1, got 1.5"),
        ("[link]\ntx_buffer_bytes = 100\n", "s.toml: link.tx_buffer_bytes: must be in [280,"),
        ("[px4]\ncom_of_loss_t_s = true\n", "s.toml: px4.com_of_loss_t_s: expected a number"),
        (
            "[px4.stream_rates_hz]\nGPS_RAW_INT = 5\n",
            "s.toml: px4.stream_rates_hz.GPS_RAW_INT: unknown key (known: ACTUATOR_OUTPUT_STATUS,",
        ),
        (
            "[px4.stream_rates_hz]\nODOMETRY = -1\n",
            "s.toml: px4.stream_rates_hz.ODOMETRY: must be >= 0, got -1",
        ),
        (
            "[lockstep]\ntrigger_message = 'ODOM'\n",
            "s.toml: lockstep.trigger_message: expected one of 'HEARTBEAT',",
        ),
        ("[lockstep]\ntimeout_s = 0\n", "s.toml: lockstep.timeout_s: must be > 0, got 0"),
    ],
)
def test_errors_name_file_table_and_key(text: str, message: str) -> None:
    got = error(text)
    assert got.startswith(message), got


def test_partial_tables_keep_defaults() -> None:
    cfg = SitlConfig.from_dict(
        tomllib.loads("[link]\nbaud = 57600\n[px4.stream_rates_hz]\nODOMETRY = 100\n")
    )
    assert cfg.link.baud == 57600 and cfg.link.tx_buffer_bytes == 2048
    assert cfg.px4.stream_rates_hz == {**DEFAULT_STREAM_RATES_HZ, "ODOMETRY": 100.0}
    assert cfg.physics == SitlConfig().physics


def test_overrides_are_validated() -> None:
    cfg = SitlConfig().with_overrides("s.toml", link={"baud": 57600, "latency_ms": None})
    assert cfg.link.baud == 57600 and cfg.link.latency_ms == 0.0
    with pytest.raises(SitlConfigError, match=r"^s.toml \(command line\): link.corrupt_rate"):
        SitlConfig().with_overrides("s.toml", link={"corrupt_rate": 2.0})


def run_sitl(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl", "--link", str(tmp_path / "tty"), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_sitl_refuses_bad_config_and_flags_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[link]\nbaud = 'fast'\n")
    proc = run_sitl(tmp_path, "--sitl-config", str(bad))
    assert proc.returncode == 2
    assert f"ihmpc-sitl: {bad}: link.baud: expected an integer, got 'fast'" in proc.stderr
    proc = run_sitl(tmp_path, "--corrupt-rate", "2")
    assert proc.returncode == 2
    assert "(command line): link.corrupt_rate: must be <= 1, got 2.0" in proc.stderr
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text("[vehicle]\nmass_kg = 8.0\n")
    proc = run_sitl(tmp_path, "--config", str(vehicle))
    assert proc.returncode == 2
    assert f"ihmpc-sitl: {vehicle}: vehicle." in proc.stderr and "missing (required)" in proc.stderr


def test_sitl_checks_its_log_dir_and_link_before_starting(tmp_path: Path) -> None:
    # One line naming the flag and the path, exit 2, nothing started (no link, no traceback).
    a_file = tmp_path / "a_file"
    a_file.write_text("")
    for log_dir, reason in (
        (a_file, "cannot write: Not a directory"),
        (a_file / "logs", "cannot create: Not a directory"),
    ):
        proc = run_sitl(tmp_path, "--log-dir", str(log_dir))
        assert proc.returncode == 2
        assert "Traceback" not in proc.stderr
        assert proc.stderr.splitlines() == [f"ihmpc-sitl: --log-dir {log_dir}: {reason}"]
        assert not (tmp_path / "tty").exists()
    proc = subprocess.run(
        [sys.executable, "-m", "sitl", "--link", str(a_file / "tty")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.splitlines()[-1] == (
        f"ihmpc-sitl: --link {a_file / 'tty'}: cannot create: Not a directory"
    )


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module)
    return out


def _daemon_imports(paths: list[Path]) -> dict[str, list[str]]:
    offenders: dict[str, list[str]] = {}
    for path in paths:
        bad = {m for m in _imports(path) if re.match(r"^daemon(\.|$)", m)}
        if bad:
            offenders[str(path.relative_to(REPO))] = sorted(bad)
    return offenders


def test_the_configuration_does_not_import_the_daemon() -> None:
    paths = [REPO / "sitl" / n for n in ("config.py", "scenario_file.py", "__main__.py")]
    assert not _daemon_imports([*paths, *(REPO / "configs").rglob("*.py")])


def test_nothing_under_sitl_imports_the_daemon() -> None:
    assert not _daemon_imports(list((REPO / "sitl").rglob("*.py")))
