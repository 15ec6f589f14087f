"""The wheel: built from a copy of the checkout, installed into a fresh venv, flown from outside.

No network: the wheel is built with the project venv's setuptools (``--no-build-isolation``; the
``test`` extra asks for setuptools ≥ 77), installed with ``--no-deps``, and the fresh venv finds
the third-party dependencies (numpy, scipy, ...) through a ``.pth`` line naming the project
venv's site-packages. A ``.pth`` line only adds a folder to ``sys.path`` (the ``.pth`` files in
it, among them the editable install's finder, are not run), so ``mpc``, ``daemon``, ``sitl``,
``ihmpc`` and ``configs`` come from the wheel alone; the test checks it.
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mpc", "daemon", "sitl", "ihmpc", "configs")
SHIPPED = (
    "configs/flying_platform.toml",
    "configs/sitl.toml",
    "configs/scenarios/corner.toml",
    "configs/scenarios/quick_succession.toml",
    "configs/campaigns/example.toml",
)

pytestmark = pytest.mark.slow


def _run(cmd: list[str], cwd: Path, timeout_s: float) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run(
        cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout_s, check=False
    )
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}"
    return proc


def _build_wheel(tmp_path_factory: pytest.TempPathFactory, env: dict[str, str]) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "setup.py"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so")  # the in-place build's
    for package in PACKAGES:
        shutil.copytree(ROOT / package, src / package, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
           "-w", str(out), str(src)]  # fmt: skip
    base = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    proc = subprocess.run(
        cmd, cwd=src, env={**base, **env}, capture_output=True, text=True, timeout=180
    )
    assert proc.returncode == 0, f"{' '.join(cmd)}\n{proc.stdout}\n{proc.stderr}"
    (built,) = out.glob("ihmpc-*.whl")
    return built


def _install(wheel: Path, target: Path) -> Path:
    """A fresh venv with ``wheel`` and, through a .pth line, the project venv's dependencies."""
    _run([sys.executable, "-m", "venv", "--without-pip", str(target)], target.parent, 60)
    python = target / "bin" / "python"
    purelib = Path(
        _run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            cwd=target,
            timeout_s=30,
        ).stdout.strip()
    )
    _run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
         "--no-index", "-q", str(wheel)],
        cwd=target,
        timeout_s=120,
    )  # fmt: skip
    # Then the dependencies, from the project venv's site-packages, after the wheel's own folder
    # on sys.path (added after the install, so pip saw only the fresh venv).
    deps = {
        sysconfig.get_paths()["purelib"],
        sysconfig.get_paths()["platlib"],
        *site.getsitepackages(),
    }
    (purelib / "zz_project_dependencies.pth").write_text("\n".join(sorted(deps)) + "\n")
    return target


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    try:
        import setuptools
    except ImportError:  # pragma: no cover - the test extra installs it
        pytest.fail("setuptools is not installed: pip install -e '.[test]'")
    if int(setuptools.__version__.split(".")[0]) < 77:
        pytest.fail(f"setuptools {setuptools.__version__} < 77: pip install -e '.[test]'")
    return _build_wheel(tmp_path_factory, {})


_KERNELS = "import mpc._native as k; print(k.description)"
_FRAMING = "from daemon import codec; print('python' if codec._framing is None else 'compiled')"


def test_the_wheel_builds_the_compiled_kernels(wheel: Path, venv: Path, tmp_path: Path) -> None:
    if not (shutil.which("gcc") or shutil.which("cc")):
        pytest.skip("no C compiler: the wheel holds no mpc._kernels")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("mpc/_kernels.") and n.endswith(".so") for n in names), names
    assert any(n.startswith("daemon/_framing.") and n.endswith(".so") for n in names), names
    out = _run([str(venv / "bin" / "python"), "-c", _KERNELS], tmp_path, 60).stdout
    assert out.startswith("compiled (mpc._kernels)")
    out = _run([str(venv / "bin" / "python"), "-c", _FRAMING], tmp_path, 60).stdout
    assert out.strip() == "compiled", out


def test_the_sdist_carries_the_kernels_and_builds_them(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    """What a board without wheels installs from: the sdist holds mpc/_kernels.c and
    setup.py, and ``pip wheel`` of it compiles the extension."""
    if not (shutil.which("gcc") or shutil.which("cc")):
        pytest.skip("no C compiler")
    src = tmp_path_factory.mktemp("sdist-src")
    for name in ("pyproject.toml", "README.md", "setup.py"):
        shutil.copy2(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.so")
    for package in PACKAGES:
        shutil.copytree(ROOT / package, src / package, ignore=ignore)
    dist = tmp_path_factory.mktemp("sdist")
    _run([sys.executable, "setup.py", "-q", "sdist", "-d", str(dist)], src, 120)
    (tarball,) = dist.glob("ihmpc-*.tar.gz")
    with tarfile.open(tarball) as tar:
        names = tar.getnames()
    assert any(n.endswith("/mpc/_kernels.c") for n in names)
    assert any(n.endswith("/daemon/_framing.c") for n in names)
    assert any(n.endswith("/setup.py") for n in names)
    out = tmp_path_factory.mktemp("sdist-wheel")
    _run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(out), str(tarball)],
        cwd=out,
        timeout_s=180,
    )  # fmt: skip
    (built,) = out.glob("ihmpc-*.whl")
    wheel_names = zipfile.ZipFile(built).namelist()
    assert any(n.startswith("mpc/_kernels.") and n.endswith(".so") for n in wheel_names)
    assert any(n.startswith("daemon/_framing.") and n.endswith(".so") for n in wheel_names)


def test_without_a_compiler_the_wheel_falls_back_to_numpy(
    tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> None:
    """``CC=false``: setup.py's extension is optional, so the build goes on without it and the
    installed package says it runs the pure-Python kernels, and flies."""
    built = _build_wheel(tmp_path_factory, {"CC": "false", "LDSHARED": "false"})
    assert not any(n.endswith(".so") for n in zipfile.ZipFile(built).namelist())
    target = _install(built, tmp_path_factory.mktemp("venv-nocc") / "venv")
    out = _run([str(target / "bin" / "python"), "-c", _KERNELS], tmp_path, 60).stdout
    assert out.startswith("pure Python (mpc._kernels not built"), out
    out = _run([str(target / "bin" / "python"), "-c", _FRAMING], tmp_path, 60).stdout
    assert out.strip() == "python", out
    code = (
        "import numpy as np; from mpc import Controller; "
        "from mpc.models.flying_platform import FlyingPlatform as P; "
        "c = Controller.for_model(P()); x = np.zeros(12); x[0] = 1.0; "
        "print(c.step(x)[1].status.value)"
    )
    assert _run([str(target / "bin" / "python"), "-c", code], tmp_path, 120).stdout.strip() == (
        "certified"
    )


def test_wheel_holds_the_packages_and_the_configs(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for package in PACKAGES:
        assert f"{package}/__init__.py" in names, package
    for data in SHIPPED:
        assert data in names, data
    assert "configs/schema.py" in names and "configs/files.py" in names
    assert not any(n.startswith("tests/") for n in names)


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _install(wheel, tmp_path_factory.mktemp("venv") / "venv")


def test_installed_packages_come_from_the_wheel(venv: Path, tmp_path: Path) -> None:
    code = (
        "import json, mpc, daemon, sitl, ihmpc, configs, configs.files as f\n"
        "from sitl.scenario_file import resolve_scenario\n"
        "print(json.dumps({'modules': [m.__file__ for m in (mpc, daemon, sitl, ihmpc, configs)],"
        " 'vehicle': str(f.vehicle_config_path()), 'sitl': str(f.sitl_config_path()),"
        " 'corner': resolve_scenario('corner').duration_s}))"
    )
    out = json.loads(_run([str(venv / "bin" / "python"), "-c", code], tmp_path, 60).stdout)
    for path in [*out["modules"], out["vehicle"], out["sitl"]]:
        assert Path(path).is_relative_to(venv), path
        assert not Path(path).is_relative_to(ROOT), path
    assert Path(out["vehicle"]).is_file() and Path(out["sitl"]).is_file()
    assert out["corner"] == 20.0
    _run(
        [str(venv / "bin" / "ihmpcd"), "--config", out["vehicle"], "--check-config"],
        tmp_path,
        120,
    )


def test_installed_fly_hover_lockstep_from_another_folder(venv: Path, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    proc = _run(
        [str(venv / "bin" / "ihmpc"), "fly", "--scenario", "hover", "--lockstep",
         "--duration", "1", "--log-dir", str(logs), "--json", str(tmp_path / "summary.json")],
        cwd=tmp_path,
        timeout_s=180,
    )  # fmt: skip
    assert "flown in" in proc.stdout
    flight = json.loads((logs / "flight.json").read_text())
    assert flight["sitl_returncode"] == 0 and flight["daemon_returncode"] == 0
    assert Path(flight["config"]).is_relative_to(venv)  # the shipped vehicle file
    assert json.loads((tmp_path / "summary.json").read_text())
