"""arm/check.sh's scripts parse (``bash -n``) and arm/summary.py reads recorded output: no qemu."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
from pathlib import Path
from types import ModuleType

import pytest

ARM = Path(__file__).resolve().parents[2] / "arm"


def _summary() -> ModuleType:
    spec = importlib.util.spec_from_file_location("arm_summary", ARM / "summary.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


summary = _summary()


@pytest.mark.parametrize("script", ["check.sh", "install.sh"])
def test_the_scripts_parse(script: str) -> None:
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("no bash")
    done = subprocess.run([bash, "-n", str(ARM / script)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_pytest_closing_line() -> None:
    log = (
        "....F.s\n"
        "FAILED tests/mpc/test_kernels.py::test_x - AssertionError: 1 != 2\n"
        "===== 1 failed, 424 passed, 2 skipped, 3 warnings in 512.31s (0:08:32) =====\n"
    )
    assert summary.pytest_counts(log) == {
        "failed": 1, "passed": 424, "skipped": 2, "warnings": 3, "seconds": 512.31,
    }  # fmt: skip
    assert summary.pytest_detail(log) == (
        "424 passed, 1 failed, 2 skipped in 512 s; failed: tests/mpc/test_kernels.py::test_x"
    )
    assert summary.pytest_counts("426 passed in 34.37s\n") == {"passed": 426, "seconds": 34.37}
    assert summary.pytest_detail("Traceback …\nImportError: x\n").startswith("no pytest summary")


def test_wheels_and_venv_lines() -> None:
    log = (
        "Processing /var/cache/ihmpc/wheels/daqp-0.11.0-cp311-cp311-linux_armv7l.whl\n"
        "File was already downloaded /var/cache/ihmpc/wheels/pymavlink-2.4.50-cp311-cp311-"
        "linux_armv7l.whl\n"
        "  Created wheel for ihmpc: filename=ihmpc-0.1.0-cp311-cp311-linux_armv7l.whl size=5497"
        " sha256=31\n"
    )
    assert summary.wheels_detail(log) == (
        "built ihmpc-0.1.0-cp311-cp311-linux_armv7l.whl; cached daqp-0.11.0-cp311-cp311-linux_"
        "armv7l.whl, pymavlink-2.4.50-cp311-cp311-linux_armv7l.whl"
    )
    assert summary.venv_detail("x\nkernels: compiled (mpc._kernels)\ny\n") == (
        "kernels: compiled (mpc._kernels)"
    )


def test_json_steps(tmp_path: Path) -> None:
    ms = {"p50": 1.25, "p99": 12.5, "max": 30.0}
    (tmp_path / "bench.json").write_text(json.dumps({
        "backend": "daqp",
        "hover": {"ticks": 2000, "solve_ms": ms, "iterations": {"mean": 1.0, "max": 1},
                  "certified_fraction": 1.0},
    }))  # fmt: skip
    assert summary.detail("bench", tmp_path / "bench.log", tmp_path) == (
        "daqp: hover 2000 ticks solve p50 1.250 ms p99 12.500 ms max 30.00 ms, iterations"
        " 1.00/1, certified 100.0 %"
    )
    (tmp_path / "fly.json").write_text(json.dumps({
        "scenario": "hover", "ticks": 501, "missed_ticks": 0, "certified_fraction": 1.0,
        "rms_position_error_m": 0.0017, "max_position_error_m": 0.0035,
        "input_bound_violation": 0.0, "solve_ms": ms,
    }))  # fmt: skip
    assert summary.detail("fly", tmp_path / "fly.log", tmp_path).startswith(
        "hover 501 ticks (missed 0), certified 100.0 %, rms position error 1.7 mm"
    )
    figures = {"ticks": 300, "mean": 412_345.0, "p50": 400_000.0, "p99": 2.5e6, "max": 3.1e6}
    (tmp_path / "callgrind.json").write_text(json.dumps({
        "harness": {"median": 3616.0},
        "scenarios": {"hover": {"paths": {"all": figures}}},
    }))  # fmt: skip
    assert summary.detail("callgrind", tmp_path / "c.log", tmp_path) == (
        "instructions per Controller.step: hover 300 ticks mean 412.3 k p50 400.0 k p99 2.50 M"
        " max 3.10 M (harness 3,616)"
    )
    assert summary.detail("fly", tmp_path / "none.log", tmp_path / "absent").startswith("no JSON")


def test_summary_table() -> None:
    rows = ["host\tok\t0.1\t0.80\tx86_64", "tests-mpc\tFAIL\t512.3\t1.9\t1 failed"]
    lines = summary.table("armhf", rows, 600.4)
    assert lines[1] == "arm-check armhf host         ok        0.1 s (load 0.80): x86_64"
    assert lines[-1] == "arm-check armhf: FAILED: tests-mpc; 600 s in all"
    last = summary.table("arm64", rows[:1], 5)[-1]
    assert last == "arm-check arm64: all steps passed; 5 s in all"
