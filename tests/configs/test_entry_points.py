"""Every program that reads a configuration says what is wrong with a file in one line naming it,
with a non-zero exit status and no traceback: ``ihmpcd``, ``ihmpc-sitl``, ``ihmpc fly``,
``ihmpc bench mpc``, ``ihmpc replay`` (issue 11, "clear errors"); and ``ihmpcd``'s log folder is
created and probed before it starts."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

import daemon.app
from daemon.__main__ import main as ihmpcd
from daemon.errors import DaemonError
from ihmpc.cli import main as ihmpc
from sitl.__main__ import main as ihmpc_sitl

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden" / "hover"
SHIPPED = ROOT / "configs" / "flying_platform.toml"

# Each bad file's message (after "PATH: "). Every name ends in .toml, so a --scenario takes it
# as a file too.
BAD_FILES: dict[str, tuple[Callable[[Path], None], str]] = {
    "not_utf8": (lambda p: p.write_bytes(b"[vehicle]\nname = '\xff'\n"), "not UTF-8 text"),
    "folder": (lambda p: p.mkdir(), "cannot read: Is a directory"),
    "missing": (lambda p: None, "cannot read: No such file or directory"),
    "invalid": (lambda p: p.write_text("[vehicle\n"), "invalid TOML: "),
}
NOT_UTF8 = "not UTF-8 text (byte 0xff at offset 18)"

# (program, its arguments around the bad file): every option that reads a TOML file.
COMMANDS: dict[str, tuple[Callable[[list[str]], int], Callable[[Path, str], list[str]], str]] = {
    "ihmpcd --config": (ihmpcd, lambda t, f: ["--config", f, "--check-config"], "ihmpcd"),
    "ihmpc-sitl --config": (
        ihmpc_sitl,
        lambda t, f: ["--link", str(t / "tty"), "--config", f],
        "ihmpc-sitl",
    ),
    "ihmpc-sitl --sitl-config": (
        ihmpc_sitl,
        lambda t, f: ["--link", str(t / "tty"), "--sitl-config", f],
        "ihmpc-sitl",
    ),
    "ihmpc-sitl --scenario": (
        ihmpc_sitl,
        lambda t, f: ["--link", str(t / "tty"), "--scenario", f],
        "ihmpc-sitl",
    ),
    "ihmpc fly --config": (ihmpc, lambda t, f: ["fly", "--config", f], "ihmpc fly"),
    "ihmpc fly --scenario": (
        ihmpc,
        lambda t, f: ["fly", "--scenario", f],
        "ihmpc fly: error: argument --scenario",
    ),
    "ihmpc bench mpc --config": (
        ihmpc,
        lambda t, f: ["bench", "mpc", "--config", f],
        "ihmpc bench",
    ),
    "ihmpc replay --config": (
        ihmpc,
        lambda t, f: ["replay", str(GOLDEN), "--config", f],
        "ihmpc replay",
    ),
}


def _run(main: Callable[[list[str]], int], argv: list[str]) -> int:
    """``main(argv)``'s exit status, be it returned or raised (argparse's usage errors)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def one_line(err: str) -> str:
    """stderr's only line (asserting there is one, and no traceback)."""
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    return lines[0]


@pytest.mark.parametrize("kind", BAD_FILES)
@pytest.mark.parametrize("command", COMMANDS)
def test_a_bad_file_is_one_line_naming_it(
    command: str, kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    main, argv, prefix = COMMANDS[command]
    make, what = BAD_FILES[kind]
    path = tmp_path / f"{kind}.toml"
    make(path)
    rc = _run(main, argv(tmp_path, str(path)))
    assert rc == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith(f"{prefix}: {path}: {what}"), line
    if kind == "not_utf8":
        assert f"{path}: {NOT_UTF8}" in line
    assert not (tmp_path / "tty").exists()  # refused before anything started


@pytest.mark.parametrize(
    "argv",
    [
        [sys.executable, "-m", "daemon", "--config", "{bad}", "--check-config"],
        [sys.executable, "-m", "sitl", "--link", "{tmp}/tty", "--config", "{bad}"],
        [sys.executable, "-m", "ihmpc.cli", "fly", "--config", "{bad}"],
    ],
    ids=["ihmpcd", "ihmpc-sitl", "ihmpc fly"],
)
def test_the_programs_exit_2_with_one_line(argv: list[str], tmp_path: Path) -> None:
    # As a user runs them: the exit status is the process's, stderr all it prints.
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[vehicle]\nname = '\xff'\n")
    args = [a.format(bad=bad, tmp=tmp_path) for a in argv]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert one_line(proc.stderr).endswith(f"{bad}: {NOT_UTF8}")


# ------------------------------------------------------------------ ihmpcd's log folder
def _config_with_log_dir(tmp_path: Path, log_dir: str) -> Path:
    text = SHIPPED.read_text(encoding="utf-8")
    assert 'log_dir = ""' in text
    path = tmp_path / "ihmpcd.toml"
    path.write_text(text.replace('log_dir = ""', f"log_dir = {log_dir!r}", 1), encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("log_dir", "reason"),
    [
        ("a_file", "cannot write: Not a directory"),  # not a folder
        ("a_file/logs", "cannot create: Not a directory"),  # cannot be created
    ],
)
def test_ihmpcd_checks_the_log_dir_before_starting(
    log_dir: str, reason: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "a_file").write_text("")
    path = str(tmp_path / log_dir)
    # From the file...
    config = _config_with_log_dir(tmp_path, path)
    assert ihmpcd(["--config", str(config), "--check-config"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"ihmpcd: {config}: recording.log_dir = {path}: {reason}"
    # ... and from the flag, which overrides it.
    assert ihmpcd(["--config", str(SHIPPED), "--log-dir", path, "--check-config"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line == f"ihmpcd: {SHIPPED} (command line): recording.log_dir = {path}: {reason}"


def test_ihmpcd_creates_a_missing_log_dir(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    logs = tmp_path / "new" / "logs"
    assert ihmpcd(["--config", str(SHIPPED), "--log-dir", str(logs), "--check-config"]) == 0
    assert logs.is_dir() and list(logs.iterdir()) == []  # and left no probe behind
    assert capsys.readouterr().err == ""


def test_ihmpcd_start_up_oserror_is_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # The recorder opens its files when the daemon is built: a failure there (the folder was
    # probed, but a disk may fill or a file be refused) is one line and exit 1.
    tick_log = tmp_path / "ihmpcd-x.ihtl"

    def refuse(*args: object, **kwargs: object) -> None:
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tick_log))

    monkeypatch.setattr(daemon.app, "Daemon", refuse)
    argv = ["--config", str(SHIPPED), "--log-dir", str(tmp_path), "--device", str(tmp_path / "x")]
    assert ihmpcd(argv) == 1
    assert one_line(capsys.readouterr().err) == f"ihmpcd: {tick_log}: Permission denied"

    class RefusedError(DaemonError, OSError):  # as daemon.recorder words its own errors
        pass

    def refuse_worded(*args: object, **kwargs: object) -> None:
        raise RefusedError(f"recording: {tick_log}: cannot open for writing: Permission denied")

    monkeypatch.setattr(daemon.app, "Daemon", refuse_worded)
    assert ihmpcd(argv) == 1
    line = one_line(capsys.readouterr().err)
    assert line == f"ihmpcd: recording: {tick_log}: cannot open for writing: Permission denied"


def test_ihmpcd_usage_error_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(ihmpcd, ["--config", str(SHIPPED), "--baud", "fast"]) == 2
    line = one_line(capsys.readouterr().err)
    assert line.startswith("ihmpcd: error: argument --baud: invalid int value: 'fast'")
