"""configs.files and configs.vehicle: reading TOML files, the shipped files, mpc's tables."""

from __future__ import annotations

import errno
import os
import re
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import pytest

from configs import files
from configs.files import ConfigError
from configs.vehicle import (
    build_controller,
    load_controller,
    load_vehicle,
    load_vehicle_params,
    parse_vehicle,
)
from mpc import ControllerConfig
from mpc.models.flying_platform import FlyingPlatformParams

ROOT = Path(__file__).resolve().parents[2]


def test_read_errors_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"nope\.toml: cannot read: No such file"):
        files.read_toml(tmp_path / "nope.toml")
    latin1 = tmp_path / "latin1.toml"
    latin1.write_bytes("name = 'caf\u00e9'\n".encode("latin-1"))
    with pytest.raises(
        ConfigError, match=r"latin1\.toml: not UTF-8 text \(byte 0xe9 at offset 11\)$"
    ):
        files.read_toml(latin1)
    with pytest.raises(
        ConfigError, match=rf"^{re.escape(str(tmp_path))}: cannot read: Is a directory$"
    ):
        files.read_toml(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text("[link\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: invalid TOML: "):
        files.read_toml(bad)
    with pytest.raises(ConfigError, match=r"^bad\.toml: link: missing table \[link\]"):
        files.require_table({}, "link", source="bad.toml")

    class MyError(ValueError):
        pass

    with pytest.raises(MyError):
        files.read_toml(bad, error=MyError)


def test_unreadable_file_is_named_with_the_systems_reason(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "secret.toml"
    path.write_text("x = 1\n")
    if os.geteuid() != 0:  # root reads a mode-000 file: the real case for everyone else
        path.chmod(0)
        with pytest.raises(ConfigError, match=r"secret\.toml: cannot read: Permission denied$"):
            files.read_toml(path)

    def denied(self: Path) -> bytes:
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))

    monkeypatch.setattr(Path, "read_bytes", denied)
    with pytest.raises(ConfigError, match=r"^.*secret\.toml: cannot read: Permission denied$"):
        files.read_toml(path)


def test_writable_dir_creates_and_probes(tmp_path: Path) -> None:
    nested = tmp_path / "a" / "b"
    assert files.writable_dir(nested) == nested and nested.is_dir()
    assert list(nested.iterdir()) == []  # the probe file is gone
    assert files.writable_dir(nested) == nested  # an existing folder is fine
    a_file = tmp_path / "f.txt"
    a_file.write_text("")
    with pytest.raises(ConfigError, match=r"f\.txt: cannot write: Not a directory$"):
        files.writable_dir(a_file)
    with pytest.raises(ConfigError, match=r"f\.txt/logs: cannot create: Not a directory$"):
        files.writable_dir(a_file / "logs")

    class MyError(ValueError):
        pass

    with pytest.raises(MyError):
        files.writable_dir(a_file, error=MyError)


def test_writable_dir_probe_failure_is_cannot_write(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A folder that exists but takes no file (read-only mount, quota, mode): the probe's error.
    def refuse(**kwargs: object) -> tuple[int, str]:
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES))

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(ConfigError, match=r"^.*: cannot write: Permission denied$"):
        files.writable_dir(tmp_path)
    with pytest.raises(ConfigError, match=r"out\.json: cannot write: Permission denied$"):
        files.writable_file(tmp_path / "out.json")


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes in a mode-555 folder")
def test_writable_dir_refuses_a_read_only_folder(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    folder.mkdir(mode=0o555)
    with pytest.raises(ConfigError, match=r"ro: cannot write: Permission denied$"):
        files.writable_dir(folder)
    with pytest.raises(ConfigError, match=r"ro/sub: cannot create: Permission denied$"):
        files.writable_dir(folder / "sub")


def test_writable_file(tmp_path: Path) -> None:
    out = tmp_path / "new" / "s.json"
    assert files.writable_file(out) == out and out.parent.is_dir() and not out.exists()
    out.write_text("kept")
    assert files.writable_file(out) == out and out.read_text() == "kept"  # left unchanged
    with pytest.raises(ConfigError, match=r"new: cannot write: Is a directory$"):
        files.writable_file(out.parent)
    with pytest.raises(ConfigError, match=r"s\.json/x\.png: cannot write: Not a directory$"):
        files.writable_file(out / "x.png")


def test_os_error_text() -> None:
    assert files.os_error_text(FileNotFoundError(2, "No such file or directory", "a")) == (
        "a: No such file or directory"
    )
    assert files.os_error_text(OSError(20, "Not a directory", "/dev/pts/0", None, "x/y")) == (
        "/dev/pts/0 -> x/y: Not a directory"
    )
    assert files.os_error_text(OSError("no pty")) == "no pty"


def test_shipped_files_are_the_package_data() -> None:
    # In a checkout they are the repository's configs/ (a wheel test checks an install).
    assert files.vehicle_config_path() == ROOT / "configs" / "flying_platform.toml"
    assert files.sitl_config_path() == ROOT / "configs" / "sitl.toml"
    assert files.scenario_names() == ("corner", "quick_succession")
    assert files.scenario_path("corner") == ROOT / "configs" / "scenarios" / "corner.toml"
    assert files.scenario_path("nope") is None
    assert files.scenario_path("../sitl") is None  # names only, not paths


def test_shipped_files_are_found_in_a_zip_import(tmp_path: Path) -> None:
    # importlib.resources, not __file__: a zipped package still finds (a copy of) its files.
    archive = tmp_path / "configs.zip"
    with zipfile.ZipFile(archive, "w") as z:
        for path in (ROOT / "configs").rglob("*"):
            if path.suffix in (".py", ".toml"):
                z.write(path, path.relative_to(ROOT).as_posix())
    code = (
        "import configs.files as f, configs.schema, tomllib;"
        "p = f.sitl_config_path(); assert 'configs.zip' in configs.schema.__file__;"
        "print(sorted(tomllib.loads(p.read_text())))"
    )
    proc = subprocess.run(
        [sys.executable, "-S", "-c", code],
        env={"PYTHONPATH": str(archive)},
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "'physics'" in proc.stdout


def test_vehicle_tables() -> None:
    params, config = load_vehicle()
    assert params == FlyingPlatformParams() and config == ControllerConfig()
    assert load_vehicle_params() == params
    doc = {"vehicle": dict(files.read_toml(files.vehicle_config_path())["vehicle"])}
    assert parse_vehicle(doc, source="x.toml") == (params, ControllerConfig())  # optional
    doc["controller"] = {"basis_size": 0}
    with pytest.raises(ConfigError, match=r"^x\.toml: controller\.basis_size: must be >= 1"):
        parse_vehicle(doc, source="x.toml")
    doc["controller"] = 3  # type: ignore[assignment]
    with pytest.raises(ConfigError, match=r"^x\.toml: controller: expected a table"):
        parse_vehicle(doc, source="x.toml")
    with pytest.raises(ConfigError, match=r"^x\.toml: vehicle: missing table"):
        parse_vehicle({}, source="x.toml")


def test_controller_from_the_file() -> None:
    ctrl = load_controller()
    assert ctrl.problem.n_free == 33 and ctrl.period_s == pytest.approx(0.01)
    assert isinstance(ctrl.model.params, FlyingPlatformParams)
    other = build_controller(FlyingPlatformParams(), ControllerConfig(basis_size=6))
    assert other.problem.basis.size == 6


def test_mpc_reads_no_file() -> None:
    # mpc's sources neither read files nor parse TOML (configs/ does), and importing mpc does
    # not load the file-reading modules.
    for path in (ROOT / "mpc").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        for needle in ("tomllib", "open(", "read_text(", "read_bytes("):
            assert needle not in text, f"{path.relative_to(ROOT)}: {needle}"
    code = (
        "import sys, mpc, mpc.models.flying_platform;"
        "bad = {'tomllib', 'configs.files', 'configs.vehicle'} & set(sys.modules);"
        "assert not bad, bad"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
