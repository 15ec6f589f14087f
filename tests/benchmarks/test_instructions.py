"""The harness of ``benchmarks/instructions.py`` (callgrind counts per ``Controller.step``).

What is checked is the counting, never a figure of the controller: a known workload marked as
a segment counts in proportion to its size, an empty segment counts ≈ 0 once the harness is
subtracted, and a few hover ticks come back one count each. Needs valgrind and gcc (skipped
without them); ~15 s of callgrind runs, hence ``slow``.
"""

from __future__ import annotations

import numpy as np
import pytest
from _scripts import load

instructions = load("instructions")


@pytest.mark.slow
@pytest.mark.usefixtures("callgrind")
def test_segments_scale_with_the_work_and_an_empty_one_is_zero() -> None:
    run = instructions.measure_loops([1000, 2000], repeats=3, empty=20, between=5000)
    harness = run.harness
    assert 100 < harness.median < 50_000  # a ctypes call and a Python call, not a tick
    loops = run.of_kind("loop")
    assert len(loops) == 6
    net = run.net(loops)
    ks = np.array([run.segments[i]["k"] for i in loops])
    small, large = float(np.median(net[ks == 1000])), float(np.median(net[ks == 2000]))
    assert small > 10_000  # ≥ 10 instructions a turn of a Python loop
    assert large / small == pytest.approx(2.0, rel=0.10)
    empty = run.net(run.of_kind("empty"))
    assert empty.size == 20
    # Measured after the harness, marked the same way, each after 5000 unmarked turns of the
    # loop (~370 k instructions that must not count): ≈ 0 (a few hundred instructions of
    # allocator jitter at most, against ~75 k for the 1000-turn loop).
    assert abs(float(np.median(empty))) < 50
    assert float(np.max(np.abs(empty))) < 500


@pytest.mark.slow
@pytest.mark.usefixtures("callgrind")
def test_hover_ticks_come_back_one_count_each() -> None:
    run, results = instructions.measure_scenarios(None, ["hover"], ticks=4)
    assert list(results) == ["hover"]
    hover = results["hover"]
    assert hover.instructions.size == 4
    assert np.all(hover.instructions > 10 * run.harness.median)  # a tick, not the harness
    assert hover.iterations.tolist() == [1, 1, 1, 1]
    assert hover.figures()["ticks"] == 4
    assert hover.figures("2+ iterations")["ticks"] == 0
    # Only hover flew: every step segment is one of its 4 ticks.
    assert len(run.of_kind("step")) == 4


def test_bad_arguments_fail_before_valgrind_starts() -> None:
    with pytest.raises(ValueError, match="scenarios"):
        instructions.measure_scenarios(None, ["orbit"], ticks=1)
    with pytest.raises(ValueError, match="ticks"):
        instructions.measure_scenarios(None, ["hover"], ticks=-1)
