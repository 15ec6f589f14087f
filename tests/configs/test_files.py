"""configs.files and configs.vehicle: reading TOML files, the shipped files, mpc's tables."""

from __future__ import annotations

import subprocess
import sys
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
    with pytest.raises(ConfigError, match=r"latin1\.toml: not UTF-8 text \(TOML files are UTF-8\)"):
        files.read_toml(latin1)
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
