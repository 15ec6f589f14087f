"""``ihmpc``: a bad flag, file or output path is one line on stderr naming it and exit status 2,
found before anything runs (no flight started, no banner, no traceback). The bad config files
of every command are in tests/configs/test_entry_points.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from ihmpc.cli import main

GOLDEN = Path(__file__).resolve().parents[1] / "data" / "golden" / "hover"


def _err_line(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    """Run ``ihmpc argv``; assert exit status 2 and one line on stderr, and return it."""
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's usage errors
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    assert rc == 2, out.err
    assert "Traceback" not in out.err
    lines = out.err.splitlines()
    assert len(lines) == 1, out.err
    return lines[0]


@pytest.fixture
def a_file(tmp_path: Path) -> Path:
    path = tmp_path / "a_file"
    path.write_text("")
    return path


@pytest.mark.parametrize(
    ("flag", "under", "reason"),
    [
        ("--log-dir", "", "cannot write: Not a directory"),
        ("--log-dir", "logs", "cannot create: Not a directory"),
        ("--json", "s.json", "cannot write: Not a directory"),
        ("--plot", "f.png", "cannot write: Not a directory"),
    ],
)
def test_fly_output_paths_are_checked_before_flying(
    flag: str, under: str, reason: str, a_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = a_file / under if under else a_file
    line = _err_line(["fly", "--lockstep", "--duration", "1", flag, str(path)], capsys)
    assert line == f"ihmpc fly: {flag} {path}: {reason}"


def test_fly_json_to_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = _err_line(["fly", "--json", str(tmp_path)], capsys)
    assert line == f"ihmpc fly: --json {tmp_path}: cannot write: Is a directory"


def test_fly_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "missing.toml"
    line = _err_line(["fly", "--config", str(missing)], capsys)
    assert line == f"ihmpc fly: {missing}: cannot read: No such file or directory"
    line = _err_line(["fly", "--scenario", "nope"], capsys)
    assert line.startswith("ihmpc fly: error: argument --scenario: unknown scenario 'nope'")
    assert "hover" in line  # the known names
    line = _err_line(["fly", "--duration", "0"], capsys)
    assert line == "ihmpc fly: duration 0.0 s: must be > 0"
    line = _err_line(["fly", "--duration", "soon"], capsys)
    assert line.startswith("ihmpc fly: error: argument --duration: invalid float value: 'soon'")
    line = _err_line(["fly", "--output", "serial"], capsys)
    assert line.startswith("ihmpc fly: error: argument --output: invalid choice: 'serial'")
    line = _err_line(["hover"], capsys)
    assert line.startswith("ihmpc: error: argument command: invalid choice: 'hover'")
    assert list(tmp_path.iterdir()) == []


def test_daemon_table_errors_are_found_before_flying(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A bad daemon table would make ihmpcd exit 2 mid-flight; ihmpc fly checks it first.
    shipped = Path(__file__).resolve().parents[2] / "configs" / "flying_platform.toml"
    config = tmp_path / "my.toml"
    text = shipped.read_text(encoding="utf-8")
    config.write_text(text.replace("flush_period_s = 0.2", "flush_period_s = -1", 1))
    line = _err_line(["fly", "--config", str(config), "--log-dir", str(tmp_path / "l")], capsys)
    assert line.startswith(f"ihmpc fly: {config}: recording.flush_period_s: must be >= ")
    assert not (tmp_path / "l").exists()


def test_replay_and_plot_output_paths(a_file: Path, capsys: pytest.CaptureFixture[str]) -> None:
    line = _err_line(["replay", str(GOLDEN), "--json", str(a_file / "r.json")], capsys)
    assert line == f"ihmpc replay: --json {a_file / 'r.json'}: cannot write: Not a directory"
    line = _err_line(["plot", str(GOLDEN), "-o", str(a_file / "f.png")], capsys)
    assert line == f"ihmpc plot: -o {a_file / 'f.png'}: cannot write: Not a directory"
