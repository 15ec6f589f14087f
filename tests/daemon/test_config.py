"""Config errors name the file and the key."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from daemon.config import describe_tables, load_config, parse_config
from daemon.errors import ConfigError

ROOT = Path(__file__).parents[2]
DOCS = ("docs/daemon.md", "docs/can.md")

BASE = "[vehicle]\nmass_kg = 1.0\n[controller]\nlambda = 5.0\n"


def test_defaults_and_foreign_tables_accepted() -> None:
    cfg = parse_config(BASE, "f.toml")
    assert cfg.link.baud == 921600
    assert cfg.mavlink.component_id == 191
    assert cfg.supervisor.hold_max_s == 0.3
    assert cfg.supervisor.plan_timeout_s == 0.035
    sup = cfg.supervisor
    assert (sup.max_position_error_m, sup.max_speed_m_s, sup.max_tilt_rad) == (20.0, 5.0, 0.6)
    assert sup.max_rate_rad_s == 4.0
    assert cfg.offboard.enable is False and cfg.offboard.arm is False
    assert cfg.vehicle["mass_kg"] == 1.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[link]\nbaud = 'fast'\n", "f.toml: link.baud: expected an integer"),
        ("[link]\nbaud_rate = 9600\n", "f.toml: link.baud_rate: unknown key"),
        ("[linkz]\n", "f.toml: linkz: unknown table"),
        ("[supervisor]\nhold_max_s = -1\n", "f.toml: supervisor.hold_max_s: must be >= 0"),
        ("[mavlink]\nstate_source = 'gps'\n", "f.toml: mavlink.state_source: expected one of"),
        ("[reference]\nposition_ned_m = [0, 0]\n", "f.toml: reference.position_ned_m: expected"),
        (
            "[reference]\nposition_ned_m = [0, 0, 9]\n",
            "f.toml: reference.position_ned_m: z = 9.0 is outside the box",
        ),
        ("[offboard]\narm = true\n", "f.toml: offboard.arm: needs offboard.enable"),
        ("[realtime]\ncpu_affinity = [-1]\n", "f.toml: realtime.cpu_affinity: expected a list"),
        ("[realtime]\nmlockall = 1\n", "f.toml: realtime.mlockall: expected true or false"),
        ("[loop]\nperiod_s = nan\n", "f.toml: loop.period_s: expected a finite number"),
        ("[supervisor]\nplan_timeout_s = 0\n", "f.toml: supervisor.plan_timeout_s: must be > 0"),
        ("[supervisor]\nplan_timeout_s = 2\n", "f.toml: supervisor.plan_timeout_s: must be <= 1"),
        (
            "[supervisor]\nplan_timeout_s = '30 ms'\n",
            "f.toml: supervisor.plan_timeout_s: expected a number",
        ),
        (
            "[supervisor]\nmax_speed_m_s = -5\n",
            "f.toml: supervisor.max_speed_m_s: must be > 0",
        ),
        (
            "[supervisor]\nmax_speed_m_s = true\n",
            "f.toml: supervisor.max_speed_m_s: expected a number",
        ),
        ("[supervisor]\nmax_tilt_rad = 4\n", "f.toml: supervisor.max_tilt_rad: must be <= 3.14"),
        (
            "[supervisor]\nmax_rate_rad_s = inf\n",
            "f.toml: supervisor.max_rate_rad_s: expected a finite number",
        ),
        (
            "[supervisor]\nmax_position_error_m = [15]\n",
            "f.toml: supervisor.max_position_error_m: expected a number",
        ),
        (
            "[supervisor]\nmax_position_error_m = 12\n",
            "f.toml: supervisor.max_position_error_m: 12 is less than the diagonal of the"
            " reference box (15.00 m)",
        ),
        ("[supervisor]\nmax_position_m = 12\n", "f.toml: supervisor.max_position_m: unknown key"),
    ],
)
def test_errors_name_the_key(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(BASE + text, "f.toml")
    assert str(info.value).startswith(message), str(info.value)


def test_table_not_a_table() -> None:
    with pytest.raises(ConfigError, match=r"^f.toml: link: expected a table"):
        parse_config("link = 3\n" + BASE, "f.toml")


def test_missing_controller_table() -> None:
    with pytest.raises(ConfigError, match=r"^f.toml: controller: missing table"):
        parse_config("[vehicle]\n", "f.toml")


def test_invalid_toml_and_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"^f.toml: invalid TOML"):
        parse_config("[link\n", "f.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "nope.toml")


def test_overrides_are_validated() -> None:
    cfg = parse_config(BASE, "f.toml")
    cfg2 = cfg.with_overrides(link={"device": "/dev/x", "baud": None})
    assert cfg2.link.device == "/dev/x" and cfg2.link.baud == 921600
    with pytest.raises(ConfigError, match=r"link.baud: must be in"):
        cfg.with_overrides(link={"baud": 0})


def test_position_error_limit_follows_the_reference_box() -> None:
    small_box = "[reference]\nbox_min_ned_m = [-2, -2, -2]\nbox_max_ned_m = [2, 2, 0]\n"
    cfg = parse_config(BASE + small_box + "[supervisor]\nmax_position_error_m = 6\n", "f.toml")
    assert cfg.supervisor.max_position_error_m == 6.0
    with pytest.raises(ConfigError, match=r"supervisor.max_position_error_m: 5 is less than"):
        cfg.with_overrides(supervisor={"max_position_error_m": 5})


def test_project_config_validates() -> None:
    path = ROOT / "configs" / "flying_platform.toml"
    if not path.exists():
        pytest.skip("configs/flying_platform.toml not written yet")
    load_config(path)


def _toml_literal(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_literal(v) for v in value) + "]"
    return repr(value)


def test_project_config_lists_every_key_with_its_default() -> None:
    doc = tomllib.loads((ROOT / "configs" / "flying_platform.toml").read_text(encoding="utf-8"))
    for name, rows in describe_tables().items():
        listed = doc.get(name, {})
        for key, default, _ in rows:
            assert key in listed, f"[{name}] {key} missing from configs/flying_platform.toml"
            want = list(default) if isinstance(default, tuple) else default
            assert listed[key] == want, f"[{name}] {key} = {listed[key]!r}, default {want!r}"


def test_docs_list_every_key_with_its_default() -> None:
    # The reference tables are hand-written: each table's keys and defaults, in order, must
    # be those of daemon/config.py (the meanings may say more than the field's doc).
    texts = {doc: (ROOT / doc).read_text(encoding="utf-8") for doc in DOCS}
    row = re.compile(r"^\| `(\w+)` \| `(.*?)` \| .* \|$")
    for name, rows in describe_tables().items():
        heading = re.compile(
            rf"^### `\[{name}\]`\n\n\| key \| default \| meaning \|\n"
            r"\|---\|---\|---\|\n((?:\|.*\n)+)",
            re.M,
        )
        tables = [(doc, m) for doc, text in texts.items() if (m := heading.search(text))]
        assert tables, f"[{name}] is documented in none of {', '.join(DOCS)}"
        for doc, m in tables:
            got = [g.groups() for g in map(row.match, m.group(1).splitlines()) if g is not None]
            assert got == [(k, _toml_literal(d)) for k, d, _ in rows], f"{doc}: [{name}]"


def test_a_file_that_is_not_utf8_is_one_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(BASE.encode() + "[link]\ndevice = '/dev/tty\u00e9'\n".encode("latin-1"))
    with pytest.raises(ConfigError, match=r"latin1\.toml: not UTF-8 text"):
        load_config(path)


def test_check_config_builds_the_controller(tmp_path: Path) -> None:
    # ihmpcd --check-config validates the daemon's tables and then [vehicle] and [controller]
    # through configs.vehicle, with the same `file: table.key: what` errors and exit 2.
    from daemon.__main__ import build_parser, configure, load_controller, main

    good = ROOT / "configs" / "flying_platform.toml"
    assert main(["--config", str(good), "--check-config"]) == 0
    bad = tmp_path / "bad.toml"
    text = good.read_text(encoding="utf-8")
    bad.write_text(text.replace("n_max = 135", "n_max = 1.5", 1), encoding="utf-8")
    cfg = configure(build_parser().parse_args(["--config", str(bad)]))
    with pytest.raises(ConfigError, match=r"bad\.toml: controller\.n_max: expected an integer"):
        load_controller(cfg)
    assert main(["--config", str(bad), "--check-config"]) == 2
