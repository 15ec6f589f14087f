"""``ihmpc bench link``'s harness: the stand-in reaches the real daemon and counts what it sends.
The figures (rates, stop times) are the benchmark's to report, not this test's to assert."""

from __future__ import annotations

import json

import pytest

from ihmpc.bench_link import run_link_bench, run_stop_bench
from ihmpc.cli import main

pytestmark = pytest.mark.slow


def test_link_bench_counts_the_daemons_setpoints_and_ticks() -> None:
    (r,) = run_link_bench([200.0], duration_s=1.0, fill=True)
    s = r.summary()
    assert set(s) >= {"setpoint_hz", "missed_ticks", "interval_ms", "daemon_cpu_pct"}
    assert r.setpoints > 0 and r.daemon_ticks > 0 and r.missed_ticks >= 0
    # The stand-in's count and the daemon's tick log describe the same window.
    assert abs(r.setpoints - r.daemon_ticks) <= 0.2 * r.daemon_ticks + 2
    assert r.bytes_in_per_s > 200 * 200  # ODOMETRY (242 B) at 200 Hz, and the filler
    json.dumps(s, allow_nan=True)


def test_stop_bench_checks_every_exit_and_log() -> None:
    r = run_stop_bench(2, seed=3)
    assert r.cycles == 2 and r.bad_exits == 0 and r.unreadable_logs == 0
    assert r.stop_ms["max"] >= r.stop_ms["p50"] > 0


def test_bad_rates_are_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "link", "--rates", "fast"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--rates" in err
