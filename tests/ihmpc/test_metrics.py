"""Summary figures of synthetic logs with known answers (ihmpc.metrics)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from ihmpc_synthetic import make_flight, write_setpoint_track

from ihmpc.flightlog import load_flight, read_truth
from ihmpc.metrics import Percentiles, Summary, format_summary, summarize

REQUIRED_KEYS = {
    "scenario", "ticks", "missed_ticks", "rms_position_error_m", "max_position_error_m",
    "recovery_time_s", "input_bound_violation", "certified_fraction", "solve_ms",
    "latency_ms", "jitter_ms",
}  # fmt: skip


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> tuple[Summary, object]:
    folder = tmp_path_factory.mktemp("synthetic")
    expected = make_flight(folder)
    return summarize(load_flight(folder)), expected


def test_truth_figures(synthetic: tuple[Summary, object]) -> None:
    s, e = synthetic
    assert s.rms_position_error_m == pytest.approx(e.rms_position_error_m, rel=1e-9)
    assert s.max_position_error_m == pytest.approx(e.max_position_error_m, rel=1e-9)
    assert s.recovery_time_s == pytest.approx(e.recovery_time_s, abs=1e-9)
    assert s.recovery_from_s == pytest.approx(2.0)
    assert s.input_bound_violation == pytest.approx(e.input_bound_violation, rel=1e-9)
    assert s.actuator_bound_violation == 0.0
    assert s.offboard_s == pytest.approx(5.01)
    assert s.settled_s == pytest.approx(1.01)  # [4, 5] s, both ends


def test_tick_figures(synthetic: tuple[Summary, object]) -> None:
    s, e = synthetic
    assert s.ticks == e.ticks
    assert s.missed_ticks == e.missed_ticks
    assert s.certified_fraction == pytest.approx(e.certified_fraction)
    assert s.solve_ms.max == pytest.approx(e.solve_ms_max, rel=1e-5)
    assert s.solve_ms.p50 == pytest.approx(np.percentile(np.arange(100) * 1e-2, 50), rel=1e-5)
    assert s.latency_ms.p50 == pytest.approx(e.latency_ms_p50, rel=1e-5)
    assert s.jitter_ms.max == pytest.approx(e.jitter_ms_max, rel=1e-5)
    assert s.commanded_bound_violation == 0.0
    assert s.statuses == {"certified": 95, "uncertified": 5}


def test_json_has_the_issue_keys(synthetic: tuple[Summary, object]) -> None:
    s, _ = synthetic
    out = json.loads(json.dumps(s.to_json()))
    assert set(out) >= REQUIRED_KEYS
    for key in ("solve_ms", "latency_ms", "jitter_ms"):
        assert set(out[key]) == {"p50", "p99", "max"}
    assert out["input_bound_violation"] == pytest.approx(0.25)
    assert "rms position error" in format_summary(s)


def test_never_recovers_is_null(tmp_path: Path) -> None:
    make_flight(tmp_path, recovers=False)
    s = summarize(load_flight(tmp_path))
    assert s.recovery_time_s is None
    assert s.to_json()["recovery_time_s"] is None
    # The settled part is [4, 5) s (2 s after the change), here at 0.2 m throughout.
    assert s.rms_position_error_m == pytest.approx(0.2)


def test_percentiles_of_nothing() -> None:
    p = Percentiles.of([math.nan])
    assert p.count == 0 and p.to_json() == {"p50": None, "p99": None, "max": None}


def test_truth_reader_keeps_modes(tmp_path: Path) -> None:
    make_flight(tmp_path)
    truth = read_truth(tmp_path / "truth.csv")
    assert truth.mode[0] == "AUTO_LOITER" and truth.mode[-1] == "OFFBOARD"
    assert truth["armed"][0] == 1.0


def test_final_error_and_time_to_reach_of_the_synthetic_shift(
    synthetic: tuple[Summary, object],
) -> None:
    s, _ = synthetic
    out = s.to_json()
    # The last row (scenario 5.0 s) is 0.04 m off the shifted set-point (1, 0, -1.5).
    assert out["final_position_error_m"] == pytest.approx(0.04)
    assert out["setpoints"] == [
        {"t_s": 0.0, "position_ned_m": [0.0, 0.0, -1.5], "yaw_rad": 0.0, "time_to_reach_s": 0.0},
        {"t_s": 2.0, "position_ned_m": [1.0, 0.0, -1.5], "yaw_rad": 0.0, "time_to_reach_s": 1.0},
    ]
    text = " ".join(format_summary(s).split())
    assert "final position error 0.0400 m to (1.00, 0.00, -1.50) m" in text
    assert "set-point 1 t = 2.00 s (1.00, 0.00, -1.50) m: reached in 1.00 s" in text


def test_time_to_reach_needs_staying_within_until_the_next_set_point(tmp_path: Path) -> None:
    a, b, c = (0.0, 0.0, -1.5), (1.0, 0.0, -1.5), (1.0, 1.0, -2.0)

    def error_m(t: float) -> float:
        if t < 1.0 - 1e-9:
            return 0.0  # on the start set-point from engagement on
        if t < 1.5 - 1e-9:
            return 1.0
        if t < 1.8 - 1e-9:
            return 0.049  # within 0.05 m from 1.5 s ...
        if t < 2.2 - 1e-9:
            return 0.1  # ... out again ...
        if t < 3.0 - 1e-9:
            return 0.01  # ... and within to the next set-point from 2.2 s: reached in 1.2 s
        return 0.2  # never within 0.05 m of c

    write_setpoint_track(tmp_path, [(0.0, a), (1.0, b), (3.0, c)], error_m, duration_s=5.0)
    s = summarize(load_flight(tmp_path))
    assert [(sp.t_s, sp.position_ned_m) for sp in s.setpoints] == [(0.0, a), (1.0, b), (3.0, c)]
    assert [sp.time_to_reach_s for sp in s.setpoints] == [0.0, pytest.approx(1.2), None]
    assert s.final_position_error_m == pytest.approx(0.2)
    assert s.to_json()["setpoints"][2]["time_to_reach_s"] is None
    text = " ".join(format_summary(s).split())
    assert "set-point 2 t = 3.00 s (1.00, 1.00, -2.00) m: not reached" in text


def test_reached_only_at_the_last_row_and_no_truth(tmp_path: Path) -> None:
    write_setpoint_track(
        tmp_path / "late", [(0.0, (0.0, 0.0, -1.5))], lambda t: 0.0 if t > 1.995 else 0.5, 2.0
    )
    s = summarize(load_flight(tmp_path / "late"))
    assert [sp.time_to_reach_s for sp in s.setpoints] == [pytest.approx(2.0)]
    assert s.final_position_error_m == 0.0
    make_flight(tmp_path / "ticks")
    (tmp_path / "ticks" / "truth.csv").unlink()
    s = summarize(load_flight(tmp_path / "ticks"))
    assert s.setpoints == () and s.to_json()["final_position_error_m"] is None
