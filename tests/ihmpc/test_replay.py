"""ihmpc replay: the golden logs replay within tolerance; an injected deviation is caught."""

from __future__ import annotations

import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from daemon.ticklog import MAGIC, read_tick_log
from ihmpc.cli import main
from ihmpc.replay import DEFAULT_TOLERANCE_N, recorded_ticks, replay

GOLDEN = Path(__file__).parents[1] / "data" / "golden"
SCENARIOS = ("hover", "setpoint_shift")


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_golden_log_replays(scenario: str) -> None:
    """If this fails after an intended change, re-record: tests/data/record_golden.py."""
    report = replay(GOLDEN / scenario)
    assert report.compared > 200, report
    assert report.ok, report
    assert report.max_deviation_n <= DEFAULT_TOLERANCE_N


def test_golden_logs_are_small() -> None:
    # ~1570 records of 636 bytes (96 of them the governor's effective reference, issue 9).
    assert sum(p.stat().st_size for p in GOLDEN.rglob("*") if p.is_file()) < 1_200_000


def _inject(src: Path, dst: Path, index: int, input_index: int, delta_n: float) -> None:
    """Copy a tick log with one recorded input changed (CRC re-sealed)."""
    data = bytearray(src.read_bytes())
    (hlen,) = struct.unpack_from("<I", data, 8)
    log = read_tick_log(src)
    records = log.records.copy()
    records["u"][index, input_index] += delta_n
    raw = records.tobytes()
    size = records.dtype.itemsize
    body = bytearray(raw)
    for k in range(len(records)):
        rec = body[k * size : (k + 1) * size]
        struct.pack_into("<I", body, k * size + size - 4, zlib.crc32(rec[: size - 4]))
    dst.write_bytes(bytes(data[: 12 + hlen]) + bytes(body))
    assert data[:8] == MAGIC


@pytest.fixture
def tampered(tmp_path: Path) -> tuple[Path, int]:
    src = GOLDEN / "setpoint_shift" / "ticks.ihtl"
    ticks = recorded_ticks(src)
    steps = np.flatnonzero(ticks.sent & np.isfinite(ticks.u).all(axis=1))
    index = int(steps[len(steps) // 2])
    folder = tmp_path / "tampered"
    folder.mkdir()
    _inject(src, folder / "ticks.ihtl", index, 5, 0.01)  # T_23 + 10 mN
    return folder, index


def test_injected_deviation_is_detected(tampered: tuple[Path, int]) -> None:
    folder, index = tampered
    report = replay(folder)
    assert not report.ok
    assert report.worst_index == index and report.worst_input == "T_23"
    assert report.max_deviation_n == pytest.approx(0.01, rel=1e-6)
    assert report.exceeded == 1 and report.first_exceeded_index == index


def test_cli_exit_status(tampered: tuple[Path, int], capsys: pytest.CaptureFixture[str]) -> None:
    folder, _ = tampered
    assert main(["replay", str(GOLDEN / "hover")]) == 0
    assert main(["replay", str(folder)]) == 1
    assert "DEVIATION" in capsys.readouterr().out
    # A tolerance above the injected 10 mN lets it through.
    assert main(["replay", str(folder), "--tolerance", "0.02"]) == 0


def test_against_another_log(tampered: tuple[Path, int], tmp_path: Path) -> None:
    folder, index = tampered
    clean = tmp_path / "clean"
    shutil.copytree(GOLDEN / "setpoint_shift", clean)
    assert replay(clean, against=clean).ok
    report = replay(clean, against=folder)
    assert not report.ok and report.worst_index == index


def test_not_a_log(tmp_path: Path) -> None:
    (tmp_path / "x.bin").write_bytes(b"nothing")
    assert main(["replay", str(tmp_path / "x.bin")]) == 2
    assert main(["replay", str(tmp_path)]) == 2
